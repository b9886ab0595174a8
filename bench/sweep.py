#!/usr/bin/env python3
"""Benchmark `covfleet sweep`: runs per minute for the chapter's study II over many seeds.

    .venv/bin/python bench/sweep.py                  # 100 seeds, --jobs 2 beside --jobs 1
    .venv/bin/python bench/sweep.py --seeds 20 --jobs 1,2,4

Each configuration runs the same sweep (scenarios/study2_awgv.json, AWGV, 8 agents, at most
1000 steps of 0.02 s; start positions from seeds 0..N-1) into a fresh directory with
services.coverage.sweep.run_sweep, and the table gives the wall time, runs per minute and the
speed-up over one process. The final H_a of every run must agree between the configurations
(same runs, same numbers): the script says so. A table-printing script, not a test: the
numbers depend on the machine and on what else runs on it.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from common.files.sweep import load_sweep  # noqa: E402
from services.coverage.sweep import TABLE, read_table, run_sweep  # noqa: E402


def _load() -> str:
    """The time (UTC) and the three load averages, as `uptime` prints them."""
    one, five, fifteen = os.getloadavg()
    return f"{time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}, load average {one:.2f}, {five:.2f}, {fifteen:.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--jobs", default="1,2", help="comma-separated process counts (default 1,2)")
    ap.add_argument("--steps", type=int, default=None, help="cap the steps per run (default: the study's 1000)")
    args = ap.parse_args(argv)
    jobs = [int(j) for j in args.jobs.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        sweep_file = Path(tmp) / "study2_seeds.toml"
        steps = f"steps = {args.steps}\n" if args.steps is not None else ""
        sweep_file.write_text(f'scenario = "{ROOT / "scenarios" / "study2_awgv.json"}"\n{steps}'
                              f"[vary]\nseed = {{start = 0, stop = {args.seeds}}}\n", encoding="utf-8")
        sweep = load_sweep(sweep_file)
        print(f"study II (AWGV, 8 agents, dt {sweep.base.dt} s, at most {sweep.base.steps} steps), "
              f"{len(sweep.runs)} seeds; {os.cpu_count()} cores; {_load()} at the start")
        print("| jobs | wall (s) | runs/min | speed-up | steps per run (median) | s per run (median) | "
              "s per run (mean: wall x jobs / runs) |")
        print("|-----:|---------:|---------:|---------:|-----------------------:|-------------------:|"
              "------------------------------------:|")
        results, first = {}, None
        for j in jobs:
            if j != jobs[0]:
                print(f"  ({_load()})", flush=True)
            out = Path(tmp) / f"jobs{j}"
            counts = run_sweep(sweep, out, jobs=j, progress=False)
            rows = read_table(out / TABLE)
            results[j] = {r["run"]: r["Ha"] for r in rows}
            wall = counts["wall_seconds"]
            first = first or wall
            print(f"| {j:>4} | {wall:8.1f} | {len(rows) / wall * 60:8.1f} | {first / wall:8.2f} | "
                  f"{statistics.median(int(r['steps']) for r in rows):>22} | "
                  f"{statistics.median(float(r['seconds']) for r in rows):18.2f} | "
                  f"{wall * j / len(rows):36.2f} |", flush=True)
        same = all(results[j] == results[jobs[0]] for j in jobs)
        print(f"final H_a of every run identical across the configurations: {'yes' if same else 'NO'}")
        print(f"{_load()} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
