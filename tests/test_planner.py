"""The planner's period, without the bus: latest poses in, targets and a snapshot out."""

from dataclasses import replace

import numpy as np
import pytest
from shapely import Point

from common.files.lab import parse_lab
from common.wire.messages import RobotPose, now_ns
from services.lab.labfile import EXPERIMENT_REGION_VERTICES, EXPERIMENT_START
from services.planner.service import Planner


def lab(mode="experiment", scheme="awgv"):
    return parse_lab({"region": {"vertices": EXPERIMENT_REGION_VERTICES},
                      "planner": {"mode": mode, "scheme": scheme},
                      "robots": [{"id": f"r{k}", "marker": 10 + k} for k in range(1, 4)]})


def feed(planner, positions, stamp=None):
    stamp = stamp or now_ns()
    for rid, (x, y, th) in positions.items():
        planner.on_pose(RobotPose(stamp=stamp, seq=1, robot=rid, x=x, y=y, theta=th, uncertainty=0.032,
                                  marker=10), "k")
    for rid in positions:
        planner.on_bridge_alive(f"covfleet/sim/alive/bridge/{rid}", True)


START = {f"r{k + 1}": p for k, p in enumerate(EXPERIMENT_START)}


def test_targets_follow_the_law_and_stay_in_the_shrunk_region():
    p = Planner(lab())
    feed(p, START)
    targets, snap = p.step()
    assert set(targets) == set(START) and snap.plan_round == 1
    shrunk = p.region.shrunk(0.032)
    for rid, t in targets.items():
        assert shrunk.buffer(1e-9).covers(Point(t.x, t.y))
        assert 0 < np.hypot(t.x - START[rid][0], t.y - START[rid][1]) <= 0.1 + 1e-9
    assert 80 < snap.Ha < 87 and len(snap.robots) == 3 and all(r.cell for r in snap.robots)


def test_experiment_mode_waits_until_every_robot_reached_its_target():
    p = Planner(lab("experiment"))
    feed(p, START)
    first, _ = p.step()
    # two robots arrive, one does not: the same targets again
    moved = {rid: (first[rid].x, first[rid].y, 0.0) for rid in ("r1", "r2")} | {"r3": START["r3"]}
    feed(p, moved)
    again, snap = p.step()
    assert snap.plan_round == 1 and all((again[r].x, again[r].y) == (first[r].x, first[r].y) for r in START)
    assert again["r1"].seq > first["r1"].seq  # republished every period, fresh stamp
    # all within d_t = 0.02 m: a new round
    feed(p, {rid: (first[rid].x + 0.01, first[rid].y, 0.0) for rid in START})
    _, snap = p.step()
    assert snap.plan_round == 2


def test_continuous_mode_replans_every_period():
    p = Planner(lab("continuous"))
    feed(p, START)
    for k in range(3):
        _, snap = p.step()
    assert snap.plan_round == 3


def test_stale_or_bridgeless_robots_are_held_where_they_are_and_left_out():
    p = Planner(lab())
    old = now_ns() - int(2e9)
    # r3's newest pose arrived 2 s ago: stale by this clock
    p.on_pose(RobotPose(stamp=old, seq=1, robot="r3", x=START["r3"][0], y=START["r3"][1], theta=0.0,
                        uncertainty=0.032, marker=12), "k", receive_ns=old)
    feed(p, {r: START[r] for r in ("r1", "r2")})
    p.on_bridge_alive("covfleet/sim/alive/bridge/r3", True)
    p.on_pose(RobotPose(stamp=old - 10**9, seq=1, robot="r3", x=0.0, y=0.0, theta=0.0,
                        uncertainty=0.032, marker=12), "k", receive_ns=old)  # older than the one held: ignored
    assert p.counters["poses_old"] == 1
    p.on_bridge_alive("covfleet/sim/alive/bridge/r2", False)
    targets, snap = p.step()
    held = {c.robot for c in snap.robots if c.held}
    assert held == {"r2", "r3"}
    for rid in held:  # told to stay put, never to chase an old target
        assert (targets[rid].x, targets[rid].y) == pytest.approx(START[rid][:2])
    assert [c.robot for c in snap.robots if not c.held] == ["r1"]


def test_bad_poses_are_counted_and_ignored():
    p = Planner(lab())
    p.on_pose(RobotPose(stamp=now_ns(), seq=1, robot="r9", x=0, y=0, theta=0, uncertainty=0.03, marker=19), "k")
    p.on_pose(RobotPose(stamp=now_ns(), seq=1, robot="r1", x=5, y=0, theta=0, uncertainty=0.03, marker=11), "k")
    assert p.counters["poses_unknown_robot"] == 1 and p.counters["poses_outside_region"] == 1
    targets, snap = p.step()
    assert targets == {} and snap.robots == [] and snap.H == 0


