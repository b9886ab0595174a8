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
from common.guard import CollisionGuard, GuardLimits, Neighbour
from services.lab.labfile import EXPERIMENT_REGION_VERTICES
from services.robot_bridge.feedback import braking_limit, feedback_law, heading_error
from services.robot_bridge.guard import SPEED_BASELINE, neighbour_travel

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


def cross(delay: float, seconds: float, neighbour_v_max: float = V_MAX, starts: dict | None = None,
          targets: dict | None = None) -> tuple[dict[str, float | None], float, float, dict[str, dict]]:
    """The crossing (or `starts` -> `targets`) for up to `seconds` s with neighbour poses `delay`
    s old, each neighbour assumed able to reach neighbour_v_max m/s; (robot -> s until within D_T
    of its target or None, smallest body gap m, smallest wall clearance m, counters)."""
    starts, targets = starts or CROSS, targets or CROSS_TARGETS
    ids = sorted(starts)
    limits = GuardLimits(v_max=CAP, omega_max=math.radians(100), period=PERIOD, decel=DECEL)
    guards = {r: CollisionGuard(r, AMIGO, REGION, limits) for r in ids}
    poses = {r: list(starts[r]) for r in ids}
    history = {r: collections.deque([(0.0, tuple(starts[r]))]) for r in ids}   # (capture s, pose)
    arrived: dict[str, float | None] = {r: None for r in ids}
    gap = wall = math.inf
    cmds = {r: (0.0, 0.0) for r in ids}

    def law(p, t):
        v, w = feedback_law(p, t, period=PERIOD, v_max=CAP, omega_max=math.radians(100))
        v, w = braking_limit(v, w, math.dist(p[:2], t), heading_error(p, t), decel=DECEL, rot_decel=math.radians(300))
        return max(-CAP, min(CAP, v)), w

    def seen(r, t):
        """The newest pose of r captured at or before t."""
        for stamp, p in reversed(history[r]):
            if stamp <= t + 1e-9:
                return stamp, p
        return history[r][0]

    k = 0
    while k * PERIOD < seconds and any(a is None for a in arrived.values()):
        now = k * PERIOD
        for r in ids:
            d = math.dist(poses[r][:2], targets[r])
            if d <= D_T and arrived[r] is None:
                arrived[r] = now
            if d <= 0.005:   # the bridge's arrived
                cmds[r] = (0.0, 0.0)
                continue
            neighbours = []
            for j in ids:
                if j != r:
                    stamp, p = seen(j, now - delay)
                    older, p0 = seen(j, stamp - SPEED_BASELINE)
                    speed = min(V_MAX, math.dist(p[:2], p0[:2]) / (stamp - older)) if stamp > older else V_MAX
                    travel = neighbour_travel(now - stamp, speed, neighbour_v_max, POSE_TIMEOUT, DECEL)
                    neighbours.append(Neighbour(j, AMIGO, p, UNCERTAINTY + travel, speed))
            res = guards[r].command(now, poses[r], UNCERTAINTY, law(poses[r], targets[r]), neighbours,
                                    targets[r], law)
            cmds[r] = (0.0, 0.0) if res.status == "infeasible" else (res.v, res.omega)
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
    travel, _ = got[None]
    assert travel == pytest.approx(0.125 + 0.25)       # 1 m/s² for 0.5 s, then braking at 0.5 m/s² from 0.5 m/s
    travel, margin = got[0.5]
    cap = 0.5 * margin                                 # 0.1 m/s
    assert cap == pytest.approx(0.1)
    assert travel == pytest.approx(cap * 0.5 + cap * cap / (2 * 0.5))   # at the cap for 0.5 s, then braking
