"""The collision guard in a four-way crossing, pure: four AmigoBot unicycles under the feedback
law and their own CollisionGuard, each seeing the others' poses `delay` s late and inflated by
how far they can have moved since (services.robot_bridge.guard.neighbour_travel, as the bridge
does), the lab's speed cap, period and deceleration. The loopback lab's
test_four_robots_cross_through_the_centre_without_contact_and_all_arrive without the processes:
deterministic, so a jam that never dissolves fails it (before the stall rule none arrived in
120 s with no delay, nor at 0.2-0.5 s; docs/bodies.md has the table)."""
from __future__ import annotations

import collections
import math

import pytest

from common.bodies import AMIGO_FOOTPRINT, Body, body_gap, wall_depth
from common.coverage.region import make_region
from common.guard import RECORD_FLOOR, CollisionGuard, GuardLimits, HeldClocks, Neighbour
from services.lab.labfile import EXPERIMENT_REGION_VERTICES
from services.robot_bridge.feedback import braking_limit, feedback_law, heading_error
from services.robot_bridge.guard import ROT_DECEL, STILL_FOR, known_travel, neighbour_travel, place_neighbour
from tests.guard_sim import measured_motion

REGION = make_region(EXPERIMENT_REGION_VERTICES)
AMIGO = Body(AMIGO_FOOTPRINT)
# tests/test_bodies.py's CROSS and CROSS_TARGETS
CROSS = {"r1": (-0.45, 0.0, 0.0), "r2": (0.45, 0.0, math.pi), "r3": (0.0, -0.42, math.pi / 2), "r4": (0.0, 0.40, -math.pi / 2)}
CROSS_TARGETS = {"r1": (0.45, 0.0), "r2": (-0.45, 0.0), "r3": (0.0, 0.40), "r4": (0.0, -0.42)}
CAP = 0.1          # m/s: the loopback lab's dead-planner speed cap (decel 0.5 m/s² × stop margin 0.2 s)
V_MAX = 1.0        # m/s: the lab's bridge.v_max, what a neighbour is assumed able to reach
PERIOD = 0.1       # s: the bridge period
DECEL = 0.5        # m/s²
POSE_TIMEOUT = 0.5  # s
UNCERTAINTY = 0.032  # m: the lab's r
D_T = 0.02         # m: the target tolerance
STEP = 0.01        # s: integration step
OMEGA_MAX = math.radians(100)   # rad/s: the lab's bridge.omega_max


def cross(delay: float, seconds: float, neighbour_v_max: float = V_MAX, starts: dict | None = None,
          targets: dict | None = None, make_way: bool = True, held_reach: bool = True, gate: bool = True,
          log: list | None = None) -> tuple[dict[str, float | None], float, float, dict[str, dict]]:
    """The crossing (or `starts` -> `targets`) for up to `seconds` s with neighbour poses `delay`
    s old, each neighbour assumed able to reach neighbour_v_max m/s; (robot -> s until within D_T
    of its target or None, smallest body gap m, smallest wall clearance m, counters). As the
    bridge does, a robot parked at its target (or away from it making way) asks
    CollisionGuard.make_way, from the others' commands of the period before (HeldClocks, as
    the bridge hears them on robot/*/cmd); make_way=False: parked robots stand (zero), as before
    that rule. held_reach: a robot in a jam (CollisionGuard.jammed) bounds a neighbour whose
    records (HeldClocks.steady: one per period, each the next of its sequence, made as it is
    sent and delivered at once, so a robot deciding after another in a period has its record
    of now) say it has stood STILL_FOR s by known_travel, as the bridge does, and every robot
    bounds and places every neighbour by its records (their trail, commanded_reach); False: the
    full worst case for every neighbour, as before those bounds. The robots here follow their
    commands at once (no ramp, no delay), faster than the AmigoBot's limits the records' bound
    assumes: its soundness is checked against robots within them (the random-commands test),
    the crossing's gaps against these. gate: as the bridge, a neighbour beyond every range of
    the deciding robot's rules keeps its full bound (CollisionGuard.ignores, known_travel's
    `needed`); False: the records' bound for every neighbour. `log`: every command appended
    as (period, robot, (v, ω), reason), and (period, robot, neighbour, "full") for each
    neighbour the gate left at its full bound."""
    starts, targets = starts or CROSS, targets or CROSS_TARGETS
    ids = sorted(starts)
    limits = GuardLimits(v_max=CAP, omega_max=math.radians(100), period=PERIOD, decel=DECEL)
    guards = {r: CollisionGuard(r, AMIGO, REGION, limits) for r in ids}
    poses = {r: list(starts[r]) for r in ids}
    history = {r: collections.deque([(0.0, tuple(starts[r]))]) for r in ids}   # (capture s, pose)
    arrived: dict[str, float | None] = {r: None for r in ids}
    gap = wall = math.inf
    cmds = {r: (0.0, 0.0) for r in ids}
    reasons = {r: "drive" for r in ids}
    holds = HeldClocks()
    # the newest record of each robot, for the reach of a still one (known_travel): delivered at
    # once, so a robot deciding after another in the same period has that one's record of now
    # (the rules' held clocks above keep the period before's, as they were tuned)
    records = HeldClocks()

    def law(p, t):
        v, w = feedback_law(p, t, period=PERIOD, v_max=CAP, omega_max=math.radians(100))
        v, w = braking_limit(v, w, math.dist(p[:2], t), heading_error(p, t), decel=DECEL, rot_decel=math.radians(300))
        return max(-CAP, min(CAP, v)), w

    def decide(r, now):
        """r's command and reason now, as its bridge decides them."""
        d = math.dist(poses[r][:2], targets[r])
        if d <= D_T and arrived[r] is None:
            arrived[r] = now
        parked = d <= 0.005   # the bridge's arrived
        if parked and not make_way:
            return (0.0, 0.0), "arrived"
        own = records.steady(r, now)          # its own commands, as its bridge counts them
        jammed = held_reach and guards[r].jammed(0.0 if own is None else own[0], STILL_FOR)
        neighbours = []
        for j in ids:
            if j != r:
                stamp, p, speed, omega = measured_motion(history[j], now - delay, V_MAX, OMEGA_MAX)
                steady = records.steady(j, now) if jammed else None

                def needed(spread, j=j, p=p):
                    if guards[r].ignores(j, poses[r], UNCERTAINTY, targets[r], p, AMIGO.reach + UNCERTAINTY + spread):
                        if log is not None:
                            log.append((round(now / PERIOD), r, j, "full"))
                        return False
                    return True
                travel, ahead, turn = known_travel(now - stamp, speed, neighbour_v_max, POSE_TIMEOUT, DECEL,
                                                   omega=omega, steady=steady, jammed=jammed, reach=AMIGO.reach,
                                                   omega_max=OMEGA_MAX, rot_decel=ROT_DECEL, floor=RECORD_FLOOR,
                                                   trail=records.trail(j) if held_reach else (), now=now,
                                                   needed=needed if gate else None)
                neighbours.append(Neighbour(j, AMIGO, place_neighbour(p, ahead, turn), UNCERTAINTY + travel, speed))
        if make_way and (parked or guards[r].away_for(targets[r])):
            res = guards[r].make_way(now, poses[r], UNCERTAINTY, targets[r], neighbours, holds.all_held(now))
            if res is not None:
                return (res.v, res.omega), "make_way"
            if parked:
                return (0.0, 0.0), "arrived"
        res = guards[r].command(now, poses[r], UNCERTAINTY, law(poses[r], targets[r]), neighbours,
                                targets[r], law, holds.all_held(now) if make_way else None)
        if res.status == "infeasible":
            return (0.0, 0.0), "collision_guard"
        return (res.v, res.omega), "drive"

    k = 0
    while k * PERIOD < seconds and any(a is None for a in arrived.values()):
        now = k * PERIOD
        for r in ids:
            cmds[r], reasons[r] = decide(r, now)
            records.on_command(r, now, *cmds[r], reasons[r], seq=k)
            if log is not None:
                log.append((k, r, cmds[r], reasons[r]))
        for r in ids:
            holds.on_command(r, now, *cmds[r], reasons[r], seq=k)   # one record per period, none lost
        for _ in range(round(PERIOD / STEP)):
            for r in ids:
                v, w = cmds[r]
                p = poses[r]
                p[0] += v * math.cos(p[2]) * STEP
                p[1] += v * math.sin(p[2]) * STEP
                p[2] += w * STEP
        k += 1
        for a, r in enumerate(ids):
            history[r].append((k * PERIOD, tuple(poses[r])))
            wall = min(wall, -wall_depth(AMIGO, poses[r], REGION))
            for s in ids[a + 1:]:
                gap = min(gap, body_gap(AMIGO, poses[r], AMIGO, poses[s]))
    return arrived, gap, wall, {r: dict(g.counters) for r, g in guards.items()}


