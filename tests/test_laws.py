"""Control laws (7) and (15) against finite differences of H, Monte Carlo H, the region
constraint (17), monotone H along trajectories, and the scheme dispatch."""
from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from common.coverage.types import Agent
from common.coverage.density import UNIFORM, gaussian_mixture
from common.coverage.disk import objective
from common.coverage.laws import constrain_step, coverage_step
from tests.disk_reference import REGION, arrays, assume_generic, awgv_membership, disk_team, moved

GAUSSIAN = gaussian_mixture([((0.15, 0.1), 0.18, 1.5), ((-0.3, -0.2), 0.12, 0.8)], base=0.2)
SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

# Central differences with ε = 1e-6 m: truncation ε²/6·|∂³H| stays below ~1e-8 even 2 mm
# from a tangency or a thin branch hook (assume_generic keeps them that far; there |∂³H| can
# reach ~1e4), rounding ~1e-16·H/ε ≈ 1e-10; the laws' Gauss sums are exact to ~1e-12.  So
# 2e-6 (φ·m, against |u| of 0.01–1; relative to |u| above 1) is ~100× the worst expected error.
EPS = 1e-6
TOL = 2e-6


def finite_difference(scheme, agents, density):
    grad = np.zeros((len(agents), 2))
    for i in range(len(agents)):
        for k in range(2):
            step = np.zeros(2)
            step[k] = EPS
            plus = objective(scheme, REGION, moved(agents, i, step), density)
            minus = objective(scheme, REGION, moved(agents, i, -step), density)
            grad[i, k] = (plus - minus) / (2 * EPS)
    return grad


def _check(scheme, agents, density):
    assume_generic(agents, scheme)
    state = coverage_step(scheme, REGION, agents, density)
    gains = np.array([a.gain for a in agents])[:, None]
    fd = finite_difference(scheme, agents, density)
    # relative part: strongly curved neutral holes make |u| and |∂³H| large together
    assert np.abs(state.u / gains - fd).max() < TOL * max(1.0, float(np.abs(fd).max())), (state.u / gains, fd)


@SETTINGS
@given(disk_team(min_n=1, max_n=6, uncertainty=False, margin=0.0))
def test_power_law_is_the_gradient_uniform(agents):
    _check("power", agents, UNIFORM)


@SETTINGS
@given(disk_team(min_n=1, max_n=6, uncertainty=False))
def test_power_law_is_the_gradient_gaussian(agents):
    _check("power", agents, GAUSSIAN)


@SETTINGS
@given(disk_team(min_n=1, max_n=6))
def test_awgv_law_is_the_gradient_uniform(agents):
    _check("awgv", agents, UNIFORM)


@SETTINGS
@given(disk_team(min_n=1, max_n=6))
def test_awgv_law_is_the_gradient_gaussian(agents):
    _check("awgv", agents, GAUSSIAN)


def test_gains_scale_the_laws():
    agents = [Agent("a", (-0.1, 0.0), sensing_radius=0.3, uncertainty=0.02, gain=2.5),
              Agent("b", (0.15, 0.1), sensing_radius=0.2, uncertainty=0.01, gain=0.5)]
    plain = [Agent(a.id, a.position, sensing_radius=a.sensing_radius, uncertainty=a.uncertainty) for a in agents]
    for scheme in ("power", "awgv"):
        u = coverage_step(scheme, REGION, agents).u
        u1 = coverage_step(scheme, REGION, plain).u
        assert np.allclose(u, u1 * np.array([[2.5], [0.5]]), atol=1e-15)
        assert np.abs(u1).max() > 1e-3


