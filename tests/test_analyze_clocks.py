"""`covfleet analyze`'s path length across tracker restarts on shifted clocks (test_time_trust's
situation, without the lab): the poses are taken in the order the recorder received them,
through the bridges' own intake, so a restarted tracker whose clock runs 2 s ahead adds no
zig-zag between the two clocks. (The excess test_time_trust once saw was that module's flood of
valid rogue poses, docs/status.md; this pins what a stamp order would have done.)"""
from __future__ import annotations

import math

from common.runs import RunRecord
from common.wire.messages import RobotPose
from services.recorder.analyze import robot_report
from services.recorder.checks import accepted_poses
from services.recorder.context import RobotInfo, RunContext
from services.recorder.stats import path_length

T0 = 1_797_000_000_000_000_000  # ns, true time
FPS = 15.0
SPEED = 0.1  # m/s along +x


def recorded_run() -> tuple[RunRecord, float]:
    """r1 drives along y = 0 at SPEED for 8 s; tracker A (true clock) sees it for 0-2 s, is
    killed, tracker B (clock 2 s ahead) for 2.5-4 s, killed, tracker C (true clock) for 4.5-8 s.
    Every pose is received 30 ms after its capture (true time). Returns the run and r1's true
    path length (m) between its first and last pose."""
    poses, log_times = [], []
    for t_from, t_to, shift in ((0.0, 2.0, 0.0), (2.5, 4.0, 2.0), (4.5, 8.0, 0.0)):
        for k in range(int((t_to - t_from) * FPS)):
            t = t_from + k / FPS
            capture = T0 + int(t * 1e9)
            poses.append(RobotPose(stamp=capture + int(shift * 1e9), seq=len(poses), robot="r1", x=-0.5 + SPEED * t,
                                   y=0.0, theta=0.0, uncertainty=0.03, marker=1))
            log_times.append(capture + 30_000_000)
    return RunRecord(poses={"r1": poses}, pose_log_times={"r1": log_times}), poses[-1].x - poses[0].x


def context() -> RunContext:
    return RunContext(region_vertices=[(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)],
                      robots={"r1": RobotInfo("r1", sensing_radius=0.5, uncertainty=0.03)}, frame_period=1 / FPS)


def test_a_tracker_restarted_on_a_clock_2_s_ahead_adds_no_path():
    run, true_length = recorded_run()
    ctx = context()
    taken, dropped = accepted_poses(run, ctx)
    report = robot_report(taken, "r1", T0, ctx)
    kept = taken.poses["r1"]
    # the straight track's length between the first and the last pose taken: no zig-zag
    assert report["distance_m"] == round(kept[-1].x - kept[0].x, 4), (report["distance_m"], dropped)
    assert report["distance_m"] <= true_length + 1e-9
    # the first tracker's and the last one's poses are taken (the shifted clock's old poses
    # refused as old for a while after the restart back, as the bridges do: clock_window)
    assert kept[0] is run.poses["r1"][0] and kept[-1] is run.poses["r1"][-1], dropped
    # ordered by stamp instead, the recorded poses would zig-zag: B's (stamps 4.5-6 s) lie
    # among C's of 4.5-6 s, 0.2 m behind them
    recorded = run.poses["r1"]
    by_stamp = path_length([(p.x, p.y) for p in sorted(recorded, key=lambda p: p.stamp)])
    by_receipt = path_length([(p.x, p.y) for p in recorded])
    assert by_receipt <= true_length + 1e-9 and by_stamp > by_receipt + 1.0, (by_stamp, by_receipt)
    assert math.isclose(true_length, SPEED * 7.9, rel_tol=1e-9)  # the last pose at 4.5 + 51 / FPS s