# s: the crossing itself is some 1.4 m of arcs round the centre at 0.1 m/s; the rest is the jam
ARRIVAL_BOUND = 75.0


def test_a_four_way_crossing_dissolves_and_every_robot_arrives_without_contact():
    """Every robot shuttled to and fro between detours round different neighbours, at full
    speed, so none was ever held and none made way (guard_yields 0): the jam never dissolved.
    A robot driving without getting nearer its target counts as stuck too and makes way for
    the robots of higher priority near it."""
    arrived, gap, wall, counters = cross(0.0, ARRIVAL_BOUND)
    print(f"\nno delay: arrived after {arrived} s, gap {gap:.3f} m, wall {wall:.3f} m, "
          f"yields {[c['guard_yields'] for c in counters.values()]}")
    assert gap > 0.02 and wall > 0, (gap, wall)
    assert all(t is not None for t in arrived.values()), (arrived, counters)
    assert sum(c["guard_yields"] for c in counters.values()) > 0, counters


def test_a_late_crossing_dissolves_when_the_neighbours_are_bounded_by_the_fleets_speed_cap():
    """Poses 0.4 s late (the loopback lab under load): a neighbour that may reach v_max = 1 m/s
    is inflated by 0.12 m where the fleet's cap of 0.1 m/s bounds it at 0.04 m. Bounded so, the
    crossing dissolves as at no delay; assumed able to reach v_max, it takes more than twice as
    long (82-86 s here) or never dissolves (0.5 s: inside 120 s, none arrived)."""
    arrived, gap, wall, counters = cross(0.4, ARRIVAL_BOUND, neighbour_v_max=CAP)
    print(f"\n0.4 s late, neighbours at most {CAP} m/s: arrived after {arrived} s, gap {gap:.3f} m")
    assert gap > 0.02 and wall > 0, (gap, wall)
    assert all(t is not None and t < 50.0 for t in arrived.values()), (arrived, counters)


def test_the_bridge_guard_bounds_a_neighbour_by_the_fleets_speed_cap_when_the_lab_sets_decel():
    """With bridge.decel in the lab file every bridge caps its guarded commands at the same
    decel · stop_margin, and a neighbour's reach grows at most that fast; without it (each robot
    brakes at its own TRANSDECEL) only v_max bounds it, as before."""
    import time

    from common.files.lab import parse_lab, stop_margin
    from common.wire.messages import RobotPose
    from services.robot_bridge.guard import BridgeGuard

    robots = [{"id": "r1", "marker": 1}, {"id": "r2", "marker": 2}]
    now = time.time_ns()
    got = {}
    for decel in (None, 0.5):
        lab = parse_lab({"region": {"vertices": EXPERIMENT_REGION_VERTICES}, "robots": robots,
                         **({"bridge": {"decel": decel}} if decel else {})})
        guard = BridgeGuard(lab, "r1")
        for k in (3, 0):   # at rest
            guard.on_pose(RobotPose(stamp=now - k * 100_000_000, seq=1, robot="r2", x=0.4, y=0.6, theta=0.0,
                                    uncertainty=0.032, marker=2))
        (nb,) = guard.neighbours(now + 3_000_000_000)
        got[decel] = nb.inflation - 0.032, stop_margin(lab)
    # the turn of a neighbour at rest (the same with either): 600 °/s² up to 100 °/s, braking at 300 °/s²
    swing = 2 * AMIGO.reach * math.sin(0.5 * _rest_turn(0.5, 3.0))
    travel, _ = got[None]
    assert travel == pytest.approx(0.125 + 0.25 + swing)       # 1 m/s² for 0.5 s, then braking at 0.5 m/s² from 0.5 m/s
    travel, margin = got[0.5]
    cap = 0.5 * margin                                 # 0.1 m/s
    assert cap == pytest.approx(0.1)
    assert travel == pytest.approx(cap * 0.5 + cap * cap / (2 * 0.5) + swing)   # at the cap for 0.5 s, then braking


def _rest_turn(moving: float, age: float) -> float:
    """rad a neighbour at rest can turn in `age` s, written out: 600 °/s² to 100 °/s, then held
    until `moving` s (its pose stale), then braking at 300 °/s² (or stopped by `age`)."""
    acc, w, dec = math.radians(600), OMEGA_MAX, ROT_DECEL
    ramp = w / acc
    angle = 0.5 * acc * moving ** 2 if moving <= ramp else w * moving - 0.5 * acc * ramp ** 2
    w_end = min(w, acc * moving)
    return angle + min(w_end ** 2 / (2 * dec), w_end * max(0.0, age - moving))


# the deadlock of a full test run (docs/status.md): late in the loopback crossing, r2 and r3 parked at
# their targets, r1 side by side with r4 and inside its margins, r4 against the wall ahead and
# r2 behind; r1 could not turn to its target without swinging a corner into r4, r4's target lay
# within r1's clearance, and neither moved for 200 s
LATE_JAM = {"r1": (-0.0485, -0.3378, -0.9746), "r2": (-0.4525, 0.0040, -2.0174), "r3": (-0.0025, 0.4001, 2.0072),
            "r4": (-0.3407, -0.5067, -0.9700)}
LATE_JAM_BOUND = 45.0   # s: 27-28 s measured (30-33 s without the records' bound; without the make-way rules neither arrives in 120 s)


def test_the_late_crossing_jam_dissolves_when_the_parked_robot_makes_way():
    """From the recorded jam with poses 0.1 s late every robot arrives: r4, held short of a target
    within the pinned r1's clearance, backs away from r1 until r1 can turn, and the parked r2,
    with r4 pinned against it, steps off r4's way out (CollisionGuard.make_way) and then returns
    to its target."""
    arrived, gap, wall, counters = cross(0.1, LATE_JAM_BOUND, starts=LATE_JAM)
    print(f"\nlate jam, 0.1 s late: arrived after {arrived} s, gap {gap:.3f} m, wall {wall:.3f} m, "
          f"make way {[c['guard_make_way'] for c in counters.values()]}")
    assert gap > 0.02 and wall > 0, (gap, wall)
    assert all(t is not None for t in arrived.values()), (arrived, counters)
    assert counters["r2"]["guard_make_way"] > 0, counters   # the parked r2 did make way


