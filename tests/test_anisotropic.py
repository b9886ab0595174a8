"""Anisotropic scheme (24)–(27): cells partition, H, laws = gradients of H, degenerate poses."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, given, settings, strategies as st

from common.coverage.anisotropic import (
    anisotropic_cells,
    anisotropic_gradients_reference,
    anisotropic_laws,
    anisotropic_objective,
    anisotropic_state,
    place_patterns,
    team_table,
    _reaches_boundary,
)
from common.coverage.arrangement import walk_cells
from common.coverage.types import Agent
from common.coverage.density import UNIFORM, gaussian_mixture
from common.coverage.metrics import area_efficiency, coverage_ratio
from common.coverage.patterns import disk, ellipse, polygon
from common.coverage.region import CHAPTER_REGION_VERTICES, make_region

REGION = make_region(CHAPTER_REGION_VERTICES)
BUMPY = gaussian_mixture([((0.15, 0.1), 0.15, 2.0), ((-0.3, -0.25), 0.25, 1.0)], base=0.3)
ARROW = [[0.25, 0.0], [0.0, 0.12], [-0.04, 0.04], [-0.08, 0.08], [-0.08, -0.08], [0.0, -0.12]]

# Fine patterns for the gradient checks: the FD side differentiates H of the placed polygons,
# the law side integrates over the exact curve; fine polygons make the two the same function.
FINE = dict(resolution=256, samples=720)


def fine_patterns():
    return [
        ellipse(0.25, 0.12, (0.06, 0.0), **FINE),
        ellipse(0.18, 0.14, (0.0, -0.03), **FINE),
        disk(0.16, **FINE),
        polygon(ARROW, samples=720),
    ]


@st.composite
def configurations(draw, max_agents=5, patterns=None):
    pats = patterns if patterns is not None else fine_patterns()
    n = draw(st.integers(1, max_agents))
    agents = []
    for k in range(n):
        x = draw(st.floats(-0.55, 0.55))
        y = draw(st.floats(-0.55, 0.55))
        th = draw(st.floats(-math.pi, math.pi))
        pat = pats[draw(st.integers(0, len(pats) - 1))]
        agents.append(Agent(id=f"a{k}", position=(x, y), heading=th, pattern=pat))
    return agents


def fd_gradients(agents, density, h=1e-5):
    """Central differences of H (computed from the union, independent of the laws)."""
    gq = np.zeros((len(agents), 2))
    gt = np.zeros(len(agents))
    for i, a in enumerate(agents):
        def H_with(**change):
            moved = list(agents)
            moved[i] = replace(a, **change)
            return anisotropic_objective(REGION, moved, density)
        x, y = a.position
        gq[i, 0] = (H_with(position=(x + h, y)) - H_with(position=(x - h, y))) / (2 * h)
        gq[i, 1] = (H_with(position=(x, y + h)) - H_with(position=(x, y - h))) / (2 * h)
        gt[i] = (H_with(heading=a.heading + h) - H_with(heading=a.heading - h)) / (2 * h)
    return gq, gt


def boundaries_apart(agents, gap=1e-3, sliver=2e-5):
    """False where H is not smooth enough for central differences to check its gradient:
    two boundaries that (nearly) coincide or share a segment (collinear polygon edges, an edge
    along ∂Ω) make a kink; two boundaries (or a boundary and ∂Ω) that nearly touch make a
    lens growing like d^(3/2), whose finite difference is off by O(√h)."""
    polys = list(place_patterns(agents).polygons)
    rings = [p.exterior for p in polys]
    omega = REGION.polygon

    def share_segment(ring, other):
        # within 1 nm rather than exactly: rounded poses make collinear edges cross at a point
        return ring.intersection(other.buffer(1e-9)).length > 1e-6

    for i in range(len(rings)):
        if share_segment(rings[i], omega.exterior):
            return False
        if rings[i].distance(omega.exterior) < gap and min(polys[i].difference(omega).area,
                                                           polys[i].intersection(omega).area) < sliver:
            return False
        for j in range(i + 1, len(rings)):
            if shapely.hausdorff_distance(rings[i], rings[j]) <= gap or share_segment(rings[i], rings[j]):
                return False
            if rings[i].distance(rings[j]) < gap and polys[i].intersection(polys[j]).area < sliver:
                return False
    return True


def check_laws_against_fd(agents, density):
    assume(boundaries_apart(agents))
    u, omega = anisotropic_laws(REGION, agents, density)
    gq, gt = fd_gradients(agents, density)
    # Absolute tolerance in units of a typical boundary integral (perimeter ~1 m, φ ~1).
    np.testing.assert_allclose(u, gq, rtol=1e-3, atol=5e-4)
    np.testing.assert_allclose(omega, gt, rtol=1e-3, atol=1e-4)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(agents=configurations())
def test_laws_equal_finite_difference_gradients_of_H_uniform(agents):
    check_laws_against_fd(agents, UNIFORM)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(agents=configurations(max_agents=4))
def test_laws_equal_finite_difference_gradients_of_H_gaussian(agents):
    check_laws_against_fd(agents, BUMPY)


def test_gains_scale_the_laws():
    agents = [Agent("a", (0.0, 0.0), 0.3, pattern=ellipse(0.3, 0.1)), Agent("b", (0.2, 0.1), 1.0, pattern=disk(0.2))]
    u1, w1 = anisotropic_laws(REGION, agents)
    scaled = [replace(agents[0], gain=2.0, rotation_gain=0.5), agents[1]]
    u2, w2 = anisotropic_laws(REGION, scaled)
    np.testing.assert_allclose(u2[0], 2.0 * u1[0])
    assert w2[0] == pytest.approx(0.5 * w1[0])
    np.testing.assert_allclose(u2[1], u1[1])


@settings(max_examples=30, deadline=None)
@given(agents=configurations(max_agents=8, patterns=[
    ellipse(0.25, 0.12, (0.06, 0.0)), disk(0.15), polygon(ARROW),
    ellipse(0.2, 0.1, samples=100), polygon(ARROW, samples=50),   # other interval counts: other batch groups
]))
def test_vectorised_laws_match_the_one_agent_at_a_time_reference(agents):
    for density in (UNIFORM, BUMPY):
        u, omega = anisotropic_laws(REGION, agents, density)
        gq, gt = anisotropic_gradients_reference(REGION, agents, density)
        np.testing.assert_allclose(u, gq, atol=1e-12)
        np.testing.assert_allclose(omega, gt, atol=1e-12)


def _brute_force_partition(cells, common, agents, seed):
    """Every grid point of Ω: covered by exactly one S_i -> in W_i only; by two or more -> in W_c."""
    placed = place_patterns(agents).polygons
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = REGION.bounds
    xs, ys = np.meshgrid(np.linspace(x0, x1, 90), np.linspace(y0, y1, 90))
    pts = np.stack([xs.ravel(), ys.ravel()], 1) + rng.uniform(-1e-3, 1e-3, size=(xs.size, 2))
    boundaries = shapely.union_all([*shapely.boundary(placed), REGION.polygon.exterior])
    clear = boundaries.distance(shapely.points(pts)) > 1e-6      # ambiguous right on a boundary
    pts = pts[clear & shapely.contains_xy(REGION.polygon, pts[:, 0], pts[:, 1])]
    count = np.sum([shapely.contains_xy(p, pts[:, 0], pts[:, 1]) for p in placed], axis=0)
    in_cell = np.array([shapely.contains_xy(c, pts[:, 0], pts[:, 1]) for c in cells]).reshape(len(cells), -1)
    in_common = shapely.contains_xy(common, pts[:, 0], pts[:, 1])
    for i, p in enumerate(placed):
        alone = (count == 1) & shapely.contains_xy(p, pts[:, 0], pts[:, 1])
        np.testing.assert_array_equal(in_cell[i], alone)
    np.testing.assert_array_equal(in_common, count >= 2)


@pytest.mark.parametrize("method", ["overlay", "arrangement", "auto"])
@settings(max_examples=25, deadline=None)
@given(agents=configurations(max_agents=9, patterns=[ellipse(0.25, 0.12, (0.06, 0.0)), disk(0.15), polygon(ARROW)]),
       seed=st.integers(0, 1000))
def test_cells_and_common_region_partition_the_covered_region(method, agents, seed):
    cells, common = anisotropic_cells(REGION, agents, method=method)
    covered = shapely.union_all(place_patterns(agents).polygons).intersection(REGION.polygon)
    total = sum(c.area for c in cells) + common.area
    assert total == pytest.approx(covered.area, rel=1e-9, abs=1e-12)
    pieces = [*cells, common]
    # The checks' own overlays run on a 1e-12 m grid: plain GEOS overlays of pieces that share
    # nearly collinear edges can return garbage (seen: a whole piece as the "intersection").
    grid = 1e-12
    for a in range(len(pieces)):
        for b in range(a + 1, len(pieces)):
            assert shapely.intersection(pieces[a], pieces[b], grid_size=grid).area < 1e-10
    union = shapely.union_all(pieces, grid_size=grid)
    assert shapely.symmetric_difference(covered, union, grid_size=grid).area < 1e-10
    _brute_force_partition(cells, common, agents, seed)


def _walked(agents):
    """The boundary walk's (cells, W_c, areas), or None where the poses are not in general position."""
    placed = place_patterns(agents)
    return walk_cells(placed.vertices, placed.starts, np.asarray(REGION.vertices, dtype=float),
                      _reaches_boundary(REGION, placed), placed.pairs, placed.crossings)


