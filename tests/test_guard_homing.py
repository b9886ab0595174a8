"""`trial home` as a pure simulation through CollisionGuard: the poses of test_lab_session's
failed run (recorded in its MCAP when `trial stop` came), each robot driven by the feedback law
to its start point past the other, as tests/test_guard_crossing.py drives its crossing.

There r2 stood 6 cm east of its home facing away from it; r1's home lies 0.43 m from r2's,
inside the 0.44 m clearance disc the detour goes round. Turning to reverse, r2 was pushed 3 cm
further by the barrier; the detour then took it a quarter of the way round r1, 0.65 m off, where the wall
wedged it and it stood, its bridge saying `drive`, until the test timed out. The same happens
here at every pose delay up to 0.3 s without the rule that a robot nearer its target than any
point of the neighbour's body is not detoured round it (CollisionGuard._detour_allowed)."""
from __future__ import annotations

import math

import pytest

from common.guard import CollisionGuard, GuardLimits
from services.lab.labfile import EXPERIMENT_START
from test_guard_crossing import AMIGO, CAP, D_T, DECEL, PERIOD, REGION, cross
from tests.guard_sim import approach

# the failed run's poses at `trial stop` (x m, y m, θ rad) and its homes (the start points)
STOPPED = {"r1": (-0.375, -0.112, -0.37), "r2": (0.212, -0.270, 0.16)}
HOMES = {"r1": (-0.277, -0.151), "r2": (0.151, -0.252)}


@pytest.mark.parametrize("delay", (0.0, 0.1, 0.2))
def test_a_robot_beside_its_home_is_not_led_round_the_neighbour_whose_clearance_holds_it(delay):
    """Both robots drive home from where they stopped, the neighbours' poses `delay` s late (the
    failed run's were fresh: r1's inflation was its 0.032 m uncertainty). Without the rule r2
    never arrives (it stands 0.6 m off by the wall); with it, within 15 s, no body touching."""
    arrived, gap, wall, counters = cross(delay, 40.0, starts=STOPPED, targets=HOMES)
    print(f"\n{delay} s late: arrived after {arrived} s, gap {gap:.3f} m, wall {wall:.3f} m, r2 {counters['r2']}")
    assert arrived["r1"] is not None and arrived["r2"] is not None and arrived["r2"] < 15.0, (arrived, counters)
    assert gap > 0.05 and wall > 0, (gap, wall)
    assert counters["r2"]["guard_detours_given_up"] == 0, counters  # never went a quarter turn round r1


@pytest.mark.parametrize("inflation", (0.032, 0.04, 0.06))
def test_a_robot_beside_its_home_facing_away_and_a_parked_neighbour(inflation):
    """r1 parked at its home (the lab's start pose), r2 where it stopped: it reaches its home, or
    stops near it where the barrier holds it (a larger inflation, as under load), never more
    than 0.2 m off (it went 0.65 m round r1 and never came back)."""
    parked = EXPERIMENT_START[0]
    guard = CollisionGuard("r2", AMIGO, REGION, GuardLimits(v_max=CAP, omega_max=math.radians(100), period=PERIOD,
                                                            decel=DECEL))   # the bridge caps the guard too
    home = HOMES["r2"]
    run = approach(guard, STOPPED["r2"], home, parked, v_max=CAP, inflation=inflation, steps=400)
    res, off = run.result, math.dist(run.pose[:2], home)
    print(f"\ninflation {inflation}: {off:.3f} m off after {run.periods * PERIOD:.1f} s, farthest {run.farthest:.3f} m, "
          f"{guard.counters}")
    assert run.gap > 0.05, run.gap   # no body touching, after any period
    assert run.farthest < 0.2, (run.farthest, guard.counters)
    assert off <= D_T or (off < 0.1 and res.status == "blocked"), (off, res)