LATE_JAM_LATER_BOUND = 70.0   # s: 35 s measured (v_max), 57 s (the cap); without the records' bound 52-56 s and 42-44 s; before the axis rule neither r1 nor r4 in 120 s


@pytest.mark.parametrize("neighbour_v_max", [V_MAX, CAP], ids=["v_max", "cap"])
def test_the_late_crossing_jam_dissolves_with_poses_two_tenths_late(neighbour_v_max):
    """The same jam with poses 0.2 s late: r4, making way for the pinned r1 beside it, was allowed
    2.7 cm/s straight back but backed away turned 60° right (a turn the margins forbid beside
    r1), counted what it got as no room and stood, while r1 followed it back a few mm/s; neither
    arrived in 120 s. Making way along its own axis where that retreat has no room
    (CollisionGuard._along_own_axis) r4 backs out of r1's turning disc and all arrive, without
    contact and inside Ω."""
    arrived, gap, wall, counters = cross(0.2, LATE_JAM_LATER_BOUND, neighbour_v_max=neighbour_v_max, starts=LATE_JAM)
    print(f"\nlate jam, 0.2 s late, neighbours up to {neighbour_v_max} m/s: arrived after {arrived} s, "
          f"gap {gap:.3f} m, wall {wall:.3f} m")
    assert gap > 0.02 and wall > 0, (gap, wall)
    assert all(t is not None for t in arrived.values()), (arrived, counters)
    assert counters["r4"]["guard_yield_commands"] > 0, counters   # r4 did make way for r1


LATE_JAM_THREE_TENTHS_BOUND = 110.0   # s: 97-100 s measured (v_max); without the records' bound never in 120 s


def test_the_late_crossing_jam_dissolves_with_poses_three_tenths_late_by_the_neighbours_records():
    """The same jam with poses 0.3 s late (neighbours up to v_max): inflated by their full worst
    case (0.077 m), the parked r2 made way for r1 first, into r4's way back, and r4 stood; none
    of r1 and r4 arrived in 120 s. Bounded by what their bridges' records say (held_travel: a
    neighbour that has stood STILL_FOR s, while this robot is in a jam), all arrive, without
    contact and inside Ω; the full worst case alone still leaves them standing."""
    arrived, gap, wall, counters = cross(0.3, LATE_JAM_THREE_TENTHS_BOUND, starts=LATE_JAM)
    print(f"\nlate jam, 0.3 s late: arrived after {arrived} s, gap {gap:.3f} m, wall {wall:.3f} m")
    assert gap > 0.02 and wall > 0, (gap, wall)
    assert all(t is not None for t in arrived.values()), (arrived, counters)
    before, gap0, wall0, _ = cross(0.3, LATE_JAM_THREE_TENTHS_BOUND, starts=LATE_JAM, held_reach=False)
    assert gap0 > 0.02 and wall0 > 0, (gap0, wall0)
    assert before["r1"] is None and before["r4"] is None, before


def _parked_guard() -> CollisionGuard:
    return CollisionGuard("r2", AMIGO, REGION, GuardLimits(v_max=CAP, omega_max=math.radians(100), period=PERIOD,
                                                           decel=DECEL))


def test_a_parked_robot_keeps_still_unless_a_neighbour_is_pinned_against_it():
    """No held neighbour, a held one far off, or one held for less than PINNED_AFTER: zero
    command (make_way None). A neighbour held for PINNED_AFTER s within the margins: a command
    that opens the gap, never out of Ω; and once it is free the robot drives back."""
    from common.guard import PINNED_AFTER

    guard = _parked_guard()
    me, target = (-0.45, 0.0, math.pi / 2), (-0.45, 0.0)
    near = Neighbour("r4", AMIGO, (-0.45, -0.33 - 0.09, math.pi / 2), UNCERTAINTY)   # behind it, facing it, 9 cm of floor
    far = Neighbour("r4", AMIGO, (0.3, 0.0, math.pi / 2), UNCERTAINTY)
    assert guard.make_way(0.0, me, UNCERTAINTY, target, [near], {}) is None
    assert guard.make_way(0.0, me, UNCERTAINTY, target, [far], {"r4": 10.0}) is None
    assert guard.make_way(0.0, me, UNCERTAINTY, target, [near], {"r4": PINNED_AFTER - 0.5}) is None
    assert not guard.away_for(target)
    res = guard.make_way(1.0, me, UNCERTAINTY, target, [near], {"r4": PINNED_AFTER + 0.1})
    assert res is not None and guard.counters["guard_make_way"] == 1
    # it may only turn first (the way off r4's axis is sideways), and must never close on r4
    pose = list(me)
    for k in range(40):
        res = guard.make_way(1.0 + k * PERIOD, pose, UNCERTAINTY, target, [near], {"r4": PINNED_AFTER + 0.1 + k * PERIOD})
        assert res is not None
        for _ in range(10):
            pose[0] += res.v * math.cos(pose[2]) * STEP
            pose[1] += res.v * math.sin(pose[2]) * STEP
            pose[2] += res.omega * STEP
        assert -wall_depth(AMIGO, pose, REGION) > 0
    gap0 = body_gap(AMIGO, me, AMIGO, near.pose)
    assert body_gap(AMIGO, pose, AMIGO, near.pose) > gap0 + 0.03, (pose, gap0)
    assert guard.away_for(target)
    # r4 no longer held: it stays aside MAKE_WAY_FOR s, then make_way hands back to the law
    t = 1.0 + 40 * PERIOD
    assert guard.make_way(t, pose, UNCERTAINTY, target, [near], {}) is not None
    assert guard.make_way(t + 10.0, pose, UNCERTAINTY, target, [near], {}) is None


def test_held_clocks_count_a_held_robot_from_its_commands():
    """Held: a reason that wants motion and (almost) no motion; reset by any motion or another
    reason; 0 once its commands stop coming."""
    from common.guard import HELD_FRESH

    clocks = HeldClocks()
    clocks.on_command("r1", 0.0, 0.0, 0.0, "drive")
    clocks.on_command("r1", 2.0, 0.005, 0.01, "drive")
    assert clocks.held_for("r1", 2.5) == pytest.approx(2.5)
    clocks.on_command("r1", 3.0, 0.0, 0.5, "drive")          # turning: not held
    assert clocks.held_for("r1", 3.0) == 0.0
    for reason in ("arrived", "make_way", "stale_pose", "estop"):
        clocks.on_command("r2", 0.0, 0.0, 0.0, reason)
        assert clocks.held_for("r2", 5.0) == 0.0
    clocks.on_command("r3", 0.0, 0.0, 0.0, "collision_guard")
    assert clocks.held_for("r3", HELD_FRESH) == pytest.approx(HELD_FRESH)
    assert clocks.held_for("r3", HELD_FRESH + 0.5) == 0.0        # its bridge went quiet