def _assert_same_partition(walked, agents):
    cells, common, areas = walked
    ref_cells, ref_common = anisotropic_cells(REGION, agents, method="arrangement")
    assert len(cells) == len(ref_cells)
    for a, b in zip(cells, ref_cells):
        assert a.is_valid and shapely.symmetric_difference(a, b, grid_size=1e-12).area < 1e-12
    assert common.is_valid and shapely.symmetric_difference(common, ref_common, grid_size=1e-12).area < 1e-12
    np.testing.assert_allclose(areas, [*shapely.area(np.asarray(cells, dtype=object)), common.area], atol=1e-15)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(agents=configurations(max_agents=12, patterns=[
    ellipse(0.25, 0.12, (0.06, 0.0)), disk(0.15), polygon(ARROW), ellipse(0.2, 0.08, resolution=24),
]))
def test_boundary_walk_gives_the_geos_arrangement(agents):
    walked = _walked(agents)
    assume(walked is not None)      # not in general position: the GEOS arrangement decides (tested above)
    _assert_same_partition(walked, agents)


def test_boundary_walk_applies_in_general_position():
    # Random poses are in general position: the walk (not the fallback) gives the cells.
    rng = np.random.default_rng(4)
    pats = [ellipse(0.2, 0.08, (0.05, 0.0)), disk(0.1), polygon(ARROW), ellipse(0.3, 0.1, resolution=40)]
    for n in (1, 2, 5, 12, 40):
        agents = [Agent(f"a{k}", tuple(rng.uniform(-0.6, 0.6, 2)), rng.uniform(-3, 3), pattern=pats[k % 4])
                  for k in range(n)]
        walked = _walked(agents)
        assert walked is not None
        _assert_same_partition(walked, agents)
    # A pattern inside another, one around a corner of Ω, one outside Ω, Ω inside a pattern.
    for agents in ([Agent("big", (0.0, 0.0), 0.2, pattern=ellipse(0.35, 0.25)),
                    Agent("small", (0.05, 0.02), 1.0, pattern=polygon(ARROW))],
                   [Agent("corner", (-0.5, -0.45), 0.3, pattern=ellipse(0.2, 0.1)),
                    Agent("out", (3.0, 3.0), 0.0, pattern=disk(0.1))],
                   [Agent("all", (0.0, 0.0), 0.0, pattern=disk(2.0)), Agent("in", (0.1, 0.1), 0.5, pattern=disk(0.1))]):
        walked = _walked(agents)
        assert walked is not None
        _assert_same_partition(walked, agents)
    # Identical coincident patterns are not in general position: the walk declines.
    pat = ellipse(0.2, 0.1)
    assert _walked([Agent("a", (0.0, 0.0), 0.3, pattern=pat), Agent("b", (0.0, 0.0), 0.3, pattern=pat)]) is None


