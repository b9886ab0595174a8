"""One AmigoBot unicycle driven by the bridge's feedback law through its CollisionGuard past a
PARKED neighbour r1, pure (no processes): the simulation tests/test_bodies.py (a target near a
parked robot) and tests/test_guard_homing.py (`trial home` beside a parked neighbour) share.
10 ms integration steps, one command per 0.1 s period, the neighbour's pose exact and fresh."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from common.bodies import AMIGO_FOOTPRINT, Body, body_gap
from common.guard import CollisionGuard, GuardResult, Neighbour
from services.robot_bridge.feedback import braking_limit, feedback_law, heading_error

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
