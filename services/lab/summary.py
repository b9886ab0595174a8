"""After a loopback run: summary.json (with the post-run check of the cells) and figure.png,
both from the recorded run.mcap, not from the live monitor."""
from __future__ import annotations

import bisect
import json
from pathlib import Path

from services.lab.supervisor import LabStartError
from services.recorder.contacts import bodies_report


def summarise(out_dir: Path, lab, *, duration: float, converged: bool, exit_codes: dict,
              restarts: dict[str, int] | None = None, restart_events: list[dict] | None = None,
              recordings: list[str] | None = None, figure: bool = True) -> dict:
    """summary.json and figure.png from the recorded run (not from the live monitor).
    figure=False: no figure.png (a stale one is removed, so it cannot pass for this run's);
    drawing it costs 2-3.4 CPU s (matplotlib's import and the drawing), which a test that
    checks only the summary need not pay."""
    from common.runs import load_run

    mcap_path = out_dir / "run.mcap"
    if not mcap_path.exists():
        raise LabStartError(f"{mcap_path} was not written (recorder exit status {exit_codes.get('recorder')})")
    run = load_run(mcap_path)
    snaps = [s for s in run.snapshots if s.robots and not any(r.held for r in s.robots)]
    if not snaps:
        raise LabStartError(f"{mcap_path}: no coverage snapshot with every robot tracked was recorded")
    first, last = snaps[0], snaps[-1]
    index = PoseIndex(run)
    headings = {c.robot: index.planned(c.robot, c.x, c.y, last.stamp).theta
                for c in last.robots if run.poses.get(c.robot)}
    inside = guaranteed_disks_inside_cells(lab, last, headings)
    summary = {
        "Ha_initial": round(first.Ha, 3), "Ha_final": round(last.Ha, 3), "Hr_final": round(last.Hr, 3),
        "converged": bool(converged), "robots": len(lab.robots), "duration_s": round(duration, 2),
        "guaranteed_disks_inside_cells": inside, "plan_rounds": last.plan_round,
        "messages_recorded": run.messages, "exit_codes": exit_codes,
        "restarts": dict(restarts or {}), "restart_events": list(restart_events or []),
    }
    bodies = bodies_report(run, {r.id: r.body.body() for r in lab.robots})
    summary["contacts"] = bodies["contacts"]
    summary["closest_approach_m"] = bodies["closest_approach_m"]
    if recordings and len(recordings) > 1:  # a restarted recorder: the run continues in these files
        summary["recordings"] = recordings
    if first.scheme == "anisotropic":  # the robots turn: where they pointed, and where they were told to
        summary["scheme"] = first.scheme
        summary["Hr_initial"] = round(first.Hr, 3)
        summary["headings_deg"] = heading_summary(run, first, last, index)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if figure:
        lab_figure(out_dir / "figure.png", lab, run, first, last, index)
    else:
        (out_dir / "figure.png").unlink(missing_ok=True)
    return summary


class PoseIndex:
    """A run's recorded poses per robot sorted by capture stamp (ns), and per robot and exact
    (x, y) (m, floor frame), for `at` and `planned` by bisection: the summary asks once per
    robot and snapshot it shows, and a long run records tens of thousands of poses per robot.
    Poses with equal stamps keep their recorded (receipt) order."""

    def __init__(self, run) -> None:
        self._by_robot: dict[str, tuple[list[int], list]] = {}
        self._by_point: dict[tuple[str, float, float], tuple[list[int], list]] = {}
        for robot, poses in run.poses.items():
            ordered = sorted(poses, key=lambda p: p.stamp)  # stable: receipt order within a stamp
            self._by_robot[robot] = ([p.stamp for p in ordered], ordered)
            for p in ordered:
                stamps, same = self._by_point.setdefault((robot, p.x, p.y), ([], []))
                stamps.append(p.stamp)
                same.append(p)

    def at(self, robot: str, stamp: int):
        """The robot's newest pose captured at or before `stamp` (ns), else its first; None: no pose."""
        stamps, poses = self._by_robot.get(robot, ([], []))
        if not poses:
            return None
        return poses[max(bisect.bisect_right(stamps, stamp) - 1, 0)]

    def planned(self, robot: str, x: float, y: float, stamp: int):
        """The recorded pose a snapshot's cell was computed from: the robot's pose with exactly the
        cell's x, y (m, floor frame), newest captured at or before `stamp` (ns), else the newest
        such (the planner's clock may run behind the tracker's); with none, `at`. The newest
        pose captured by `stamp` is not always it: on a loaded machine a pose can reach the
        planner after a newer snapshot, and a turning robot's heading then differs by degrees."""
        stamps, same = self._by_point.get((robot, x, y), ([], []))
        if same:
            k = bisect.bisect_right(stamps, stamp) - 1
            return same[k] if k >= 0 else same[-1]
        return self.at(robot, stamp)


