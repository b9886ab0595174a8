"""AWGV cells (13) and r-limited cells G_i^R against the definition and fine polygons."""
from __future__ import annotations

import itertools

import numpy as np
import shapely
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from common.coverage.disk.cells import awgv_cells, awgv_r_limited_cells, awgv_semi_axis, disk_cells
from common.coverage.types import Agent
from common.coverage.density import UNIFORM
from common.coverage.disk.envelope import hyperbola_branch_polygon
from common.coverage.laws import coverage_step
from tests.disk_reference import (
    REGION,
    awgv_membership,
    disk_team,
    fine_awgv_cell,
    generic,
    grid_points,
    mismatches_away_from_boundary,
)

SETTINGS = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def strongly_heterogeneous():
    """Teams where some a_ij < 0: one agent's guaranteed radius exceeds another's by more
    than r_i + r_j (H_ij is then the non-convex side of its branch)."""
    return disk_team(min_n=2, max_n=6).filter(lambda ag: any(
        awgv_semi_axis(a.guaranteed_radius, a.uncertainty, b.guaranteed_radius, b.uncertainty) < 0
        for a, b in itertools.permutations(ag, 2)))


@SETTINGS
@given(disk_team(min_n=2, max_n=8))
def test_cells_are_pairwise_disjoint(agents):
    for cells in (awgv_cells(REGION, agents), awgv_r_limited_cells(REGION, agents)):
        assert all(c.is_valid for c in cells)
        for a, b in itertools.combinations(cells, 2):
            # branches of a pair are r_i + r_j apart; with r = 0 they coincide and the
            # inscribed chords of a non-convex side overlap by at most a sliver
            assert a.intersection(b).area < 2e-6
        assert sum(c.area for c in cells) <= REGION.area + 5e-6


# Two agents 1e-13 m apart with a_01 = 0 but r_0 + r_1 > 0 (found by hypothesis): ∂H_01 is the
# bisector of the two points, so G_0 is a half-plane (G_1 is empty, a_10 = r_1 ≥ c), not the
# whole region as when coincident agents were all treated as one point.
COINCIDENT_BISECTOR = [Agent("a0", (0.0, 0.0), sensing_radius=0.25, uncertainty=0.0),
                       Agent("a1", (1e-13, 0.0), sensing_radius=0.25, uncertainty=0.03125)]
# The same 1.6e-179 m apart (a full run's hypothesis example): the reference's distance
# difference must not round to 0 there, which gave G_0 the whole region.
COINCIDENT_BISECTOR_TINY = [Agent("a0", (0.0, 1.6220331765596632e-179), sensing_radius=0.25, uncertainty=0.0),
                            Agent("a1", (0.0, 0.0), sensing_radius=0.25, uncertainty=0.03125)]


@SETTINGS
@given(st.one_of(disk_team(min_n=2, max_n=7), strongly_heterogeneous()))
@example(COINCIDENT_BISECTOR)
@example(COINCIDENT_BISECTOR_TINY)
def test_cells_agree_with_brute_force_grid(agents):
    pts = grid_points(REGION, 0.02)
    full = awgv_membership(pts, agents, limited=False)
    limited = awgv_membership(pts, agents, limited=True)
    # polygonised arcs and branches (64 vertices per turn) stay within ~1 mm of the truth
    assert mismatches_away_from_boundary(awgv_cells(REGION, agents), full, pts, tol=1.5e-3) == 0
    assert mismatches_away_from_boundary(awgv_r_limited_cells(REGION, agents), limited, pts, tol=1.5e-3) == 0


def test_coincident_agents_with_zero_semi_axis_split_by_the_bisector():
    """a_ij = 0 for agents 1e-13 m apart (r_i = 0, r_j = 1/32, R = 1/4): H_ij is the bisector
    half-plane, so G_i^R is half of i's disk and G_j^R is empty; the laws stay finite."""
    agents = COINCIDENT_BISECTOR
    assert awgv_semi_axis(0.25, 0.0, 0.21875, 0.03125) == 0.0
    cells = awgv_r_limited_cells(REGION, agents)
    assert cells[1].is_empty
    assert abs(cells[0].area - 0.5 * np.pi * 0.25**2) < 2e-3 * 0.5 * np.pi * 0.25**2  # inscribed arcs
    assert cells[0].bounds[2] <= 1e-8  # the half x ≤ 0 (the bisector, moved out by at most 1 nm)
    state = coverage_step("awgv", REGION, agents)
    assert abs(state.cell_mass[0] - 0.5 * np.pi * 0.25**2) < 1e-9 and state.cell_mass[1] == 0.0
    assert np.isfinite(state.u).all()


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(st.one_of(disk_team(min_n=2, max_n=5), strongly_heterogeneous()))
def test_masses_match_fine_shapely_cells(agents):
    """Masses from the exact quadrature vs shapely cells built from 4096-vertex disks and
    branches (their error is ~(2π/4096)² relative).  Near |a_ij| = c_ij a branch is a hook
    thinner than the reference's angular step, so those configurations are left to the
    grid test."""
    assume(generic(agents, "awgv"))
    mass = disk_cells("awgv", REGION, agents).masses(UNIFORM)
    for i in range(len(agents)):
        ref = fine_awgv_cell(REGION, agents, i).area
        # + 1e-7 m²: the 4096-vertex branch polygons (angle steps about a focus) lose up to
        # ~1e-7 m² where a cell hugs a strongly curved branch; they converge to the masses
        assert abs(mass[i] - ref) <= 2e-6 * max(ref, 1e-3) + 1e-7, (i, mass[i], ref)


