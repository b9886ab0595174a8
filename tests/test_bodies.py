"""Robot bodies (issue 12): footprints in the lab file, the simulator's contact model, the
collision guard on every bridge command, and the loopback-lab runs that prove no body touches
another, judged from the simulator's true poses and its contact count."""
from __future__ import annotations

import collections
import math
import time

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, given, settings, strategies as st

from common.bodies import (AMIGO_FOOTPRINT, Body, BodySpec, body_gap, penetration_depth, pose_problems,
                           separate_targets, wall_depth)
from common.guard import CollisionGuard, GuardLimits, Neighbour, detour_point, filter_command, sigma
from common.files.lab import LabConfigError, parse_lab
from common.coverage.region import make_region
from services.lab.labfile import EXPERIMENT_REGION_VERTICES, EXPERIMENT_START, start_poses
from services.robot_bridge.feedback import braking_limit, feedback_law, heading_error
from tests.guard_sim import approach

REGION = make_region(EXPERIMENT_REGION_VERTICES)
AMIGO = Body(AMIGO_FOOTPRINT)
LIMITS = GuardLimits(v_max=1.0, omega_max=math.radians(100), period=0.1, decel=0.5)
D_T = 0.02  # m: the lab's target tolerance d_t


# ----------------------------------------------------------------------------- bodies (pure)
def test_the_default_body_is_the_amigobot_footprint_about_its_axle():
    # ARIA params/amigo.p: RobotLengthFront 160, RobotLengthRear 170, RobotWidth 279 (mm)
    xs, ys = zip(*BodySpec().body().vertices)
    assert (min(xs), max(xs), min(ys), max(ys)) == (-0.170, 0.160, -0.1395, 0.1395)
    assert AMIGO.reach == pytest.approx(math.hypot(0.170, 0.1395))
    assert BodySpec(radius=0.2).body().polygon((0, 0, 0)).contains(shapely.Point(0.0, 0.0).buffer(0.2 - 1e-9, 64))


@pytest.mark.parametrize("body,says", [
    ({"footprint": [[0, 0], [1, 0], [0.2, 0.2], [0, 1]]}, "not convex"),
    ({"footprint": [[0.1, -0.1], [0.3, -0.1], [0.3, 0.1], [0.1, 0.1]]}, "does not contain the robot point"),
    ({"footprint": [[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1]], "radius": 0.2}, "not both"),
    ({"radius": -0.2}, "greater than 0"),
    ({"radius": 0.2, "colour": "red"}, "Extra inputs"),
])
def test_a_bad_body_is_refused_naming_the_field(body, says):
    doc = {"robots": [{"id": "r1", "marker": 1, "body": body}]}
    with pytest.raises(LabConfigError, match=says) as err:
        parse_lab(doc)
    assert "robots[0].body" in str(err.value)


def _lab_doc(poses):
    return {"region": {"vertices": EXPERIMENT_REGION_VERTICES},
            "robots": [{"id": rid, "marker": k} for k, rid in enumerate(poses)],
            "sim": {"initial_poses": poses}}


def test_start_poses_with_bodies_in_contact_or_across_the_wall_are_refused():
    parse_lab(_lab_doc({"a": [0, 0, 0], "b": [0.4, 0, 0]}))     # 7 cm of floor between them: fine
    with pytest.raises(LabConfigError, match=r"sim.initial_poses: a and b start with their bodies in contact"):
        parse_lab(_lab_doc({"a": [0, 0, 0], "b": [0.3, 0, 0]}))
    with pytest.raises(LabConfigError, match=r"sim.initial_poses: a at \(0.700, 0.000\) puts its body 0.0[67]\d m across the wall"):
        parse_lab(_lab_doc({"a": [0.7, 0, 0]}))


@pytest.mark.parametrize("n", range(1, 9))
def test_the_loopback_labs_generated_start_poses_never_touch(n):
    poses = start_poses(n)
    assert len(poses) == n and poses[:3] == EXPERIMENT_START[:n]
    ids = [f"r{k}" for k in range(n)]
    assert pose_problems(dict(zip(ids, poses)), {i: AMIGO for i in ids}, REGION, clearance=0.05) == []


def test_more_robots_than_the_floor_holds_are_refused_with_the_number():
    with pytest.raises(ValueError, match="holds only 8 of 9 robot bodies"):
        start_poses(9)
    from services.lab.labfile import write_sim_lab
    with pytest.raises(ValueError, match="of 12 robot bodies"):
        write_sim_lab("/tmp/covfleet-bodies-never-written", robots=12)


def test_gap_and_penetration_depth_match_the_geometry():
    assert body_gap(AMIGO, (0, 0, 0), AMIGO, (0.5, 0, 0)) == pytest.approx(0.5 - 0.33)
    assert body_gap(AMIGO, (0, 0, 0), AMIGO, (0.30, 0, 0)) == pytest.approx(-0.03)   # overlap 3 cm along x
    assert body_gap(AMIGO, (0, 0, 0), AMIGO, (0.0, 0.25, 0)) == pytest.approx(-(0.279 - 0.25))
    a, b = AMIGO.corners((0, 0, 0.3)), AMIGO.corners((0.2, 0.1, -0.4))
    inter = shapely.Polygon(a).intersection(shapely.Polygon(b))
    depth = penetration_depth(a, b)
    assert inter.area > 0 and 0 < depth <= math.sqrt(inter.area) * 4
    # moving b by the depth along some axis separates them: the depth is a separating translation length
    assert penetration_depth(a, b + np.array([0.0, 0.0])) == depth
    assert 0.06 <= wall_depth(AMIGO, (0.7, 0, 0), REGION) <= 0.08  # the front corners, by the slanted edge


def test_targets_are_moved_apart_and_off_the_wall_and_that_is_reported():
    reach = {"a": AMIGO.reach, "b": AMIGO.reach, "c": AMIGO.reach}
    unc = {"a": 0.032, "b": 0.032, "c": 0.032}
    out, limited = separate_targets(REGION, {"a": (0, 0), "b": (0.1, 0), "c": (0.75, 0)}, reach, unc, fixed={"a"})
    assert limited and tuple(out["a"]) == (0, 0)
    assert math.dist(out["a"], out["b"]) >= 2 * AMIGO.reach + 0.064 + 0.06 - 1e-6
    assert REGION.signed_distance(out["c"]) >= AMIGO.reach + 0.032 + 0.06 - 1e-6
    far, limited = separate_targets(REGION, {"a": (-0.3, 0), "b": (0.3, 0)}, reach, unc)
    assert not limited and tuple(far["a"]) == (-0.3, 0)


def test_heading_targets_are_kept_apart_by_their_footprints_and_point_targets_by_their_reach():
    # the anisotropic optimum (test_heading): two AmigoBots side by side 0.447 m axle to axle
    reach, unc, bodies = {"a": AMIGO.reach, "b": AMIGO.reach}, {"a": 0.032, "b": 0.032}, {"a": AMIGO, "b": AMIGO}
    need = 0.032 + 0.032 + 0.06
    side = {"a": (0.0, -0.2235), "b": (0.0, 0.2235)}
    out, limited = separate_targets(REGION, side, reach, unc, headings={"a": 0.0, "b": 0.0}, bodies=bodies)
    assert not limited and tuple(out["a"]) == side["a"] and tuple(out["b"]) == side["b"]
    # the same two as point targets may turn there: the reach discs move them
    out, limited = separate_targets(REGION, side, reach, unc)
    assert limited and math.dist(out["a"], out["b"]) >= 2 * AMIGO.reach + need - 1e-6
    # end to end 0.30 m apart the footprints overlap by 3 cm: pushed along the centre line until clear
    ends = {"a": (-0.15, 0.0), "b": (0.15, 0.0)}
    assert body_gap(AMIGO, (*ends["a"], 0.0), AMIGO, (*ends["b"], 0.0)) < 0
    out, limited = separate_targets(REGION, ends, reach, unc, headings={"a": 0.0, "b": 0.0}, bodies=bodies)
    assert limited and abs(out["a"][1]) < 1e-9 and abs(out["b"][1]) < 1e-9 and out["a"][0] < -0.15 < 0.15 < out["b"][0]
    gap = body_gap(AMIGO, (*out["a"], 0.0), AMIGO, (*out["b"], 0.0))
    assert need - 1e-6 <= gap <= need + 0.01  # moved the least: no further than the clearance asks
    assert math.dist(out["a"], out["b"]) < 2 * AMIGO.reach + need  # nearer than the discs would allow
    # one heading target, one point target: the footprint against the other's reach disc
    out, limited = separate_targets(REGION, side, reach, unc, headings={"a": 0.0}, bodies=bodies)
    assert limited
    assert shapely.distance(AMIGO.polygon((*out["a"], 0.0)), shapely.Point(*out["b"])) >= AMIGO.reach + need - 1e-6
    with pytest.raises(ValueError, match="bodies"):
        separate_targets(REGION, side, reach, unc, headings={"a": 0.0})


