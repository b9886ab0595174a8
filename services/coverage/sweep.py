"""`covfleet sweep SWEEP.toml --out DIR [--jobs N]`: many simulations of one scenario, in parallel.

Every combination of the sweep file's varied parameters (common.files.sweep) is one run of
common.coverage.simulate on its own process. DIR/runs.csv gets one row per finished run as soon
as it finishes (run key, the parameters, steps, converged, final H, H_r, H_a, seconds of compute);
DIR/summary.png plots final H_a against each varied parameter. Interrupted (Ctrl-C, a killed
machine), the same command again skips the rows already in runs.csv and runs the rest; a
runs.csv of a different sweep (other columns) is refused rather than mixed.
"""
from __future__ import annotations

import csv
import io
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from common.errors import CovfleetError
from common.files.sweep import Sweep, SweepRun

RESULT_COLUMNS = ("steps", "converged", "H", "Hr", "Ha", "seconds")
TABLE = "runs.csv"
FIGURE = "summary.png"


class SweepOutputError(CovfleetError):
    """The output directory holds a table this sweep cannot continue."""


def columns(sweep: Sweep) -> list[str]:
    return ["run", *sweep.varied, *RESULT_COLUMNS]


def run_one(run: SweepRun) -> dict[str, Any]:
    """Simulate one run (in a worker process); the table row (parameters and final metrics)."""
    from common.coverage.simulate import simulate

    region, agents, density = run.scenario.build()
    started = time.perf_counter()
    result = simulate(run.scenario.scheme, region, agents, density, dt=run.scenario.dt,
                      steps=run.scenario.steps, tolerance=run.scenario.tolerance, keep="ends",
                      bodies=run.scenario.body_rule())
    seconds = time.perf_counter() - started
    return {"run": run.key, **run.params, "steps": result.steps, "converged": bool(result.converged),
            "H": float(result.H[-1]), "Hr": float(result.Hr[-1]), "Ha": float(result.Ha[-1]),
            "seconds": round(seconds, 4)}


def read_done(path: Path, header: list[str]) -> list[dict[str, str]]:
    """Rows already in DIR/runs.csv. A torn last line (the process was killed while writing)
    is dropped and the file rewritten without it; other columns than `header`: refused."""
    if not path.exists():
        return []
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines(keepends=True)
    if not lines:
        return []
    found = next(csv.reader([lines[0]]))
    if found != header:
        raise SweepOutputError(f"{path}: its columns {found} are not this sweep's {header}; "
                               f"use another --out directory or remove the file")
    rows, good = [], [lines[0]]
    for line in lines[1:]:
        if not line.endswith("\n"):
            break  # torn by an interruption
        values = next(csv.reader([line]), [])
        if len(values) != len(header):
            break
        rows.append(dict(zip(header, values)))
        good.append(line)
    if len(good) != len(lines):
        tmp = path.with_name(path.name + ".part")
        tmp.write_text("".join(good), encoding="utf-8")
        tmp.replace(path)
    return rows


