"""Every degenerate case of the disk schemes: valid geometry, no exception, and the same
answer as the definitions evaluated point by point on a grid."""
from __future__ import annotations

import numpy as np
import pytest
import shapely

from common.coverage.disk.cells import awgv_cells, awgv_r_limited_cells, awgv_semi_axis, power_cells, power_r_limited_cells
from common.coverage.types import Agent
from common.coverage.laws import coverage_step
from tests.disk_reference import (
    REGION,
    awgv_membership,
    exact_power_cell,
    grid_points,
    mismatches_away_from_boundary,
    power_limited_owner,
    power_owner,
)

PTS = grid_points(REGION, 0.01)


def check_power(agents):
    full = power_cells(REGION, agents)
    limited = power_r_limited_cells(REGION, agents)
    assert all(c.is_valid for c in full + limited)
    assert mismatches_away_from_boundary(full, power_owner(PTS, agents), PTS, tol=1e-6) == 0
    assert mismatches_away_from_boundary(limited, power_limited_owner(PTS, agents), PTS, tol=5e-4) == 0
    assert abs(sum(c.area for c in full) - REGION.area) < 1e-7
    for i, c in enumerate(full):
        assert c.symmetric_difference(exact_power_cell(REGION, agents, i)).area < 1e-7
    state = coverage_step("power", REGION, agents)
    assert np.isfinite(state.u).all() and np.isfinite(state.H)
    return state


def check_awgv(agents):
    full = awgv_cells(REGION, agents)
    limited = awgv_r_limited_cells(REGION, agents)
    assert all(c.is_valid for c in full + limited)
    assert mismatches_away_from_boundary(full, awgv_membership(PTS, agents, False), PTS, tol=1.5e-3) == 0
    assert mismatches_away_from_boundary(limited, awgv_membership(PTS, agents, True), PTS, tol=1.5e-3) == 0
    state = coverage_step("awgv", REGION, agents)
    assert np.isfinite(state.u).all() and np.isfinite(state.H)
    return state


def test_a_at_least_c_empties_the_weaker_cell():
    """|a_ij| ≥ c_ij: agent 1's guaranteed disk is far smaller and it sits 2 cm from agent 0,
    so a_10 ≥ c (G_1 = ∅) and a_01 ≤ −c (H_01 is the whole plane)."""
    agents = [Agent("big", (0.0, 0.0), sensing_radius=0.3, uncertainty=0.02),
              Agent("small", (0.02, 0.0), sensing_radius=0.1, uncertainty=0.02)]
    a10 = awgv_semi_axis(0.08, 0.02, 0.28, 0.02)
    assert a10 >= 0.01
    state = check_awgv(agents)
    assert state.cells[1].is_empty and state.cell_mass[1] == 0.0 and not state.u[1].any()
    assert abs(state.cell_mass[0] - np.pi * 0.28**2) < 1e-12


def test_exactly_a_equals_c():
    # d = 2|a| exactly: the weaker cell is a ray (empty), the stronger one whole
    agents = [Agent("big", (0.0, 0.0), sensing_radius=0.3, uncertainty=0.0),
              Agent("small", (0.1, 0.0), sensing_radius=0.2, uncertainty=0.0)]
    state = check_awgv(agents)
    assert state.cell_mass[1] == 0.0


@pytest.mark.parametrize("radii", [(0.2, 0.2), (0.2, 0.3), (0.25, 0.1)])
@pytest.mark.parametrize("r", [0.0, 0.02])
def test_coincident_agents(radii, r):
    """Two agents at the same point: the larger (guaranteed) disk wins; a tie goes to the
    lower index.  Cells never double count and the laws stay finite."""
    agents = [Agent("a", (0.1, 0.05), sensing_radius=radii[0], uncertainty=r),
              Agent("b", (0.1, 0.05), sensing_radius=radii[1], uncertainty=r),
              Agent("c", (-0.2, -0.1), sensing_radius=0.2, uncertainty=r)]
    power = check_power(agents)
    awgv = check_awgv(agents)
    loser = 1 if radii[0] >= radii[1] else 0
    assert power.cell_mass[loser] == 0.0 and awgv.cell_mass[loser] == 0.0
    union = shapely.union_all([shapely.Point(a.position).buffer(a.sensing_radius, 1024) for a in agents])
    assert abs(power.H - union.intersection(REGION.polygon).area) < 1e-5