def test_the_bridge_makes_way_from_an_arrived_robot_only_for_a_neighbour_its_bridge_holds(monkeypatch):
    """BridgeGuard: an arrived robot's zero command passes unchanged while its neighbour's bridge
    drives it, or says arrived; once that bridge has held it (reason drive, zero) for
    PINNED_AFTER s, by this bridge's clock as the commands arrive, the arrived robot's command is
    a make_way one, guarded."""
    import time

    from common.files.lab import parse_lab
    from common.guard import PINNED_AFTER
    from common.wire.messages import RobotPose, Target, WheelCommand
    from services.robot_bridge import guard as bridge_guard
    from services.robot_bridge.guard import BridgeGuard
    from services.robot_bridge.safety import BridgeController

    lab = parse_lab({"region": {"vertices": EXPERIMENT_REGION_VERTICES},
                     "robots": [{"id": "r2", "marker": 2}, {"id": "r4", "marker": 4}]})
    ctl = BridgeController("r2", lab.region_polygon(), 0.032, lab.bridge)
    guard = BridgeGuard(lab, "r2")
    now = time.time_ns()
    ctl.on_pose(RobotPose(stamp=now, seq=1, robot="r2", x=-0.45, y=0.0, theta=math.pi / 2, uncertainty=0.032, marker=2))
    ctl.on_target(Target(stamp=now, seq=1, robot="r2", x=-0.45, y=0.0, valid_until=now + 900_000_000))
    for k in (3, 0):   # r4 behind r2, facing it, 9 cm of floor, at rest
        guard.on_pose(RobotPose(stamp=now - k * 100_000_000, seq=1, robot="r4", x=-0.45, y=-0.42, theta=math.pi / 2,
                                uncertainty=0.032, marker=4))
    parked = ctl.decide(now)
    assert parked.reason == "arrived"
    clock = [now]
    monkeypatch.setattr(bridge_guard, "wall_clock_ns", lambda: clock[0])   # the receipt times of r4's commands

    def r4_says(at: int, v: float, reason: str) -> None:
        clock[0] = at
        guard.on_command(WheelCommand(stamp=at, robot="r4", v=v, omega=0.0, left=v, right=v, reason=reason))

    r4_says(now, 0.1, "drive")
    assert guard.apply(parked, ctl, now, None) == parked                 # driving: not pinned
    for k in range(int(PINNED_AFTER * 10) + 2):
        r4_says(now + k * 100_000_000, 0.0, "arrived")
    later = now + int((PINNED_AFTER + 0.2) * 1e9)
    assert guard.apply(parked, ctl, later, None) == parked               # arrived too: not pinned
    for k in range(int(PINNED_AFTER * 10) + 2):
        r4_says(later + k * 100_000_000, 0.0, "drive")                   # held by its guard
    at = later + int((PINNED_AFTER + 0.2) * 1e9)
    ctl.on_pose(RobotPose(stamp=at, seq=2, robot="r2", x=-0.45, y=0.0, theta=math.pi / 2, uncertainty=0.032, marker=2))
    ctl.on_target(Target(stamp=at, seq=2, robot="r2", x=-0.45, y=0.0, valid_until=at + 900_000_000))
    guard.on_pose(RobotPose(stamp=at, seq=2, robot="r4", x=-0.45, y=-0.42, theta=math.pi / 2, uncertainty=0.032, marker=4))
    d = ctl.decide(at)
    assert d.reason == "arrived"
    out = guard.apply(d, ctl, at, None)
    assert out.reason == "make_way" and (out.v, out.omega) != (0.0, 0.0), out
    assert guard.status_counters()["guard_make_way"] == 1


def test_held_travel_is_known_only_after_the_robot_has_settled_and_grows_with_the_records_age():
    """held_travel: None until the still run covers the pose's age plus the settle time; then the
    bound of its docstring, below the full worst case, and larger the older the newest record."""
    from common.guard import HELD_OMEGA, HELD_V, held_travel

    kw = dict(v_max=V_MAX, accel=1.0, rot_accel=math.radians(600), settle=2.5, floor=RECORD_FLOOR)
    assert held_travel(0.5, 2.9, 0.05, AMIGO.reach, **kw) is None            # 2.9 < 0.5 + 2.5
    got = held_travel(0.5, 3.1, 0.05, AMIGO.reach, **kw)
    tail = 0.05 + RECORD_FLOOR
    u = HELD_V + HELD_OMEGA * AMIGO.reach
    want = (u * (0.5 - tail) + HELD_V * tail + 0.5 * tail ** 2
            + AMIGO.reach * (HELD_OMEGA * tail + 0.5 * math.radians(600) * tail ** 2))
    assert got == pytest.approx(want)
    full = neighbour_travel(0.5, 0.0, V_MAX, POSE_TIMEOUT, DECEL, omega=0.0, omega_max=OMEGA_MAX, reach=AMIGO.reach,
                            rot_decel=ROT_DECEL)
    assert got < full / 3, (got, full)                                        # 0.125 m for 0.5 s at 1 m/s²
    assert held_travel(0.5, 3.1, 0.2, AMIGO.reach, **kw) > got
    # commands that stood exactly (peaks 0): only the tail's start from rest
    zero = held_travel(0.5, 3.1, 0.05, AMIGO.reach, **kw, v_held=0.0, omega_held=0.0)
    assert zero == pytest.approx(0.5 * tail ** 2 + AMIGO.reach * 0.5 * math.radians(600) * tail ** 2)
    # never more than the tail's all-out start allows, however the robot moves meanwhile
    assert held_travel(0.05, 3.1, 0.5, AMIGO.reach, **kw) == pytest.approx(
        min(V_MAX * 0.05, HELD_V * 0.05 + 0.5 * 0.05 ** 2) + AMIGO.reach * (HELD_OMEGA * 0.05 + 0.5 * math.radians(600) * 0.05 ** 2))


def test_held_travel_bounds_every_corner_of_a_robot_that_obeys_its_records_then_starts_all_out():
    """The derivation checked by integration: a robot at its held peaks (v, ω) until the tail
    starts, then speeding up and turning at the assumed accelerations (the fastest it can leave
    its pose), never has a corner farther from where its pose put it than held_travel says."""
    import random

    from common.guard import held_travel

    rnd = random.Random(7)
    accel, rot_accel = 1.0, math.radians(600)
    for _ in range(200):
        age, record_age = rnd.uniform(0.0, 0.8), rnd.uniform(0.0, 0.25)
        v_held, w_held = rnd.uniform(0.0, 0.02), rnd.uniform(0.0, 0.1)
        bound = held_travel(age, 10.0, record_age, AMIGO.reach, v_max=V_MAX, accel=accel, rot_accel=rot_accel,
                            settle=2.5, floor=RECORD_FLOOR, v_held=v_held, omega_held=w_held)
        tail = min(age, record_age + RECORD_FLOOR)
        sv, sw = rnd.choice((-1, 1)), rnd.choice((-1, 1))
        pose, t, dt = [0.0, 0.0, rnd.uniform(-math.pi, math.pi)], 0.0, 1e-3
        start = AMIGO.corners(pose)
        while t < age - 1e-12:
            dt = min(1e-3, age - t)
            late = max(0.0, t + dt / 2 - (age - tail))   # the step's mean speeds (exact for the ramps)
            v = min(V_MAX, v_held + accel * late) * sv
            w = (w_held + rot_accel * late) * sw
            pose[0] += v * math.cos(pose[2]) * dt
            pose[1] += v * math.sin(pose[2]) * dt
            pose[2] += w * dt
            t += dt
        moved = max(math.dist(a, b) for a, b in zip(start, AMIGO.corners(pose)))
        assert moved <= bound + 1e-6, (moved, bound, age, record_age)   # 1 µm: the integration's error


