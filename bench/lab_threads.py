"""Which threads of the loopback lab's processes take the CPU and the wake-ups, per camera
frame: bench/latency.py's per-process table split by thread name (Linux /proc/<pid>/task/*/comm;
threads of one name summed: Zenoh's runtimes name theirs by pool). For the processes off the
control path (recorder, planner, sim, the lab monitor) that compete for the cores while a
frame's poses travel tracker -> router -> bridges.

    .venv/bin/python bench/lab_threads.py [--seconds 10] [--robots 3] [--only recorder,planner]

CPU is user + system time (clock ticks: 10 ms each, so a thread's row is good to about
10 ms over the run), wake-ups are voluntary context switches, both over the run divided by the
tracker's frames. The lab runs as in `covfleet up --sim` (continuous mode, as bench/latency.py).
"""
from __future__ import annotations

import argparse
import collections
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def thread_usage(pid: int) -> dict[int, tuple[str, float, int]]:
    """tid -> (thread name, CPU s, voluntary context switches) of a process so far."""
    out = {}
    tick = os.sysconf("SC_CLK_TCK")
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            cpu = (int(fields[11]) + int(fields[12])) / tick
            wakeups = next(int(line.split()[1]) for line in (task / "status").read_text().splitlines()
                           if line.startswith("voluntary_ctxt_switches:"))
            out[int(task.name)] = (name, cpu, wakeups)
        except (OSError, IndexError, ValueError, StopIteration):
            continue  # a thread that ended meanwhile
    return out


def by_name(before: dict, after: dict) -> dict[str, list[float]]:
    """Thread name -> [threads, CPU s, wake-ups] over the run (a thread started in it counts from 0;
    one that ended in it is missing: the process table of bench/latency.py has its total)."""
    out: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0, 0])
    for tid, (name, cpu, wakeups) in after.items():
        _, cpu0, wakeups0 = before.get(tid, (name, 0.0, 0))
        row = out[name]
        row[0] += 1
        row[1] += cpu - cpu0
        row[2] += wakeups - wakeups0
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--only", default="", help="comma-separated process names (default: all)")
    args = ap.parse_args()
    from common.wire.keys import status_key
    from services.lab.up import LoopbackLab

    def frames(lab) -> int:
        status = lab.monitor.bus.query_status(status_key("threads", "tracker", "main"))
        return status[0].counters.get("frames", 0) if status else 0

    out = Path(tempfile.mkdtemp(prefix="covfleet-threads-"))
    with LoopbackLab(out, robots=args.robots, lab_name="threads", mode="continuous") as lab:
        procs = {p.name: p.popen.pid for p in lab.fleet.procs}
        procs["monitor (this process)"] = os.getpid()
        only = [n for n in args.only.split(",") if n]
        procs = {n: pid for n, pid in procs.items() if not only or any(n.startswith(o) for o in only)}
        f0 = frames(lab)
        before = {n: thread_usage(pid) for n, pid in procs.items()}
        lab.run(args.seconds, settle=1e9)
        after = {n: thread_usage(pid) for n, pid in procs.items()}
        n_frames = frames(lab) - f0
    print(f"{n_frames} frames over {args.seconds:.0f} s, {args.robots} robots; load average "
          f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print("| process | thread | threads | CPU ms per frame | wake-ups per frame |")
    print("|---|---|---|---|---|")
    for name in procs:
        rows = by_name(before[name], after[name])
        total = [sum(r[1] for r in rows.values()), sum(r[2] for r in rows.values())]
        print(f"| **{name}** | all | {sum(r[0] for r in rows.values())} | **{total[0] / n_frames * 1e3:.2f}** | "
              f"**{total[1] / n_frames:.1f}** |")
        for thread, (k, cpu, wakeups) in sorted(rows.items(), key=lambda kv: -kv[1][1]):
            if cpu or wakeups:
                print(f"| | {thread} | {k} | {cpu / n_frames * 1e3:.2f} | {wakeups / n_frames:.1f} |")


if __name__ == "__main__":
    main()
