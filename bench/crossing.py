#!/usr/bin/env python3
"""Where the four-way crossing's time goes: tests/test_bodies.py's crossing (CROSS, its targets
published straight to the bridges, no planner) in its loopback lab, logged once a second per
robot: distance to target (m), true pose, last command (v m/s, ω rad/s) and the count of each
command reason since the last line; every 5 s and at the end each bridge's guard counters
(guard_yields, guard_detours, guard_target_blocked, guard_infeasible, ...) and at the end its
pose latency (capture_to_received p50/p99, µs) and the arrival times (s).

    nice .venv/bin/python bench/crossing.py OUT_DIR [TIMEOUT_S]          # the lab as the test has it
    DECEL=0.5 nice .venv/bin/python bench/crossing.py OUT_DIR            # with bridge.decel = 0.5 m/s²

A script that prints a log, not a test: run several copies at once to see it under load, and
say the load average (`uptime`) beside its numbers. Loopback only.
"""
from __future__ import annotations

import collections
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from bodies_lab import BodiesLab  # noqa: E402
from common.wire.keys import all_robots_key  # noqa: E402
from common.wire.messages import RobotPose, now_ns  # noqa: E402
from test_bodies import CROSS, CROSS_TARGETS, D_T  # noqa: E402


def main() -> int:
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    timeout = float(sys.argv[2]) if len(sys.argv) > 2 else 120.0
    bridge = {"decel": float(os.environ["DECEL"])} if os.environ.get("DECEL") else None
    log = open(out / "crossing.log", "w")

    def say(*a) -> None:
        print(*a, file=log, flush=True)
        print(*a, flush=True)

    say(f"load average {os.getloadavg()}")
    with BodiesLab(out / "lab", CROSS, name="cross", bridge=bridge) as lab:
        ages: list[float] = []   # s from capture to this process (its own queue included)
        lab.loop.monitor.bus.subscribe(all_robots_key(lab.lab.name, "pose"), RobotPose,
                                       lambda m, _k: ages.append((now_ns() - m.stamp) / 1e9))
        lab.wait_tracked()
        lab.drive(CROSS_TARGETS)
        t0 = time.monotonic()
        arrived: dict[str, float | None] = {r: None for r in CROSS_TARGETS}
        last_line, seen = -1.0, collections.Counter()
        while time.monotonic() - t0 < timeout and any(v is None for v in arrived.values()):
            lab.check()
            t = time.monotonic() - t0
            for r in arrived:
                if arrived[r] is None and lab.distance_to_target(r) <= D_T:
                    arrived[r] = t
            if t - last_line >= 1.0:
                last_line = t
                with lab.lock:
                    cmds = {r: lab.cmds[r][-1] if lab.cmds[r] else None for r in arrived}
                    reasons = {r: dict(collections.Counter(c.reason for c in lab.cmds[r][seen[r]:])) for r in arrived}
                    for r in arrived:
                        seen[r] = len(lab.cmds[r])
                row = []
                for r in sorted(arrived):
                    c = cmds[r]
                    x, y, th = lab.pose(r)
                    row.append(f"{r} d={lab.distance_to_target(r):.3f} ({x:+.2f},{y:+.2f},{math.degrees(th):+4.0f}) "
                               f"v={c.v if c else 0:+.3f} w={c.omega if c else 0:+.2f} {reasons[r]}")
                say(f"t={t:6.1f} gap={lab.closest:.3f} | " + " | ".join(row))
                if int(t) % 5 == 0:
                    for r in sorted(arrived):
                        try:
                            st = lab.status("bridge", r, attempts=1, timeout=2.0)
                            say(f"   {r} {({k: v for k, v in st.counters.items() if k.startswith('guard')})}")
                        except AssertionError as exc:
                            say(f"   {r} status: {exc}")
            time.sleep(0.05)
        a = sorted(ages)
        if a:
            say(f"pose age at this process: n={len(a)} median {a[len(a) // 2]:.3f} p90 {a[int(len(a) * 0.9)]:.3f} s")
        say(f"arrived {arrived} closest {lab.closest:.3f} contacts {lab.contact_count()}")
        for r in sorted(arrived):
            st = lab.status("bridge", r)
            say(f"final {r} " + json.dumps({k: v for k, v in st.counters.items() if k.startswith("guard")}))
            say(f"times {r} " + json.dumps({k: v for k, v in st.counters.items() if "capture" in k or "written" in k}))
    say(f"load average {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