def test_held_clocks_know_a_still_stream_only_while_it_is_gapless_and_fresh():
    """HeldClocks.steady: a run of still records (any reason whose command reached the robot),
    each the next seq and within HELD_RECORD_GAP s of the one before; a lost record (a seq
    skipped), a pause, a moving command, a link_lost record or one without seq start it again
    or end it; None once the records stop coming."""
    from common.guard import HELD_RECORD_GAP

    c = HeldClocks()
    for k in range(10):
        c.on_command("r1", k * 0.1, 0.0, 0.0, "arrived", seq=k)
    held, age, v, w = c.steady("r1", 0.95)
    assert held == pytest.approx(0.95) and age == pytest.approx(0.05) and (v, w) == (0.0, 0.0)
    assert c.steady("r1", 0.9 + HELD_RECORD_GAP + 0.01) is None               # stopped coming
    c.on_command("r1", 1.0, 0.01, 0.05, "collision_guard", seq=10)
    assert c.steady("r1", 1.0)[2:] == (0.01, 0.05)                             # the run's peaks
    c.on_command("r1", 1.1, 0.0, 0.0, "drive", seq=12)                         # seq 11 lost
    assert c.steady("r1", 1.1)[0] == pytest.approx(0.0)
    c.on_command("r1", 1.1 + HELD_RECORD_GAP + 0.05, 0.0, 0.0, "drive", seq=13)   # a pause
    assert c.steady("r1", 1.1 + HELD_RECORD_GAP + 0.05)[0] == pytest.approx(0.0)
    for reason, v in (("drive", 0.05), ("link_lost", 0.0), ("shutdown", 0.0)):
        c.on_command("r2", 0.0, 0.0, 0.0, "arrived", seq=0)
        c.on_command("r2", 0.1, v, 0.0, reason, seq=1)
        assert c.steady("r2", 0.1) is None, reason
    c.on_command("r3", 0.0, 0.0, 0.0, "arrived")                               # no seq: not known
    assert c.steady("r3", 0.0) is None


def test_the_bridge_bounds_a_neighbour_its_records_say_stands_by_those_records(monkeypatch):
    """BridgeGuard.neighbours: a neighbour at rest whose bridge's records have stood for
    STILL_FOR s, gapless, is inflated by what those records bound (commanded_reach, in or out of
    a jam), and by held_travel too when this robot has stood STILL_FOR s; with a record lost or
    once its records stop, by the full worst case (0.157 m at 0.5 s here without the turn, as
    before)."""
    import time

    from common.files.lab import parse_lab
    from common.guard import HELD_RECORD_GAP
    from common.wire.messages import RobotPose, WheelCommand
    from services.robot_bridge import guard as bridge_guard
    from services.robot_bridge.guard import BridgeGuard

    lab = parse_lab({"region": {"vertices": EXPERIMENT_REGION_VERTICES},
                     "robots": [{"id": "r1", "marker": 1}, {"id": "r4", "marker": 4}]})
    guard = BridgeGuard(lab, "r1")
    t0 = time.time_ns()
    clock = [t0]
    monkeypatch.setattr(bridge_guard, "wall_clock_ns", lambda: clock[0])   # the records' receipt times
    n = int((STILL_FOR + 3.0) / 0.05)
    for k in range(n):                                   # r4's bridge: zero, every 50 ms
        clock[0] = t0 + k * 50_000_000
        guard.on_command(WheelCommand(stamp=clock[0], robot="r4", v=0.0, omega=0.0, left=0.0, right=0.0,
                                      reason="collision_guard", seq=k + 1))
    now = clock[0] + 10_000_000
    for stamp in (now - 800_000_000, now - 500_000_000):  # r4 at rest, its newest pose 0.5 s old
        guard.on_pose(RobotPose(stamp=stamp, seq=1, robot="r4", x=0.3, y=0.0, theta=0.0, uncertainty=0.032,
                                marker=4))
    full = 0.032 + neighbour_travel(0.5, 0.0, V_MAX, POSE_TIMEOUT, DECEL, omega=0.0, omega_max=OMEGA_MAX,
                                    reach=AMIGO.reach, rot_decel=ROT_DECEL)
    (nb,) = guard.neighbours(now)
    # r1 itself not in a jam: the records' bound (commanded_reach), 20 ms of anything since the
    # newest record (its floor and age) after 9 s of zero commands
    travel, ahead, turn = known_travel(0.5, 0.0, V_MAX, POSE_TIMEOUT, DECEL, omega=0.0, steady=None, jammed=False,
                                       reach=AMIGO.reach, omega_max=OMEGA_MAX, rot_decel=ROT_DECEL,
                                       floor=RECORD_FLOOR, trail=guard.holds.trail("r4"), now=now / 1e9)
    assert nb.inflation == pytest.approx(0.032 + travel)
    assert nb.pose == pytest.approx((0.3 + ahead, 0.0, turn), abs=1e-12)
    assert 0.032 < nb.inflation < 0.032 + 0.003 < full, (nb.inflation, full)
    guard.own_still_since = now / 1e9 - STILL_FOR - 0.1   # r1 has stood that long
    (nb,) = guard.neighbours(now)
    assert 0.032 < nb.inflation < 0.032 + 0.03 < full, (nb.inflation, full)
    clock[0] = now + 20_000_000
    guard.on_command(WheelCommand(stamp=clock[0], robot="r4", v=0.0, omega=0.0, left=0.0, right=0.0,
                                  reason="collision_guard", seq=n + 2))   # seq n + 1 was lost
    (nb,) = guard.neighbours(clock[0] + 10_000_000)
    assert nb.inflation > 0.15, nb.inflation
    (nb,) = guard.neighbours(clock[0] + int((HELD_RECORD_GAP + 0.05) * 1e9))   # and nothing came since
    assert nb.inflation > 0.15, nb.inflation


