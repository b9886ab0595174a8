"""How long a unicycle takes to reach a pose target (point + heading) under two bridge laws,
in simulated time (not wall time): prints a table.

The robot ramps to its commands at the AmigoBot's FLASH accelerations (0.5 m/s², 300 deg/s²,
as the emulator and the real robot do), is commanded every T_s = 0.1 s from a pose LAG s old
predicted to now at its measured speeds (as the bridge does), and has reached the target
when it is within 5 mm and 0.035 rad of it and at rest. Targets: random, 1-10 cm away (the
size of one planning round's step), at a random bearing and with a random heading.

- chapter law, then turn: the chapter's feedback law (with the point target's braking caps)
  to the point, then a turn in place braked by √(2·α·|e|);
- pose_target_law: services/robot_bridge/feedback.py (align, drive forwards or in reverse,
  turn, with the command period counted in the braking).

    python bench/pose_targets.py [--targets 200] [--lag 0.1] [--seed 1]
"""
from __future__ import annotations

import argparse
import math
import random
import statistics

from services.robot_bridge.feedback import braking_limit, feedback_law, heading_error, pose_target_law, turn_error
from services.robot_bridge.robot import DEFAULT_OMEGA_MAX

ACC, ROT = 0.5, math.radians(300)
POS_TOL, HEAD_TOL = 0.005, 0.035
DT = 0.01          # s of integration
PERIOD = 0.1       # s between commands
LIMIT = 30.0       # s of simulated time before a run counts as not arrived


def chapter_then_turn(pose, target, heading, at_point):
    x, y, th = pose
    d = math.hypot(target[0] - x, target[1] - y)
    if d > POS_TOL * (3 if at_point else 1):
        v, w = feedback_law(pose, target)
        v, w = braking_limit(v, w, d, heading_error(pose, target), decel=ACC, rot_decel=ROT)
        return v, w, "drive"
    e = turn_error(th, heading)
    if abs(e) <= HEAD_TOL:
        return 0.0, 0.0, "arrived"
    w = math.copysign(min(abs(e) / PERIOD, DEFAULT_OMEGA_MAX), e)
    return 0.0, braking_limit(0.0, w, 0.0, e, decel=ACC, rot_decel=ROT)[1], "turn"


def phased(pose, target, heading, at_point):
    return pose_target_law(pose, target, heading, position_tolerance=POS_TOL, heading_tolerance=HEAD_TOL,
                           at_point=at_point, decel=ACC, rot_decel=ROT)


def _ramp(current: float, wanted: float, acc: float) -> float:
    step = acc * DT
    return wanted if abs(wanted - current) <= step else current + math.copysign(step, wanted - current)


def time_to_arrive(law, start, target, heading, lag: float) -> float | None:
    """Simulated seconds until the law says "arrived" with the robot at rest; None past LIMIT."""
    lag_steps = round(lag / DT)
    x, y, th = start
    v = w = 0.0
    seen = [(x, y, th)] * (lag_steps + 1)
    at_point = False
    cv = cw = 0.0
    per_command = round(PERIOD / DT)
    for k in range(int(LIMIT / DT)):
        if k % per_command == 0:
            ox, oy, oth = seen[-1 - lag_steps]
            mid = oth + 0.5 * w * lag
            now = (ox + v * lag * math.cos(mid), oy + v * lag * math.sin(mid), oth + w * lag)
            cv, cw, phase = law(now, target, heading, at_point)
            at_point = phase in ("turn", "arrived")
            if phase == "arrived" and v == 0.0 and w == 0.0:
                return k * DT
        v, w = _ramp(v, cv, ACC), _ramp(w, cw, ROT)
        th += w * DT
        x += v * math.cos(th) * DT
        y += v * math.sin(th) * DT
        seen.append((x, y, th))
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=200)
    ap.add_argument("--lag", type=float, default=0.1, help="pose latency (s)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    cases = []
    for _ in range(args.targets):
        d, b = rng.uniform(0.01, 0.1), rng.uniform(-math.pi, math.pi)
        cases.append(((0.0, 0.0, rng.uniform(-math.pi, math.pi)), (d * math.cos(b), d * math.sin(b)),
                      rng.uniform(-math.pi, math.pi)))
    print(f"{args.targets} pose targets 1-10 cm away, pose latency {args.lag:.2f} s, simulated seconds to arrive")
    print(f"{'law':<26}{'median':>8}{'p90':>8}{'max':>8}{'not arrived':>13}")
    for name, law in (("chapter law, then turn", chapter_then_turn), ("pose_target_law", phased)):
        times = [time_to_arrive(law, *case, lag=args.lag) for case in cases]
        done = sorted(t for t in times if t is not None)
        q = statistics.quantiles(done, n=10) if len(done) >= 2 else [math.nan] * 9
        print(f"{name:<26}{statistics.median(done):>8.2f}{q[8]:>8.2f}{max(done):>8.2f}"
              f"{len(times) - len(done):>13d}")


if __name__ == "__main__":
    main()