def _monte_carlo(scheme, agents, density, k=200_000, seed=4):
    """H ≈ |box| · mean(φ · covered): covered = in some S_i (power), or in some G_i^R by the
    definition (13) (AWGV: the neutral region does not count)."""
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = REGION.bounds
    pts = rng.uniform([x0, y0], [x1, y1], (k, 2))
    inside = shapely.contains_xy(REGION.polygon, pts[:, 0], pts[:, 1])
    q, R, r = arrays(agents)
    if scheme == "power":
        covered = (np.linalg.norm(pts[:, None] - q[None], axis=-1) <= R[None]).any(axis=1)
    else:
        covered = awgv_membership(pts, agents, limited=True).any(axis=1)
    f = density(pts) * (inside & covered)
    box = (x1 - x0) * (y1 - y0)
    return box * f.mean(), box * f.std() / math.sqrt(k)


@settings(max_examples=6, deadline=None)
@given(disk_team(min_n=2, max_n=8), st.sampled_from(["power", "awgv"]), st.sampled_from([UNIFORM, GAUSSIAN]))
def test_monte_carlo_agrees_with_exact_H(agents, scheme, density):
    state = coverage_step(scheme, REGION, agents, density)
    estimate, sigma = _monte_carlo(scheme, agents, density)
    assert abs(state.H - estimate) < 5 * sigma + 1e-9
    assert abs(state.H - state.cell_mass.sum()) < 1e-12


@SETTINGS
@given(disk_team(min_n=1, max_n=6), st.floats(0.001, 0.5), st.sampled_from(["power", "awgv"]),
       st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=6, max_size=6))
# found by hypothesis in a full run: an agent on the edge x = -0.5 with an outward drift of
# 1e-45 m/s (below the position's rounding) lost its whole step along the edge (τ = 0)
@example([Agent("a0", (-0.5, 0.0), sensing_radius=0.25)], 0.125, "power",
         [(-1.401298464324817e-45, 1.0)] + [(0.0, 0.0)] * 5)
def test_constrain_step_never_leaves_the_shrunk_region(agents, dt, scheme, raw_u):
    u = np.array(raw_u[: len(agents)], float)
    new = constrain_step(REGION, agents, u, dt)
    for a, q_old, q_new, ui in zip(agents, arrays(agents)[0], new, u):
        shrunk = REGION.shrunk(a.uncertainty)
        assert shrunk.distance(shapely.Point(q_new)) < 1e-12
        target = q_old + dt * ui
        if shapely.Point(target).distance(shrunk) == 0 and shrunk.covers(shapely.Point(q_old)):
            assert np.allclose(q_new, target, atol=1e-12)   # a step that stays inside is untouched
        elif shrunk.covers(shapely.Point(q_old)):
            # stopped on the boundary, on the segment towards the target
            assert shrunk.exterior.distance(shapely.Point(q_new)) < 1e-9
            d1, d2 = target - q_old, q_new - q_old
            along = d1[0] * d2[1] - d1[1] * d2[0]
            assert abs(along) < 1e-9


@SETTINGS
@given(disk_team(min_n=1, max_n=5), st.floats(0.001, 0.5),
       st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=5, max_size=5))
def test_constrain_step_for_a_few_agents_equals_the_tables(agents, dt, raw_u):
    """constrain_step's Python path for a few agents gives the (n, m) tables' positions bit for
    bit, and defers to them (None) only when an agent is outside its shrunk region (agents within r_i of Ω's edge, which the team often has)."""
    from common.coverage.laws import _constrain_few, _constrain_tables

    u = np.array(raw_u[: len(agents)], float)
    normals, offsets = REGION.halfplanes
    few = _constrain_few(normals, offsets, agents, u, dt)
    tables = _constrain_tables(REGION, agents, u, dt)
    outside = [not REGION.shrunk(a.uncertainty).covers(shapely.Point(a.position)) for a in agents]
    if few is None:
        assert any(outside)
    else:
        assert np.array_equal(few, tables)
        assert not any(REGION.shrunk(a.uncertainty).distance(shapely.Point(a.position)) > 1e-9 for a in agents)
    assert np.array_equal(constrain_step(REGION, agents, u, dt), tables if few is None else few)


