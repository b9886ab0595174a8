#!/usr/bin/env python3
"""Instructions per planner step (callgrind), for the core of any checkout: a count that does
not move with the machine's load, unlike wall or CPU time (±5–50 % here when the 2 cores are
shared), so two versions can be compared on a busy machine.

    .venv/bin/python bench/step_instructions.py                     # this tree: awgv 3, power 3, awgv 8
    .venv/bin/python bench/step_instructions.py /tmp/old awgv:3     # another tree's core, AWGV n = 3
    .venv/bin/python bench/step_instructions.py . awgv:3 --stages   # and per stage (as bench/disk_stages.py)

Runs bench/planner_step.py's core_step (cells, laws, constraint, the published cell geometry)
of the tree at ROOT on its benchmark team under `valgrind --tool=callgrind` (Debian/apt package
valgrind), 5 warm-up steps, then STEPS steps between two time.sleep(0) calls (callgrind's
--dump-before=time_sleep cuts the count there), and prints the instructions (Ir) per step.
Instructions are not time: a numpy call on a few dozen floats is ~4-10k of them, and at small n
the step's time follows their count closely, but cache misses and the other processes' load do
not show.  About 1-2 min per configuration (Python's start-up under valgrind).  A script that
prints numbers, not a test.
"""
from __future__ import annotations

import glob
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _child(root: str, scheme: str, n: int, steps: int) -> None:
    sys.path.insert(0, str(Path(root) / "bench"))
    sys.path.insert(0, root)
    import planner_step as ps  # the tree's own bench module, hence its own core

    region, q, h, R, r, e = ps.make_team(n, scheme)
    agents = ps.core_agents(scheme, q, h, R, r, e)
    for _ in range(5):
        ps.core_step(scheme, region, agents)
    time.sleep(0)  # callgrind dumps here: what follows until the next sleep is the steps
    for _ in range(steps):
        ps.core_step(scheme, region, agents)
    time.sleep(0)


STAGES = ("_arrays", "_python_rows", "_dense_envelope", "disk_cells", "uniform_integrals", "_upper_vertices",
          "pieces_to_rings (vertices cached)", "constrain_step", "disk_state", "core_step")


def _child_stages(root: str, scheme: str, n: int, steps: int) -> None:
    """Each stage of bench/disk_stages.py (and the rows and the envelope alone) `steps` times
    between sleeps, the per-pieces caches cleared before each call."""
    sys.path.insert(0, str(Path(root) / "bench"))
    sys.path.insert(0, root)
    import numpy as np
    import planner_step as ps
    from common.coverage.disk import cells as C, envelope as geo, law
    from common.coverage.laws import constrain_step

    region, q, h, R, r, e = ps.make_team(n, scheme)
    agents = ps.core_agents(scheme, q, h, R, r, e)
    cells = C.disk_cells(scheme, region, agents, limited=True, samples=8)
    qq, RR, rr = C._arrays(agents)
    Rg = RR - rr if scheme == "awgv" else RR
    normals, offsets = region.halfplanes
    # (as _solve_small calls the dense envelope with _python_rows' padded table)
    cons, count, _, _, start, K, table, every_owner, _ = C._python_rows(scheme, normals, offsets, qq, RR, rr, Rg,
                                                                        Rg.copy())
    pieces, unc = cells.pieces, (cells.uncertainty if scheme == "awgv" else None)
    u = np.asarray(law.disk_state(scheme, region, agents).u)

    def integrals():
        for name in ("_uniform", "_frames", "_branch", "_kinds"):
            pieces.__dict__.pop(name, None)
        geo.uniform_integrals(pieces, cells.positions, n, unc)

    def vertices():
        pieces.__dict__.pop("_upper", None), pieces.__dict__.pop("_kinds", None)
        geo._upper_vertices(pieces, cells.positions, geo.TWO_PI / 64)

    calls = [lambda: C._arrays(agents),
             lambda: C._python_rows(scheme, normals, offsets, qq, RR, rr, Rg, Rg.copy()),
             lambda: geo._dense_envelope(cons, n, 8, count, start, K, None, True, table, every_owner),
             lambda: C.disk_cells(scheme, region, agents, limited=True, samples=8),
             integrals, vertices, lambda: geo.pieces_to_rings(pieces, cells.positions, n),
             lambda: constrain_step(region, agents, u, 0.05), lambda: law.disk_state(scheme, region, agents),
             lambda: ps.core_step(scheme, region, agents)]
    for call in calls:
        call(), call()
    for call in calls:
        time.sleep(0)
        for _ in range(steps):
            call()
    time.sleep(0)


def instructions(root: str, scheme: str, n: int, steps: int = 20, stages: bool = False):
    """Ir per core_step of the tree at root (callgrind); with stages, a dict of Ir per call of
    each of STAGES."""
    if shutil.which("valgrind") is None:
        raise SystemExit("valgrind not found (apt-get install valgrind)")
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "cg.out")
        subprocess.run(["valgrind", "--tool=callgrind", "--dump-before=time_sleep", f"--callgrind-out-file={out}",
                        sys.executable, __file__, "--child-stages" if stages else "--child", root, scheme, str(n),
                        str(steps)],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        parts = sorted(glob.glob(out + ".*"), key=lambda p: int(p.rsplit(".", 1)[1]))
        # part 1: start-up to the first sleep; part 2 (on): the steps (of each stage)
        totals = []
        for part in parts[1:]:
            with open(part) as f:
                totals.append(next(int(line.split()[1]) for line in f if line.startswith("totals:")) // steps)
    return dict(zip(STAGES, totals)) if stages else totals[0]


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args and args[0] in ("--child", "--child-stages"):
        (_child if args[0] == "--child" else _child_stages)(args[1], args[2], int(args[3]), int(args[4]))
        return 0
    stages = "--stages" in args
    args = [a for a in args if a != "--stages"]
    root = str(Path(args[0] if args and ":" not in args[0] else ".").resolve())
    configs = [a for a in args if ":" in a] or ["awgv:3", "power:3", "awgv:8"]
    for cfg in configs:
        scheme, n = cfg.split(":")
        if stages:
            print(f"{root} {scheme} n = {n}: instructions per call", flush=True)
            for name, ir in instructions(root, scheme, int(n), 10, stages=True).items():
                print(f"  {name:36s} {ir:>10,}", flush=True)
        else:
            print(f"{root} {scheme} n = {n}: {instructions(root, scheme, int(n)):,} instructions per step", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