@pytest.mark.parametrize("scheme", ["power", "anisotropic"])
def test_other_schemes_plan_too(scheme):
    p = Planner(lab(scheme=scheme))
    feed(p, START)
    targets, snap = p.step()
    assert len(targets) == 3 and snap.scheme == scheme and snap.H > 0


# three elliptical sensors whose rotation law turns every one of them from these starts
ANISOTROPIC_STARTS = {"r1": (-0.277, -0.151, -0.6), "r2": (0.151, -0.252, 2.0), "r3": (-0.05, 0.202, -1.2)}


def anisotropic_lab():
    return parse_lab({"region": {"vertices": EXPERIMENT_REGION_VERTICES}, "planner": {"scheme": "anisotropic"},
                      "robots": [{"id": f"r{k}", "marker": 10 + k, "rotation_gain": 20.0,
                                  "pattern": {"kind": "ellipse", "a": 0.45, "b": 0.18, "offset": [0.3, 0.0]}}
                                 for k in range(1, 4)]})


def test_anisotropic_targets_carry_the_rotation_laws_heading_and_disk_targets_none():
    from common.angles import wrap_angle
    from common.coverage.laws import coverage_step
    from common.coverage.planning import HEADING_ARRIVAL_TOLERANCE
    from common.files.agents import build_agent

    lab_, starts = anisotropic_lab(), dict(ANISOTROPIC_STARTS)
    p = Planner(lab_)
    feed(p, starts)
    targets, _ = p.step()
    agents = [build_agent(lab_.robot(i), "anisotropic", starts[i][:2], starts[i][2]) for i in sorted(starts)]
    omega = coverage_step("anisotropic", p.region, agents).omega
    for i, w in zip(sorted(starts), omega):
        t = targets[i]
        assert abs(w) > 0.5  # these starts matter: every robot's law turns it
        assert t.heading == pytest.approx(wrap_angle(starts[i][2] + float(np.clip(0.1 * w, -0.5, 0.5))))
        assert t.heading_tolerance == HEADING_ARRIVAL_TOLERANCE
    # a round is reached only when the headings are too
    feed(p, {i: (targets[i].x, targets[i].y, starts[i][2]) for i in starts})
    _, snap = p.step()
    assert snap.plan_round == 1
    feed(p, {i: (targets[i].x, targets[i].y, targets[i].heading) for i in starts})
    _, snap = p.step()
    assert snap.plan_round == 2
    # a held robot is told to stay where it is, with no heading to turn to
    p.on_bridge_alive("covfleet/sim/alive/bridge/r2", False)
    targets, _ = p.step()
    assert targets["r2"].heading is None and targets["r1"].heading is not None
    # disks: no rotation law, no heading
    q = Planner(lab())
    feed(q, START)
    assert all(t.heading is None and t.heading_tolerance is None for t in q.step()[0].values())


def test_a_robot_released_mid_turn_gets_its_next_heading_from_the_one_it_was_sent():
    lab_, starts = anisotropic_lab(), dict(ANISOTROPIC_STARTS)
    aside = None
    for grace in (1.0, 0.0):
        p = Planner(lab_)
        # the protocol's hold_grace: 1 s (the default), or 0, a hold as long as that grace or longer
        p.protocol.settings = replace(p.protocol.settings, hold_grace=grace)
        feed(p, starts)
        first, _ = p.step()
        # every robot held (stale poses) while r1 had turned 90° aside to face its point
        for rid in starts:
            p.on_bridge_alive(f"covfleet/sim/alive/bridge/{rid}", False)
        held, _ = p.step()
        assert all(t.heading is None for t in held.values())
        aside = {i: (first[i].x, first[i].y, first[i].heading) for i in starts}
        aside["r1"] = (first["r1"].x, first["r1"].y, first["r1"].heading + 1.5)
        feed(p, aside)
        again, snap = p.step()
        if grace > 0:  # back within the grace: the same round, every robot sent its round target again
            assert snap.plan_round == 1
            assert all((again[i].x, again[i].y, again[i].heading) == (first[i].x, first[i].y, first[i].heading)
                       for i in starts)
    assert snap.plan_round == 2  # held as long as the grace: they had left, a new round from where they are
    # r1's law was evaluated at the heading it is turning to, not at the one it passed through
    ref = Planner(lab_)
    feed(ref, {i: (first[i].x, first[i].y, first[i].heading) for i in starts})
    expected, _ = ref.step()
    assert again["r1"].heading == pytest.approx(expected["r1"].heading, abs=1e-9)
    assert abs(again["r1"].heading - aside["r1"][2]) > 1.0


