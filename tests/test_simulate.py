"""The in-process simulator: H never decreases along small steps, agents stay in Ω_i^s, it stops
when the laws vanish, and its records are consistent."""
from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from common.coverage.types import Agent
from common.coverage.density import UNIFORM, gaussian_mixture
from common.coverage.patterns import disk, ellipse
from common.coverage.region import CHAPTER_REGION_VERTICES, make_region
from common.coverage.simulate import agents_with_poses, simulate, wrap_angle

REGION = make_region(CHAPTER_REGION_VERTICES)

# Crowded starts so the laws are far from zero and cells interact.
START = [(-0.30, -0.25), (-0.15, -0.30), (-0.28, -0.08), (-0.10, -0.12), (0.05, -0.30)]


def _team(scheme: str) -> list[Agent]:
    radii = [0.16, 0.19, 0.21, 0.17, 0.2]
    agents = []
    for k, (p, R) in enumerate(zip(START, radii)):
        if scheme == "anisotropic":
            pattern = ellipse(0.22 + 0.02 * k, 0.09 + 0.01 * k) if k % 2 == 0 else disk(0.12 + 0.01 * k)
            agents.append(Agent(id=f"a{k}", position=p, heading=0.7 * k, sensing_radius=pattern.max_radius,
                                pattern=pattern, gain=1.0, rotation_gain=0.8))
        else:
            agents.append(Agent(id=f"a{k}", position=p, sensing_radius=R,
                                uncertainty=0.01 + 0.005 * k if scheme == "awgv" else 0.0, gain=1.0))
    return agents


def _monotone(H: np.ndarray, scale: float) -> float:
    """Largest decrease of H between consecutive steps, relative to `scale`."""
    return float(max(0.0, -np.diff(H).min(initial=0.0)) / scale)


@pytest.mark.parametrize("scheme", ["power", "awgv", "anisotropic"])
def test_objective_never_decreases_with_small_steps(scheme):
    result = simulate(scheme, REGION, _team(scheme), dt=0.01, steps=60)
    assert result.steps == 60 or result.converged
    # Gradient ascent with small steps: H(k+1) >= H(k) up to the core's polygonisation noise.
    assert _monotone(result.H, REGION.area) < 2e-5, np.diff(result.H).min()
    assert result.H[-1] > result.H[0] + 1e-3 * REGION.area, "the team must actually gain coverage"


@pytest.mark.parametrize("scheme", ["power", "awgv", "anisotropic"])
def test_objective_never_decreases_with_non_uniform_density(scheme):
    phi = gaussian_mixture([((0.2, 0.2), 0.15, 2.0)], base=0.2)
    result = simulate(scheme, REGION, _team(scheme), phi, dt=0.01, steps=20)
    assert _monotone(result.H, float(phi.mass(REGION.polygon))) < 2e-5
    assert result.H[-1] > result.H[0]


@pytest.mark.parametrize("scheme", ["power", "awgv", "anisotropic"])
def test_agents_stay_in_their_allowed_region(scheme):
    # Large steps push agents against ∂Ω; the constraint (17) must hold them in Ω_i^s.
    agents = _team(scheme)
    result = simulate(scheme, REGION, agents, dt=0.2, steps=40)
    for k, agent in enumerate(agents):
        allowed = REGION.shrunk(agent.uncertainty)
        for x, y, _ in result.poses[:, k]:
            assert allowed.distance(shapely.Point(x, y)) < 1e-9, (agent.id, x, y)


def test_records_are_consistent():
    seen = []
    result = simulate("awgv", REGION, _team("awgv"), dt=0.02, steps=12, on_step=lambda k, n, s: seen.append((k, n)))
    assert seen == [(k, 12) for k in range(result.steps + 1)]
    T = result.steps + 1
    assert result.poses.shape == (T, 5, 3)
    assert result.H.shape == result.Hr.shape == result.Ha.shape == result.times.shape == (T,)
    assert np.allclose(np.diff(result.times), 0.02)
    assert len(result.states) == T and result.state_steps == list(range(T))
    # the recorded metrics are the ones of the recorded poses
    from common.coverage.laws import coverage_step
    k = 7
    again = coverage_step("awgv", REGION, result.agents_at(k))
    assert again.H == pytest.approx(result.H[k], rel=1e-9)
    assert again.Ha == pytest.approx(result.Ha[k], rel=1e-9)
    assert result.Hr[k] == pytest.approx(100 * result.H[k] / REGION.area, rel=1e-6)
    ends = simulate("awgv", REGION, _team("awgv"), dt=0.02, steps=12, keep="ends")
    assert ends.state_steps == [0, 12] and np.allclose(ends.H, result.H)


def test_headings_turn_only_in_the_anisotropic_scheme():
    disks = simulate("power", REGION, _team("power"), dt=0.05, steps=10)
    assert np.all(disks.poses[:, :, 2] == disks.poses[0, :, 2])
    aniso = simulate("anisotropic", REGION, _team("anisotropic"), dt=0.05, steps=10)
    turned = np.abs(aniso.poses[-1, :, 2] - aniso.poses[0, :, 2])
    assert turned[0] > 1e-4, "an ellipse overlapping others must rotate"
    assert np.all(np.abs(aniso.poses[:, :, 2]) <= math.pi + 1e-12)


