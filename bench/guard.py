#!/usr/bin/env python3
"""Benchmark the collision guard: its time per command with 2, 8 and 32 nearby robots, beside the
bridge's whole decision without it.

    .venv/bin/python bench/guard.py            # the table (about a minute)
    .venv/bin/python bench/guard.py --quick    # smoke run

For each count n of neighbours it builds a lab (a 6 m square floor, AmigoBot bodies), places n
robots on rings 0.45-1.5 m around the guarded robot (every one within the guard's reach, so none
is pruned: the worst case), feeds their poses to services.robot_bridge.guard.BridgeGuard, and
times, per command, with time.perf_counter_ns:
  decide       BridgeController.decide: the safety rules and the feedback law (no guard)
  guard        BridgeGuard.apply on that decision: neighbours, detour, constraints, DAQP
  decide+guard both, i.e. the bridge's whole decision with the guard
over a sweep of robot poses and targets (fixed seed), and prints median and p99 (µs). This is a
script that prints a table, not a test: timings depend on the machine and its load. On a shared
machine use --repeat R: the whole sweep runs R times (the counts interleaved) and each cell is
the median over the R runs of that run's median (p99); the header gives the load average before
and after (os.getloadavg, what `uptime` prints).
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import random
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.files.lab import parse_lab  # noqa: E402
from common.wire.messages import RobotPose, Target, now_ns  # noqa: E402
from services.robot_bridge.guard import BridgeGuard  # noqa: E402
from services.robot_bridge.safety import BridgeController  # noqa: E402


def lab_with(n: int):
    doc = {"region": {"vertices": [[-3, -3], [3, -3], [3, 3], [-3, 3]]},
           "robots": [{"id": f"r{k:02d}", "marker": k} for k in range(n + 1)]}
    return parse_lab(doc)


def ring_poses(n: int, rng: random.Random) -> list[tuple[float, float, float]]:
    out = []
    per_ring = [6, 12, 18, 24]
    radii = [0.45, 0.8, 1.15, 1.5]
    k = 0
    for count, radius in zip(per_ring, radii):
        for j in range(count):
            if k == n:
                return out
            a = 2 * math.pi * j / count + rng.uniform(-0.05, 0.05)
            out.append((radius * math.cos(a), radius * math.sin(a), rng.uniform(-math.pi, math.pi)))
            k += 1
    return out


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))]


def bench(n: int, commands: int, seed: int = 1) -> dict[str, list[float]]:
    rng = random.Random(seed)
    lab = lab_with(n)
    me = lab.robots[0].id
    ctl = BridgeController(me, lab.region_polygon(), lab.robots[0].uncertainty, lab.bridge)
    ctl.decel, ctl.rot_decel = 0.5, math.radians(300)
    guard = BridgeGuard(lab, me)
    times = {"decide": [], "guard": [], "decide+guard": []}
    for k in range(commands):
        now = now_ns()
        for j, (x, y, th) in enumerate(ring_poses(n, rng)):
            guard.on_pose(RobotPose(stamp=now - 60_000_000 - j, seq=k, robot=lab.robots[j + 1].id, x=x, y=y,
                                    theta=th, uncertainty=0.032, marker=j + 1))
        ctl.on_pose(RobotPose(stamp=now - 50_000_000, seq=k, robot=me, x=rng.uniform(-0.05, 0.05),
                              y=rng.uniform(-0.05, 0.05), theta=rng.uniform(-math.pi, math.pi), uncertainty=0.032,
                              marker=0))
        a = rng.uniform(-math.pi, math.pi)
        ctl.on_target(Target(stamp=now, seq=k, robot=me, x=2.0 * math.cos(a), y=2.0 * math.sin(a),
                             valid_until=now + 900_000_000))
        t0 = time.perf_counter_ns()
        decision = ctl.decide(now, (0.2, 0.0))
        t1 = time.perf_counter_ns()
        guard.apply(decision, ctl, now, (0.2, 0.0))
        t2 = time.perf_counter_ns()
        times["decide"].append((t1 - t0) / 1e3)
        times["guard"].append((t2 - t1) / 1e3)
        times["decide+guard"].append((t2 - t0) / 1e3)
    return times


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few commands (smoke run)")
    ap.add_argument("--commands", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=1, help="runs of the whole sweep; medians over them")
    args = ap.parse_args()
    commands = 100 if args.quick else args.commands
    counts = (2, 8, 32)
    load0 = os.getloadavg()
    cells: dict[int, dict[str, list[float]]] = {n: {} for n in counts}
    for n in counts:
        bench(n, 20)  # warm-up (imports, caches)
    for _ in range(max(1, args.repeat)):
        for n in counts:
            t = bench(n, commands)
            for k, v in t.items():
                cells[n].setdefault(f"{k} med", []).append(statistics.median(v))
                cells[n].setdefault(f"{k} p99", []).append(pct(v, 99))
    load1 = os.getloadavg()
    print(f"# bench/guard.py  {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}  {platform.node()}  "
          f"{platform.processor() or platform.machine()} ({os.cpu_count()} cores)  Python {platform.python_version()}  "
          f"{commands} commands x {max(1, args.repeat)} runs  load average {load0[0]:.1f} {load0[1]:.1f} {load0[2]:.1f} "
          f"-> {load1[0]:.1f} {load1[1]:.1f} {load1[2]:.1f}")
    print(f"{'neighbours':>10}  {'decide med':>10} {'p99':>8}  {'guard med':>10} {'p99':>8}  "
          f"{'decide+guard med':>16} {'p99':>8}   (µs)")
    for n in counts:
        c = {k: statistics.median(v) for k, v in cells[n].items()}
        print(f"{n:>10}  {c['decide med']:10.1f} {c['decide p99']:8.1f}  {c['guard med']:10.1f} {c['guard p99']:8.1f}  "
              f"{c['decide+guard med']:16.1f} {c['decide+guard p99']:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
