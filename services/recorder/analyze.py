"""`covfleet analyze RUN.mcap`: what happened in a recorded run, recomputed from its poses.

- H, H_r, H_a over time recomputed with the core (common.laws.coverage_step) from the recorded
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
"""
from __future__ import annotations

import bisect
import json
import math
import statistics
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from services.lab.runfile import RunRecord, lab_info_metadata, load_run

DEFAULT_TOLERANCE = 1.0   # percentage points of H_a / H_r before a disagreement is flagged
STOP_SPEED = 1e-9         # |v|, |ω| below this: the command is a stop


class AnalysisError(ValueError):
    """The run cannot be analysed (no region, no poses); the message says what is missing."""


@dataclass(frozen=True)
class RobotInfo:
    """A robot as analysis needs it: sensing radius R and uncertainty r (m)."""

    id: str
    sensing_radius: float
    uncertainty: float
    pattern: Any = None        # common.specs pattern spec (anisotropic scheme) or None


@dataclass
class RunContext:
    """What the recording itself does not say: the region, the robots, the planner's settings."""

    region_vertices: list[tuple[float, float]]
    robots: dict[str, RobotInfo]
    scheme: str = "awgv"
    period: float = 0.1          # s, planner period T_s
    pose_timeout: float = 0.5    # s, a pose older than this is stale (robot held)
    source: str = ""             # where this came from (for the report)
    density_spec: Any = None     # common.specs.DensitySpec; None = φ ≡ 1 (what the lab's planner uses)
    # the bridges' acceptance rules (common.acceptance): poses they would have refused are dropped
    future_tolerance: float = 5.0  # s
    clock_window: float = 5.0      # s
    frame_period: float | None = None  # s, at most one pose per robot per frame period (a lab's tracker)

    def density(self):
        from common.density import density_from_spec

        return density_from_spec(self.density_spec)

    def region(self):
        from common.region import make_region

        return make_region(self.region_vertices)

    def to_json(self) -> dict:
        doc = {"region": [list(v) for v in self.region_vertices],
               "robots": [{"id": r.id, "sensing_radius": r.sensing_radius, "uncertainty": r.uncertainty,
                           **({"pattern": r.pattern.model_dump(mode="json")} if r.pattern is not None else {})}
                          for r in self.robots.values()],
               "scheme": self.scheme, "period": self.period, "pose_timeout": self.pose_timeout}
        if self.density_spec is not None:
            doc["density"] = self.density_spec.model_dump(mode="json")
        return doc


def context_from_lab(lab, source: str = "") -> RunContext:
    """A RunContext from a common.lab.LabConfig."""
    robots = {r.id: RobotInfo(r.id, r.sensing_radius, r.uncertainty, r.pattern) for r in lab.robots}
    return RunContext(region_vertices=[tuple(v) for v in lab.region_polygon().polygon.exterior.coords[:-1]],
                      robots=robots, scheme=lab.planner.scheme, period=lab.planner.period,
                      pose_timeout=lab.planner.pose_timeout, source=source,
                      future_tolerance=lab.bridge.future_tolerance, clock_window=lab.bridge.clock_window,
                      frame_period=1.0 / lab.tracker.fps)


def context_from_metadata(info: dict, source: str = "") -> RunContext:
    """A RunContext from the `covfleet.lab` metadata JSON (see RunContext.to_json)."""
    from pydantic import TypeAdapter

    from common.specs import DensitySpec, SensingPatternSpec

    try:
        patterns = TypeAdapter(SensingPatternSpec)
        robots = {str(r["id"]): RobotInfo(str(r["id"]), float(r["sensing_radius"]), float(r.get("uncertainty", 0.0)),
                                          patterns.validate_python(r["pattern"]) if r.get("pattern") else None)
                  for r in info["robots"]}
        density = TypeAdapter(DensitySpec).validate_python(info["density"]) if info.get("density") else None
        return RunContext(region_vertices=[(float(x), float(y)) for x, y in info["region"]], robots=robots,
                          scheme=str(info.get("scheme", "awgv")), period=float(info.get("period", 0.1)),
                          pose_timeout=float(info.get("pose_timeout", 0.5)), source=source, density_spec=density)
    except (KeyError, TypeError, ValueError) as exc:  # pydantic's ValidationError is a ValueError
        raise AnalysisError(f"{source}: covfleet.lab metadata is malformed ({exc!r})") from None