def test_overlapping_uncertainty_disks():
    """d < r_i + r_j: the uncertainty disks overlap; with equal radii a_ij = r > c, so both
    agents could be anywhere in the overlap: both cells are empty."""
    agents = [Agent("a", (0.0, 0.0), sensing_radius=0.25, uncertainty=0.05),
              Agent("b", (0.06, 0.0), sensing_radius=0.25, uncertainty=0.05),
              Agent("c", (-0.3, 0.25), sensing_radius=0.2, uncertainty=0.01)]
    state = check_awgv(agents)
    assert state.cell_mass[0] == 0.0 and state.cell_mass[1] == 0.0 and state.cell_mass[2] > 0


def test_overlapping_uncertainty_but_different_radii():
    agents = [Agent("a", (0.0, 0.0), sensing_radius=0.35, uncertainty=0.05),
              Agent("b", (0.06, 0.02), sensing_radius=0.2, uncertainty=0.04)]
    state = check_awgv(agents)
    assert state.cell_mass[1] == 0.0 and state.cell_mass[0] > 0


@pytest.mark.parametrize("where", [(-0.5, 0.0), (-0.5, -0.43), (0.5, 0.1), (0.2, 0.475)])
def test_agent_on_the_region_boundary(where):
    """On an edge, on a vertex, on the edge between two vertices: half (or less) of the disk."""
    agents = [Agent("edge", where, sensing_radius=0.2, uncertainty=0.0),
              Agent("in", (0.0, 0.0), sensing_radius=0.25, uncertainty=0.01)]
    check_power(agents)
    state = check_awgv(agents)
    assert 0 < state.cell_mass[0] <= 0.5 * np.pi * 0.2**2 + 1e-9


def test_agent_outside_its_own_power_cell():
    """R_j² > d² + R_i²: the power half-plane of i excludes q_i itself; P_i^R still holds the
    part of S_i beyond the radical line, and the law (arcs only) is still the gradient."""
    agents = [Agent("j", (0.1, 0.0), sensing_radius=0.3), Agent("i", (0.2, 0.0), sensing_radius=0.25)]
    q_i = shapely.Point(0.2, 0.0)
    state = check_power(agents)
    cell = state.cells[1]
    assert not cell.is_empty and not cell.covers(q_i)
    assert power_cells(REGION, agents)[1].bounds[0] > 0.2  # P_i lies wholly beyond q_i


def test_agent_outside_the_region_and_cells_of_several_pieces():
    """An agent 7.5 cm outside Ω (below its bottom edge) and a weaker neighbour just inside
    (a = −0.03, c = 0.04): the neighbour's convex side of the branch opens upwards across Ω
    and its vertex pokes out below the edge, so G_i^R = Ω ∩ S_i^g ∩ H_ij is two pieces."""
    edge_y = -0.5 + 0.03 * 0.2 / 0.39  # bottom edge (−0.05, −0.5)–(0.34, −0.47) at x = 0.15
    agents = [Agent("out", (0.15, edge_y - 0.075), sensing_radius=0.3, uncertainty=0.0),
              Agent("in", (0.15, edge_y + 0.005), sensing_radius=0.24, uncertainty=0.0)]
    assert REGION.signed_distance(agents[0].position) < -0.07
    state = check_awgv(agents)
    cell = state.cells[0]
    assert cell.geom_type == "MultiPolygon" and len(cell.geoms) == 2
    check_power(agents)


def test_empty_cells_and_tiny_agents():
    agents = [Agent("big", (0.0, 0.0), sensing_radius=0.4, uncertainty=0.0),
              Agent("hidden", (0.05, 0.05), sensing_radius=0.05, uncertainty=0.0),   # inside big's disk
              Agent("tiny", (0.3, -0.3), sensing_radius=1e-4, uncertainty=0.0)]
    power = check_power(agents)
    awgv = check_awgv(agents)
    assert power.cell_mass[1] == 0.0 and awgv.cell_mass[1] == 0.0
    assert not power.u[1].any() and not awgv.u[1].any()


def test_guaranteed_radius_zero_or_negative():
    """R_i ≤ r_i (possible for Agent built in code, refused in scenario files): no disk."""
    agents = [Agent("blind", (0.0, 0.0), sensing_radius=0.05, uncertainty=0.05),
              Agent("ok", (0.2, 0.0), sensing_radius=0.2, uncertainty=0.01)]
    state = check_awgv(agents)
    assert state.cell_mass[0] == 0.0 and state.cells[0].is_empty


def test_no_agents_and_one_agent():
    for scheme in ("power", "awgv"):
        empty = coverage_step(scheme, REGION, [])
        assert empty.H == 0.0 and empty.u.shape == (0, 2) and empty.cells == []
        one = coverage_step(scheme, REGION, [Agent("a", (0.0, 0.0), sensing_radius=0.2)])
        assert abs(one.H - np.pi * 0.04) < 1e-12 and np.abs(one.u).max() < 1e-12