def test_a_neighbour_turning_in_place_swings_its_corners_inside_the_new_bound_and_outside_the_old():
    """BridgeGuard.neighbours: r2 turning in place at omega_max (its poses at 30 Hz say so), its
    newest pose 0.1 s old. By then its front corner has swung 10° (3.8 cm of chord, at the
    AmigoBot's 0.22 m reach), farther outside its body at that pose than the translation-only
    bound (the bound before, with reach 0) and GUARD_MARGIN together allow; the new bound, with
    the turn, covers every corner (no uncertainty in either: the poses are exact here)."""
    import time

    from shapely.geometry import Point, Polygon

    from common.files.lab import parse_lab
    from common.guard import GUARD_MARGIN
    from common.wire.messages import RobotPose
    from services.robot_bridge.guard import BridgeGuard

    lab = parse_lab({"region": {"vertices": EXPERIMENT_REGION_VERTICES},
                     "robots": [{"id": "r1", "marker": 1}, {"id": "r2", "marker": 2}]})
    guard = BridgeGuard(lab, "r1")
    w = lab.bridge.omega_max
    assert w == pytest.approx(OMEGA_MAX)
    t0, dt = time.time_ns(), 1 / 30
    theta = lambda k: 3.0 + w * k * dt   # noqa: E731 -- through ±π: the headings must be unwrapped
    for k in range(10):          # received as captured: each ages from its stamp
        stamp = t0 + round(k * dt * 1e9)
        guard.on_pose(RobotPose(stamp=stamp, seq=k, robot="r2", x=0.3, y=0.2,
                                theta=math.remainder(theta(k), math.tau), uncertainty=0.0, marker=2), receive_ns=stamp)
    assert guard.newest["r2"][6] == pytest.approx(w, rel=1e-6)
    age = 0.1
    newest = t0 + round(9 * dt * 1e9)
    (nb,) = guard.neighbours(newest + round(age * 1e9))
    unc = nb.inflation - neighbour_travel(age, nb.speed, guard.neighbour_v_max, POSE_TIMEOUT, DECEL, omega=w,
                                          omega_max=w, reach=AMIGO.reach, rot_decel=ROT_DECEL)
    assert unc == pytest.approx(lab.robot("r2").uncertainty)        # the lab's r, the rest is the bound
    old = neighbour_travel(age, nb.speed, guard.neighbour_v_max, POSE_TIMEOUT, DECEL, omega=w, omega_max=w,
                           reach=0.0, rot_decel=ROT_DECEL)          # the translation alone, as before
    new = nb.inflation - unc
    at_pose = Polygon(AMIGO.corners(nb.pose))
    now_corners = AMIGO.corners((0.3, 0.2, theta(9) + w * age))    # it kept turning at omega_max
    outside = max(at_pose.exterior.distance(Point(c)) for c in now_corners if not at_pose.contains(Point(c)))
    print(f"\nturning at omega_max, pose {age} s old: a corner {outside * 100:.1f} cm outside, "
          f"old bound {old * 100:.1f} cm, new {new * 100:.1f} cm")
    assert outside > old + GUARD_MARGIN, (outside, old)
    assert outside <= new, (outside, new)
    # and every corner is within the new bound of where the pose put it (the chord, plus nothing moved)
    assert max(math.dist(a, b) for a, b in zip(AMIGO.corners(nb.pose), now_corners)) <= new + 1e-9


def test_a_neighbour_whose_records_say_it_turns_is_placed_round_that_turn_and_its_corners_covered(monkeypatch):
    """BridgeGuard.neighbours: r2 turning in place at omega_max as above, and now its bridge's
    records (robot/r2/cmd, every 1/30 s for 4 s, gapless) say so, the newest made 10 ms before now; its
    newest pose 0.3 s old. The full bound (its measured rate up to omega_max) swings its
    corners by the chord of 30°; its records place it halfway round the turn they allow and
    bound it by the chord of half of it, so its true corners (it kept turning) are within the
    smaller inflation of where the guard places it."""
    import time

    from common.files.lab import parse_lab
    from common.wire.messages import RobotPose, WheelCommand
    from services.robot_bridge import guard as bridge_guard
    from services.robot_bridge.guard import BridgeGuard

    lab = parse_lab({"region": {"vertices": EXPERIMENT_REGION_VERTICES},
                     "robots": [{"id": "r1", "marker": 1}, {"id": "r2", "marker": 2}]})
    guard = BridgeGuard(lab, "r1")
    w, dt = lab.bridge.omega_max, 1 / 30
    t0 = time.time_ns()
    clock = [t0]
    monkeypatch.setattr(bridge_guard, "wall_clock_ns", lambda: clock[0])
    theta = lambda t: 3.0 + w * t   # noqa: E731 -- s since t0 -> heading (through ±π)
    for k in range(120):        # 4 s of records and poses (its speed bound falls from v_max at 0.5 m/s² in 2 s)
        clock[0] = t0 + round(k * dt * 1e9)
        guard.on_command(WheelCommand(stamp=clock[0], robot="r2", v=0.0, omega=w, left=0.0, right=0.0,
                                      reason="turn", seq=k + 1))
        guard.on_pose(RobotPose(stamp=clock[0], seq=k, robot="r2", x=0.3, y=0.2,
                                theta=math.remainder(theta(k * dt), math.tau), uncertainty=0.0, marker=2))
    newest_record = clock[0]
    now = newest_record + 10_000_000
    age = 0.3
    capture = now - round(age * 1e9)
    for h in guard.history["r2"]:                         # the poses after the capture never came
        assert h.stamp <= newest_record
    guard.history["r2"].clear(), guard.stamps["r2"].clear()
    del guard.newest["r2"]    # (else the later poses, made after these, stand as its newest)
    for k in (-6, 0):                                      # its newest pose 0.3 s old, 0.2 s of them
        stamp = capture + round(k * dt * 1e9)
        guard.on_pose(RobotPose(stamp=stamp, seq=100 + k, robot="r2", x=0.3, y=0.2,
                                theta=math.remainder(theta((stamp - t0) / 1e9), math.tau), uncertainty=0.0,
                                marker=2))
    (nb,) = guard.neighbours(now)
    full = neighbour_travel(age, nb.speed, guard.neighbour_v_max, POSE_TIMEOUT, DECEL, omega=w, omega_max=w,
                            reach=AMIGO.reach, rot_decel=ROT_DECEL)
    unc = lab.robot("r2").uncertainty
    at_capture = theta((capture - t0) / 1e9)
    assert nb.pose[2] == pytest.approx(math.remainder(at_capture, math.tau) + 0.5 * w * age, abs=0.01)
    print(f"\nturning at omega_max with its records, pose {age} s old: bound {(nb.inflation - unc) * 100:.1f} cm "
          f"placed {math.degrees(nb.pose[2] - math.remainder(at_capture, math.tau)):.0f}° round, full {full * 100:.1f} cm")
    assert nb.inflation - unc < 0.6 * full, (nb.inflation - unc, full)
    true_corners = AMIGO.corners((0.3, 0.2, at_capture + w * age))   # it kept turning
    assert max(math.dist(a, b) for a, b in zip(AMIGO.corners(nb.pose), true_corners)) <= nb.inflation - unc
    # for a command of r1 it can change (r1 0.5 m from it) the same; for one 1.9 m away, beyond
    # every range of r1's rules at the fleet's cap (CollisionGuard.ignores: 0.93 m beyond r2's
    # body grown by twice its full bound, 16 cm), the full bound at its pose, the records' bound
    # not worked out
    from dataclasses import replace
    guard.core.limits = replace(guard.core.limits, v_max=CAP)
    (near,) = guard.neighbours(now, 0, ((-0.2, 0.2, 0.0), unc, (-0.2, 0.5)))
    assert near == nb
    (far,) = guard.neighbours(now, 0, ((-1.2, -1.0, 0.0), unc, (-1.1, -1.0)))
    assert far.pose == (0.3, 0.2, pytest.approx(math.remainder(at_capture, math.tau), abs=1e-6))
    assert far.inflation == pytest.approx(unc + full)


