#!/usr/bin/env python3
"""Instructions per statement (callgrind) of some functions of the planner step: where inside a
stage the count goes, which bench/step_instructions.py gives per stage only.

    .venv/bin/python bench/line_instructions.py . awgv:3 envelope._dense_envelope
    .venv/bin/python bench/line_instructions.py . awgv:3 envelope.uniform_integrals cells._python_rows

Each named function (module of common.coverage.disk, or laws / law, then the name) is recompiled
with a marker before every statement (also inside if / for / while / with / try bodies) and one
when it returns; a marker is a time.sleep(0), where callgrind (--dump-before=time_sleep) cuts the
count, so each statement's instructions are those from its marker to the next one: its own
numpy calls and Python, without the statements of other marked functions it calls (exclusive),
and with the marker's own cost (measured on empty pairs of markers) subtracted.  Prints, per
function and line, the instructions per step and how many times the line ran per step, after
STEPS (10) marked steps of bench/planner_step.py's core_step on its benchmark team.  "<after>"
is the caller's time from the function's return to the next marker.  Slow (valgrind, one dump
file per statement run: a few minutes); a script that prints numbers, not a test.
"""
from __future__ import annotations

import ast
import glob
import importlib
import inspect
import json
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

MODULES = {"envelope": "common.coverage.disk.envelope", "cells": "common.coverage.disk.cells",
           "law": "common.coverage.disk.law", "laws": "common.coverage.laws"}


class _Marker(ast.NodeTransformer):
    """Inserts `__mark__(id)` before every statement of a function body (recursively)."""

    def __init__(self, tag: str):
        self.tag, self.labels = tag, {}

    def _mark(self, lineno: int, label: str) -> ast.stmt:
        key = len(self.labels)
        self.labels[key] = (self.tag, lineno, label)
        return ast.Expr(ast.Call(ast.Name("__mark__", ast.Load()), [ast.Constant(key)], []))

    def body(self, stmts: list[ast.stmt]) -> list[ast.stmt]:
        out = []
        for s in stmts:
            self.generic_visit_stmt(s)
            out += [self._mark(s.lineno, ""), s]
        return out

    def generic_visit_stmt(self, s: ast.stmt) -> None:
        for field in ("body", "orelse", "finalbody"):
            block = getattr(s, field, None)
            if isinstance(block, list) and block and isinstance(block[0], ast.stmt) and not isinstance(
                    s, (ast.FunctionDef, ast.Lambda, ast.ClassDef)):
                setattr(s, field, self.body(block))
        for h in getattr(s, "handlers", []):
            h.body = self.body(h.body)


def _instrument(qualified: str, marks: list, labels: dict) -> None:
    mod_key, *path = qualified.split(".")
    module = importlib.import_module(MODULES[mod_key])
    owner = module
    for part in path[:-1]:   # a class's method: Class.method
        owner = getattr(owner, part)
    name = path[-1]
    fn = getattr(owner, name)
    if hasattr(fn, "cache_info"):
        raise SystemExit(f"{qualified}: a cached function, mark its callee")
    src = textwrap.dedent(inspect.getsource(fn))
    tree = ast.parse(src)
    func = tree.body[0]
    ast.increment_lineno(tree, fn.__code__.co_firstlineno - 1)
    marker = _Marker(qualified)
    marker.labels = labels
    func.decorator_list = []
    body = marker.body(func.body)
    func.body = [ast.Try(body=body, handlers=[], orelse=[], finalbody=[marker._mark(func.lineno, "<after>")])]
    ast.fix_missing_locations(tree)
    ns = module.__dict__
    ns["__mark__"] = lambda k, _m=marks.append, _s=time.sleep: (_m(k), _s(0))
    exec(compile(tree, inspect.getsourcefile(fn), "exec"), ns)
    if owner is not module:
        setattr(owner, name, ns.pop(name))
        return
    for other in list(sys.modules.values()):   # names imported elsewhere (from x import f) too
        for key, value in list(getattr(other, "__dict__", {}).items()):
            if value is fn:
                setattr(other, key, ns[name])