@settings(max_examples=60, deadline=None)
@given(st.floats(-0.3, 0.3), st.floats(0.01, 0.3), st.floats(0, 2 * np.pi))
def test_branch_polygon_is_the_right_side(a, c, angle):
    """hyperbola_branch_polygon = {‖q−q_j‖ − ‖q−q_i‖ ≥ 2a} for both signs of a (the
    non-convex side when a < 0), reaching past the whole region."""
    qi = np.array([0.05, -0.02])
    qj = qi + 2 * c * np.array([np.cos(angle), np.sin(angle)])
    poly = hyperbola_branch_polygon(qi, qj, a, reach=3.0, n=1024)
    pts = np.random.default_rng(0).uniform(-0.8, 0.8, (4000, 2))
    f = np.linalg.norm(pts - qj, axis=1) - np.linalg.norm(pts - qi, axis=1) - 2 * a
    inside = shapely.contains_xy(poly, pts[:, 0], pts[:, 1])
    if a >= c:
        assert poly.is_empty
        return
    if a <= -c:
        assert inside.all()
        return
    far = np.abs(f) > 0.01
    assert (inside[far] == (f[far] >= 0)).all()


def test_neutral_region_and_global_optimum():
    """Well separated agents: each G_i^R is its whole guaranteed disk (S_i^g ⊂ G_i) and the
    cells leave a neutral region between them."""
    agents = [Agent("a", (-0.25, -0.2), sensing_radius=0.15, uncertainty=0.03),
              Agent("b", (0.2, 0.15), sensing_radius=0.2, uncertainty=0.02)]
    state = coverage_step("awgv", REGION, agents)
    for a, m in zip(agents, state.cell_mass):
        assert abs(m - np.pi * a.guaranteed_radius**2) < 1e-12
    assert np.abs(state.u).max() < 1e-12  # every arc is interior: the laws vanish
    full = awgv_cells(REGION, agents)
    assert sum(c.area for c in full) < REGION.area - 1e-3


def test_zero_uncertainty_covers_like_the_power_diagram():
    """With r = 0 the AWGV cells split the disks' overlaps by hyperbolas instead of radical
    lines, but both partition Ω ∩ ∪S_i: same H, hence the same gradient laws."""
    rng = np.random.default_rng(11)
    agents = [Agent(f"a{k}", tuple(rng.uniform(-0.4, 0.4, 2)), sensing_radius=float(rng.uniform(0.1, 0.3)))
              for k in range(6)]
    aw = coverage_step("awgv", REGION, agents)
    pw = coverage_step("power", REGION, agents)
    assert abs(aw.H - pw.H) < 1e-9
    assert np.allclose(aw.u, pw.u, atol=1e-8)


@pytest.mark.parametrize("scheme", ["power", "awgv"])
def test_neighbour_pruning_changes_nothing(scheme, monkeypatch):
    """A 150-agent team: cells, masses and laws with the bucket-grid pruning (only pairs with
    ‖q_i − q_j‖ < R_i + R_j) equal those computed against every other agent."""
    import common.coverage.disk.cells as cells_mod
    from common.coverage.region import make_region

    region = make_region((np.asarray(REGION.vertices) * 4.0).tolist())
    rng = np.random.default_rng(21)
    pts = []
    while len(pts) < 150:
        p = rng.uniform(-2, 2, 2)
        if region.contains(p):
            pts.append(p)
    agents = [Agent(f"a{k}", tuple(p), sensing_radius=float(rng.uniform(0.15, 0.3)),
                    uncertainty=float(rng.uniform(0, 0.03))) for k, p in enumerate(pts)]
    pruned = coverage_step(scheme, region, agents, full_cells=False)
    assert max(len(nb) for nb in pruned.neighbours) < 20  # the grid really prunes
    real = cells_mod.neighbour_pairs
    monkeypatch.setattr(cells_mod, "neighbour_pairs", lambda q, reach: real(q, np.full(len(q), np.inf)))
    everyone = coverage_step(scheme, region, agents, full_cells=False)
    assert np.allclose(pruned.cell_mass, everyone.cell_mass, atol=1e-14)
    assert np.allclose(pruned.u, everyone.u, atol=1e-12)


@pytest.mark.parametrize("scheme", ["power", "awgv"])
def test_full_cells_search_finds_every_cutting_agent(scheme, monkeypatch):
    """Full cells P_i / G_i of a 90-agent team (clustered, so some cells reach far): the
    growing, verified neighbour search gives the same cells as using every pair."""
    import common.coverage.disk.cells as cells_mod
    from common.coverage.disk.cells import disk_cells
    from common.coverage.region import make_region

    region = make_region((np.asarray(REGION.vertices) * 3.0).tolist())
    rng = np.random.default_rng(5)
    pts = []
    while len(pts) < 90:
        p = rng.normal(0, 0.35, 2) if len(pts) < 70 else rng.uniform(-1.5, 1.5, 2)
        if region.contains(p):
            pts.append(p)
    agents = [Agent(f"a{k}", tuple(p), sensing_radius=float(rng.uniform(0.1, 0.3)),
                    uncertainty=float(rng.uniform(0, 0.03))) for k, p in enumerate(pts)]
    searched = disk_cells(scheme, region, agents, limited=False).polygons()
    real = cells_mod.neighbour_pairs
    monkeypatch.setattr(cells_mod, "neighbour_pairs", lambda q, reach: real(q, np.full(len(q), np.inf)))
    everyone = disk_cells(scheme, region, agents, limited=False).polygons()
    for a, b in zip(searched, everyone):
        assert a.symmetric_difference(b).area < 1e-9
    if scheme == "power":
        assert abs(sum(c.area for c in searched) - region.area) < 1e-7