def test_the_emulators_stop_and_stall_where_bodies_meet_and_the_contact_is_an_event():
    from services.robot_bridge.emulator import EmulatedRobot
    from services.sim.contact import ContactModel

    model = ContactModel({"a": AMIGO, "b": AMIGO}, {"a": "r1", "b": "r2"}, REGION)
    a = EmulatedRobot("a", (-0.3, 0.0, 0.0), contact=model, directory="/tmp")
    b = EmulatedRobot("b", (0.3, 0.0, math.pi), contact=model, directory="/tmp")
    for r in (a, b):  # an open session driving forward, as after the handshake and VEL 300
        r._open = r._motors = True
        r._v_set = 0.3
    def run(t: float, steps: int) -> float:  # both emulators' physics, 10 ms steps, commands fresh
        for _ in range(steps):
            t += 0.01
            for r in (a, b):
                r._last_command = t
                with r._lock:
                    r._advance(t)
        return t
    t = run(a._last_physics, 300)
    assert a.stalled and b.stalled and a._v == 0.0          # the SIP reports stall flags 0x0101
    gap = body_gap(AMIGO, a._pose, AMIGO, b._pose)
    assert 0 <= gap < 0.01, gap                              # they stopped where they met, not through
    events = model.drain(t)
    assert [(c.a, c.b) for c in events] == [("r1", "r2")] and not events[0].ended
    assert abs(events[0].x) < 0.02 and events[0].depth < 0.01
    for r in (a, b):
        r._v_set = -0.1                                      # backing off is allowed
    t = run(t, 100)
    assert not a.stalled and body_gap(AMIGO, a._pose, AMIGO, b._pose) > 0.05
    ended = model.drain(t)
    assert ended and ended[-1].ended and ended[-1].duration > 0 and model.count == 1


def test_the_contact_channel_is_in_the_key_layout():
    from common.wire.keys import MODEL_FOR_KIND, contact_key, parse_key
    from common.wire.messages import Contact, MESSAGE_TYPES

    info = parse_key(contact_key("lab1"))
    assert info.kind == "contact" and info.model is Contact and MODEL_FOR_KIND["contact"] is Contact
    assert MESSAGE_TYPES["Contact"] is Contact


def test_up_refuses_more_robots_than_the_floor_holds():
    from tests.cli_helpers import covfleet_in_process  # the refusal comes before anything starts

    out = covfleet_in_process("up", "--robots", "12", "--seconds", "1")
    assert out.returncode == 2 and "--robots 12" in out.stderr and "holds only 8 of 12" in out.stderr


# ----------------------------------------------------------------------------- the guard (pure)
def test_sigma_is_the_braking_bound():
    s = sigma(0.1, 0.1, 0.5)
    assert s * 0.1 + s * s / (2 * 0.5) == pytest.approx(0.1)
    assert sigma(0.0, 0.1, 0.5) == pytest.approx(0.01) and 0 < sigma(-0.005, 0.1, 0.5) < 0.01
    assert sigma(-0.015, 0.1, 0.5) == 0.0 and sigma(-0.03, 0.1, 0.5) < 0


def test_the_guard_slows_a_head_on_approach_and_stops_when_nothing_is_safe():
    other = Neighbour("r2", AMIGO, (0.8, 0.0, math.pi), 0.04)
    far = filter_command(AMIGO, (0, 0, 0), 0.032, (0.5, 0.0), [other], REGION, LIMITS)
    near = filter_command(AMIGO, (0.3, 0, 0), 0.032, (0.5, 0.0), [other], REGION, LIMITS)
    assert 0 < near.v < far.v <= 0.5
    # pinned: a body on each side inside the margins and the command straight into one of them
    pinned = [Neighbour("r2", AMIGO, (0.35, 0.0, 0.0), 0.04), Neighbour("r3", AMIGO, (-0.35, 0.0, 0.0), 0.04),
              Neighbour("r4", AMIGO, (0.0, 0.30, 0.0), 0.04), Neighbour("r5", AMIGO, (0.0, -0.30, 0.0), 0.04)]
    res = filter_command(AMIGO, (0, 0, 0), 0.032, (0.5, 0.0), pinned, REGION, LIMITS)
    assert res.status in ("stopped", "infeasible") and res.v == 0.0


def test_a_turn_in_place_near_a_neighbour_is_slowed_not_turned_into_a_drive():
    # an AmigoBot at its pose target turning past a neighbour 0.15 m away: its corners swing
    # closer, so the guard must cut the approach; it slows the turn and keeps the robot on its
    # point (a drive off it had the robot drive back and turn again, round after round)
    other = Neighbour("r2", AMIGO, (0.181, -0.216, math.radians(108.7)), 0.032 + 0.04)
    limits = GuardLimits(v_max=0.1, omega_max=math.radians(100), period=0.1, decel=0.5)
    res = filter_command(AMIGO, (-0.338, -0.206, 0.0), 0.032, (0.0, -1.3), [other], REGION, limits)
    assert res.status == "filtered" and abs(res.v) < 0.01 and -1.3 < res.omega < -0.2


