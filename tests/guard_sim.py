"""One AmigoBot unicycle driven by the bridge's feedback law through its CollisionGuard past a
PARKED neighbour r1, pure (no processes): the simulation tests/test_bodies.py (a target near a
parked robot) and tests/test_guard_homing.py (`trial home` beside a parked neighbour) share.
10 ms integration steps, one command per 0.1 s period, the neighbour's pose exact and fresh."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from collections.abc import Sequence

from common.bodies import AMIGO_FOOTPRINT, Body, body_gap
from common.guard import CollisionGuard, GuardResult, Neighbour
from services.robot_bridge.feedback import braking_limit, feedback_law, heading_error
from services.robot_bridge.guard import SPEED_BASELINE

AMIGO = Body(AMIGO_FOOTPRINT)
PERIOD = 0.1        # s: the bridge period (one command each)
STEP = 0.01         # s: integration step
D_T = 0.02          # m: the lab's target tolerance d_t
UNCERTAINTY = 0.032  # m: the lab's r, the robot's own pose uncertainty


def braked_law(v_max: float):
    """The bridge's feedback law capped at v_max m/s and 100 °/s, braking at 0.5 m/s² and
    300 °/s² (pose, target point -> (v m/s, ω rad/s)), as the guard's detours also use it."""
    def law(q, t):
        v, w = feedback_law(q, t, period=PERIOD, v_max=v_max, omega_max=math.radians(100))
        return braking_limit(v, w, math.dist(q[:2], t), heading_error(q, t), decel=0.5, rot_decel=math.radians(300))
    return law


def seen(history: Sequence[tuple[float, tuple[float, float, float]]], t: float) -> tuple[int, float, tuple]:
    """(index, capture s, pose) of the newest pose of `history` ((capture s, (x, y, θ)), oldest
    first) captured at or before t s, else the oldest."""
    for i in range(len(history) - 1, -1, -1):
        if history[i][0] <= t + 1e-9:
            return i, history[i][0], history[i][1]
    return 0, history[0][0], history[0][1]


def measured_motion(history: Sequence[tuple[float, tuple[float, float, float]]], t: float, v_max: float,
                    omega_max: float) -> tuple[float, tuple[float, float, float], float, float]:
    """A neighbour as its pose history shows it at t s, measured as BridgeGuard._speed does:
    (capture s, pose, speed m/s, |turn rate| rad/s) from the newest pose at least SPEED_BASELINE
    older than the newest one seen (else the oldest) to it, the headings unwrapped pose by pose;
    a single pose says v_max and omega_max."""
    i, stamp, p = seen(history, t)
    k, older, p0 = seen(history, stamp - SPEED_BASELINE)
    if stamp <= older:
        return stamp, p, v_max, omega_max
    turned, before = 0.0, p0[2]
    for _, q in list(history)[k + 1:i + 1]:
        turned += math.remainder(q[2] - before, math.tau)
        before = q[2]
    dt = stamp - older
    return stamp, p, min(v_max, math.dist(p[:2], p0[:2]) / dt), min(omega_max, abs(turned) / dt)


@dataclass
class Approach:
    """How one approach went: arrived (s until within D_T of the target, None: not within the
    steps), path (m driven), result (the last GuardResult), gap (smallest body gap to r1, m, after
    each period), farthest (largest distance from the target after a period, m), pose (the last)."""
    arrived: float | None
    path: float
    result: GuardResult | None
    gap: float
    farthest: float
    pose: list[float] = field(default_factory=list)
    periods: int = 0


def approach(guard: CollisionGuard, start, target, parked, *, v_max: float, inflation: float,
             steps: int) -> Approach:
    """Drive from `start` (x, y, θ) towards `target` (x, y) for up to `steps` periods, r1 parked
    at `parked` (its pose inflated by `inflation` m, speed 0), until within D_T."""
    law = braked_law(v_max)
    p, path, gap, farthest, res = list(start), 0.0, math.inf, 0.0, None
    for k in range(steps):
        if math.dist(p[:2], target) <= D_T:
            return Approach(k * PERIOD, path, res, gap, farthest, p, k)
        res = guard.command(k * PERIOD, p, UNCERTAINTY, law(p, target), [Neighbour("r1", AMIGO, parked, inflation, 0.0)],
                            target, law)
        for _ in range(round(PERIOD / STEP)):
            p[0] += res.v * math.cos(p[2]) * STEP
            p[1] += res.v * math.sin(p[2]) * STEP
            p[2] += res.omega * STEP
            path += abs(res.v) * STEP
        gap = min(gap, body_gap(AMIGO, p, AMIGO, parked))
        farthest = max(farthest, math.dist(p[:2], target))
    return Approach(None, path, res, gap, farthest, p, steps)