def test_constrain_step_projects_an_outside_agent_in():
    agents = [Agent("out", (0.9, 0.0), sensing_radius=0.3, uncertainty=0.05)]
    new = constrain_step(REGION, agents, np.zeros((1, 2)), 0.1)
    shrunk = REGION.shrunk(0.05)
    assert shrunk.distance(shapely.Point(new[0])) < 1e-12
    assert abs(np.linalg.norm(new[0] - [0.9, 0.0]) - shrunk.distance(shapely.Point(0.9, 0.0))) < 1e-9


def test_constrain_step_holds_an_agent_with_no_room():
    # r_i beyond Ω's inradius (about 0.45 m): Ω_i^s is empty, so the agent stays where it is,
    # inside Ω or not, while an ordinary agent beside it still moves.
    agents = [Agent("big", (0.0, 0.0), sensing_radius=0.9, uncertainty=0.6),
              Agent("big-out", (0.9, 0.0), sensing_radius=0.9, uncertainty=0.6),
              Agent("ok", (-0.2, -0.2), sensing_radius=0.2)]
    assert REGION.shrunk(0.6).is_empty
    new = constrain_step(REGION, agents, np.ones((3, 2)), 0.05)
    assert new[0] == pytest.approx([0.0, 0.0]) and new[1] == pytest.approx([0.9, 0.0])
    assert new[2] == pytest.approx([-0.15, -0.15])


def _hook_signs(agents):
    """sign(c_ij − |a_ij|) for every ordered pair (AWGV: where H_ij stops being the plane)."""
    q, R, r = arrays(agents)
    Rg = R - r
    out = []
    for i in range(len(agents)):
        for j in range(len(agents)):
            if i != j:
                a = 0.5 * (r[i] + r[j] - Rg[i] + Rg[j])
                out.append(np.sign(0.5 * np.linalg.norm(q[i] - q[j]) - abs(a)))
    return np.array(out)


def _tangency_signs(agents, scheme):
    """sign(dist(q_i, ∂Ω) − ρ_i) per agent and sign(d_ij − (ρ_i + ρ_j)), sign(d_ij − |ρ_i − ρ_j|)
    per pair, ρ the disk that limits the cells (R, or R − r for AWGV): where a disk starts or
    stops crossing ∂Ω, or two disks start or stop overlapping or nesting."""
    q, R, r = arrays(agents)
    rho = R - r if scheme == "awgv" else R
    edge = [np.sign(REGION.signed_distance((float(x), float(y))) - k) for (x, y), k in zip(q, rho)]
    d = np.hypot(*(q[:, None, :] - q[None, :, :]).transpose(2, 0, 1))
    i, j = np.triu_indices(len(agents), 1)
    return np.concatenate([edge, np.sign(d[i, j] - (rho[i] + rho[j])), np.sign(d[i, j] - np.abs(rho[i] - rho[j]))])


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(disk_team(min_n=3, max_n=6), st.sampled_from(["power", "awgv"]))
@example([Agent("a0", (0.0, 0.15234375), sensing_radius=0.23380179706865645),  # seed 1: a0 leaves an edge
          Agent("a1", (0.0, 0.25), sensing_radius=0.125), Agent("a2", (0.21875, 0.0), sensing_radius=0.140625)],
         "power")