def _child(root: str, scheme: str, n: int, steps: int, out: str, targets: list[str]) -> None:
    sys.path.insert(0, str(Path(root) / "bench"))
    sys.path.insert(0, root)
    import planner_step as ps

    region, q, h, R, r, e = ps.make_team(n, scheme)
    agents = ps.core_agents(scheme, q, h, R, r, e)
    for _ in range(5):
        ps.core_step(scheme, region, agents)
    marks: list[int] = []
    labels: dict = {-1: ("<step>", 0, "between steps"), -2: ("<calibration>", 0, "")}
    for t in targets:
        _instrument(t, marks, labels)
    mark = lambda k, _m=marks.append, _s=time.sleep: (_m(k), _s(0))  # noqa: E731
    ps.core_step(scheme, region, agents)  # (the new functions' first run)
    mark(-2)
    for _ in range(200):   # the marker's own cost: -2 followed by -2
        mark(-2)
    mark(-1)
    for _ in range(steps):
        ps.core_step(scheme, region, agents)
        mark(-1)
    with open(out, "w") as f:
        json.dump({"marks": marks, "labels": {str(k): v for k, v in labels.items()}}, f)


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args and args[0] == "--child":
        _child(args[1], args[2], int(args[3]), int(args[4]), args[5], args[6:])
        return 0
    if shutil.which("valgrind") is None:
        raise SystemExit("valgrind not found (apt-get install valgrind)")
    root = str(Path(args[0]).resolve())
    sys.path.insert(0, root)
    scheme, n = args[1].split(":")
    targets = args[2:]
    steps = 10
    with tempfile.TemporaryDirectory() as tmp:
        out, js = os.path.join(tmp, "cg.out"), os.path.join(tmp, "marks.json")
        subprocess.run(["valgrind", "--tool=callgrind", "--dump-before=time_sleep", f"--callgrind-out-file={out}",
                        sys.executable, __file__, "--child", root, scheme, n, str(steps), js, *targets],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        with open(js) as f:
            data = json.load(f)
        parts = sorted(glob.glob(out + ".*"), key=lambda p: int(p.rsplit(".", 1)[1]))
        totals = []
        for part in parts:
            with open(part) as f:
                totals.append(next(int(line.split()[1]) for line in f if line.startswith("totals:")))
    marks, labels = data["marks"], data["labels"]
    # parts[0]: start-up to the first sleep; parts[k] (k ≥ 1): from the sleep of marks[k-1] to the next
    seg = totals[1:]
    calib = [seg[k] for k in range(len(marks) - 1) if marks[k] == -2 and marks[k + 1] == -2]
    overhead = sorted(calib)[len(calib) // 2]
    first = marks.index(-1)
    per: dict = {}
    for k in range(first + 1, min(len(marks), len(seg))):
        key = marks[k - 1]   # the segment before marker k belongs to the marker before it
        ir, cnt = per.get(key, (0, 0))
        per[key] = (ir + seg[k - 1] - overhead, cnt + 1)
    print(f"{root} {scheme} n = {n}: instructions per step by statement (marker cost {overhead} subtracted)")
    total = 0
    for tag in dict.fromkeys(v[0] for v in labels.values()):
        rows = [(labels[str(k)], ir / steps, cnt / steps) for k, (ir, cnt) in per.items() if labels[str(k)][0] == tag]
        if not rows:
            continue
        mod = importlib.import_module(MODULES[tag.split(".")[0]]) if "." in tag else None
        lines = Path(inspect.getsourcefile(mod)).read_text().splitlines() if mod else []
        sub = sum(ir for _, ir, _ in rows)
        total += sub
        print(f"{tag}: {sub:,.0f}")
        merged: dict = {}
        for (t, lineno, label), ir, cnt in rows:
            a, c = merged.get((lineno, label), (0.0, 0.0))
            merged[(lineno, label)] = (a + ir, c + cnt)
        for (lineno, label), (ir, cnt) in sorted(merged.items()):
            text = label or (lines[lineno - 1].strip() if lineno and lines else "")
            print(f"  {lineno:5d} {ir:>9,.0f} {cnt:5.1f}x  {text[:90]}")
    print(f"total marked: {total:,.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
