"""`covfleet compare A.mcap B.mcap`: the chapter's experiment-versus-simulation comparison (§2.5).

Both runs are analysed (services.recorder.analyze: coverage recomputed from the poses); then
- trajectories of both overlaid on the region (A solid, B dashed),
- H_a over time of both (each from its own start),
- the final-position error: per robot ‖q_i^A − q_i^B‖ at the end of each run, and their mean as a
  percentage of the region's diameter (the chapter reports 9.27 % between its experiment and
  its simulation). Robots are matched by id; runs with different ids are matched by start
  position (nearest first) and the pairing is reported;
- for schemes that turn the robots (anisotropic), the final-heading error beside it: per robot
  |θ_i^A − θ_i^B| wrapped to [0°, 180°] from each run's last recorded pose, and the mean and max;
- the final H_a and H_r of both (percent, recomputed from each run's poses): where the two end on
  other headings or positions, whether they end as well placed. The anisotropic laws can end on
  a plateau of equal H_r where the headings differ (docs/anisotropic-lab.md): the errors are
  measured, not bounded, and H_r says whether both reached the same optimum.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Sequence

from common.runs import RunRecord
from services.recorder.analyze import analyze_run, check_options
from services.recorder.context import AnalysisError


def final_positions(report: dict) -> dict[str, tuple[float, float]]:
    """Each robot's last recorded position (m) from an analysis report."""
    return {rid: tuple(r["end"]) for rid, r in report["robots"].items() if r["end"] is not None}


def start_positions(report: dict) -> dict[str, tuple[float, float]]:
    return {rid: tuple(r["start"]) for rid, r in report["robots"].items() if r["start"] is not None}


def match_robots(a_start: dict[str, tuple[float, float]], b_start: dict[str, tuple[float, float]]
                 ) -> list[tuple[str, str]]:
    """Pairs (id in A, id in B): by id where both have it, the rest greedily by nearest start."""
    pairs = [(i, i) for i in sorted(a_start) if i in b_start]
    left_a = [i for i in sorted(a_start) if i not in b_start]
    left_b = [i for i in sorted(b_start) if i not in a_start]
    candidates = sorted((math.dist(a_start[i], b_start[j]), i, j) for i in left_a for j in left_b)
    used_a, used_b = set(), set()
    for _, i, j in candidates:
        if i not in used_a and j not in used_b:
            pairs.append((i, j))
            used_a.add(i)
            used_b.add(j)
    return pairs


def final_position_error(a_end: dict[str, tuple[float, float]], b_end: dict[str, tuple[float, float]],
                         pairs: Sequence[tuple[str, str]], diameter: float) -> dict:
    """Per pair the distance (m) between the final positions, and the mean, max and RMS of those as
    a percentage of the region's diameter (m)."""
    if not pairs:
        raise AnalysisError("the two runs have no robots in common to compare")
    if not diameter > 0:
        raise AnalysisError(f"region diameter {diameter!r}: must be > 0")
    errors = {f"{i}~{j}" if i != j else i: math.dist(a_end[i], b_end[j]) for i, j in pairs}
    values = list(errors.values())
    mean = sum(values) / len(values)
    rms = math.sqrt(sum(v * v for v in values) / len(values))
    return {"per_robot_m": {k: round(v, 5) for k, v in errors.items()},
            "mean_m": round(mean, 5), "max_m": round(max(values), 5),
            "diameter_m": round(diameter, 5),
            "mean_percent_of_diameter": round(100.0 * mean / diameter, 3),
            "max_percent_of_diameter": round(100.0 * max(values) / diameter, 3),
            "rms_percent_of_diameter": round(100.0 * rms / diameter, 3)}


def final_headings(run: RunRecord) -> dict[str, float]:
    """Each robot's last recorded heading (rad, floor frame) in a run."""
    return {rid: poses[-1].theta for rid, poses in run.poses.items() if poses}