def test_many_coincident_and_collinear_agents():
    agents = [Agent(f"c{k}", (0.0, 0.0), sensing_radius=0.2) for k in range(4)]
    agents += [Agent(f"l{k}", (-0.4 + 0.1 * k, 0.3), sensing_radius=0.12, uncertainty=0.01) for k in range(8)]
    check_power(agents)
    check_awgv(agents)


def test_coincident_with_a_zero_on_one_side_only():
    """a_21 = 0 but a_12 > 0 (r_1 + r_2 > 0): agent 2 keeps its whole disk, agent 1 loses;
    no tie-break applies (that needs a_12 = a_21 = 0)."""
    agents = [Agent("x", (0.3, 0.3), sensing_radius=0.1),
              Agent("1", (0.0, 0.0), sensing_radius=0.25, uncertainty=0.03125),
              Agent("2", (0.0, 0.0), sensing_radius=0.25, uncertainty=0.0)]
    assert awgv_semi_axis(0.25, 0.0, 0.21875, 0.03125) == 0.0
    state = check_awgv(agents)
    assert state.cell_mass[1] == 0.0
    assert abs(state.cell_mass[2] - np.pi * 0.25**2) < 1e-12


@pytest.mark.parametrize("scheme, agents", [
    ("power", [Agent("j", (0.1, 0.0), sensing_radius=0.3), Agent("i", (0.2, 0.0), sensing_radius=0.25)]),
    ("awgv", [Agent("out", (0.15, -0.5596), sensing_radius=0.3), Agent("in", (0.15, -0.4796), sensing_radius=0.24)]),
    ("awgv", [Agent("out", (0.62, 0.05), sensing_radius=0.3, uncertainty=0.02), Agent("in", (0.3, 0.0), sensing_radius=0.2, uncertainty=0.01)]),
])
def test_laws_are_gradients_when_agents_are_outside_their_cells(scheme, agents):
    """Cells that do not contain their agent (lower ray bounds, several pieces): the laws
    are still ∂H/∂q_i (central differences, ε = 1e-6 m)."""
    from tests.test_laws import finite_difference
    from common.coverage.density import UNIFORM

    state = coverage_step(scheme, REGION, agents)
    fd = finite_difference(scheme, agents, UNIFORM)
    assert np.abs(state.u - fd).max() < 2e-6 * max(1.0, float(np.abs(fd).max()))
    assert np.abs(fd).max() > 1e-3


def test_dense_cluster_stays_cheap_and_correct():
    """120 agents within a few centimetres (unphysical for robots, but a tracker glitch can
    report it): the crowded-agent passes keep the per-agent work bounded, the power H is
    still the area of Ω ∩ ∪S_i, and the AWGV cells still match the definition."""
    rng = np.random.default_rng(3)
    agents = [Agent(f"a{k}", tuple(rng.normal(0, 0.03, 2)), sensing_radius=float(rng.uniform(0.15, 0.3)),
                    uncertainty=float(rng.uniform(0, 0.003))) for k in range(120)]
    power = coverage_step("power", REGION, agents, full_cells=False)
    union = shapely.union_all([shapely.Point(a.position).buffer(a.sensing_radius, 2048) for a in agents])
    assert abs(power.H - union.intersection(REGION.polygon).area) < 1e-6
    limited = awgv_r_limited_cells(REGION, agents)
    pts = grid_points(REGION, 0.02)
    assert mismatches_away_from_boundary(limited, awgv_membership(pts, agents, True), pts, tol=1.5e-3) == 0
    awgv = coverage_step("awgv", REGION, agents, full_cells=False)
    assert np.isfinite(awgv.u).all() and awgv.H > 0


@pytest.mark.parametrize("field, value, message", [
    ("position", (float("nan"), 0.0), "position must be finite"),
    ("sensing_radius", 0.0, "sensing_radius must be a positive number"),
    ("sensing_radius", float("inf"), "sensing_radius must be a positive number"),
    ("uncertainty", -0.01, "uncertainty must be >= 0"),
    ("gain", float("nan"), "gain must be finite"),
])
def test_bad_agents_are_refused_with_the_field_and_value(field, value, message):
    good = Agent("ok", (0.0, 0.0), sensing_radius=0.2)
    fields = {"position": (0.1, 0.1), "sensing_radius": 0.2, field: value}
    bad = Agent("r7", **fields)
    for scheme in ("power", "awgv"):
        with pytest.raises(ValueError, match=message) as info:
            coverage_step(scheme, REGION, [good, bad])
        assert "'r7'" in str(info.value) and repr(value) in str(info.value)
