"""AWGV cells (13) and r-limited cells G_i^R against the definition and fine polygons."""
from __future__ import annotations

import itertools

import numpy as np
import shapely
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from common.cells import Agent, awgv_cells, awgv_r_limited_cells, awgv_semi_axis, disk_cells
from common.density import UNIFORM
from common.geometry import hyperbola_branch_polygon
from common.laws import coverage_step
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


@SETTINGS
@given(st.one_of(disk_team(min_n=2, max_n=7), strongly_heterogeneous()))
def test_cells_agree_with_brute_force_grid(agents):
    pts = grid_points(REGION, 0.02)
    full = awgv_membership(pts, agents, limited=False)
    limited = awgv_membership(pts, agents, limited=True)
    # polygonised arcs and branches (64 vertices per turn) stay within ~1 mm of the truth
    assert mismatches_away_from_boundary(awgv_cells(REGION, agents), full, pts, tol=1.5e-3) == 0
    assert mismatches_away_from_boundary(awgv_r_limited_cells(REGION, agents), limited, pts, tol=1.5e-3) == 0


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
