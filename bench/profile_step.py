#!/usr/bin/env python3
"""Where one planner step's time goes: wall time, stages, and a cProfile of the step.

    .venv/bin/python bench/profile_step.py awgv 3            # stages + the 25 costliest functions
    .venv/bin/python bench/profile_step.py power 8 --sort cumtime --top 40

The step is bench/planner_step.py's core step (coverage_step + constrain_step + the cells'
geometry the planner publishes) on the same team. Stages (disk schemes, each the fastest of
300 repeats, cumulative): the constraint rows and the polar envelope (cells), + the masses
(closed form for uniform φ), + the laws, + the cells' vertex rings the planner publishes (or,
for comparison, the shapely polygons, which the step no longer builds for star-shaped cells).
Then cProfile over 100 steps, with the number of Python-level calls per step: at small n that
count, not the arithmetic, is the cost.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import planner_step as ps  # noqa: E402


def fastest(fn, repeats: int = 300, clock=time.perf_counter) -> float:
    """Fastest of `repeats` calls (ms) by `clock` (wall by default; time.thread_time for CPU
    time on a loaded machine), after 10 warm-up calls."""
    for _ in range(10):
        fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = clock()
        fn()
        best = min(best, clock() - t0)
    return best * 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scheme", choices=("power", "awgv", "anisotropic"))
    ap.add_argument("n", type=int)
    ap.add_argument("--sort", default="tottime", choices=("tottime", "cumtime", "ncalls"))
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args(argv)
    region, q, h, R, r, e = ps.make_team(args.n, args.scheme)
    agents = ps.core_agents(args.scheme, q, h, R, r, e)
    step = lambda: ps.core_step(args.scheme, region, agents)  # noqa: E731
    print(f"{args.scheme} n = {args.n}: one step {fastest(step):.3f} ms (fastest of 300)")
    if args.scheme != "anisotropic":
        from common.coverage.density import UNIFORM
        from common.coverage.disk.cells import disk_cells

        cells = lambda: disk_cells(args.scheme, region, agents, limited=True, samples=8)  # noqa: E731
        stages = [("cells (rows + envelope)", lambda: cells()),
                  ("+ masses", lambda: cells().masses(UNIFORM)),
                  ("+ laws", lambda: _laws(cells())),
                  ("+ rings (published)", lambda: _laws(cells()).star_rings()),
                  ("(+ shapely polygons instead)", lambda: _laws(cells()).polygons())]
        for name, fn in stages:
            print(f"  {name:<26} {fastest(fn):.3f} ms")
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(100):
        step()
    prof.disable()
    out = io.StringIO()
    stats = pstats.Stats(prof, stream=out)
    print(f"cProfile of 100 steps: {stats.total_calls / 100:.0f} Python-level calls per step")
    stats.sort_stats(args.sort).print_stats(args.top)
    text = out.getvalue()
    print(text[text.index("   ncalls"):] if "   ncalls" in text else text)
    return 0


def _laws(cells):
    from common.coverage.density import UNIFORM
    from common.coverage.disk.law import disk_law

    cells.masses(UNIFORM)
    disk_law(cells, UNIFORM)
    return cells


if __name__ == "__main__":
    sys.exit(main())