def test_overlay_and_arrangement_give_the_same_cells():
    rng = np.random.default_rng(2)
    pats = [ellipse(0.2, 0.08, (0.05, 0.0)), disk(0.1), polygon(ARROW)]
    agents = [Agent(f"a{k}", tuple(rng.uniform(-0.5, 0.5, 2)), rng.uniform(-3, 3), pattern=pats[k % 3])
              for k in range(30)]
    agents.append(replace(agents[0], id="twin"))          # identical, coincident pattern
    agents.append(Agent("away", (4.0, 4.0), pattern=pats[0]))
    c1, w1 = anisotropic_cells(REGION, agents, method="overlay")
    c2, w2 = anisotropic_cells(REGION, agents, method="arrangement")
    for a, b in zip(c1, c2):
        assert a.symmetric_difference(b).area < 1e-12
    assert w1.symmetric_difference(w2).area < 1e-12 and w2.is_valid
    assert all(c.is_valid for c in c2)
    c3, w3 = anisotropic_cells(REGION, agents, method="auto")     # the twin: the walk declines, GEOS decides
    for a, b in zip(c1, c3):
        assert a.symmetric_difference(b).area < 1e-12
    assert w1.symmetric_difference(w3).area < 1e-12
    with pytest.raises(ValueError, match="not in general position"):
        anisotropic_cells(REGION, agents, method="walk")
    with pytest.raises(ValueError, match="method must be"):
        anisotropic_cells(REGION, agents, method="voronoi")