def find_context(path: str | Path, run: RunRecord, config: str | None = None) -> RunContext:
    """The run's context: --config, else the file's covfleet.lab metadata, else lab.toml beside it."""
    from common.lab import LabConfigError, load_lab

    if config:
        try:
            return context_from_lab(load_lab(config), source=str(config))
        except LabConfigError as exc:
            raise AnalysisError(str(exc)) from None
    info = lab_info_metadata(run)
    if info is not None:
        return context_from_metadata(info, source=f"{path} (covfleet.lab metadata)")
    beside = Path(path).resolve().parent / "lab.toml"
    if beside.exists():
        try:
            return context_from_lab(load_lab(beside), source=str(beside))
        except LabConfigError as exc:
            raise AnalysisError(f"{exc} (pass --config LAB.toml to use another lab file)") from None
    raise AnalysisError(f"{path}: the recording does not say which region and robots it ran on; pass "
                        f"--config LAB.toml (the lab file of the run)")


# ---------------------------------------------------------------------------------------------
# What the services would have accepted, and whether the file agrees with itself
# ---------------------------------------------------------------------------------------------
def accepted_poses(run: RunRecord, ctx: RunContext) -> tuple[RunRecord, dict[str, int]]:
    """The run with only the poses a bridge would have taken (common.acceptance.PoseIntake, the
    recorder's receive time as the receive time), and the refused ones counted by kind."""
    from dataclasses import replace

    from common.acceptance import PoseIntake

    intake = PoseIntake(ctx.robots, ctx.region(), future_tolerance=ctx.future_tolerance,
                        clock_window=ctx.clock_window, frame_period=ctx.frame_period)
    merged = sorted(((lt, k, p) for rid, ps in run.poses.items()
                     for k, (p, lt) in enumerate(zip(ps, run.pose_log_times.get(rid, [])))),
                    key=lambda e: (e[0], e[1]))
    poses: dict[str, list] = {}
    times: dict[str, list[int]] = {}
    for lt, _k, p in merged:
        if intake.refusal(p, lt, lt / 1e9) is None:
            poses.setdefault(p.robot, []).append(p)
            times.setdefault(p.robot, []).append(lt)
    dropped = {k: v for k, v in intake.refused.items() if v}
    return replace(run, poses=poses, pose_log_times=times), dropped


def statistics_warnings(path: str | Path, run: RunRecord) -> list[str]:
    """Where the file's own MCAP statistics (message count, per-channel counts, time span) and the
    messages it holds disagree. A salvaged file has no statistics: nothing to compare."""
    if run.salvage is not None and not run.salvage.complete:
        return []
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            counts: dict[int, int] = {}
            first = last = None
            for _schema, channel, message in reader.iter_messages():
                counts[channel.id] = counts.get(channel.id, 0) + 1
                first = message.log_time if first is None else min(first, message.log_time)
                last = message.log_time if last is None else max(last, message.log_time)
    except Exception as exc:  # the file read before; a summary the library cannot parse is itself a finding
        return [f"cannot compare the file's statistics with its messages: {exc}"]
    st = summary.statistics if summary is not None else None
    if st is None:
        return ["the file has no statistics record"]
    out = []
    total = sum(counts.values())
    if st.message_count != total:
        out.append(f"statistics say {st.message_count} messages, the file holds {total}")
    if run.messages + run.undecodable != total:
        out.append(f"{total} messages in the file, {run.messages + run.undecodable} read back")
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    for cid in sorted(set(st.channel_message_counts) | set(counts)):
        said, held = st.channel_message_counts.get(cid, 0), counts.get(cid, 0)
        if said != held:
            out.append(f"channel {topics.get(cid, cid)}: statistics say {said} messages, the file holds {held}")
    if total and (st.message_start_time != first or st.message_end_time != last):
        out.append(f"statistics span {st.message_start_time}..{st.message_end_time} ns, the messages {first}..{last} ns")
    return out