def test_the_bridge_guard_assumes_the_worst_of_absent_and_stale_neighbours():
    from common.wire.messages import RobotPose, Target
    from services.robot_bridge.guard import BridgeGuard
    from services.robot_bridge.safety import BridgeController

    lab = parse_lab({"region": {"vertices": EXPERIMENT_REGION_VERTICES},
                     "robots": [{"id": "r1", "marker": 1}, {"id": "r2", "marker": 2}]})
    ctl = BridgeController("r1", lab.region_polygon(), 0.032, lab.bridge)
    guard = BridgeGuard(lab, "r1")
    now = time.time_ns()
    ctl.on_pose(RobotPose(stamp=now, seq=1, robot="r1", x=-0.4, y=0.0, theta=0.0, uncertainty=0.032, marker=1))
    ctl.on_target(Target(stamp=now, seq=1, robot="r1", x=0.4, y=0.0, valid_until=now + 900_000_000))
    d = ctl.decide(now)
    assert d.reason == "drive" and d.v > 0
    absent = guard.apply(d, ctl, now, None)        # r2 never seen: it could be anywhere
    assert (absent.reason, absent.v, absent.omega) == ("collision_guard", 0.0, 0.0)
    for k in (3, 0):  # at rest for 0.3 s (one pose alone would say nothing about its speed: v_max)
        guard.on_pose(RobotPose(stamp=now - k * 100_000_000, seq=1, robot="r2", x=0.4, y=0.6, theta=0.0,
                                uncertainty=0.032, marker=2))
    fresh = guard.apply(d, ctl, now, None)
    assert fresh.reason == "drive" and fresh.v > 0
    # the same pose 3 s later (marker hidden): r2, at rest, may have sped up at 1 m/s² for the
    # 0.5 s until its bridge found its pose stale, then braked at 0.5 m/s²: 0.125 + 0.25 m; and
    # turned at 600 °/s² up to 100 °/s, then braked at 300 °/s²: 0.727 + 0.291 rad, its corners
    # (0.22 m reach) swung by the chord of that
    (nb,) = guard.neighbours(now + 3_000_000_000)
    w, acc, dec = math.radians(100), math.radians(600), math.radians(300)
    angle = w * 0.5 - w * w / (2 * acc) + w * w / (2 * dec)
    assert nb.inflation == pytest.approx(0.032 + 0.125 + 0.25 + 2 * nb.body.reach * math.sin(angle / 2))
    assert guard.neighbours(now + 30_000_000_000)[0].inflation == pytest.approx(nb.inflation)  # bounded
    guard.on_pose(RobotPose(stamp=now + 1, seq=2, robot="r2", x=-0.1, y=0.3, theta=0.0, uncertainty=0.032, marker=2))
    late = now + 3_000_000_000
    ctl.on_pose(RobotPose(stamp=late, seq=2, robot="r1", x=-0.4, y=0.0, theta=0.0, uncertainty=0.032, marker=1))
    ctl.on_target(Target(stamp=late, seq=2, robot="r1", x=0.4, y=0.0, valid_until=late + 900_000_000))
    stale = guard.apply(ctl.decide(late), ctl, late, None)   # its worst-case reach now covers r1's body
    assert (stale.reason, stale.v, stale.omega) == ("collision_guard", 0.0, 0.0)


def test_the_bridge_guard_carries_every_field_of_the_decision():
    """BridgeGuard.apply builds the filtered DriveDecision field by field (no dataclasses.replace
    in the hot path): a field added to DriveDecision must be carried there too."""
    import dataclasses

    from services.robot_bridge.safety import DriveDecision
    assert [f.name for f in dataclasses.fields(DriveDecision)] == ["v", "omega", "reason", "pose_stamp", "target_seq"]


def _unicycles(poses, targets, steps, *, guard=True, speeds=None):
    """A pure simulation of unicycles under the feedback law (and the guard), 10 ms steps, 0.1 s
    commands; returns (final poses, arrival times, smallest body gap, smallest wall clearance)."""
    n = len(poses)
    guards = [CollisionGuard(f"r{i}", AMIGO, REGION, LIMITS) for i in range(n)]
    poses = [list(p) for p in poses]
    prev = [list(p) for p in poses]
    arrived = [None] * n
    gap = wall = math.inf

    def law(p, t):
        v, w = feedback_law(p, t, period=0.1, v_max=1.0, omega_max=math.radians(100))
        return braking_limit(v, w, math.dist(p[:2], t), heading_error(p, t), decel=0.5, rot_decel=math.radians(300))

    for k in range(steps):
        speed = [math.dist(poses[i][:2], prev[i][:2]) / 0.1 for i in range(n)]
        prev = [list(p) for p in poses]
        cmds = []
        for i in range(n):
            if math.dist(poses[i][:2], targets[i]) <= D_T and arrived[i] is None:
                arrived[i] = k * 0.1
            if math.dist(poses[i][:2], targets[i]) <= 0.005:
                cmds.append((0.0, 0.0))
                continue
            nominal = law(poses[i], targets[i])
            if guard:
                nb = [Neighbour(f"r{j}", AMIGO, tuple(poses[j]), 0.04, speed[j]) for j in range(n) if j != i]
                r = guards[i].command(k * 0.1, poses[i], 0.032, nominal, nb, targets[i], law)
                nominal = (r.v, r.omega)
            cmds.append(nominal)
        for i, (v, w) in enumerate(cmds):
            for _ in range(10):
                poses[i][0] += v * math.cos(poses[i][2]) * 0.01
                poses[i][1] += v * math.sin(poses[i][2]) * 0.01
                poses[i][2] += w * 0.01
        for i in range(n):
            wall = min(wall, -wall_depth(AMIGO, poses[i], REGION))
            for j in range(i + 1, n):
                gap = min(gap, body_gap(AMIGO, poses[i], AMIGO, poses[j]))
    return poses, arrived, gap, wall


def test_a_symmetric_swap_does_not_deadlock_and_no_body_touches():
    _, arrived, gap, wall = _unicycles([(-0.45, 0, 0), (0.45, 0, math.pi)], [(0.45, 0), (-0.45, 0)], 600)
    assert all(t is not None and t < 60 for t in arrived), arrived
    assert gap > 0.05 and wall > 0
    _, arrived, gap, _ = _unicycles([(-0.45, 0, 0), (0.45, 0, math.pi)], [(0.45, 0), (-0.45, 0)], 100, guard=False)
    assert gap < 0  # without the guard they drive through each other: the check can fail


def test_a_target_beyond_the_wall_for_the_body_stops_the_body_inside():
    poses, _, _, wall = _unicycles([(0.0, 0.0, 0.0)], [(0.74, 0.0)], 200)
    assert wall >= 0 and poses[0][0] > 0.5


def _approach(start, target, parked, inflation: float = 0.04, steps: int = 600):
    """One unicycle under the law and the guard towards `target` past a PARKED neighbour r1
    (tests/guard_sim.py: 10 ms steps, 0.1 s commands, the law capped at the dead-planner 0.1 m/s
    of the lab); returns (arrival time or None, path length m, the last GuardResult, the guard,
    smallest body gap m)."""
    guard = CollisionGuard("r2", AMIGO, REGION, LIMITS)
    run = approach(guard, start, target, parked, v_max=0.1, inflation=inflation, steps=steps)
    return run.arrived, run.path, run.result, guard, run.gap


# bearings (deg) from r2's home of starts 7 cm off it whose body is at least 8 cm from r1's (the
# others, towards r1, start inside the guard's margins)
@pytest.mark.parametrize("bearing", (0, 30, 60, 90, 240, 270, 300, 330))
def test_a_target_near_a_parked_robot_is_reached_not_orbited(bearing):
    """`trial home` in test_lab_session: r1 parked at its start pose, r2 7 cm from its own home,
    which lies 0.44 m from r1, inside the disc the detour went round (r2's half width, r1's reach,
    inflation, margin, clearance: 0.45 m). Going round that disc never reaches a point inside it:
    r2 circled r1 (from 30°, 60° and 300° it ran 3-5 m in 60 s and never arrived). It drives
    straight in and arrives, or stops near it where the barrier holds its body off r1's (at a
    heading the footprints do not fit in) and says so: status "blocked", the reason naming r1,
    guard_target_blocked counting, a detour round r1 given up after a quarter turn without
    getting nearer (guard_detours_given_up). Its body never touches r1's."""
    r1, home = EXPERIMENT_START[0], EXPERIMENT_START[1][:2]
    a = math.radians(bearing)
    start = (home[0] + 0.07 * math.cos(a), home[1] + 0.07 * math.sin(a), a + math.pi)
    arrived, path, res, guard, gap = _approach(start, home, r1)
    print(f"\nfrom {bearing}°: arrived after {arrived} s, path {path:.2f} m, {guard.counters}")
    assert path < 1.0, (path, guard.counters)  # 7 cm to go: no lap round r1 (it ran 3-5 m)
    assert gap > 0.05
    if arrived is None:
        assert (res.status, res.reason) == ("blocked", "the target is within r1's clearance"), res
        c = guard.counters
        assert c["guard_target_blocked"] > 100 and c["guard_detours"] < 100, c  # a lap is some 280 commands
        assert abs(res.v) < 0.02


