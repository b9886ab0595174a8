"""`covfleet analyze RUN.mcap`: what happened in a recorded run, recomputed from its poses.

- H, H_r, H_a over time recomputed with the core (common.coverage.laws.coverage_step) from the recorded
  RobotPose messages, independently of the planner's CoverageSnapshots, and compared with them:
  every instant where they differ by more than a tolerance is flagged.
- trajectories and the final configuration, drawn in the chapter's style (services.figures);
- per robot: distance travelled, time stopped and why (the bridges' cmd reasons), command and
  pose rates, gaps in the pose stream;
- planner loop: period statistics and overruns, step durations;
- latency: pose capture stamp -> wheel command stamp (WheelCommand.pose_stamp), and pose
  capture -> recorder receive.

The region and the robots' radii come from the run's own `covfleet.lab` metadata (written by
`covfleet simulate`), else --config LAB.toml, else the lab.toml beside the file (`covfleet up`).
Times in the report are seconds from the first recorded message unless a name says otherwise;
positions are metres in the floor frame.

The jobs: context.py (which region and robots), checks.py (what the services would have
accepted, whether the file agrees with itself), stats.py (small statistics), recompute.py
(coverage from the poses, agreement, tracking error), report.py (figures and text); this module
puts the report together and is the command's handler.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from common.runs import RunRecord, load_run
from services.recorder.checks import accepted_poses, statistics_warnings
from services.recorder.contacts import bodies_report
from services.recorder.context import AnalysisError, RunContext, find_context
from services.recorder.recompute import (CoverageSeries, agreement, analysis_instants, recompute_coverage, run_start_ns,
                                         tracking_errors, true_tracks)
from services.recorder.report import text_report, write_figures
from services.recorder.trial_meta import trials_from_metadata
from services.recorder.stats import gaps, path_length, rate_hz, stopped_time, summary_stats

DEFAULT_TOLERANCE = 1.0   # percentage points of H_a / H_r before a disagreement is flagged


def robot_report(run: RunRecord, rid: str, t0: int, ctx: RunContext,
                 truth: list[tuple[int, float, float]] | None = None) -> dict:
    poses = run.poses.get(rid, [])
    cmds = run.commands.get(rid, [])
    pose_stamps = [p.stamp for p in poses]
    cmd_stamps = [c.stamp for c in cmds]
    pose_gap = max(3 * ctx.period, 0.25)
    reasons: dict[str, int] = {}
    for c in cmds:
        reasons[c.reason] = reasons.get(c.reason, 0) + 1
    pose_gaps = gaps(pose_stamps, pose_gap, t0)
    cmd_gaps = gaps(cmd_stamps, max(5 * ctx.period, 0.5), t0)
    latency = [(c.stamp - c.pose_stamp) / 1e9 for c in cmds if c.pose_stamp is not None]
    seen = [(p.x, p.y) for p in poses if not p.predicted] or [(p.x, p.y) for p in poses]
    return {
        "poses": len(poses), "commands": len(cmds),
        "pose_rate_hz": round(rate_hz(pose_stamps), 2), "command_rate_hz": round(rate_hz(cmd_stamps), 2),
        "distance_m": round(path_length(seen), 4),
        "predicted_poses": sum(1 for p in poses if p.predicted),
        "start": [round(poses[0].x, 4), round(poses[0].y, 4)] if poses else None,
        "end": [round(poses[-1].x, 4), round(poses[-1].y, 4)] if poses else None,
        "time_stopped_s": round(sum(stopped_time(cmds, cap=max(5 * ctx.period, 1.0)).values()), 3),
        "stopped_by_reason_s": stopped_time(cmds, cap=max(5 * ctx.period, 1.0)),
        "command_reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
        "pose_gaps": {"threshold_s": pose_gap, "count": len(pose_gaps),
                      "longest_s": max((g[1] for g in pose_gaps), default=0.0), "first": pose_gaps[:10]},
        "command_gaps": {"count": len(cmd_gaps), "longest_s": max((g[1] for g in cmd_gaps), default=0.0),
                         "first": cmd_gaps[:10]},
        "latency_pose_to_cmd_ms": summary_stats(latency, 1e3),
        # only for simulated labs (sim/truth recorded): tracker error and the true path length
        "tracking_error_mm": summary_stats(tracking_errors(poses, truth), 1e3, 2) if truth else None,
        "true_distance_m": round(path_length([(x, y) for _, x, y in truth]), 4) if truth else None,
    }


def trajectories(run: RunRecord, t0: int, max_points: int = 2000) -> dict[str, list[list[float]]]:
    """Per robot [[t s, x m, y m, θ rad], ...] of its recorded poses, evenly thinned to at most
    max_points (the last pose always kept)."""
    out = {}
    for rid in sorted(run.poses):
        poses = run.poses[rid]
        step = max(1, math.ceil(len(poses) / max_points))
        picked = poses[::step]
        if poses and picked[-1] is not poses[-1]:
            picked.append(poses[-1])
        out[rid] = [[round((p.stamp - t0) / 1e9, 3), round(p.x, 4), round(p.y, 4), round(p.theta, 4)] for p in picked]
    return out


def loop_report(run: RunRecord, ctx: RunContext) -> dict:
    """The planner's period (from snapshot stamps), its overruns and its step durations."""
    stamps = [s.stamp for s in run.snapshots]
    intervals = [(b - a) / 1e9 for a, b in zip(stamps, stamps[1:])]
    steps = [s.step_duration for s in run.snapshots]
    late = [d for d in intervals if d > 1.5 * ctx.period]
    return {"period_s": ctx.period, "snapshots": len(stamps),
            "interval_ms": summary_stats(intervals, 1e3),
            "overruns": sum(1 for d in steps if d > ctx.period),
            "late_periods": len(late),       # a period more than 1.5 T_s after the previous one
            "missed_periods": int(sum(round(d / ctx.period) - 1 for d in late)),
            "step_duration_ms": summary_stats(steps, 1e3)}