def final_heading_error(a_end: dict[str, float], b_end: dict[str, float],
                        pairs: Sequence[tuple[str, str]]) -> dict:
    """Per pair the angle (degrees, 0-180) between the final headings (rad), and its mean and max."""
    from common.angles import wrap_angle

    errors = {f"{i}~{j}" if i != j else i: abs(math.degrees(wrap_angle(a_end[i] - b_end[j])))
              for i, j in pairs if i in a_end and j in b_end}
    if not errors:
        raise AnalysisError("the two runs have no robot headings in common to compare")
    values = list(errors.values())
    return {"per_robot_deg": {k: round(v, 3) for k, v in errors.items()},
            "mean_deg": round(sum(values) / len(values), 3), "max_deg": round(max(values), 3)}


def compare_runs(path_a: str | Path, path_b: str | Path, *, config_a: str | None = None,
                 config_b: str | None = None, every: int = 1, runs: tuple[RunRecord, RunRecord] | None = None):
    """(comparison dict, (report, run, ctx, series) of A, same of B). `runs`: both files already
    read with common.runs.load_run (else they are read here)."""
    run_a, run_b = runs if runs is not None else (None, None)
    a = analyze_run(path_a, config=config_a, every=every, run=run_a)
    b = analyze_run(path_b, config=config_b, every=every, run=run_b)
    rep_a, ctx_a = a[0], a[2]
    rep_b = b[0]
    pairs = match_robots(start_positions(rep_a), start_positions(rep_b))
    region = ctx_a.region()
    error = final_position_error(final_positions(rep_a), final_positions(rep_b), pairs, region.diameter)
    turning = "anisotropic" in (ctx_a.scheme, b[2].scheme)  # a rotation law: headings are part of the result
    heading_error = final_heading_error(final_headings(a[1]), final_headings(b[1]), pairs) if turning else None
    region_b = b[2].region()
    same_region = region.polygon.symmetric_difference(region_b.polygon).area <= 1e-6 * region.area
    comparison = {
        "a": str(path_a), "b": str(path_b),
        "pairs": [list(p) for p in pairs],
        "same_region": bool(same_region),
        "final_position_error": error,
        "final_heading_error": heading_error,
        "Ha_final": {"a": rep_a["coverage"]["Ha_final"], "b": rep_b["coverage"]["Ha_final"]},
        "Ha_initial": {"a": rep_a["coverage"]["Ha_initial"], "b": rep_b["coverage"]["Ha_initial"]},
        "Hr_final": {"a": rep_a["coverage"]["Hr_final"], "b": rep_b["coverage"]["Hr_final"]},
        "duration_s": {"a": rep_a["duration_s"], "b": rep_b["duration_s"]},
        "complete": {"a": rep_a["complete"], "b": rep_b["complete"]},
    }
    return comparison, a, b


def _label(path: str) -> str:
    p = Path(path)
    return f"{p.parent.name}/{p.name}" if p.parent.name else p.name


def aligned_curve(series, n_robots: int) -> tuple[list[float], list[float]]:
    """(t, H_a) from the first instant where all n_robots had a fresh pose (t = 0 there), so runs
    that took different times to come up start together."""
    first = next((k for k, ids in enumerate(series.robots) if len(ids) == n_robots), 0)
    t0 = series.t[first] if series.t else 0.0
    return [t - t0 for t in series.t[first:]], list(series.Ha[first:])