def test_a_target_within_a_parked_robots_margins_stops_the_robot_and_says_so():
    """A target the body cannot reach without entering a parked robot's margins (its footprint
    would overlap r1's): the robot comes as near as the barrier allows and stays there with the
    status "blocked", the reason naming r1 and guard_target_blocked counting, never orbiting r1
    (a detour round it is given up after a quarter turn without getting nearer) nor making way
    for r1 only to come back (the priority rule is for a jam, not for a taken target)."""
    parked = (0.0, 0.0, 0.0)
    for target, start in (((0.3, 0.0), (0.45, 0.15, -2.356)), ((0.35, 0.0), (0.45, 0.0, math.pi)),
                          ((0.0, 0.3), (0.0, 0.5, -math.pi / 2))):
        arrived, path, res, guard, gap = _approach(start, target, parked)
        assert arrived is None
        assert res.status == "blocked" and res.reason == "the target is within r1's clearance", res
        c = guard.counters
        assert c["guard_target_blocked"] > 400 and c["guard_yields"] == 0, c
        assert c["guard_detours"] < 100, c  # a lap round r1 at 0.1 m/s is some 280 commands
        assert path < 1.0 and gap > 0.05, (path, gap)
        assert abs(res.v) < 0.02


# the guard's commands on random scenes: the same as the floor-frame implementation it replaced
# (tests/guard_reference.py), and every one keeps every barrier constraint, checked from the
# geometry alone (shapely distances under the exact unicycle motion)
_BODIES = (AMIGO, Body.disc(0.18), Body(((-0.12, -0.1), (0.2, 0.0), (-0.12, 0.1))))  # 4, 16 and 3 corners
_LIMITS = (LIMITS, GuardLimits(v_max=0.3, omega_max=1.0, period=0.05, decel=0.3),
           GuardLimits(v_max=1.0, omega_max=3.0, period=0.2, decel=1.5),
           GuardLimits(v_max=0.05, omega_max=0.3, period=0.1, decel=0.5))


@st.composite
def _scenes(draw, apart: bool = False):
    """(body, pose, uncertainty, nominal, neighbours, region, limits); apart: no neighbour's body
    within 5 mm of the own one (a unique nearest point everywhere, for finite differences)."""
    fleet = draw(st.booleans())   # one footprint for everyone (the usual batch) or mixed ones
    pick = (lambda: AMIGO) if fleet else (lambda: draw(st.sampled_from(_BODIES)))
    body = pick()
    pose = (draw(st.floats(-0.6, 0.6)), draw(st.floats(-0.6, 0.6)), draw(st.floats(-math.pi, math.pi)))
    neighbours = []
    for j in range(draw(st.integers(0, 8))):
        nb = Neighbour(f"n{j}", pick(), (pose[0] + draw(st.floats(-1.2, 1.2)), pose[1] + draw(st.floats(-1.2, 1.2)),
                                         draw(st.floats(-math.pi, math.pi))),
                       draw(st.floats(0.0, 0.2)), draw(st.floats(0.0, 0.5)))
        if not apart or body_gap(body, pose, nb.body, nb.pose) > 0.005:
            neighbours.append(nb)
    nominal = (draw(st.floats(-1.2, 1.2)), draw(st.floats(-2.5, 2.5)))
    return (body, pose, draw(st.floats(0.0, 0.05)), nominal, neighbours, draw(st.sampled_from([REGION, None])),
            draw(st.sampled_from(_LIMITS)))


def _on_a_knife_edge(body, pose, neighbours, tol: float = 1e-9) -> bool:
    """A corner of one body within `tol` of the other's outline, or inside it and as near to two
    of its edges: there the nearest point, or whether the way out is flipped, turns on the sign
    of a rounding error, and the two implementations round differently (found by hypothesis:
    AmigoBots at (0, 0, 0) and (0.25, 0, 0), corners exactly on each other's sides)."""
    for nb in neighbours:
        for pts, poly in ((body.corners(pose), nb.body.corners(nb.pose)), (nb.body.corners(nb.pose), body.corners(pose))):
            seg = np.roll(poly, -1, axis=0) - poly
            for p in pts:
                rel = p - poly
                t = np.clip((rel * seg).sum(1) / np.maximum((seg * seg).sum(1), 1e-18), 0.0, 1.0)
                dist = np.sort(np.hypot(*(rel - t[:, None] * seg).T))
                inside = (seg[:, 0] * rel[:, 1] - seg[:, 1] * rel[:, 0] >= -tol).all()
                if dist[0] < tol or (inside and dist[1] - dist[0] < tol):
                    return True
    return False


def _clear_bound(body, nominal, limits) -> float:
    """2·reachable_gap of the nominal command's fastest body point (m): above it a neighbour's
    rows cannot bind that command (filter_command skips their geometry)."""
    from common.guard import reachable_gap

    v = max(-limits.v_max, min(limits.v_max, nominal[0]))
    w = max(-limits.omega_max, min(limits.omega_max, nominal[1]))
    return 2.0 * reachable_gap(abs(v) + abs(w) * body.reach, limits.period + limits.latency, limits.decel)


def _assert_closest(got, want, body, nominal, limits) -> None:
    """The guard's `closest` against the reference's: equal while it is at most the clear bound
    (every margin that could bind the nominal command); above it, where filter_command may
    report its centre bound instead of building the rows, a lower bound that is still above
    the clear bound (never a margin larger than the true one)."""
    bound = _clear_bound(body, nominal, limits)
    if want.closest <= bound + 1e-6:
        assert got.closest == pytest.approx(want.closest, abs=1e-9), (got, want, bound)
    else:
        assert bound - 1e-9 <= got.closest <= want.closest + 1e-9, (got, want, bound)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(_scenes(), st.booleans())
def test_the_batched_guard_gives_the_same_commands_as_the_reference(scene, keep_right):
    import tests.guard_reference as reference
    from common.guard import _table

    body, pose, unc, nominal, neighbours, region, limits = scene
    assume(not _on_a_knife_edge(body, pose, neighbours))
    want = reference.filter_command(body, pose, unc, nominal, neighbours, region, limits, keep_right=keep_right)
    table = _table(neighbours, body.reach, unc, limits.margin) if neighbours else None
    for got in (filter_command(body, pose, unc, nominal, neighbours, region, limits, keep_right=keep_right),
                filter_command(body, pose, unc, nominal, neighbours, region, limits, keep_right=keep_right, table=table)):
        assert (got.status, got.reason, got.active) == (want.status, want.reason, want.active), (got, want)
        assert got.v == pytest.approx(want.v, abs=1e-9) and got.omega == pytest.approx(want.omega, abs=1e-9), (got, want)
        _assert_closest(got, want, body, nominal, limits)
    target = (pose[0] + nominal[0], pose[1] + nominal[1])
    got = detour_point(pose, target, body.reach, neighbours, region, limits.margin, 0.1395)
    want = reference.detour_point(pose, target, body.reach, neighbours, region, limits.margin, 0.1395)
    assert (got is None) == (want is None) and (got is None or got == pytest.approx(want, abs=1e-12)), (got, want)


