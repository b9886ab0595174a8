"""Where a bridge's CPU and wake-ups go in the loopback lab, thread by thread: one lab run as in
bench/latency.py (3 robots, continuous targets), each bridge process's threads read from
/proc/<pid>/task before and after, per camera frame the tracker processed. Prints a table.

    .venv/bin/python bench/bridge_threads.py [--seconds 20]

Threads by their kernel name (comm): Zenoh's runtime threads (rx-0, rx-1: the receiving tasks,
which also run the direct callbacks' Python, the own pose, target and neighbours' cmd records;
tx-0, app-0, net-0), and `python` for the interpreter's own (the main thread's 10 Hz tick, the
serial link's reader, zenoh-python's callback threads for the indirect subscribers). CPU is
user + system time in clock ticks (10 ms each: read it over a long run, not per frame alone);
wake-ups are voluntary context switches. Under load the tracker processes fewer frames, and the
bridge's fixed-rate work (tick, SIPs, targets at 10 Hz) then counts for more per frame: compare
runs of about the same frame count.
"""
from __future__ import annotations

import argparse
import collections
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def threads(pid: int) -> dict[str, tuple[str, float, int]]:
    """tid -> (comm, CPU s, voluntary context switches) of every thread of a process."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            stat = (task / "stat").read_text()
            comm = stat[stat.index("(") + 1:stat.rindex(")")]
            fields = stat.rsplit(")", 1)[1].split()
            cpu = (int(fields[11]) + int(fields[12])) / tick
            vol = next(int(line.split()[1]) for line in (task / "status").read_text().splitlines()
                       if line.startswith("voluntary_ctxt_switches:"))
            out[task.name] = (comm, cpu, vol)
        except (OSError, ValueError, IndexError, StopIteration):
            continue   # a thread that ended meanwhile
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    from common.wire.keys import status_key
    from services.lab.up import LoopbackLab

    def frames(lab) -> int:
        st = lab.monitor.bus.query_status(status_key("latency", "tracker", "main"))
        return st[0].counters.get("frames", 0) if st else 0

    load = os.getloadavg()
    out = Path(tempfile.mkdtemp(prefix="covfleet-threads-"))
    with LoopbackLab(out, robots=3, lab_name="latency", mode="continuous") as lab:
        procs = {p.name: p.popen.pid for p in lab.fleet.procs if p.name.startswith("bridge-")}
        f0 = frames(lab)
        before = {name: threads(pid) for name, pid in procs.items()}
        lab.run(args.seconds, settle=1e9)
        after = {name: threads(pid) for name, pid in procs.items()}
        n = max(1, frames(lab) - f0)
    print(f"loopback lab, 3 robots, {args.seconds:g} s, {n} frames; {time.strftime('%H:%M', time.gmtime())} UTC, "
          f"load average {load[0]:.2f} at the start, {os.getloadavg()[0]:.2f} at the end")
    print()
    print("| bridge | thread (threads) | CPU ms per frame | wake-ups per frame |")
    print("|---|---|---|---|")
    for name in procs:
        by = collections.defaultdict(lambda: [0.0, 0, 0])
        for tid, (comm, cpu, vol) in after[name].items():
            _, cpu0, vol0 = before[name].get(tid, (comm, 0.0, 0))
            row = by[comm]
            row[0] += cpu - cpu0
            row[1] += vol - vol0
            row[2] += 1
        total = [sum(r[0] for r in by.values()), sum(r[1] for r in by.values())]
        print(f"| {name} | all | {total[0] * 1e3 / n:.2f} | {total[1] / n:.1f} |")
        for comm, (cpu, vol, k) in sorted(by.items(), key=lambda kv: (-kv[1][0], -kv[1][1])):
            if cpu or vol:
                print(f"| | {comm} ({k}) | {cpu * 1e3 / n:.2f} | {vol / n:.2f} |")


if __name__ == "__main__":
    main()