# ---------------------------------------------------------------------------------------------
# Pure statistics helpers
# ---------------------------------------------------------------------------------------------
def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0-100) by linear interpolation; NaN for no values."""
    if not values:
        return math.nan
    s = sorted(values)
    pos = (len(s) - 1) * q / 100.0
    lo = int(math.floor(pos))
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def summary_stats(values: Sequence[float], scale: float = 1.0, digits: int = 3) -> dict:
    """count, mean, median, p90, p99, max of values*scale (None entries when empty)."""
    if not values:
        return {"count": 0, "mean": None, "median": None, "p90": None, "p99": None, "max": None}
    v = [x * scale for x in values]
    r = lambda x: round(float(x), digits)  # noqa: E731
    return {"count": len(v), "mean": r(statistics.fmean(v)), "median": r(percentile(v, 50)),
            "p90": r(percentile(v, 90)), "p99": r(percentile(v, 99)), "max": r(max(v))}


def rate_hz(stamps_ns: Sequence[int]) -> float:
    """Messages per second over the span of the stamps (0 for fewer than two)."""
    if len(stamps_ns) < 2 or stamps_ns[-1] <= stamps_ns[0]:
        return 0.0
    return (len(stamps_ns) - 1) / ((stamps_ns[-1] - stamps_ns[0]) / 1e9)


def gaps(stamps_ns: Sequence[int], threshold: float, t0_ns: int) -> list[tuple[float, float]]:
    """(start s from t0, length s) of every interval between consecutive stamps longer than threshold s."""
    out = []
    for a, b in zip(stamps_ns, stamps_ns[1:]):
        dt = (b - a) / 1e9
        if dt > threshold:
            out.append((round((a - t0_ns) / 1e9, 3), round(dt, 3)))
    return out


def path_length(points: Sequence[tuple[float, float]]) -> float:
    """Sum of the straight segments between consecutive points (m)."""
    return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(points, points[1:])))


def stopped_time(commands, cap: float) -> dict[str, float]:
    """Seconds spent under zero-velocity commands, by reason.

    Each command holds until the next one (at most `cap` s: the bridge's watchdog would have
    stopped the robot anyway, and a gap is not time the bridge chose to stop)."""
    out: dict[str, float] = {}
    for a, b in zip(commands, commands[1:]):
        if abs(a.v) <= STOP_SPEED and abs(a.omega) <= STOP_SPEED:
            out[a.reason] = out.get(a.reason, 0.0) + min((b.stamp - a.stamp) / 1e9, cap)
    return {k: round(v, 3) for k, v in sorted(out.items(), key=lambda kv: -kv[1])}


# ---------------------------------------------------------------------------------------------
# Coverage recomputed from poses
# ---------------------------------------------------------------------------------------------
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
    from common.laws import coverage_step

    region = ctx.region()
    density = ctx.density()
    series = CoverageSeries()
    for stamp in instants_ns:
        poses = latest_poses_at(run, stamp, ctx.pose_timeout)
        ids = sorted(i for i in poses if i in ctx.robots)
        H = Hr = Ha = 0.0
        if ids:
            agents = [_agent(ctx.robots[i], poses[i]) for i in ids]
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


def _agent(info: RobotInfo, pose):
    from common.cells import Agent

    pattern = None
    if info.pattern is not None:
        from common.patterns import pattern_from_spec

        pattern = pattern_from_spec(info.pattern)
    return Agent(id=info.id, position=(pose.x, pose.y), heading=pose.theta, sensing_radius=info.sensing_radius,
                 uncertainty=info.uncertainty, pattern=pattern)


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


# ---------------------------------------------------------------------------------------------
# The whole analysis
# ---------------------------------------------------------------------------------------------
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
    from common.messages import TruePoses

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
        # poses the services would have refused (common.acceptance), left out of everything below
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
    }
    return report, run, ctx, series


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------
def configuration_at(ctx: RunContext, positions: dict[str, tuple[float, float, float]]):
    """services.figures.Configuration of the robots at `positions`, cells recomputed by the core."""
    from common.laws import coverage_step
    from services.figures import configuration_of

    ids = sorted(positions)
    agents = [_agent(ctx.robots[i], _Pose(*positions[i])) for i in ids]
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
    return "\n".join(lines)


def analyze_command(args) -> int:
    from services.cli import UsageError
    from services.lab.runfile import NotMcapError
    from services.recorder.trial_window import TrialNotFound, select_trial, trial_text

    try:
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
    except (NotMcapError, AnalysisError, TrialNotFound) as exc:
        raise UsageError(str(exc)) from None
    if args.out:
        out = Path(args.out)
        written = write_figures(out, report, run, ctx, series)
        (out / "analysis.json").write_text(json.dumps(report, indent=2) + "\n")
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
