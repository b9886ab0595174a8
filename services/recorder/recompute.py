"""H, H_r, H_a over a run recomputed with the core from the recorded poses, its agreement with the
planner's snapshots, and the tracker's error against the simulator's truth (floor frame, m)."""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

from common.runs import RunRecord

from services.recorder.context import RobotInfo, RunContext
from services.recorder.stats import summary_stats

@dataclass
class CoverageSeries:
    """H, H_r, H_a (percent) recomputed from poses at instants t (s from the run's start)."""

    t: list[float] = field(default_factory=list)
    stamps: list[int] = field(default_factory=list)       # ns, wall clock of each instant
    robots: list[list[str]] = field(default_factory=list)  # ids used at each instant
    positions: list[dict[str, tuple[float, float, float]]] = field(default_factory=list)
    H: list[float] = field(default_factory=list)
    Hr: list[float] = field(default_factory=list)
    Ha: list[float] = field(default_factory=list)


def latest_poses_at(run: RunRecord, stamp_ns: int, pose_timeout: float) -> dict[str, Any]:
    """Per robot, the newest pose the bus had delivered by `stamp_ns` (recorder receive time) and
    captured at most pose_timeout s before it; robots with none are left out (held)."""
    out = {}
    limit = int(pose_timeout * 1e9)
    for rid, poses in run.poses.items():
        times = run.pose_log_times.get(rid, [])
        k = bisect.bisect_right(times, stamp_ns) - 1
        # log times come from one recorder clock and are ordered; take the newest delivered one
        if k >= 0 and stamp_ns - poses[k].stamp <= limit:
            out[rid] = poses[k]
    return out


def recompute_coverage(run: RunRecord, ctx: RunContext, instants_ns: Sequence[int], t0_ns: int) -> CoverageSeries:
    """The core's H, H_r, H_a at each instant from the latest fresh recorded poses."""
    from common.coverage.laws import coverage_step

    region = ctx.region()
    density = ctx.density()
    series = CoverageSeries()
    for stamp in instants_ns:
        poses = latest_poses_at(run, stamp, ctx.pose_timeout)
        ids = sorted(i for i in poses if i in ctx.robots)
        H = Hr = Ha = 0.0
        if ids:
            agents = [agent_at(ctx.robots[i], poses[i], ctx.scheme) for i in ids]
            state = coverage_step(ctx.scheme, region, agents, density)  # type: ignore[arg-type]
            H, Hr, Ha = float(state.H), float(state.Hr), float(state.Ha)
        series.t.append(round((stamp - t0_ns) / 1e9, 4))
        series.stamps.append(stamp)
        series.robots.append(ids)
        series.positions.append({i: (poses[i].x, poses[i].y, poses[i].theta) for i in ids})
        series.H.append(H)
        series.Hr.append(Hr)
        series.Ha.append(Ha)
    return series


def agent_at(info: RobotInfo, pose, scheme: str):
    from common.files.agents import build_agent

    return build_agent(info, scheme, (pose.x, pose.y), pose.theta)  # type: ignore[arg-type]


def agreement(series: CoverageSeries, run: RunRecord, tolerance: float) -> dict:
    """Recomputed H_a/H_r against the planner's snapshots at the same instants (series built on
    the snapshots' stamps): differences and the instants beyond `tolerance` percentage points."""
    by_stamp = {s.stamp: s for s in run.snapshots}
    diffs_a, diffs_r, flagged = [], [], []
    for t, stamp, ids, Ha, Hr in zip(series.t, series.stamps, series.robots, series.Ha, series.Hr):
        snap = by_stamp.get(stamp)
        if snap is None:
            continue
        active = sorted(c.robot for c in snap.robots if not c.held)
        da, dr = Ha - snap.Ha, Hr - snap.Hr
        diffs_a.append(abs(da))
        diffs_r.append(abs(dr))
        if abs(da) > tolerance or abs(dr) > tolerance or active != ids:
            flagged.append({"t": t, "seq": snap.seq, "Ha_planner": round(snap.Ha, 3), "Ha_recomputed": round(Ha, 3),
                            "Hr_planner": round(snap.Hr, 3), "Hr_recomputed": round(Hr, 3),
                            "robots_planner": active, "robots_recomputed": ids})
    return {"tolerance": tolerance, "compared": len(diffs_a),
            "Ha_abs_diff": summary_stats(diffs_a), "Hr_abs_diff": summary_stats(diffs_r),
            "disagreements": len(flagged), "flagged": flagged[:50],
            "agree": not flagged}


def run_start_ns(run: RunRecord) -> int:
    """The earliest stamp among poses, commands and snapshots (ns): t = 0 of the report."""
    starts = [p[0].stamp for p in run.poses.values() if p] + [c[0].stamp for c in run.commands.values() if c]
    if run.snapshots:
        starts.append(run.snapshots[0].stamp)
    return min(starts) if starts else 0


def analysis_instants(run: RunRecord, ctx: RunContext, every: int = 1) -> list[int]:
    """Where to recompute: each snapshot's stamp (so the planner can be compared), else a grid of
    the planner period over the poses' span."""
    if run.snapshots:
        return [s.stamp for s in run.snapshots][::max(1, every)]
    stamps = sorted(p.stamp for ps in run.poses.values() for p in ps)
    if not stamps:
        return []
    step = int(ctx.period * 1e9 * max(1, every))
    return list(range(stamps[0], stamps[-1] + 1, step))


def true_tracks(run: RunRecord) -> dict[str, list[tuple[int, float, float]]]:
    """Per robot (stamp ns, x, y) from the simulator's TruePoses, when the run recorded them."""
    from common.wire.messages import TruePoses

    out: dict[str, list[tuple[int, float, float]]] = {}
    for _, msg in run.other:
        if isinstance(msg, TruePoses):
            for p in msg.poses:
                out.setdefault(p.robot, []).append((msg.stamp, p.x, p.y))
    for track in out.values():
        track.sort()
    return out


def tracking_errors(poses, truth: list[tuple[int, float, float]]) -> list[float]:
    """‖pose − truth‖ (m) for each measured (not predicted) pose, truth interpolated linearly
    at the pose's capture stamp; poses outside the truth's time span are skipped."""
    if len(truth) < 2:
        return []
    stamps = [t for t, _, _ in truth]
    out = []
    for p in poses:
        if p.predicted or not stamps[0] <= p.stamp <= stamps[-1]:
            continue
        k = min(max(bisect.bisect_right(stamps, p.stamp) - 1, 0), len(truth) - 2)
        (ta, xa, ya), (tb, xb, yb) = truth[k], truth[k + 1]
        w = (p.stamp - ta) / (tb - ta) if tb > ta else 0.0
        out.append(math.hypot(p.x - (xa + w * (xb - xa)), p.y - (ya + w * (yb - ya))))
    return out