def test_a_neighbour_whose_centre_bound_clears_the_nominal_command_is_not_built_and_the_command_is_the_same():
    """filter_command's shortcut (docs/benchmarks.md, Control-path latency, fifth round): a
    neighbour within reach of the fastest command but whose reach discs' gap already lets the
    nominal command through gives the reference's command, status and row count, with `closest`
    the centre bound (below the true margin); a faster turn, a wall row that binds, or the
    in-QP keep-right turn take the full computation, exact as before."""
    import tests.guard_reference as reference
    from common.guard import _table

    lab_limits = GuardLimits(v_max=0.1, omega_max=math.radians(100), period=0.1, decel=0.5)  # the loopback lab's cap
    nb = Neighbour("r2", AMIGO, (0.75, 0.0, math.pi / 2), 0.03)
    pose, unc = (0.0, 0.0, 0.0), 0.032
    tab = _table([nb], AMIGO.reach, unc, lab_limits.margin)
    h_lb = float(abs(tab.centres[0]) - tab.clear[0])   # the reach discs' gap less the margins
    assert _clear_bound(AMIGO, (0.1, 0.1), lab_limits) < h_lb < 2 * 0.33   # within reach of the fastest command
    cases = [((0.1, 0.1), None, False, True),       # slow: shortcut
             ((0.1, 1.7), None, False, False),      # turning fast: its corners may reach the neighbour's margins
             ((0.1, 0.1), None, True, False),       # keep-right needs the neighbour's margins
             ((-0.1, 0.0), REGION, False, True)]    # walls far behind it: shortcut
    for nominal, region, keep_right, skipped in cases:
        want = reference.filter_command(AMIGO, pose, unc, nominal, [nb], region, lab_limits, keep_right=keep_right)
        got = filter_command(AMIGO, pose, unc, nominal, [nb], region, lab_limits, keep_right=keep_right)
        assert (got.status, got.active, got.reason) == (want.status, want.active, want.reason), (nominal, got, want)
        assert (got.v, got.omega) == pytest.approx((want.v, want.omega), abs=1e-12), (nominal, got, want)
        if skipped:
            assert got.status == "free" and got.closest == pytest.approx(h_lb, abs=1e-12), (nominal, got)
            assert got.closest < want.closest - 0.05, (got, want)
        else:
            assert got.closest == pytest.approx(want.closest, abs=1e-9)
    # a wall row that binds the nominal command: the whole QP, the neighbour's rows included
    near_wall = (-0.62, 0.0, math.pi)   # facing the wall x = -0.8, its rear corners 0.01 m inside the margin band
    nb_far = Neighbour("r2", AMIGO, (0.2, 0.0, math.pi / 2), 0.03)
    for nominal in ((0.1, 0.0), (0.1, 0.05)):
        want = reference.filter_command(AMIGO, near_wall, unc, nominal, [nb_far], REGION, lab_limits, keep_right=False)
        got = filter_command(AMIGO, near_wall, unc, nominal, [nb_far], REGION, lab_limits, keep_right=False)
        assert want.status in ("filtered", "stopped"), want
        assert (got.status, got.active) == (want.status, want.active) and got.closest == pytest.approx(want.closest, abs=1e-9)
        assert (got.v, got.omega) == pytest.approx((want.v, want.omega), abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.sampled_from([1, 33_333_333, 50_000_000, 199_999_999, 200_000_000, 200_000_001, 310_000_000]),
                min_size=1, max_size=24), st.integers(0, 10**9))
def test_a_neighbours_speed_is_measured_over_the_newest_poses_at_least_the_baseline_apart(steps, start):
    """BridgeGuard measures a neighbour's speed as each pose comes in (a bisection of its
    history): from the newest pose at least SPEED_BASELINE older than the newest one, else the
    oldest kept; the same as scanning the history back."""
    from common.wire.messages import RobotPose
    from services.robot_bridge.guard import SPEED_BASELINE, BridgeGuard

    lab = parse_lab({"region": {"vertices": EXPERIMENT_REGION_VERTICES},
                     "robots": [{"id": "r1", "marker": 1}, {"id": "r2", "marker": 2}]})
    guard = BridgeGuard(lab, "r1")
    stamp = 1_800_000_000_000_000_000 + start
    for k, step in enumerate(steps):
        stamp += step
        guard.on_pose(RobotPose(stamp=stamp, seq=k, robot="r2", x=0.01 * k * k, y=-0.02 * k, theta=0.0,
                                uncertainty=0.032, marker=2), receive_ns=stamp)   # (a stamp of 2027: received then)
        h = guard.history["r2"]
        newest = h[-1]
        older = next((p for p in reversed(h) if newest.stamp - p.stamp >= SPEED_BASELINE * 1e9), h[0])
        dt = (newest.stamp - older.stamp) / 1e9
        want = guard.v_max if dt <= 0 else min(guard.v_max, math.hypot(newest.x - older.x, newest.y - older.y) / dt)
        assert guard.newest["r2"][5] == want
        assert guard.newest["r2"][6] == (guard.settings.omega_max if dt <= 0 else 0.0)   # it never turned


def _unicycle_at(pose, u, t):
    x, y, th = pose
    v, w = u
    if abs(w) < 1e-12:
        return x + v * t * math.cos(th), y + v * t * math.sin(th), th
    return x + v / w * (math.sin(th + w * t) - math.sin(th)), y - v / w * (math.cos(th + w * t) - math.cos(th)), th + w * t


def _outside(poly: shapely.Polygon, point) -> float:
    """Signed distance (m) of a point from a polygon's outline, negative inside."""
    p = shapely.Point(float(point[0]), float(point[1]))
    d = poly.exterior.distance(p)
    return -d if poly.contains(p) else d


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(_scenes(apart=True))
def test_every_guarded_command_keeps_every_barrier_by_brute_force(scene):
    """Independent of the guard's maths: for the returned (v, ω), the rate (central difference
    of shapely distances, exact unicycle motion) at which each own corner nears each neighbour's
    body, each neighbour's corner nears the own body and each own corner nears each wall is at
    most σ(h/2) (σ(h) for a wall), or 0 where the pinned fallback relaxed a margin to "close
    none"; the neighbours stand still (their travel is in their inflation)."""
    body, pose, unc, nominal, neighbours, region, limits = scene
    res = filter_command(body, pose, unc, nominal, neighbours, region, limits)
    assume(res.status != "infeasible")
    u, dt = (res.v, res.omega), 1e-6
    T, dec = limits.period + limits.latency, limits.decel
    tol = 1e-6 + (1.01 * 1e-3 if res.status == "stopped" else 0.0)   # "stopped" zeroes a |v| < 1 mm/s
    before, now, after = (_unicycle_at(pose, u, t) for t in (-dt, 0.0, dt))
    own = [body.polygon(p) for p in (before, after)]
    corners = [body.corners(p) for p in (before, now, after)]

    def bound(h, half):
        return min(-float(sigma(h / 2 if half else h, T, dec)), 0.0) - tol

    for nb in neighbours:
        other, infl = nb.body.polygon(nb.pose), nb.inflation + unc + limits.margin
        for c0, c, c1 in zip(*corners):           # own corners against its body
            rate = (_outside(other, c1) - _outside(other, c0)) / (2 * dt)
            assert rate >= bound(_outside(other, c) - infl, True), (nb, c, rate)
        own_now = body.polygon(now)
        for c in nb.body.corners(nb.pose):          # its corners against the own (moving) body
            rate = (_outside(own[1], c) - _outside(own[0], c)) / (2 * dt)
            assert rate >= bound(_outside(own_now, c) - infl, True), (nb, c, rate)
    if region is not None:
        normals, offsets = region.halfplanes
        for c0, c, c1 in zip(*corners):
            for n, b in zip(normals, offsets):
                rate = -float(n @ (c1 - c0)) / (2 * dt)
                assert rate >= bound(b - float(n @ c) - unc - limits.margin, False), (c, n, rate)


# ----------------------------------------------------------------------------- loopback lab (real processes)
from common.wire.messages import now_ns  # noqa: E402
from tests.bodies_lab import BodiesLab  # noqa: E402

SWAP = {"r1": (-0.45, 0.0, 0.0), "r2": (0.45, 0.0, math.pi)}
SWAP_TARGETS = {"r1": (0.45, 0.0), "r2": (-0.45, 0.0)}


def _report(lab: BodiesLab, what: str, contacts: int | None = None) -> None:
    contacts = lab.contact_count() if contacts is None else contacts
    print(f"\n{what}: contacts {contacts}, closest approach {lab.closest:.3f} m "
          f"({lab.closest_pair}), closest to the wall {lab.wall_closest:.3f} m")