def test_the_full_bound_covers_every_corner_of_a_neighbour_that_drives_and_turns_within_its_limits():
    """neighbour_travel's derivation checked by integration: a neighbour whose speed and turn rate
    start at the measured ones and change at most at NEIGHBOUR_ACCEL / NEIGHBOUR_ROT_ACCEL (at
    most v_max, omega_max) until pose_timeout, then brake at decel / rot_decel (the stale-pose
    rule), never has a corner farther from where its pose put it than the bound; one that turns
    all out from its measured rate turns by neighbour_turn's angle (that term is exact)."""
    import random

    from services.robot_bridge.guard import NEIGHBOUR_ACCEL, NEIGHBOUR_ROT_ACCEL, neighbour_turn

    rnd = random.Random(11)
    checked = 0
    for n in range(200):
        age, speed, omega = rnd.uniform(0.0, 1.2), rnd.uniform(0.0, CAP), rnd.uniform(0.0, OMEGA_MAX)
        all_out = n % 4 == 0
        bound = neighbour_travel(age, speed, CAP, POSE_TIMEOUT, DECEL, omega=omega, omega_max=OMEGA_MAX,
                                 reach=AMIGO.reach, rot_decel=ROT_DECEL)
        pose = [0.0, 0.0, rnd.uniform(-math.pi, math.pi)]
        theta0, start = pose[2], AMIGO.corners(pose)
        v, w, sw, t, dt = speed, omega * rnd.choice((-1, 1)), rnd.choice((-1, 1)), 0.0, 1e-3
        while t < age - 1e-12:
            h = min(dt, age - t)
            if t < POSE_TIMEOUT:
                a = NEIGHBOUR_ACCEL if all_out else rnd.uniform(-1, 1) * NEIGHBOUR_ACCEL
                b = (math.copysign(NEIGHBOUR_ROT_ACCEL, w) if all_out and w else
                     sw * NEIGHBOUR_ROT_ACCEL if all_out else rnd.uniform(-1, 1) * NEIGHBOUR_ROT_ACCEL)
                v2 = max(-CAP, min(CAP, v + a * h))
                w2 = max(-OMEGA_MAX, min(OMEGA_MAX, w + b * h))
            else:
                v2 = math.copysign(max(0.0, abs(v) - DECEL * h), v)
                w2 = math.copysign(max(0.0, abs(w) - ROT_DECEL * h), w)
            vm, wm = 0.5 * (v + v2), 0.5 * (w + w2)
            pose[0] += vm * math.cos(pose[2]) * h
            pose[1] += vm * math.sin(pose[2]) * h
            pose[2] += wm * h
            v, w, t = v2, w2, t + h
        moved = max(math.dist(a, b) for a, b in zip(start, AMIGO.corners(pose)))
        assert moved <= bound + 1e-5, (moved, bound, age, speed, omega)   # 10 µm: the integration's error
        if all_out:   # the turn's bound is the angle this profile turns (the exact bound, not a loose one)
            turned = abs(pose[2] - theta0)
            assert turned == pytest.approx(neighbour_turn(age, omega, OMEGA_MAX, POSE_TIMEOUT, ROT_DECEL), abs=1e-3)
            checked += 1
    assert checked == 50


def _toward(x: float, c: float, up: float, down: float, h: float) -> float:
    """A robot's speed or turn rate `x` one step of `h` s toward its command `c`: away from zero
    at rate `up`, toward zero at rate `down` (through zero it stops there for the step)."""
    if x * c < 0.0:                                   # the other way: first down to zero
        return math.copysign(max(0.0, abs(x) - down * h), x)
    if abs(c) > abs(x):
        return math.copysign(min(abs(c), abs(x) + up * h), c)
    return math.copysign(max(abs(c), abs(x) - down * h), x) if x else 0.0


def test_the_records_bound_covers_every_corner_of_a_neighbour_driven_by_random_commands():
    """commanded_reach and known_travel's placements checked by integration: a neighbour's bridge
    sends random commands (every 20-100 ms, |v| ≤ CAP, |ω| ≤ omega_max; some runs all one way,
    some holding a command for long), each reaching the robot 0-0.1 s after it was made (in
    order, the serial link's), the robot speeding up toward each at a random rate up to the
    AmigoBot's limits (NEIGHBOUR_ACCEL, NEIGHBOUR_ROT_ACCEL) and slowing at DECEL / ROT_DECEL
    or faster; its records known to the guard from a random one on (a gap before it), made
    0-RECORD_FLOOR s before their origin, up to the newest delivered by `now`; the commands
    after that stop once the pose is stale (the stale-pose rule). The robot point drives at
    most `distance`, its heading turns within [−cw, ccw], and every corner is within
    known_travel's bound of where it places the body. And the bound is a gain: on average
    under half the full bound's where the commands are held a while, and exact for a robot
    long turning at a steady command."""
    import random

    from common.guard import commanded_reach
    from services.robot_bridge.guard import NEIGHBOUR_ACCEL, NEIGHBOUR_ROT_ACCEL

    rnd = random.Random(5)
    latency, dt = 0.1, 1e-3
    ratios = []
    for n in range(150):
        style = n % 3          # 0: anything, 1: turning one way, 2: commands held 0.5-1 s
        made, arrive, cmds, t = [], [], [], 0.0
        while t < 2.5:
            t += rnd.uniform(0.02, 0.1)
            if style == 2 and cmds and rnd.random() < 0.9:
                c = cmds[-1]
            else:
                w = rnd.uniform(0.0 if style == 1 else -OMEGA_MAX, OMEGA_MAX)
                c = (rnd.uniform(-CAP, CAP), w)
            made.append(t)
            arrive.append(max(arrive[-1] if arrive else 0.0, t + rnd.uniform(0.0, latency)))
            cmds.append(c)
        capture = rnd.uniform(1.0, 1.6)
        age = rnd.uniform(0.0, 0.9)
        now = capture + age
        known = max(i for i in range(len(made)) if made[i] + rnd.uniform(0.0, 0.02) <= now or made[i] < 0.5)
        first = rnd.randrange(0, known + 1)
        cmds = [(0.0, 0.0) if i > known and made[i] >= capture + POSE_TIMEOUT else c for i, c in enumerate(cmds)]
        trail, last = [], -math.inf
        for i in range(first, known + 1):
            last = max(last, made[i] + rnd.uniform(0.0, RECORD_FLOOR))   # its origin, monotone as HeldClocks keeps it
            trail.append((last, *cmds[i]))
        up_v, up_w = rnd.uniform(0.2, 1.0) * NEIGHBOUR_ACCEL, rnd.uniform(0.2, 1.0) * NEIGHBOUR_ROT_ACCEL
        down_v, down_w = rnd.uniform(1.0, 2.0) * DECEL, rnd.uniform(1.0, 2.0) * ROT_DECEL
        # before the first command arrives it acts on one unknown (and its state is any)
        pose, v, w = [0.0, 0.0, rnd.uniform(-math.pi, math.pi)], rnd.uniform(-CAP, CAP), rnd.uniform(-OMEGA_MAX, OMEGA_MAX)
        before = (rnd.uniform(-CAP, CAP), rnd.uniform(-OMEGA_MAX, OMEGA_MAX))
        k, t, at_capture, path = -1, 0.0, None, 0.0
        while t < now - 1e-12:
            if at_capture is None and t >= capture - 1e-12:
                at_capture = (tuple(pose), path)
            h = min(dt, now - t, capture - t) if t < capture - 1e-12 else min(dt, now - t)
            while k + 1 < len(arrive) and arrive[k + 1] <= t:
                k += 1
            cv, cw_ = cmds[k] if k >= 0 else before
            v2, w2 = _toward(v, cv, up_v, down_v, h), _toward(w, cw_, up_w, down_w, h)
            vm, wm = 0.5 * (v + v2), 0.5 * (w + w2)
            pose[0] += vm * math.cos(pose[2] + 0.5 * wm * h) * h
            pose[1] += vm * math.sin(pose[2] + 0.5 * wm * h) * h
            pose[2] += wm * h
            path += abs(vm) * h
            v, w, t = v2, w2, t + h
        if at_capture is None:
            at_capture = (tuple(pose), path)
        p0, path0 = at_capture
        r = commanded_reach(now, capture, trail, v_max=CAP, omega_max=OMEGA_MAX, accel=NEIGHBOUR_ACCEL,
                            rot_accel=NEIGHBOUR_ROT_ACCEL, decel=DECEL, rot_decel=ROT_DECEL,
                            pose_timeout=POSE_TIMEOUT, floor=RECORD_FLOOR, latency=latency)
        eps = 1e-6   # the integration's error
        turned = pose[2] - p0[2]
        assert path - path0 <= r.distance + eps, (n, path - path0, r)
        assert -r.cw - eps <= turned <= r.ccw + eps, (n, turned, r)
        travel, ahead, turn = known_travel(age, CAP, CAP, POSE_TIMEOUT, DECEL, omega=OMEGA_MAX, steady=None,
                                           jammed=False, reach=AMIGO.reach, omega_max=OMEGA_MAX,
                                           rot_decel=ROT_DECEL, floor=RECORD_FLOOR, latency=latency,
                                           trail=trail, now=now)
        placed = AMIGO.corners(place_neighbour(p0, ahead, turn))
        moved = max(math.dist(a, b) for a, b in zip(placed, AMIGO.corners(pose)))
        assert moved <= travel + eps, (n, moved, travel, ahead, turn)
        full = neighbour_travel(age, CAP, CAP, POSE_TIMEOUT, DECEL, omega=OMEGA_MAX, omega_max=OMEGA_MAX,
                                reach=AMIGO.reach, rot_decel=ROT_DECEL)
        assert travel <= full + 1e-12
        if age > 0.1 and style == 2 and first <= known - 10:   # held commands, records well before the pose
            ratios.append(travel / full)
    print(f"\nheld commands, the records' bound over the full one: mean {sum(ratios) / len(ratios):.2f} "
          f"over {len(ratios)}, max {max(ratios):.2f}")
    assert len(ratios) > 20 and sum(ratios) / len(ratios) < 0.5, ratios
    # long turning at a steady 60 °/s, records at 30 Hz up to now: ccw is that turn but for the
    # newest record's floor (10 ms in which a newer command may have started: a ramp either way);
    # a robot may lag its command (nothing bounds how slowly it speeds up), so the body is
    # placed halfway round that turn, bounded by the chord of half of it
    w = math.radians(60)
    trail = [(k / 30, 0.0, w) for k in range(60)]
    now = 59 / 30
    r = commanded_reach(now, now - 0.3, trail, v_max=CAP, omega_max=OMEGA_MAX, accel=NEIGHBOUR_ACCEL,
                        rot_accel=NEIGHBOUR_ROT_ACCEL, decel=DECEL, rot_decel=ROT_DECEL, pose_timeout=POSE_TIMEOUT,
                        floor=RECORD_FLOOR, latency=latency)
    ramp = 0.5 * NEIGHBOUR_ROT_ACCEL * RECORD_FLOOR ** 2
    assert r.ccw == pytest.approx(w * 0.3 + ramp, abs=1e-9), r
    assert r.cw == pytest.approx(ramp, abs=1e-9), r
    travel, ahead, turn = known_travel(0.3, 0.0, CAP, POSE_TIMEOUT, DECEL, omega=w, steady=None, jammed=False,
                                       reach=AMIGO.reach, omega_max=OMEGA_MAX, rot_decel=ROT_DECEL,
                                       floor=RECORD_FLOOR, latency=latency, trail=trail, now=now)
    assert turn == pytest.approx(0.5 * w * 0.3) and travel < 0.3 * neighbour_travel(
        0.3, 0.0, CAP, POSE_TIMEOUT, DECEL, omega=w, omega_max=OMEGA_MAX, reach=AMIGO.reach, rot_decel=ROT_DECEL)


