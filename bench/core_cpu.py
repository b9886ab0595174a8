#!/usr/bin/env python3
"""CPU time of one planner step of the disk schemes, for the core of any checkout: compare two
versions side by side on a machine whose cores are all busy (wall time there is mostly waiting).

    git archive 7d94434 common bench | tar -x -C /tmp/old          # an older core
    for i in 1 2 3 4; do
      .venv/bin/python bench/core_cpu.py /tmp/old; .venv/bin/python bench/core_cpu.py .
    done

Times bench/planner_step.py's core_step (cells, laws, constraint, the published cell geometry)
of the tree at ROOT on its benchmark teams with this thread's CPU time (time.thread_time): the
fastest of 300 repeats at n ≤ 8, 60 up to n = 100, 8 above. Prints one JSON line of ms per
"scheme n". A script that prints numbers, not a test.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    root = Path(args[0] if args else ".").resolve()
    sizes = [int(x) for x in (args[1] if len(args) > 1 else "3,8,32,100,1024").split(",")]
    sys.path.insert(0, str(root / "bench"))
    sys.path.insert(0, str(root))
    import planner_step as ps  # the tree's own bench module, hence its own core

    out = {}
    for scheme in ("power", "awgv"):
        for n in sizes:
            region, q, h, R, r, e = ps.make_team(n, scheme)
            agents = ps.core_agents(scheme, q, h, R, r, e)
            for _ in range(5):
                ps.core_step(scheme, region, agents)
            best = float("inf")
            for _ in range(300 if n <= 8 else (60 if n <= 100 else 8)):
                t0 = time.thread_time()
                ps.core_step(scheme, region, agents)
                best = min(best, time.thread_time() - t0)
            out[f"{scheme} {n}"] = round(best * 1e3, 3)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