def test_state_fields_and_H_three_ways():
    agents = [
        Agent("a", (-0.2, 0.0), 0.4, pattern=ellipse(0.3, 0.12, (0.05, 0.0))),
        Agent("b", (0.1, 0.1), -1.0, pattern=ellipse(0.25, 0.1)),
        Agent("c", (0.3, -0.3), 2.0, pattern=polygon(ARROW)),
        Agent("d", (0.0, -0.35), 0.0, sensing_radius=0.2),  # no pattern: a disk of sensing_radius
    ]
    for density in (UNIFORM, BUMPY):
        s = anisotropic_state(REGION, agents, density)
        assert s.scheme == "anisotropic" and s.full_cells is None and s.common_region is not None
        assert len(s.cells) == 4 and s.u.shape == (4, 2) and s.omega.shape == (4,)
        np.testing.assert_allclose(s.cell_mass, [density.mass(c) for c in s.cells])
        # (25) as the sum over cells and W_c equals the φ-mass of Ω ∩ ∪S_i.
        assert s.H == pytest.approx(sum(s.cell_mass) + density.mass(s.common_region), rel=1e-12)
        assert s.H == pytest.approx(anisotropic_objective(REGION, agents, density), rel=1e-7)  # quadrature ~1e-9
        assert s.Hr == pytest.approx(coverage_ratio(s.H, REGION, density), rel=1e-9)
        assert s.Ha == pytest.approx(area_efficiency(s.H, agents, "anisotropic"), rel=1e-9)
        u, w = anisotropic_laws(REGION, agents, density)
        np.testing.assert_allclose(s.u, u) and np.testing.assert_allclose(s.omega, w)
    placed = place_patterns(agents).polygons
    assert s.neighbours == [[j for j in range(4) if j != i and placed[i].intersects(placed[j])] for i in range(4)]


def test_monte_carlo_H_agrees_with_exact_H():
    rng = np.random.default_rng(3)
    agents = [Agent(f"a{k}", tuple(rng.uniform(-0.4, 0.4, 2)), rng.uniform(-3, 3),
                    pattern=ellipse(0.22, 0.1, (0.05, 0.0))) for k in range(6)]
    s = anisotropic_state(REGION, agents, BUMPY)
    placed = place_patterns(agents).polygons
    x0, y0, x1, y1 = REGION.bounds
    pts = rng.uniform([x0, y0], [x1, y1], size=(300_000, 2))
    inside = shapely.contains_xy(REGION.polygon, pts[:, 0], pts[:, 1])
    covered = np.any([shapely.contains_xy(p, pts[:, 0], pts[:, 1]) for p in placed], axis=0)
    samples = np.where(inside & covered, BUMPY(pts), 0.0) * (x1 - x0) * (y1 - y0)
    estimate, stderr = samples.mean(), samples.std() / math.sqrt(len(samples))
    assert abs(s.H - estimate) < 4 * stderr