def check_options(*, tolerance: float = DEFAULT_TOLERANCE, every: int = 1) -> None:
    """AnalysisError unless tolerance (percentage points) >= 0 and every (planner steps) >= 1;
    commands call it before reading a file, analyze_run again for API callers."""
    if not tolerance >= 0:  # also refuses nan
        raise AnalysisError(f"--tolerance {tolerance}: must be >= 0 percentage points")
    if every < 1:
        raise AnalysisError(f"--every {every}: must be >= 1")


def analyze_run(path: str | Path, *, config: str | None = None, tolerance: float = DEFAULT_TOLERANCE,
                every: int = 1, run: RunRecord | None = None) -> tuple[dict, RunRecord, RunContext, CoverageSeries]:
    """The full report (a JSON-able dict) of one recorded file, plus what the figures need."""
    check_options(tolerance=tolerance, every=every)
    run = run if run is not None else load_run(path)
    ctx = find_context(path, run, config)
    recorded_poses = sum(len(p) for p in run.poses.values())
    run, dropped = accepted_poses(run, ctx)
    warnings = statistics_warnings(path, run)
    if not run.poses:
        raise AnalysisError(f"{path}: no RobotPose messages recorded; nothing to analyse")
    t0 = run_start_ns(run)
    series = recompute_coverage(run, ctx, analysis_instants(run, ctx, every), t0)
    truth = true_tracks(run)
    robots = {rid: robot_report(run, rid, t0, ctx, truth.get(rid)) for rid in sorted(run.poses)}
    all_lat = [(c.stamp - c.pose_stamp) / 1e9 for cs in run.commands.values() for c in cs if c.pose_stamp is not None]
    capture_to_record = [(lt - p.stamp) / 1e9 for rid, ps in run.poses.items()
                         for p, lt in zip(ps, run.pose_log_times.get(rid, []))]
    full = [k for k, ids in enumerate(series.robots) if len(ids) == len(ctx.robots)]
    salvage = run.salvage
    report = {
        "file": str(path),
        "complete": bool(salvage.complete) if salvage else True,
        "salvage_warning": salvage.warning() if salvage else None,
        "context": {**ctx.to_json(), "source": ctx.source},
        "messages": run.messages, "undecodable": run.undecodable, "topics": sorted(run.topics),
        # poses the services would have refused (common.trust.acceptance), left out of everything below
        "poses_recorded": recorded_poses, "poses_dropped": dropped,
        "warnings": warnings,
        "duration_s": round(max(series.t, default=0.0), 3),
        "coverage": {
            "instants": len(series.t),
            "Ha_initial": round(series.Ha[full[0]], 3) if full else None,
            "Ha_final": round(series.Ha[full[-1]], 3) if full else None,
            "Hr_final": round(series.Hr[full[-1]], 3) if full else None,
            "H_final": round(series.H[full[-1]], 6) if full else None,
            "Ha_max": round(max(series.Ha), 3) if series.Ha else None,
            "planner_Ha_final": round(run.snapshots[-1].Ha, 3) if run.snapshots else None,
        },
        "agreement": agreement(series, run, tolerance) if run.snapshots else None,
        "robots": robots,
        "loop": loop_report(run, ctx) if run.snapshots else None,
        "latency_pose_to_cmd_ms": summary_stats(all_lat, 1e3),
        "latency_capture_to_record_ms": summary_stats(capture_to_record, 1e3),
        "trajectories": trajectories(run, t0),
        "bodies": bodies_report(run, ctx.bodies),
        "trials": trials_from_metadata(run.metadata_records),  # one covfleet.trial record per trial
    }
    return report, run, ctx, series


def analyze_command(args) -> int:
    from services.recorder.trial_window import select_trial, trial_text

    check_options(tolerance=args.tolerance, every=args.every)
    loaded = load_run(args.run, log_salvage=False)  # its warning is printed here, once
    if loaded.salvage is not None and loaded.salvage.warning():
        print(f"covfleet analyze: warning: {loaded.salvage.warning()}", file=sys.stderr)
    trial = None
    if getattr(args, "trial", None):  # one trial's span only (services/recorder/trial_window.py)
        loaded, trial = select_trial(loaded, args.trial)
    report, run, ctx, series = analyze_run(args.run, config=args.config, tolerance=args.tolerance,
                                           every=args.every, run=loaded)
    if trial is not None:
        report["trial"] = trial
    if args.out:
        out = Path(args.out)
        written = write_figures(out, report, run, ctx, series)
        (out / "analysis.json").write_text(json.dumps(report, indent=2) + "\n")
        from services.recorder.report_page import write_report
        written.append(write_report(out, report, run, written))  # report.html, figures embedded
        report["figures"] = [str(p) for p in written]
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(text_report(report))
        if trial is not None:
            print("  " + trial_text(trial))
        if args.out:
            print(f"  wrote {', '.join(report['figures'])} and {Path(args.out) / 'analysis.json'}")
    return 0