def heading_summary(run, first, last, index: PoseIndex | None = None) -> dict[str, dict[str, float | None]]:
    """Per robot, degrees in the floor frame: tracked heading at the first and last snapshot,
    and the heading of the planner's last target (None for a point target)."""
    import math

    from common.wire.messages import Target

    index = index or PoseIndex(run)
    targets = {}
    for _rec, msg in run.other:
        if isinstance(msg, Target):
            targets[msg.robot] = msg
    out = {}
    for c in last.robots:
        start, end = index.at(c.robot, first.stamp), index.at(c.robot, last.stamp)
        t = targets.get(c.robot)
        deg = lambda a: None if a is None else round(math.degrees(a), 2)  # noqa: E731
        out[c.robot] = {"start": deg(start.theta if start else None), "end": deg(end.theta if end else None),
                        "target": deg(t.heading if t is not None else None)}
    return out


def guaranteed_disks_inside_cells(lab, snapshot, headings: dict[str, float] | None = None) -> dict[str, bool]:
    """Per robot: does the region it is sure to sense lie in its own cell, recomputed with the
    core from the snapshot's poses under the snapshot's scheme? AWGV: the guaranteed disk
    S_i^g (radius R_i − r_i) in G_i; power: the sensing disk S_i in P_i; anisotropic: the
    placed pattern S_i in W_i (sensed by i alone), at `headings` (rad; the snapshot has none).
    The summary key keeps its first (AWGV) name."""
    from shapely import Point

    from common.coverage.laws import coverage_step
    from common.files.agents import build_agent

    region = lab.region_polygon()
    robots = {r.id: r for r in lab.robots}
    scheme = snapshot.scheme
    headings = headings or {}
    agents = [build_agent(robots[c.robot], scheme, (c.x, c.y), headings.get(c.robot, 0.0)) for c in snapshot.robots]
    state = coverage_step(scheme, region, agents)
    out = {}
    for k, a in enumerate(agents):
        if scheme == "anisotropic" and a.pattern is not None:
            sensed, cell = a.pattern.placed(a.position, a.heading), state.cells[k]
        elif scheme == "anisotropic":
            sensed, cell = Point(a.position).buffer(a.sensing_radius, quad_segs=64), state.cells[k]
        else:
            radius = a.guaranteed_radius if scheme == "awgv" else a.sensing_radius
            sensed, cell = Point(a.position).buffer(radius, quad_segs=64), state.full_cells[k]
        out[a.id] = bool(sensed.difference(cell).area <= 1e-4 * sensed.area)
    return out


def _configuration(lab, snap, index: PoseIndex | None = None):
    import numpy as np
    from shapely import Point

    from common.wire.rings import rings_polygon
    from services.figures import Configuration

    robots = {r.id: r for r in lab.robots}
    if snap.scheme == "anisotropic" and index is not None:
        # the patterns placed at the tracked headings, with arrows: what the rotation law turns
        from common.files.agents import build_agent

        headings = np.array([getattr(index.planned(c.robot, c.x, c.y, snap.stamp), "theta", 0.0)
                             for c in snap.robots])
        agents = [build_agent(robots[c.robot], snap.scheme, (c.x, c.y), h) for c, h in zip(snap.robots, headings)]
        return Configuration(positions=np.array([[c.x, c.y] for c in snap.robots]),
                             cells=[rings_polygon(c.cell) for c in snap.robots],
                             sensing=[a.pattern.placed(a.position, a.heading) if a.pattern is not None
                                      else Point(a.position).buffer(a.sensing_radius, quad_segs=32) for a in agents],
                             headings=headings)
    return Configuration(
        positions=np.array([[c.x, c.y] for c in snap.robots]),
        cells=[rings_polygon(c.cell) for c in snap.robots],
        sensing=[Point(c.x, c.y).buffer(robots[c.robot].sensing_radius, quad_segs=32) for c in snap.robots],
        uncertainty=np.array([robots[c.robot].uncertainty for c in snap.robots]),
    )


def lab_figure(path: Path, lab, run, first, last, index: PoseIndex | None = None) -> Path:
    """The chapter's four panels for a lab run: start, trajectories (tracked poses), end, H_a/H_r."""
    import numpy as np

    from services.figures import coverage_figure

    index = index or PoseIndex(run)
    ids = [c.robot for c in first.robots]
    t0 = first.stamp
    # trajectories sampled on the snapshots' clock from each snapshot's robot positions
    traj, times, ha, hr = [], [], [], []
    for s in run.snapshots:
        if s.stamp < t0:
            continue
        pos = {c.robot: (c.x, c.y) for c in s.robots}
        if all(i in pos for i in ids):
            traj.append([pos[i] for i in ids])
        times.append((s.stamp - t0) / 1e9)
        ha.append(s.Ha)
        hr.append(s.Hr)
    return coverage_figure(path, lab.region_polygon(), np.array(traj), _configuration(lab, first, index),
                           _configuration(lab, last, index), np.array(times), np.array(ha), np.array(hr),
                           title=f"covfleet loopback lab: {len(ids)} robots, {first.scheme}")