def test_neighbours_are_exactly_the_intersecting_patterns():
    rng = np.random.default_rng(11)
    pats = [ellipse(0.2, 0.08, (0.05, 0.0)), disk(0.1), polygon(ARROW)]
    agents = [Agent(f"a{k}", tuple(rng.uniform(-1.0, 1.0, 2)), rng.uniform(-3, 3), pattern=pats[k % 3])
              for k in range(40)]
    placed = place_patterns(agents)
    for i in range(40):
        brute = [j for j in range(40) if j != i and placed.polygons[i].intersects(placed.polygons[j])]
        assert placed.neighbours[i] == brute
    # An agent's law depends on its neighbours only: a far-away newcomer changes nothing.
    u, w = anisotropic_laws(REGION, agents)
    far = Agent("far", (50.0, 50.0), 0.0, pattern=ellipse(0.3, 0.2))
    u2, w2 = anisotropic_laws(REGION, [*agents, far])
    np.testing.assert_array_equal(u2[:40], u)
    np.testing.assert_array_equal(w2[:40], w)


def test_team_table_is_per_team_and_may_be_passed_in():
    pats = [ellipse(0.25, 0.12, (0.06, 0.0)), disk(0.15), polygon(ARROW)]
    agents = [Agent(f"a{k}", (0.3 * k - 0.3, 0.1 * k), 0.4 * k, pattern=pats[k]) for k in range(3)]
    table = team_table(pats)
    assert team_table(list(pats)) is table                       # same pattern objects, same order
    assert team_table(pats[::-1]) is not table                   # another order: another table
    assert table.radii.flags.writeable is False
    with pytest.raises(ValueError):
        table.radii[0] = 1.0
    given_table = anisotropic_state(REGION, agents, BUMPY, team=table)
    plain = anisotropic_state(REGION, agents, BUMPY)
    np.testing.assert_array_equal(given_table.u, plain.u)
    np.testing.assert_array_equal(given_table.omega, plain.omega)
    assert given_table.H == plain.H
    with pytest.raises(ValueError, match="does not match"):
        place_patterns(agents, team=team_table(pats[::-1]))
    with pytest.raises(ValueError, match="does not match"):
        place_patterns(agents[:2], team=table)


# --- degenerate poses: valid results, never an exception -------------------------------------

def test_coincident_agents_with_identical_patterns():
    pat = ellipse(0.2, 0.1)
    agents = [Agent("a", (0.0, 0.0), 0.3, pattern=pat), Agent("b", (0.0, 0.0), 0.3, pattern=pat)]
    s = anisotropic_state(REGION, agents, BUMPY)
    assert all(c.is_empty or c.area < 1e-12 for c in s.cells)
    assert s.common_region.area == pytest.approx(pat.area, rel=1e-9)
    assert s.H == pytest.approx(BUMPY.mass(pat.placed((0, 0), 0.3)), rel=1e-7)
    assert np.isfinite(s.u).all() and np.isfinite(s.omega).all()
    # Each one's boundary lies on the other's: nothing of it bounds a private cell.
    np.testing.assert_allclose(s.u, 0.0, atol=1e-12)
    # Same for three coincident disks (no pattern given).
    s3 = anisotropic_state(REGION, [Agent(f"d{k}", (0.1, 0.1)) for k in range(3)])
    assert np.isfinite(s3.u).all() and s3.H == pytest.approx(disk(0.3).placed((0.1, 0.1)).intersection(REGION.polygon).area)