def _drive_until_arrived(lab: BodiesLab, targets: dict, timeout: float, what: str) -> dict:
    """Targets straight to the bridges (no planner); robot -> s until it arrived within D_T (None: not)."""
    lab.wait_tracked()
    lab.drive(targets)
    arrived = lab.wait_arrived(targets, D_T, timeout)
    _report(lab, f"{what}, arrived after {arrived} s")
    return arrived


def _run_planner(lab: BodiesLab, seconds: float, until=None, poll: float = 0.5) -> float:
    """The planner drives the lab for `seconds` s (or until until() holds); the time it ran (s)."""
    lab.wait_tracked()
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds and not (until is not None and until()):
        lab.check()
        time.sleep(poll)
    return time.monotonic() - t0


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_two_robots_swap_places_without_contact_and_both_arrive(tmp_path):
    with BodiesLab(tmp_path, SWAP, name="swap") as lab:
        arrived = _drive_until_arrived(lab, SWAP_TARGETS, 60.0, "swap with the guard")
        assert all(t is not None for t in arrived.values()), f"not every robot arrived within 60 s: {arrived}"
        assert lab.contact_count() == 0 and not lab.contacts
        assert lab.closest > 0 and lab.wall_closest > 0


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_without_the_guard_the_swap_ends_in_recorded_contacts(tmp_path):
    with BodiesLab(tmp_path, SWAP, name="swapoff", guard=False) as lab:
        lab.wait_tracked()
        lab.drive(SWAP_TARGETS)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not lab.contacts:
            time.sleep(0.1)
        time.sleep(1.0)
        _report(lab, "swap without the guard")
        assert lab.contacts, "the simulator published no contact"
        c = lab.contacts[0]
        assert {c.a, c.b} == {"r1", "r2"} and abs(c.x) < 0.2 and abs(c.y) < 0.2
        assert lab.contact_count() >= 1
        # pushing: the wheels stall, as the motor current would say
        states = lab.status("bridge", "r1").counters
        assert states.get("reason_drive", 0) > 0
    from mcap.reader import make_reader
    with open(lab.recording(), "rb") as f:
        topics = {ch.topic for _s, ch, _m in make_reader(f).iter_messages()}
    assert "covfleet/swapoff/sim/contact" in topics
    from services.recorder.analyze import analyze_run
    # the bodies' part of the report is what is asserted: one coverage instant, not every step
    report, *_ = analyze_run(tmp_path / "run.mcap", config=str(tmp_path / "lab.toml"), every=10**6)
    assert report["bodies"]["contacts"] >= 1 and report["bodies"]["poses"] == "true poses"
    assert report["bodies"]["closest_approach_m"] <= 1e-3 and report["bodies"]["closest_pair"] == "r1-r2"


CROSS = {"r1": (-0.45, 0.0, 0.0), "r2": (0.45, 0.0, math.pi), "r3": (0.0, -0.42, math.pi / 2), "r4": (0.0, 0.40, -math.pi / 2)}
CROSS_TARGETS = {"r1": (0.45, 0.0), "r2": (-0.45, 0.0), "r3": (0.0, 0.40), "r4": (0.0, -0.42)}


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_four_robots_cross_through_the_centre_without_contact_and_all_arrive(tmp_path):
    # liveness, not speed: 25-55 s here at load 4-11, but on a loaded CI machine most commands
    # are stale-pose stops (docs/bodies.md), so the wait is generous
    with BodiesLab(tmp_path, CROSS, name="cross") as lab:
        arrived = _drive_until_arrived(lab, CROSS_TARGETS, 240.0, "four-way crossing")
        assert lab.contact_count() == 0 and not lab.contacts
        assert lab.closest > 0
        assert all(t is not None for t in arrived.values()), f"not every robot arrived: {arrived}"


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_robot_whose_bridge_is_killed_is_driven_round_without_contact(tmp_path):
    """r2's bridge is killed where it stands in r1's way. First the double fault: its marker is
    hidden too (no poses and no bridge). Its worst-case reach grows from its last pose (at rest:
    0.125 m speeding up until its pose is stale, 0.25 m braking, plus r = 0.032 m) and soon
    covers r1's body: r1 must not drive into where r2 could be (it stops: collision_guard).
    Then r2 is seen again, still without a bridge: r1 goes round it and arrives."""
    poses = {"r1": (-0.45, 0.0, 0.0), "r2": (0.0, 0.0, math.pi / 2)}
    with BodiesLab(tmp_path, poses, name="killed") as lab:
        lab.wait_tracked()
        lab.kill("bridge-r2")          # r2 stands in the middle, nobody drives it any more
        time.sleep(1.0)                # r1's guard has r2's poses (a robot never seen stops it anyway)
        lab.fault(robot="r2", hide=60)
        hidden_at, hidden_ns = time.monotonic(), now_ns()
        gap0 = lab.gap("r1", "r2")
        lab.drive({"r1": (0.45, 0.0)})
        gaps, still = [], []
        while time.monotonic() - hidden_at < 8.0:
            lab.check()
            gaps.append(lab.gap("r1", "r2"))
            if time.monotonic() - hidden_at > 2.0:   # r2's last pose long stale: its reach at its bound (1.5 s)
                still.append(lab.last_pose("r1"))
            time.sleep(0.05)
        with lab.lock:
            hidden = collections.Counter(c.reason for c in lab.cmds["r1"] if c.stamp >= hidden_ns)
        moved = math.dist(still[0][:2], still[-1][:2])
        _report(lab, f"double fault (no bridge, marker hidden): gap {gap0:.3f} m when hidden, smallest "
                     f"{min(gaps):.3f} m, r1 moved {moved * 1000:.1f} mm once r2's reach was at its bound, "
                     f"r1's reasons {dict(hidden)}")
        assert lab.contact_count() == 0 and not lab.contacts
        # not into where r2 could be: it barely closed in while r2's reach grew, then stood still
        assert min(gaps) > gap0 - 0.05 and min(gaps) > 0.05, (gap0, min(gaps))
        assert moved < 0.005, "r1 drove while r2's worst-case reach covered it"
        assert hidden["collision_guard"] > 0, hidden

        lab.fault(robot="r2", hide=0)   # seen again, still without a bridge
        seen_ns = now_ns()
        arrived = lab.wait_arrived(["r1"], D_T, 90.0)
        with lab.lock:
            seen = collections.Counter(c.reason for c in lab.cmds["r1"] if c.stamp >= seen_ns)
        _report(lab, f"round a robot without a bridge, arrived after {arrived} s (r1's reasons {dict(seen)})")
        assert lab.contact_count() == 0 and not lab.contacts
        assert arrived["r1"] is not None, "r1 was stuck behind the robot without a bridge"
        x, y, _ = lab.pose("r2")
        assert math.hypot(x, y) < 0.01, "r2 (no bridge) was pushed"


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_robot_sent_at_the_wall_stops_with_its_body_inside(tmp_path):
    with BodiesLab(tmp_path, {"r1": (0.0, 0.0, 0.0)}, name="wall") as lab:
        lab.wait_tracked()
        lab.drive({"r1": (0.74, 0.0)})   # in Ω ⊖ r, but the body (0.16 m ahead of the axle) is not
        # at the wall margin the guard lets a corner creep (1 cm/s, fading) for a while: up to
        # 20 s for it to stop, then 2 s of standing still (the same bound as a fixed 20 s + 2 s
        # wait, judged as soon as the robot has stood 2 s by the wall)
        t0 = time.monotonic()
        while True:
            x0, x1, spread = _still_window(lab, "r1", 2.0)
            if (spread < 0.005 and x0 > 0.5) or time.monotonic() - t0 > 22.0:
                break
            time.sleep(0.1)
        _report(lab, f"pushed to the wall, stopped at x = {x0:.3f} m after {time.monotonic() - t0:.1f} s")
        assert lab.contact_count() == 0 and not lab.contacts
        assert lab.wall_closest >= 0, "the body crossed the wall"
        assert abs(x1 - x0) < 0.005 and x0 > 0.5, "it did not stop at the wall"


