#!/usr/bin/env python3
"""Start-up cost of the loopback lab: each service's CPU time until its liveliness token is on
the bus, and the wall time until everything is alive (what every lab test and `covfleet up`
pays before the first planner step).

    nice .venv/bin/python bench/startup.py              # 3 robots, 3 starts, a table of medians
    nice .venv/bin/python bench/startup.py --robots 8 --repeat 5 --json

Starts services.lab.up.LoopbackLab (127.0.0.1 only, scouting off) in a temporary folder and
watches the bus's liveliness tokens from the `up` process; when a service's token appears its
process's CPU (user + system, /proc/<pid>/stat) is read, so `cpu_s` is what the service burnt
to get there (interpreter, imports, lab file, bus open). `alive_s` is wall time from start()
to the token; `lab` is the whole start (up to the planner's token) and the `up` process's own
CPU. The router's token is there before the monitor subscribes: its CPU is read when the
monitor sees it, a little late. Wall time depends on the load (say `uptime` beside it); CPU
time much less. A script that prints numbers, not a test.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.lab import up  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")


def proc_cpu(pid: int) -> float | None:
    """user + system CPU (s) of a live process, from /proc/<pid>/stat."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / TICK


def self_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def process_name(token: str) -> str:
    service, instance = token.split("/", 1)
    return f"bridge-{instance}" if service == "bridge" else service


def one_start(robots: int, view: bool) -> dict[str, dict]:
    seen: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="covfleet-startup-") as tmp:
        cpu0 = self_cpu()
        lab = up.LoopbackLab(tmp, robots=robots, view_port=0 if view else None)
        t0 = time.monotonic()
        original = up.Monitor._on_alive

        def on_alive(monitor, key: str, alive: bool) -> None:
            original(monitor, key, alive)
            if alive:
                parts = key.split("/")
                token = f"{parts[-2]}/{parts[-1]}"
                name = process_name(token)
                if name not in seen:
                    proc = next((p for p in lab.fleet.procs if p.name == name), None)
                    cpu = proc_cpu(proc.popen.pid) if proc is not None else None
                    seen[name] = {"alive_s": time.monotonic() - t0, "cpu_s": cpu}

        up.Monitor._on_alive = on_alive
        try:
            lab.start()
            wall = time.monotonic() - t0
            seen["lab"] = {"alive_s": wall, "cpu_s": self_cpu() - cpu0}
        finally:
            up.Monitor._on_alive = original
            if lab.monitor is not None:
                lab.monitor.close()
                lab.monitor = None
            lab.fleet.stop()
    return seen


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--view", action="store_true", help="also start `covfleet view`")
    ap.add_argument("--json", action="store_true", help="one JSON line of medians instead of the table")
    args = ap.parse_args(argv)
    runs = [one_start(args.robots, args.view) for _ in range(args.repeat)]
    names = [n for n in runs[0] if n != "lab"] + ["lab"]
    med = {}
    for n in names:
        cpus = [r[n]["cpu_s"] for r in runs if n in r and r[n]["cpu_s"] is not None]
        walls = [r[n]["alive_s"] for r in runs if n in r]
        med[n] = {"cpu_s": round(statistics.median(cpus), 3) if cpus else None,
                  "alive_s": round(statistics.median(walls), 3)}
    services = [n for n in names if n != "lab"]
    med["all services"] = {"cpu_s": round(sum(med[n]["cpu_s"] or 0 for n in services), 3), "alive_s": None}
    load = os.getloadavg()
    if args.json:
        print(json.dumps({"robots": args.robots, "repeat": args.repeat, "load": [round(x, 2) for x in load], **med}))
        return 0
    print(f"{args.robots} robots, median of {args.repeat} starts, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"{'service':<14} {'cpu_s':>7} {'alive_s':>8}")
    for n, v in med.items():
        cpu = "-" if v["cpu_s"] is None else f"{v['cpu_s']:.3f}"
        wall = "-" if v["alive_s"] is None else f"{v['alive_s']:.3f}"
        print(f"{n:<14} {cpu:>7} {wall:>8}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