def test_pattern_entirely_outside_the_region():
    agents = [Agent("in", (0.0, 0.0), 0.0, pattern=ellipse(0.2, 0.1)),
              Agent("out", (3.0, 3.0), 1.0, pattern=ellipse(0.2, 0.1))]
    s = anisotropic_state(REGION, agents, BUMPY)
    assert s.cells[1].is_empty and s.cell_mass[1] == 0.0
    np.testing.assert_array_equal(s.u[1], [0.0, 0.0])
    assert s.omega[1] == 0.0 and s.neighbours == [[], []]
    solo = anisotropic_state(REGION, agents[:1], BUMPY)
    assert s.H == pytest.approx(solo.H) and np.allclose(s.u[0], solo.u[0])


def test_pattern_entirely_inside_another_agents_pattern():
    big = Agent("big", (0.0, 0.0), 0.2, pattern=ellipse(0.35, 0.25))
    small = Agent("small", (0.05, 0.02), 1.0, pattern=polygon(ARROW))
    s = anisotropic_state(REGION, [big, small], BUMPY)
    assert s.cells[1].is_empty or s.cells[1].area < 1e-12
    np.testing.assert_array_equal(s.u[1], [0.0, 0.0])
    assert s.omega[1] == 0.0
    solo = anisotropic_state(REGION, [big], BUMPY)
    np.testing.assert_allclose(s.u[0], solo.u[0], atol=1e-12)
    assert s.omega[0] == pytest.approx(solo.omega[0], abs=1e-12)
    assert s.H == pytest.approx(solo.H, rel=1e-7)
    assert s.common_region.area == pytest.approx(small.pattern.area, rel=1e-9)


def test_agent_on_the_region_boundary_is_pushed_inwards():
    # A disk centred on the left edge x = −0.5: only the half inside Ω counts, the law points +x.
    agent = Agent("edge", (-0.5, -0.1), 0.0, pattern=disk(0.15, **FINE))
    s = anisotropic_state(REGION, [agent])
    assert s.cells[0].area == pytest.approx(disk(0.15, **FINE).area / 2, rel=1e-6)
    # ∫ n over the inner half circle = 2R along +x.
    np.testing.assert_allclose(s.u[0], [2 * 0.15, 0.0], atol=1e-5)
    assert abs(s.omega[0]) < 1e-12     # a disk turning about its centre changes nothing
    gq, gt = fd_gradients([agent], UNIFORM)
    np.testing.assert_allclose(s.u[0], gq[0], atol=2e-3)


def test_disk_inside_the_region_alone_has_zero_laws_and_disks_never_turn():
    s = anisotropic_state(REGION, [Agent("a", (0.0, 0.0), 0.7, pattern=ellipse(0.2, 0.1))])
    np.testing.assert_allclose(s.u, 0.0, atol=1e-12)
    assert abs(s.omega[0]) < 1e-12
    rng = np.random.default_rng(5)
    disks = [Agent(f"d{k}", tuple(rng.uniform(-0.4, 0.4, 2)), rng.uniform(-3, 3), sensing_radius=rng.uniform(0.1, 0.3))
             for k in range(6)]
    np.testing.assert_allclose(anisotropic_laws(REGION, disks, BUMPY)[1], 0.0, atol=1e-12)


def test_no_agents():
    s = anisotropic_state(REGION, [], UNIFORM)
    assert s.H == 0.0 and s.cells == [] and s.u.shape == (0, 2) and s.omega.shape == (0,)
    assert s.common_region.is_empty


def test_tangent_and_nearly_identical_patterns_do_not_raise():
    pat = ellipse(0.2, 0.1)
    configs = [
        [Agent("a", (0.0, 0.0), 0.0, pattern=pat), Agent("b", (0.4, 0.0), 0.0, pattern=pat)],      # tangent
        [Agent("a", (0.0, 0.0), 0.0, pattern=pat), Agent("b", (1e-13, 0.0), 1e-13, pattern=pat)],  # almost coincident
        [Agent("a", (-0.5, -0.43), 0.0, pattern=pat), Agent("b", (-0.5, -0.43), math.pi, pattern=pat)],  # on a corner
    ]
    for agents in configs:
        s = anisotropic_state(REGION, agents, BUMPY)
        assert np.isfinite(s.u).all() and np.isfinite(s.omega).all() and np.isfinite(s.H)
        assert s.H == pytest.approx(anisotropic_objective(REGION, agents, BUMPY), rel=1e-6)