def _still_window(lab: BodiesLab, rid: str, window: float) -> tuple[float, float, float]:
    """(x window s ago, x now, largest - smallest x over the window) from the true poses; a
    spread of inf while the truth does not yet reach back the whole window."""
    with lab.lock:
        hist = [(t, p[rid][0]) for t, p in lab.truth if rid in p]
    now = hist[-1][0]
    xs = [x for t, x in hist if t >= now - window]
    if hist[0][0] > now - window:
        return xs[0], xs[-1], math.inf
    return xs[0], xs[-1], max(xs) - min(xs)


# the chapter's experiment with bodies (3 robots, AWGV, the guard on) is the loopback lab's own
# run: tests/test_loopback_lab.py asserts it converges without contact on alpha's recording


# planner rounds the eight-robot run watches at least: the start's and five more (each robot
# given new AWGV targets, moved apart by the bodies rule, and driven past its neighbours for them)
EIGHT_ROUNDS = 6


def _gaps_now(lab: BodiesLab) -> float:
    """The smallest floor (m) between two true bodies at their newest true poses."""
    ids = sorted(lab.last)
    return min((lab.gap(a, b) for k, a in enumerate(ids) for b in ids[k + 1:]), default=math.inf)


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_eight_robots_from_a_bunched_start_under_awgv_never_touch(tmp_path):
    from common.bodies import BODY_CLEARANCE
    from services.recorder.analyze import analyze_run

    with BodiesLab(tmp_path, {}, robots=8, name="eight", planner=True) as lab:
        # up to 60 s, ended once the planner has reported convergence for 2 s (the robots hold
        # their targets), or once the bunch has spread: EIGHT_ROUNDS rounds of targets driven and
        # every pair of bodies further apart than the planner's clearance (the start has pairs
        # 0.051 m apart, inside the guard's margins). In a 60 s run (22:28 UTC, load 4-8) the
        # closest approach was the start's and every pair was past the clearance by 3 s; the rest
        # was the rounds crawling (one per 5 s replan timeout) at that clearance. Without the
        # guard the first contact came 0.9 s in.
        def spread() -> bool:
            snap = lab.loop.monitor.snapshot
            return snap is not None and snap.plan_round >= EIGHT_ROUNDS and _gaps_now(lab) > BODY_CLEARANCE

        duration = _run_planner(lab, 60, until=lambda: lab.loop.monitor.converged_for() >= 2.0 or spread(), poll=0.2)
        converged = lab.loop.monitor.converged_for() >= 2.0
        rounds = lab.loop.monitor.snapshot.plan_round if lab.loop.monitor.snapshot else 0
        contacts = lab.contact_count()
        reasons = {rid: {c.reason for c in cs} for rid, cs in lab.cmds.items()}
        planner = lab.status("planner").counters
    # not converging is expected: eight bodies keep AWGV's targets apart from the first round
    # (targets_limited_by_bodies) and the rounds crawl (H_a ~70 -> ~78 % in 11 rounds); what is
    # asserted is the spreading from the bunched start, where bodies could meet, and none did
    _report(lab, f"eight robots, {duration:.0f} s of AWGV (converged {converged}, rounds {planner.get('rounds')}, "
                 f"limited by bodies {planner.get('targets_limited_by_bodies')}), reasons {reasons}", contacts)
    assert contacts == 0 and not lab.contacts
    assert lab.closest > 0
    assert converged or rounds >= EIGHT_ROUNDS, f"only {rounds} planner rounds in {duration:.0f} s"
    # the bodies' part of the report is what is asserted: one coverage instant, not every step
    report, *_ = analyze_run(lab.recording(), config=str(tmp_path / "lab.toml"), every=10**6)
    b = report["bodies"]
    print(f"  covfleet analyze: closest approach {b['closest_approach_m']} m ({b['closest_pair']}), contacts {b['contacts']}")
    assert b["contacts"] == 0 and b["poses"] == "true poses" and len(b["closest_by_pair_m"]) == 28
    assert b["closest_approach_m"] == pytest.approx(lab.closest, abs=0.02)


def test_a_neighbour_pose_from_the_far_future_is_refused_and_does_not_freeze_that_neighbour():
    """A rogue's (or a broken clock's) pose of r2 stamped 11.6 days ahead, 0.3 m off: taken, it
    stood as r2's newest pose, of age 0, and every true pose after it, stamped earlier, was
    ignored, so r1's guard held r2 where the rogue put it (tests/test_time_trust.py's future
    stamps left a bridge at collision_guard for the rest of the module). Refused and counted,
    as the own pose's intake refuses it; the true poses go on updating r2."""
    from common.files.lab import parse_lab
    from common.wire.messages import RobotPose
    from services.robot_bridge.guard import BridgeGuard

    lab = parse_lab({"region": {"vertices": EXPERIMENT_REGION_VERTICES},
                     "robots": [{"id": "r1", "marker": 1}, {"id": "r2", "marker": 2}]})
    guard = BridgeGuard(lab, "r1")
    now = time.time_ns()

    def pose(stamp, x):
        return RobotPose(stamp=stamp, seq=1, robot="r2", x=x, y=0.6, theta=0.0, uncertainty=0.032, marker=2)

    guard.on_pose(pose(now - 100_000_000, 0.4), receive_ns=now)
    guard.on_pose(pose(now + 10**15, 0.7), receive_ns=now + 1_000_000)
    assert guard.counters["guard_neighbour_pose_refused"] == 1
    guard.on_pose(pose(now + 50_000_000, 0.1), receive_ns=now + 60_000_000)
    (nb,) = guard.neighbours(now + 60_000_000)
    assert nb.pose[0] == pytest.approx(0.1)   # the true pose, not the rogue's 0.7
    # within the tolerance (bridge.future_tolerance, 5 s) a stamp ahead is a clock offset, taken
    guard.on_pose(pose(now + 2_000_000_000, 0.2), receive_ns=now + 100_000_000)
    assert guard.neighbours(now + 100_000_000)[0].pose[0] == pytest.approx(0.2)