def test_the_records_bound_is_exactly_the_reference_piece_by_piece_integration():
    """common.guard.commanded_reach, inlined for speed (it runs per neighbour and command), gives
    bit for bit the bound of the piece-by-piece integration it replaced (tests/reach_reference.py):
    random trails of 0-128 records (30 Hz, 15 Hz, bursts, gaps; still, capped and v_max drives,
    turns either way), poses from now to 3 s old, neighbours up to the cap and up to v_max."""
    import random

    from common.guard import commanded_reach
    from services.robot_bridge.guard import NEIGHBOUR_ACCEL, NEIGHBOUR_ROT_ACCEL
    from tests.reach_reference import commanded_reach_reference

    rnd = random.Random(11)
    for _ in range(1500):
        now = 1000.0 + rnd.random()
        t = now - 0.05 * rnd.random()
        trail = []
        for _k in range(rnd.randint(0, 128)):
            trail.append((t, rnd.uniform(-1.0, 1.0) * rnd.choice((0.0, CAP, V_MAX)),
                          rnd.uniform(-OMEGA_MAX, OMEGA_MAX) * rnd.choice((0.0, 1.0))))
            t -= rnd.choice((1 / 30, 1 / 15, 0.1, 0.0, 0.2))
        trail.reverse()
        capture = now - rnd.choice((0.0, 0.01, 0.05, 0.3, 0.6, 1.0, 3.0, rnd.random()))
        kw = dict(v_max=rnd.choice((CAP, V_MAX)), omega_max=OMEGA_MAX, accel=NEIGHBOUR_ACCEL,
                  rot_accel=NEIGHBOUR_ROT_ACCEL, decel=DECEL, rot_decel=ROT_DECEL, pose_timeout=POSE_TIMEOUT,
                  floor=RECORD_FLOOR, latency=0.1)
        assert commanded_reach(now, capture, trail, **kw) == commanded_reach_reference(now, capture, trail, **kw)


# four robots from the corners to the opposite ones: 1.7 m apart at first, beyond the guard's
# ranges, then through the centre
CORNERS = {"r1": (-0.6, -0.6, math.pi / 4), "r2": (0.6, 0.6, -3 * math.pi / 4), "r3": (0.6, -0.6, 3 * math.pi / 4),
           "r4": (-0.6, 0.6, -math.pi / 4)}
CORNER_TARGETS = {"r1": (0.6, 0.6), "r2": (-0.6, -0.6), "r3": (-0.6, 0.6), "r4": (0.6, -0.6)}


@pytest.mark.parametrize("neighbour_v_max", [V_MAX, CAP], ids=["v_max", "cap"])
def test_a_neighbour_the_rules_cannot_see_keeps_its_full_bound_and_every_command_is_the_same(neighbour_v_max):
    """CollisionGuard.ignores (known_travel's `needed`, as the bridge asks it): a neighbour whose
    full bound, doubled, keeps it beyond every range of the deciding robot's rules is left at
    that bound and its records' bound is not worked out (tens to hundreds of µs per neighbour and
    command). Every command of every robot over 30 s is exactly the one it gets with the records'
    bound for every neighbour, and the gate did leave some neighbours at the full bound."""
    gated, plain = [], []
    cross(0.0, 30.0, neighbour_v_max=neighbour_v_max, starts=CORNERS, targets=CORNER_TARGETS, log=gated)
    cross(0.0, 30.0, neighbour_v_max=neighbour_v_max, starts=CORNERS, targets=CORNER_TARGETS, gate=False, log=plain)
    left = sum(1 for e in gated if e[3] == "full")
    print(f"\nneighbours left at the full bound: {left} of {3 * len(plain)}")
    assert left > 50, left
    assert [e for e in gated if e[3] != "full"] == plain