def test_stops_when_the_laws_vanish():
    # Two small disks far apart, wholly inside Ω: every law is zero at once.
    agents = [Agent(id="a", position=(-0.2, 0.0), sensing_radius=0.1),
              Agent(id="b", position=(0.2, 0.0), sensing_radius=0.1, uncertainty=0.01)]
    result = simulate("awgv", REGION, agents, dt=0.05, steps=100, tolerance=1e-6)
    assert result.converged and result.steps == 1
    assert result.Ha[-1] == pytest.approx(100.0, abs=1e-6)
    # and a crowded team does not stop at once
    busy = simulate("awgv", REGION, _team("awgv"), dt=0.05, steps=5, tolerance=1e-6)
    assert not busy.converged and busy.steps == 5


def test_bad_arguments():
    with pytest.raises(ValueError, match="dt"):
        simulate("power", REGION, _team("power"), dt=0.0, steps=3)
    with pytest.raises(ValueError, match="steps"):
        simulate("power", REGION, _team("power"), dt=0.1, steps=-1)


def test_helpers():
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-0.5) == pytest.approx(-0.5)
    moved = agents_with_poses(_team("power")[:2], np.array([[0.1, 0.2], [0.3, 0.4]]))
    assert moved[0].position == (0.1, 0.2) and moved[1].sensing_radius == 0.19
    assert UNIFORM.is_uniform


def _amigo_team():
    """Three AmigoBots with forward ellipses, started with their bodies a few cm apart (the loopback
    lab's anisotropic start): the law drives them closer than the planner's clearance allows."""
    from common.bodies import AMIGO_FOOTPRINT, Body
    from common.coverage.planning import BodyRule

    region = make_region([[x * 1.6, y * 1.6] for x, y in CHAPTER_REGION_VERTICES])
    pattern = ellipse(0.45, 0.18, offset=(0.3, 0.0))
    starts = [(-0.277, -0.151, -0.6), (0.151, -0.252, 2.0), (-0.05, 0.202, -1.2)]
    agents = [Agent(id=f"r{k + 1}", position=(x, y), heading=h, sensing_radius=pattern.max_radius, uncertainty=0.032,
                    pattern=pattern, rotation_gain=20.0) for k, (x, y, h) in enumerate(starts)]
    body = Body(AMIGO_FOOTPRINT)
    rule = BodyRule({a.id: body for a in agents}, {a.id: a.uncertainty for a in agents})
    return region, agents, rule


def test_agents_with_bodies_follow_the_planners_rule_after_every_step():
    from common.bodies import body_gap, separate_targets
    from common.coverage.laws import constrain_step, coverage_step

    region, agents, rule = _amigo_team()
    bare = simulate("anisotropic", region, agents, dt=0.1, steps=12)
    kept = simulate("anisotropic", region, agents, dt=0.1, steps=12, bodies=rule)
    assert bare.bodies is None and bare.steps_limited_by_bodies == 0
    assert kept.bodies is rule and kept.steps_limited_by_bodies >= 1
    need = rule.clearance + 2 * 0.032
    ids = [a.id for a in agents]
    for k in range(1, kept.steps + 1):
        poses = kept.poses[k]
        # each step is the bare step moved apart by separate_targets (the planner's rule), in the new headings
        before = kept.agents_at(k - 1)
        state = coverage_step("anisotropic", region, before)
        step = constrain_step(region, before, np.asarray(state.u), 0.1)
        expected, _ = separate_targets(region, dict(zip(ids, step)), rule.reach, rule.uncertainty,
                                       headings=dict(zip(ids, poses[:, 2])), bodies=rule.bodies)
        assert np.allclose(poses[:, :2], [expected[i] for i in ids], atol=1e-12)
        for a in range(3):
            wall = region.signed_distance((float(poses[a][0]), float(poses[a][1])))
            assert wall >= rule.reach[ids[a]] + 0.032 + rule.clearance - 1e-6
            for b in range(a + 1, 3):
                assert body_gap(rule.bodies[ids[a]], poses[a], rule.bodies[ids[b]], poses[b]) >= need - 1e-6
    # without the rule the bodies come closer than that
    worst = min(body_gap(rule.bodies["r1"], p[a], rule.bodies["r1"], p[b])
                for p in bare.poses[1:] for a in range(3) for b in range(a + 1, 3))
    assert worst < need


def test_disk_agents_with_bodies_are_kept_apart_by_their_reach_and_every_agent_needs_a_body():
    from common.bodies import AMIGO_FOOTPRINT, Body
    from common.coverage.planning import BodyRule

    agents = [Agent(id="a", position=(-0.05, 0.0), sensing_radius=0.3, uncertainty=0.02),
              Agent(id="b", position=(0.05, 0.0), sensing_radius=0.3, uncertainty=0.02)]
    region = make_region([[x * 1.6, y * 1.6] for x, y in CHAPTER_REGION_VERTICES])
    body = Body(AMIGO_FOOTPRINT)
    rule = BodyRule({"a": body, "b": body}, {"a": 0.02, "b": 0.02})
    result = simulate("awgv", region, agents, dt=0.05, steps=3, bodies=rule)
    gap = np.hypot(*(result.poses[1, 0, :2] - result.poses[1, 1, :2]))
    assert gap >= 2 * body.reach + 0.04 + rule.clearance - 1e-6  # any heading: the reach discs
    assert np.all(result.poses[:, :, 2] == 0.0)
    with pytest.raises(ValueError, match="bodies"):
        simulate("awgv", region, agents, dt=0.05, steps=3, bodies=BodyRule({"a": body}, {"a": 0.02}))