def test_a_rogue_neighbour_pose_stamped_ahead_within_the_tolerance_does_not_hide_its_true_later_poses():
    """A pose of r2 stamped 3 s ahead of the tracker's clock, 0.3 m off (a rogue on the bus, a
    broken tracker clock): within bridge.future_tolerance (5 s), so not refused. Taken as r2's
    newest by its stamp it stood, of age 0, and every true pose after it, stamped earlier, was
    ignored until its stamp had passed: 3 s in which r1's guard did not see r2 move. Judged by
    its origin on r1's clock (its receipt: the tracker's clock, as r1's own poses measure it,
    says it cannot have been made later), the first true pose captured after it arrived is
    newer: the guard sees r2 where the true poses put it, aged from their capture. The tracker
    runs 2 s ahead of r1's clock, a legitimate offset between two machines, which must still
    work: before the rogue, and after, r2 is seen at its newest true pose, 100 ms old."""
    from common.files.lab import parse_lab
    from common.wire.messages import RobotPose, Target
    from services.robot_bridge.guard import BridgeGuard, neighbour_travel, neighbour_v_max
    from services.robot_bridge.safety import BridgeController

    lab = parse_lab({"region": {"vertices": EXPERIMENT_REGION_VERTICES},
                     "robots": [{"id": "r1", "marker": 1}, {"id": "r2", "marker": 2}]})
    ctl = BridgeController("r1", lab.region_polygon(), 0.032, lab.bridge)
    guard = BridgeGuard(lab, "r1")
    ahead, lag, frame = 2_000_000_000, 100_000_000, 50_000_000   # ns: tracker clock − r1's; capture → r1; 20 fps
    start = time.time_ns()

    def r2_x(k: int) -> float:      # r2 drives along y = 0.6 at 0.1 m/s
        return -0.5 + 0.1 * k * frame / 1e9

    def frame_at(k: int, rogue: bool = False) -> int:
        """Frame k, captured at start + k·frame by r1's clock, received lag later; returns then."""
        capture = start + k * frame
        stamp, receive = capture + ahead, capture + lag
        ctl.on_pose(RobotPose(stamp=stamp, sent=stamp + lag - 1_000_000, seq=k, robot="r1", x=-0.4, y=-0.5,
                              theta=0.0, uncertainty=0.032, marker=1), receive, receive / 1e9)
        guard.on_pose(RobotPose(stamp=stamp, sent=stamp + lag - 1_000_000, seq=k, robot="r2", x=r2_x(k), y=0.6,
                                theta=0.0, uncertainty=0.032, marker=2), receive_ns=receive)
        if rogue:   # the rogue's pose arrives just after this frame's, 3 s ahead of it
            guard.on_pose(RobotPose(stamp=stamp + 3_000_000_000, seq=k, robot="r2", x=r2_x(k) + 0.3, y=0.6,
                                    theta=0.0, uncertainty=0.032, marker=2), receive_ns=receive + 1_000_000)
        ctl.on_target(Target(stamp=receive, seq=k, robot="r1", x=0.4, y=-0.5, valid_until=receive + 900_000_000))
        d = ctl.decide(receive)
        assert d.reason == "drive", d
        assert guard.apply(d, ctl, receive, None).reason == "drive"   # r2 far away: not in the way
        return receive

    def seen(now: int):
        (nb,) = guard.neighbours(now, ctl.poses.origin("r1", now) - ctl.pose.stamp)
        return nb

    def travel(age: float, speed: float) -> float:   # r2 never turns: its measured turn rate is 0
        return neighbour_travel(age, speed, neighbour_v_max(lab), lab.bridge.pose_timeout, 0.5, omega=0.0,
                                omega_max=lab.bridge.omega_max, reach=guard.others["r2"][0].reach,
                                rot_decel=guard.rot_decel)

    for k in range(10):
        now = frame_at(k)
    nb = seen(now)
    assert nb.pose[0] == pytest.approx(r2_x(9)) and nb.speed == pytest.approx(0.1)
    assert nb.inflation == pytest.approx(0.032 + travel(0.099, 0.1), abs=1e-6)   # 100 ms old, less the bus's 1 ms
    now = frame_at(10, rogue=True)
    assert guard.counters["guard_neighbour_pose_refused"] == 0   # within the tolerance: taken
    for k in range(11, 20):        # 0.45 s more of r2's true poses, 2.55 s before the rogue's stamp has passed
        now = frame_at(k)
        if k >= 13:   # the first captured after the rogue arrived (at frame 12's capture + 1 ms) and since
            nb = seen(now)
            assert nb.pose[0] == pytest.approx(r2_x(k)), (k, nb.pose)
            assert nb.inflation == pytest.approx(0.032 + travel(0.099, nb.speed), abs=1e-6)
    assert nb.speed == pytest.approx(0.1)   # measured over the true poses, not the rogue's


@settings(max_examples=400, deadline=None)
@given(x=st.floats(-0.5, 3.5), y=st.floats(-0.5, 3.5), th=st.floats(-math.pi, math.pi))
def test_the_contact_models_wall_quick_reject_only_skips_poses_clear_of_the_wall(x, y, th):
    """services/sim/contact.py skips wall_depth when the robot point alone shows the body clear
    of the wall: only ever where wall_depth is below -CONTACT_GAP (nothing to note or refuse),
    a step there notes a wall contact exactly when the body is within CONTACT_GAP of the wall,
    and the poses far inside Ω are skipped."""
    from services.sim.contact import CONTACT_GAP, ContactModel

    model = ContactModel({"a": AMIGO}, {"a": "r1"}, REGION)
    depth = wall_depth(AMIGO, (x, y, th), REGION)
    if model._clear_of_wall(AMIGO, (x, y, th)):
        assert depth < -CONTACT_GAP
    if depth < -2 * AMIGO.reach - 0.001:  # every corner that far inside: so is the robot point
        assert model._clear_of_wall(AMIGO, (x, y, th))
    assert not model.blocked("a", (x - 0.001, y, th), (x, y, th), 0.0) or depth > -CONTACT_GAP
    assert model.count == (1 if depth > -CONTACT_GAP else 0)


def test_queued_neighbour_poses_are_taken_when_a_command_reads_one_and_after_every_other():
    """With the bridge's drained subscriber (BridgeGuard.take_poses), a parked robot's command
    reads no neighbour, so the poses queued meanwhile wait until it is written (settle); a
    driving command takes them before it reads one, and is the command a guard given them
    before it computes. Either way each is judged by the tracker offset of the command before,
    and the offset of this one holds only from settle on."""
    from common.files.lab import parse_lab
    from common.wire.messages import RobotPose, Target
    from services.robot_bridge.guard import BridgeGuard, tracker_offset
    from services.robot_bridge.safety import BridgeController

    lab = parse_lab({"region": {"vertices": EXPERIMENT_REGION_VERTICES},
                     "robots": [{"id": "r1", "marker": 1}, {"id": "r2", "marker": 2}]})
    ctl = BridgeController("r1", lab.region_polygon(), 0.032, lab.bridge)
    lazy, eager = BridgeGuard(lab, "r1"), BridgeGuard(lab, "r1")
    queue: list[tuple[RobotPose, int]] = []
    taken = []

    def take() -> int:
        taken.append(len(queue))
        for pose, receive in queue:
            lazy.on_pose(pose, receive_ns=receive)
        n, queue[:] = len(queue), []
        return n

    lazy.take_poses = take
    start, frame = time.time_ns(), 50_000_000
    for k in range(6):
        capture = start + k * frame
        receive = capture + 20_000_000
        ctl.on_pose(RobotPose(stamp=capture, sent=capture + 10_000_000, seq=k, robot="r1", x=-0.4, y=-0.5,
                              theta=0.0, uncertainty=0.032, marker=1), receive, receive / 1e9)
        r2 = RobotPose(stamp=capture, sent=capture + 10_000_000, seq=k, robot="r2", x=-0.1, y=-0.5 + 0.01 * k,
                       theta=math.pi, uncertainty=0.032, marker=2)
        queue.append((r2, receive + 1_000_000))
        eager.on_pose(r2, receive_ns=receive + 1_000_000)
        parked = k % 2 == 0
        tx, ty = (-0.4, -0.5) if parked else (0.4, -0.5)
        ctl.on_target(Target(stamp=receive, seq=k, robot="r1", x=tx, y=ty, valid_until=receive + 900_000_000))
        now = receive + 2_000_000
        d = ctl.decide(now)
        assert d.reason == ("arrived" if parked else "drive"), d
        before = lazy.pose_offset
        out = lazy.apply(d, ctl, now, None)
        assert out == eager.apply(d, ctl, now, None)   # the same command as with every pose taken first
        assert taken[-1:] == ([] if parked and k == 0 else [0] if parked else [1]), (k, taken)
        if not parked:   # the driving command read r2's newest pose: the one queued for it
            assert lazy.newest["r2"][0] == capture and not queue
        assert lazy.pose_offset == before          # this command's offset only from settle on
        lazy.settle()
        assert not queue and lazy.newest["r2"] == eager.newest["r2"]
        assert lazy.pose_offset == tracker_offset(ctl, now) == eager.pose_offset