def _format(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


class Table:
    """DIR/runs.csv, appended one flushed row at a time (so an interruption loses no finished run)."""

    def __init__(self, path: Path, header: list[str]):
        self.header = header
        fresh = not path.exists() or path.stat().st_size == 0
        self.file = open(path, "a", encoding="utf-8", newline="")
        self.writer = csv.writer(self.file, lineterminator="\n")
        if fresh:
            self.writer.writerow(header)
            self.file.flush()

    def add(self, row: dict[str, Any]) -> None:
        self.writer.writerow([_format(row[c]) for c in self.header])
        self.file.flush()
        os.fsync(self.file.fileno())

    def close(self) -> None:
        self.file.close()


class Progress:
    """`sweep [#####.....] 12/100 runs` on a terminal's stderr; silent otherwise."""

    def __init__(self, total: int, skipped: int, stream=None, width: int = 30):
        self.stream = stream or sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.total, self.done, self.width = total, skipped, width
        self.started = time.monotonic()
        self.draw()

    def step(self) -> None:
        self.done += 1
        self.draw()

    def draw(self) -> None:
        if not self.enabled:
            return
        frac = self.done / self.total if self.total else 1.0
        filled = int(round(frac * self.width))
        self.stream.write(f"\rsweep [{'#' * filled}{'.' * (self.width - filled)}] {self.done}/{self.total} runs  "
                          f"{time.monotonic() - self.started:6.1f} s")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def run_sweep(sweep: Sweep, out: Path, *, jobs: int = 1, progress: bool = True) -> dict[str, Any]:
    """Run every run of `sweep` not yet in out/runs.csv with `jobs` processes; returns counts."""
    out.mkdir(parents=True, exist_ok=True)
    header = columns(sweep)
    path = out / TABLE
    done = {row["run"] for row in read_done(path, header)}
    todo = [run for run in sweep.runs if run.key not in done]
    table = Table(path, header)
    bar = Progress(len(sweep.runs), len(sweep.runs) - len(todo), stream=None if progress else io.StringIO())
    started = time.monotonic()
    try:
        if jobs <= 1 or len(todo) <= 1:
            for run in todo:
                table.add(run_one(run))
                bar.step()
        else:
            import multiprocessing
            from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

            # spawn: a worker is a fresh interpreter (no locks or sessions inherited from the parent)
            with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
                pending = set()
                queue = iter(todo)
                try:
                    for run in queue:  # keep 2 runs per worker in flight, not the whole sweep
                        pending.add(pool.submit(run_one, run))
                        if len(pending) >= 2 * jobs:
                            break
                    while pending:
                        finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                        for fut in finished:
                            table.add(fut.result())
                            bar.step()
                            nxt = next(queue, None)
                            if nxt is not None:
                                pending.add(pool.submit(run_one, nxt))
                except BaseException:
                    for fut in pending:
                        fut.cancel()
                    raise
    finally:
        table.close()
        bar.close()
    return {"runs": len(sweep.runs), "skipped": len(sweep.runs) - len(todo), "ran": len(todo),
            "wall_seconds": time.monotonic() - started}


def read_table(path: Path) -> list[dict[str, str]]:
    with open(path, encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def summary_figure(sweep: Sweep, rows: list[dict[str, str]], path: Path) -> None:
    """Final H_a against each varied parameter: every run a dot, the mean per value a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(sweep.varied)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.6), squeeze=False)
    for ax, name in zip(axes[0], names):
        categorical = name == "scheme"
        values = [r[name] for r in rows]
        ha = [float(r["Ha"]) for r in rows]
        if categorical:
            labels = sorted(set(values), key=values.index)
            x = [labels.index(v) for v in values]
            ax.set_xticks(range(len(labels)), labels)
        else:
            x = [float(v) for v in values]
        ax.plot(x, ha, "o", alpha=0.35, ms=4, color="tab:blue", label="run")
        means: dict[float, list[float]] = {}
        for xv, h in zip(x, ha):
            means.setdefault(xv, []).append(h)
        xs = sorted(means)
        if len(xs) > 1 and name != "seed":
            ax.plot(xs, [sum(means[v]) / len(means[v]) for v in xs], "-", color="tab:red", label="mean")
        ax.set_xlabel(name + ("" if categorical or name == "seed" else " (m)" if name in ("sensing_radius", "uncertainty") else ""))
        ax.set_ylabel("final H_a (%)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(loc="lower right", fontsize=8)
    fig.suptitle(f"{Path(sweep.source).name}: {len(rows)} runs ({sweep.base.scheme} base, "
                 f"{len(sweep.base.agents)} agents)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sweep_command(args) -> int:
    from common.errors import UsageError
    from common.files.sweep import load_sweep

    jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1)
    if jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {jobs}")
    sweep = load_sweep(args.sweep)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot create the directory ({exc.strerror or exc})") from None
    counts = run_sweep(sweep, out, jobs=jobs)
    rows = read_table(out / TABLE)
    if not args.no_figure and rows:
        summary_figure(sweep, rows, out / FIGURE)
    rate = counts["ran"] / counts["wall_seconds"] * 60 if counts["wall_seconds"] > 0 and counts["ran"] else math.nan
    print(f"{args.sweep}: {counts['runs']} runs ({counts['skipped']} already in {out / TABLE}, "
          f"{counts['ran']} run now on {jobs} process{'es' if jobs > 1 else ''}"
          + (f", {rate:.1f} runs/min" if counts["ran"] else "") + ")")
    if rows:
        ha = [float(r["Ha"]) for r in rows]
        print(f"final H_a: min {min(ha):.1f} %, max {max(ha):.1f} % over {len(rows)} runs")
    print(f"wrote {out / TABLE}" + ("" if args.no_figure or not rows else f" and {out / FIGURE}"))
    return 0
