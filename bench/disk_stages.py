#!/usr/bin/env python3
"""CPU time of each stage of one disk-scheme planner step, on bench/planner_step.py's team.

    .venv/bin/python bench/disk_stages.py              # AWGV, n = 3
    .venv/bin/python bench/disk_stages.py power 8

Times, each alone with this thread's CPU time (time.thread_time), the fastest of 400 calls (the
per-pieces caches cleared before each, so every call does the stage's work): the cells
(disk_cells, r-limited: the rows and the envelope), uniform_integrals (masses and laws, constant
φ), _upper_vertices (the ring vertices), pieces_to_rings after them (the star check),
constrain_step, the whole disk_state, and bench/planner_step.py's core_step (the step the
benchmark times). Prints µs per stage. A script that prints numbers, not a test.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

import planner_step as ps  # noqa: E402
from profile_step import fastest  # noqa: E402
from common.coverage.disk import cells as disk_cells_module, envelope as geo, law  # noqa: E402
from common.coverage.laws import constrain_step, coverage_step  # noqa: E402


def _best(stage, repeats: int = 400) -> float:
    """The stage's fastest CPU time (µs)."""
    return fastest(stage, repeats, clock=time.thread_time) * 1e3


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    scheme = args[0] if args else "awgv"
    n = int(args[1]) if len(args) > 1 else 3
    region, q, h, R, r, e = ps.make_team(n, scheme)
    agents = ps.core_agents(scheme, q, h, R, r, e)
    cells = disk_cells_module.disk_cells(scheme, region, agents, limited=True, samples=8)
    pieces = cells.pieces
    unc = cells.uncertainty if scheme == "awgv" else None
    u = np.asarray(coverage_step(scheme, region, agents).u)

    def clear(*names):
        for name in names:
            pieces.__dict__.pop(name, None)

    def integrals():
        clear("_uniform", "_frames", "_kinds")
        geo.uniform_integrals(pieces, cells.positions, n, unc)

    def vertices():
        clear("_upper", "_kinds")
        geo._upper_vertices(pieces, cells.positions, geo.TWO_PI / 64)

    stages = {
        "cells": lambda: disk_cells_module.disk_cells(scheme, region, agents, limited=True, samples=8),
        "uniform_integrals": integrals,
        "_upper_vertices": vertices,
    }
    out = {name: _best(stage) for name, stage in stages.items()}
    geo._upper_vertices(pieces, cells.positions, geo.TWO_PI / 64)  # cached: the check alone
    out["pieces_to_rings (vertices cached)"] = _best(lambda: geo.pieces_to_rings(pieces, cells.positions, n))
    out["constrain_step"] = _best(lambda: constrain_step(region, agents, u, 0.05))
    out["disk_state"] = _best(lambda: law.disk_state(scheme, region, agents))
    out["core_step (the benchmark's step)"] = _best(lambda: ps.core_step(scheme, region, agents))
    print(f"{scheme} n = {n}: {len(pieces.owner)} pieces, {len(pieces.constraints.owner)} rows; thread CPU µs")
    for name, us in out.items():
        print(f"  {name:36s} {us:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