def test_H_never_decreases_along_a_trajectory(agents, scheme):
    """Gradient ascent with the region constraint: H is non-decreasing for small steps
    (capped at 2 mm).  Starts are generic: at coincident agents with a_ij = 0 < a_ji the
    AWGV objective itself jumps.  An AWGV run is cut where some pair crosses c_ij = |a_ij|:
    there the neighbour's neutral hole appears with unbounded slope (its width grows like
    sqrt(c − |a|)), so H is not Lipschitz and any finite step across it loses a little H
    (in continuous time the law stops the agent on that boundary instead).  Any run is cut
    likewise where a disk starts or stops crossing ∂Ω, overlapping or nesting in another
    (_tangency_signs): the cap or lens there has area ~ε^(3/2), so H's gradient changes like
    sqrt(ε) and a 2 mm step across loses a little H though the gradient is right (seed 1:
    a0's disk 9e-5 m across an edge, its chord term 0.013 gone 0.13 mm into a 0.65 mm step,
    H 3.9e-6 m² down; the directional derivative matched u·Δq to 0.2 % at 1e-3 of the step)."""
    # start inside Ω_i^s: projecting an agent in is a jump, not a small step
    start = constrain_step(REGION, agents, np.zeros((len(agents), 2)), 0.0)
    agents = [Agent(a.id, (float(p[0]), float(p[1])), sensing_radius=a.sensing_radius, uncertainty=a.uncertainty)
              for a, p in zip(agents, start)]
    assume_generic(agents, scheme)
    H = []
    signs = _hook_signs(agents)
    tangency = _tangency_signs(agents, scheme)
    for _ in range(30):
        if scheme == "awgv" and (_hook_signs(agents) != signs).any():
            break
        if (_tangency_signs(agents, scheme) != tangency).any():
            break
        state = coverage_step(scheme, REGION, agents, full_cells=False)
        H.append(state.H)
        speed = float(np.abs(state.u).max())
        dt = min(0.05, 2e-3 / speed) if speed > 0 else 0.05
        new = constrain_step(REGION, agents, state.u, dt)
        agents = [Agent(a.id, (float(p[0]), float(p[1])), sensing_radius=a.sensing_radius,
                        uncertainty=a.uncertainty) for a, p in zip(agents, new)]
    assert (np.diff(H) >= -1e-10).all(), np.diff(H).min()
    assert H[-1] >= H[0]


def test_anisotropic_dispatch_delegates():
    from common.coverage.anisotropic import anisotropic_state
    from common.coverage.patterns import ellipse

    agents = [Agent("a", (-0.1, 0.0), heading=0.3, pattern=ellipse(0.3, 0.1)),
              Agent("b", (0.2, 0.1), heading=-1.0, pattern=ellipse(0.25, 0.12))]
    mine = coverage_step("anisotropic", REGION, agents)
    theirs = anisotropic_state(REGION, agents, UNIFORM)
    assert mine.scheme == "anisotropic" and mine.full_cells is None
    assert np.allclose(mine.u, theirs.u) and np.allclose(mine.omega, theirs.omega) and mine.H == theirs.H


def test_state_fields_for_disk_schemes():
    agents = [Agent("a", (-0.1, 0.0), sensing_radius=0.3, uncertainty=0.02),
              Agent("b", (0.15, 0.1), sensing_radius=0.2, uncertainty=0.01),
              Agent("c", (0.45, -0.4), sensing_radius=0.1, uncertainty=0.0)]
    for scheme in ("power", "awgv"):
        s = coverage_step(scheme, REGION, agents)
        assert s.scheme == scheme and s.common_region is None
        assert s.u.shape == (3, 2) and s.omega.shape == (3,) and not s.omega.any()
        assert len(s.cells) == 3 and len(s.full_cells) == 3
        assert s.neighbours == [[1], [0], []]
        # G_i^R ⊂ G_i, P_i^R ⊂ P_i (up to the polygonisation of arcs and branches)
        assert all(c.difference(full).area < 1e-6 for c, full in zip(s.cells, s.full_cells))
        for c, m in zip(s.cells, s.cell_mass):
            assert abs(c.area - m) < 2e-3 * m  # polygons inscribe the arcs; masses are exact
    assert coverage_step("awgv", REGION, agents, full_cells=False).full_cells is None
    try:
        coverage_step("voronoi", REGION, agents)  # type: ignore[arg-type]
    except ValueError as exc:
        assert "voronoi" in str(exc)
    else:
        raise AssertionError("unknown scheme accepted")