def test_non_finite_pose_is_refused_naming_the_agent():
    agents = [Agent("ok", (0.0, 0.0)), Agent("r2", (float("nan"), 0.1), 0.0)]
    with pytest.raises(ValueError, match=r"agent 'r2': position \[nan, 0.1\] and heading 0.0 must be finite"):
        anisotropic_state(REGION, agents)
    with pytest.raises(ValueError, match="agent 'r3'"):
        anisotropic_laws(REGION, [Agent("r3", (0.0, 0.0), float("inf"))])


@pytest.mark.parametrize("method", ["overlay", "arrangement", "auto"])
def test_polygon_patterns_with_shared_and_collinear_edges(method):
    square = polygon([[0.1, 0.1], [-0.1, 0.1], [-0.1, -0.1], [0.1, -0.1]])
    layouts = [
        [(0.0, 0.0), (0.2, 0.0)],                 # touching along a whole edge
        [(0.0, 0.0), (0.1, 0.0)],                 # overlapping, top and bottom edges collinear
        [(0.0, 0.0), (0.1, 0.0), (0.05, 0.0)],    # three in a row, all collinear
        [(-0.4, 0.0), (-0.4, 0.0)],               # identical, cut by ∂Ω (x = −0.5)
    ]
    for layout in layouts:
        agents = [Agent(f"s{k}", p, 0.0, pattern=square) for k, p in enumerate(layout)]
        cells, common = anisotropic_cells(REGION, agents, method=method)
        covered = shapely.union_all(place_patterns(agents).polygons).intersection(REGION.polygon)
        assert sum(c.area for c in cells) + common.area == pytest.approx(covered.area, rel=1e-12)
        assert all(c.is_valid for c in cells) and common.is_valid
        s = anisotropic_state(REGION, agents, BUMPY)
        assert np.isfinite(s.u).all() and np.isfinite(s.omega).all()
    # Side by side: each square's free boundary excludes the shared edge only, so the pair is pushed apart.
    s = anisotropic_state(REGION, [Agent("l", (0.0, 0.0), pattern=square), Agent("r", (0.2, 0.0), pattern=square)])
    assert s.u[0, 0] == pytest.approx(-0.2, abs=1e-9) and s.u[1, 0] == pytest.approx(0.2, abs=1e-9)


def test_a_corner_poking_between_boundary_samples_is_integrated(monkeypatch):
    # Coarse sampling (64 intervals, ~2 cm apart) and a polygon's sharp tip poking 3 mm out of
    # the ellipse midway between two samples: the blocked arc (~1 mm) contains no sample.
    coarse = ellipse(0.3, 0.2, resolution=2048, samples=64)
    spike = polygon([[0.0, -0.02], [0.1, 0.0], [0.0, 0.02], [-0.05, 0.0]], samples=64)
    p, n, _ = coarse.boundary_param(np.array([0.5 / 64]))
    tip = p[0] + 0.003 * n[0]
    agents = [Agent("e", (0.0, 0.0), 0.0, pattern=coarse),
              Agent("p", tuple(tip - 0.1 * n[0]), math.atan2(n[0, 1], n[0, 0]), pattern=spike)]
    gq, gt = fd_gradients(agents, UNIFORM)
    u, omega = anisotropic_laws(REGION, agents)
    np.testing.assert_allclose(u[0], gq[0], atol=5e-5)          # the poke itself is ~1.2e-3
    assert omega[0] == pytest.approx(gt[0], abs=3e-6)
    ref_q, ref_t = anisotropic_gradients_reference(REGION, agents)
    np.testing.assert_allclose(ref_q, u, atol=1e-12)
    # Without the corner refinement the sampled integral misses the poke entirely.
    import common.coverage.anisotropic as aniso
    monkeypatch.setattr(aniso, "_poke_corrections", lambda *args: None)
    assert np.abs(anisotropic_laws(REGION, agents)[0][0] - gq[0]).max() > 5e-4