def test_a_future_stamped_pose_is_refused_and_a_near_future_one_ages_from_its_arrival():
    p = Planner(lab())
    now = now_ns()
    p.on_pose(RobotPose(stamp=now + 10**15, seq=1, robot="r1", x=START["r1"][0], y=START["r1"][1], theta=0.0,
                        uncertainty=0.032, marker=11), "k", receive_ns=now)
    assert p.counters["poses_stamp_future"] == 1 and p.latest == {}
    # 2 s ahead (inside planner.future_tolerance): taken, but stale 0.5 s after it arrived
    p.on_pose(RobotPose(stamp=now + 2 * 10**9, seq=1, robot="r1", x=START["r1"][0], y=START["r1"][1], theta=0.0,
                        uncertainty=0.032, marker=11), "k", receive_ns=now - 6 * 10**8)
    p.on_bridge_alive("covfleet/sim/alive/bridge/r1", True)
    active, held = p.active_and_held(now)
    assert "r1" in held and not active
    assert p.hold_reasons(now)["r1"][1] == "stale_pose"


def test_held_robots_say_why_in_the_snapshot():
    """A stale pose, a bridge without liveliness: each robot's RobotCell says which."""
    p = Planner(lab())
    now = now_ns()
    for rid, age_ns in (("r1", 0), ("r2", 0), ("r3", 10**9)):
        p.on_pose(RobotPose(stamp=now - age_ns, seq=1, robot=rid, x=START[rid][0], y=START[rid][1], theta=0.0,
                            uncertainty=0.032, marker=11), "k", receive_ns=now - age_ns)
    p.on_bridge_alive("covfleet/sim/alive/bridge/r1", True)
    p.on_bridge_alive("covfleet/sim/alive/bridge/r3", True)
    _targets, snap = p.step()
    assert {c.robot: (c.held, c.held_because) for c in snap.robots} == {
        "r1": (False, None), "r2": (True, "no_bridge"), "r3": (True, "stale_pose")}


def test_targets_are_kept_apart_by_the_rule_simulate_applies_unless_the_lab_file_turns_it_off():
    from common.coverage.laws import coverage_step
    from common.coverage.planning import BodyRule, PlanSettings, law_targets
    from common.files.agents import build_agent

    doc = {"region": {"vertices": EXPERIMENT_REGION_VERTICES}, "planner": {"scheme": "anisotropic"},
           "robots": [{"id": f"r{k}", "marker": 10 + k, "rotation_gain": 20.0,
                       "pattern": {"kind": "ellipse", "a": 0.45, "b": 0.18, "offset": [0.3, 0.0]}}
                      for k in range(1, 4)]}
    starts = {"r1": (-0.277, -0.151, -0.6), "r2": (0.151, -0.252, 2.0), "r3": (-0.05, 0.202, -1.2)}
    on = parse_lab(doc)
    off = parse_lab({**doc, "planner": {**doc["planner"], "separate_bodies": False}})
    assert on.planner.separate_bodies and not off.planner.separate_bodies
    ids = sorted(starts)
    agents = [build_agent(on.robot(i), "anisotropic", starts[i][:2], starts[i][2]) for i in ids]
    state = coverage_step("anisotropic", on.region_polygon(), agents)
    bare = law_targets(on.region_polygon(), np.array([starts[i][:2] for i in ids]), state.u,
                       np.full(3, 0.032), PlanSettings())
    results = {}
    for name, lab_ in (("on", on), ("off", off)):
        p = Planner(lab_)
        feed(p, starts)
        targets, _ = p.step()
        results[name] = (p, targets)
    p, targets = results["off"]
    assert p.body_rule is None and p.counters["targets_limited_by_bodies"] == 0
    assert all((targets[i].x, targets[i].y) == pytest.approx(tuple(t), abs=1e-12) for i, t in zip(ids, bare))
    p, targets = results["on"]
    rule = BodyRule({r.id: r.body.body() for r in on.robots}, {r.id: r.uncertainty for r in on.robots})
    apart, limited = rule.apply(on.region_polygon(), "anisotropic", dict(zip(ids, bare)),
                                {i: targets[i].heading for i in ids})
    assert limited and p.counters["targets_limited_by_bodies"] == 1
    assert all((targets[i].x, targets[i].y) == pytest.approx(apart[i], abs=1e-12) for i in ids)
