"""The analysis report as figures (the chapter's style, services.figures) and as text."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from common.runs import RunRecord

from services.recorder.contacts import text_lines as body_lines
from services.recorder.context import RunContext
from services.recorder.recompute import CoverageSeries, agent_at, run_start_ns

def configuration_at(ctx: RunContext, positions: dict[str, tuple[float, float, float]]):
    """services.figures.Configuration of the robots at `positions`, cells recomputed by the core."""
    from common.coverage.laws import coverage_step
    from services.figures import configuration_of

    ids = sorted(positions)
    agents = [agent_at(ctx.robots[i], _Pose(*positions[i]), ctx.scheme) for i in ids]
    state = coverage_step(ctx.scheme, ctx.region(), agents, ctx.density())  # type: ignore[arg-type]
    return configuration_of(agents, state, ctx.scheme)


@dataclass
class _Pose:
    x: float
    y: float
    theta: float


def trajectory_array(series: CoverageSeries, ids: Sequence[str]):
    """(T, n, 2) positions at the instants where every robot of `ids` had a fresh pose."""
    import numpy as np

    rows = [[series.positions[k][i][:2] for i in ids] for k in range(len(series.t))
            if all(i in series.positions[k] for i in ids)]
    return np.array(rows, dtype=float).reshape(-1, len(ids), 2)


def write_figures(out: Path, report: dict, run: RunRecord, ctx: RunContext, series: CoverageSeries) -> list[Path]:
    """figure.png (the chapter's four panels), final.png (the final configuration alone),
    coverage.png (recomputed vs planner H_a, H_r) and trajectories.png (every pose) in `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from services.figures import agent_colours, coverage_figure, draw_configuration, draw_region

    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        written.append(out / name)

    ids = sorted(ctx.robots)
    full = [k for k, r in enumerate(series.robots) if r == ids]
    region = ctx.region()
    if full:
        first, last = full[0], full[-1]
        density = ctx.density() if ctx.density_spec is not None else None
        final = configuration_at(ctx, series.positions[last])  # the core's cells: computed once for both figures
        written.append(coverage_figure(
            out / "figure.png", region, trajectory_array(series, ids),
            configuration_at(ctx, series.positions[first]), final,
            np.array(series.t), np.array(series.Ha), np.array(series.Hr),
            title=f"{Path(report['file']).name}: {len(ids)} robots, {ctx.scheme} (recomputed from poses)",
            density=density))
        fig, ax = plt.subplots(figsize=(7, 7))
        try:
            draw_configuration(ax, region, final, density=density,
                               title=f"Final configuration (t = {series.t[last]:.1f} s, H_a = {series.Ha[last]:.2f} %)")
            ax.set_aspect("equal")
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            save(fig, "final.png")
        finally:
            plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4.5))
    try:
        ax.plot(series.t, series.Ha, "b-", label="H_a recomputed from poses")
        ax.plot(series.t, series.Hr, "r--", label="H_r recomputed from poses")
        if run.snapshots:
            t0 = run_start_ns(run)
            ts = [(s.stamp - t0) / 1e9 for s in run.snapshots]
            ax.plot(ts, [s.Ha for s in run.snapshots], "c:", lw=2, label="H_a planner")
            ax.plot(ts, [s.Hr for s in run.snapshots], "m:", lw=2, label="H_r planner")
            flagged = (report.get("agreement") or {}).get("flagged") or []
            if flagged:
                ax.plot([f["t"] for f in flagged], [f["Ha_recomputed"] for f in flagged], "kx",
                        label="disagreement")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("%")
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize="small")
        ax.set_title("Coverage over time")
        save(fig, "coverage.png")
    finally:
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 7))
    try:
        draw_region(ax, region)
        colours = agent_colours(len(run.poses))
        for colour, rid in zip(colours, sorted(run.poses)):
            xy = np.array([(p.x, p.y) for p in run.poses[rid]])
            ax.plot(xy[:, 0], xy[:, 1], "-", color=colour, lw=1.5, label=rid)
            ax.plot(xy[0, 0], xy[0, 1], "k.", ms=8)
            ax.plot(xy[-1, 0], xy[-1, 1], "o", mfc="none", mec="k", ms=8)
        ax.set_aspect("equal")
        ax.legend(loc="best", fontsize="small")
        ax.set_title("Trajectories (every recorded pose)")
        save(fig, "trajectories.png")
    finally:
        plt.close(fig)
    return written


def text_report(report: dict) -> str:
    """A short human-readable summary of the report."""
    c = report["coverage"]
    lines = [f"{report['file']}: {report['messages']} messages, {report['duration_s']:.1f} s"
             + ("" if report["complete"] else " (UNFINISHED FILE, salvaged)")]
    fmt = lambda v, unit="": "-" if v is None else f"{v:.2f}{unit}"  # noqa: E731
    lines.append(f"  H_a (recomputed from poses): {fmt(c['Ha_initial'], ' %')} -> {fmt(c['Ha_final'], ' %')}"
                 f"   H_r final {fmt(c['Hr_final'], ' %')}   planner's final H_a {fmt(c['planner_Ha_final'], ' %')}")
    ag = report.get("agreement")
    if ag:
        verdict = "agree" if ag["agree"] else f"DISAGREE at {ag['disagreements']} of {ag['compared']} instants"
        lines.append(f"  recomputed vs planner: {verdict} (tolerance {ag['tolerance']} points, "
                     f"max |dH_a| {fmt(ag['Ha_abs_diff']['max'])})")
        for f in ag["flagged"][:5]:
            lines.append(f"    t={f['t']:.2f} s: H_a planner {f['Ha_planner']:.2f} vs {f['Ha_recomputed']:.2f}; "
                         f"robots planner {f['robots_planner']} vs poses {f['robots_recomputed']}")
    lp = report.get("loop")
    if lp:
        lines.append(f"  planner loop: {lp['snapshots']} steps, interval median {fmt(lp['interval_ms']['median'])} ms "
                     f"p99 {fmt(lp['interval_ms']['p99'])} ms, overruns {lp['overruns']}, late periods "
                     f"{lp['late_periods']}, step median {fmt(lp['step_duration_ms']['median'])} ms")
    if report.get("poses_dropped"):
        lines.append(f"  poses dropped as the services would (of {report['poses_recorded']}): "
                     + ", ".join(f"{k} {v}" for k, v in report["poses_dropped"].items()))
    for w in report.get("warnings") or []:
        lines.append(f"  WARNING: {w}")
    lat = report["latency_pose_to_cmd_ms"]
    lines.append(f"  latency pose capture -> cmd: median {fmt(lat['median'])} ms, p99 {fmt(lat['p99'])} ms, "
                 f"max {fmt(lat['max'])} ms ({lat['count']} commands)")
    lines.append(f"  {'robot':<8}{'dist m':>8}{'stopped s':>11}{'pose Hz':>9}{'cmd Hz':>8}{'gaps':>6}  stopped because")
    for rid, r in report["robots"].items():
        why = ", ".join(f"{k} {v:.1f} s" for k, v in list(r["stopped_by_reason_s"].items())[:4]) or "-"
        lines.append(f"  {rid:<8}{r['distance_m']:>8.3f}{r['time_stopped_s']:>11.1f}{r['pose_rate_hz']:>9.1f}"
                     f"{r['command_rate_hz']:>8.1f}{r['pose_gaps']['count']:>6d}  {why}")
    tracked = {rid: r["tracking_error_mm"] for rid, r in report["robots"].items() if r.get("tracking_error_mm")}
    if tracked:
        lines.append("  tracker error vs the simulator's truth (mm, median / p99): " + ", ".join(
            f"{rid} {e['median']} / {e['p99']}" for rid, e in tracked.items() if e["count"]))
    if report.get("bodies"):
        lines.extend(body_lines(report["bodies"]))
    if report.get("trials"):  # the file's covfleet.trial metadata (services/recorder/trial_meta.py)
        from services.recorder.trial_meta import trials_text
        lines.extend("  " + line for line in trials_text(report["trials"]))
    return "\n".join(lines)