def write_compare_figure(path: Path, comparison: dict, a, b) -> Path:
    """Two panels: trajectories overlaid on A's region, and both H_a curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from services.figures import agent_colours, draw_region

    _, run_a, ctx_a, series_a = a
    _, run_b, _, series_b = b
    pairs = comparison["pairs"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 6))
    try:
        draw_region(ax1, ctx_a.region())
        for colour, (i, j) in zip(agent_colours(len(pairs)), pairs):
            pa = np.array([(p.x, p.y) for p in run_a.poses[i]])
            pb = np.array([(p.x, p.y) for p in run_b.poses[j]])
            ax1.plot(pa[:, 0], pa[:, 1], "-", color=colour, lw=2, label=f"{i} (A)")
            ax1.plot(pb[:, 0], pb[:, 1], "--", color=colour, lw=1.5, label=f"{j} (B)")
            ax1.plot(pa[-1, 0], pa[-1, 1], "o", mfc="none", mec="k", ms=9)
            ax1.plot(pb[-1, 0], pb[-1, 1], "s", mfc="none", mec="k", ms=7)
            if comparison["final_heading_error"] is not None:  # final headings: A solid, B hollow arrows
                for p, fill in ((run_a.poses[i][-1], colour), (run_b.poses[j][-1], "none")):
                    ax1.arrow(p.x, p.y, 0.12 * math.cos(p.theta), 0.12 * math.sin(p.theta), width=0.008,
                              length_includes_head=True, fc=fill, ec=colour)
        ax1.set_aspect("equal")
        err = comparison["final_position_error"]
        herr = comparison["final_heading_error"]
        ax1.set_title(f"Trajectories: A solid, B dashed\nfinal-position error {err['mean_percent_of_diameter']:.2f} % "
                      f"of diam(Ω) = {err['diameter_m']:.3f} m"
                      + (f", final-heading error {herr['mean_deg']:.1f}°" if herr is not None else ""))
        ax1.legend(loc="best", fontsize="x-small", ncol=2)
        for series, ctx, style, which in ((series_a, ctx_a, "b-", "a"), (series_b, b[2], "r--", "b")):
            t, ha = aligned_curve(series, len(ctx.robots))
            ax2.plot(t, ha, style, label=f"H_a {which.upper()} ({_label(comparison[which])})")
        ax2.set_xlabel("t (s) from the first instant with every robot tracked")
        ax2.set_ylabel("H_a (%)")
        ax2.grid(True, alpha=0.3)
        ax2.legend(loc="lower right", fontsize="small")
        ax2.set_title("H_a over time (recomputed from poses)")
        fig.tight_layout()
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
        return path
    finally:
        plt.close(fig)


def compare_command(args) -> int:
    from common.runs import load_run

    check_options(every=args.every)  # before reading two files
    runs = []
    for p in (args.a, args.b):
        runs.append(load_run(p, log_salvage=False))  # its warning is printed here, once
        warning = runs[-1].salvage.warning() if runs[-1].salvage is not None else None
        if warning:
            print(f"covfleet compare: warning: {warning}", file=sys.stderr)
    comparison, a, b = compare_runs(args.a, args.b, config_a=args.config_a, config_b=args.config_b,
                                    every=args.every, runs=(runs[0], runs[1]))
    if args.out:
        out = Path(args.out)
        comparison["figure"] = str(write_compare_figure(out / "compare.png", comparison, a, b))
        (out / "compare.json").write_text(json.dumps(comparison, indent=2) + "\n")
    if args.json:
        print(json.dumps(comparison, indent=2))
    else:
        err = comparison["final_position_error"]
        print(f"A {args.a}\nB {args.b}")
        print(f"  final-position error: mean {err['mean_m']:.4f} m = {err['mean_percent_of_diameter']:.2f} % of the "
              f"region's diameter ({err['diameter_m']:.3f} m); max {err['max_percent_of_diameter']:.2f} %  "
              f"(chapter: 9.27 %)")
        herr = comparison["final_heading_error"]
        if herr is not None:
            print(f"  final-heading error: mean {herr['mean_deg']:.2f}°, max {herr['max_deg']:.2f}°")
        for k, v in err["per_robot_m"].items():
            print(f"    {k:<10}{v:.4f} m" + (f"  {herr['per_robot_deg'][k]:7.2f}°" if herr is not None else ""))
        ha_f, ha_i = comparison["Ha_final"], comparison["Ha_initial"]
        hr_f = comparison["Hr_final"]
        print(f"  H_a: A {ha_i['a']} -> {ha_f['a']} %, B {ha_i['b']} -> {ha_f['b']} %; final H_r: A {hr_f['a']} %, "
              f"B {hr_f['b']} %")
        if not comparison["same_region"]:
            print("  note: the two runs were on different regions; positions compared in A's frame")
        if args.out:
            print(f"  wrote {comparison['figure']} and {Path(args.out) / 'compare.json'}")
    return 0
