"""The lab summary's pose look-ups (services.lab.summary.PoseIndex): by bisection on each robot's
poses sorted by capture stamp, the same answers as the definitions' linear scans, also when a
restarted tracker on another clock left the poses out of stamp order in the recording."""
from __future__ import annotations

import random

from common.runs import RunRecord
from common.wire.messages import RobotPose
from services.lab.summary import PoseIndex

T0 = 1_797_000_000_000_000_000  # ns


def pose(stamp: int, x: float, y: float, theta: float, seq: int, robot: str = "r1") -> RobotPose:
    return RobotPose(stamp=stamp, seq=seq, robot=robot, x=x, y=y, theta=theta, uncertainty=0.03, marker=1)


def newest_by(poses, stamp):
    """The definition: the pose with the greatest capture stamp <= stamp (the later recorded of
    equal stamps), else the earliest captured."""
    before = [(p.stamp, k, p) for k, p in enumerate(poses) if p.stamp <= stamp]
    if before:
        return max(before, key=lambda e: (e[0], e[1]))[2]
    return min(((p.stamp, k, p) for k, p in enumerate(poses)), key=lambda e: (e[0], e[1]))[2]


def planned_by(poses, x, y, stamp):
    same = [p for p in poses if p.x == x and p.y == y]
    if not same:
        return newest_by(poses, stamp)
    before = [(p.stamp, k, p) for k, p in enumerate(same) if p.stamp <= stamp]
    if before:
        return max(before, key=lambda e: (e[0], e[1]))[2]
    return max(((p.stamp, k, p) for k, p in enumerate(same)), key=lambda e: (e[0], e[1]))[2]


def test_a_restarted_tracker_on_a_clock_4_s_ahead_is_answered_by_capture_stamp_not_receipt():
    # recorded in receipt order: 10 poses at 0.1 s steps, then a tracker restarted 4 s ahead,
    # then the old clock again (the restart undone): stamps out of order in the file
    poses = [pose(T0 + k * 10**8, 0.01 * k, 0.0, 0.1 * k, k) for k in range(10)]
    poses += [pose(T0 + 4 * 10**9 + k * 10**8, 0.5, 0.5, 1.0 + 0.01 * k, 100 + k) for k in range(5)]
    poses += [pose(T0 + 15 * 10**8 + k * 10**8, 0.2, 0.01 * k, -0.5 - 0.01 * k, 200 + k) for k in range(5)]
    index = PoseIndex(RunRecord(poses={"r1": poses}))
    # 1.6 s: the second pose of the old clock's return, not the last pose of the shifted run
    # (a bisect on the receipt order would land there: its stamps are not sorted)
    assert index.at("r1", T0 + 16 * 10**8) is poses[16]
    assert index.at("r1", T0 + 45 * 10**8) is poses[14]
    assert index.at("r1", T0 - 1) is poses[0]
    assert index.at("r2", T0) is None
    # the pose a cell at (0.5, 0.5) was planned from, at a snapshot stamped before any of them:
    # the newest with that x, y (the planner's clock behind the tracker's)
    assert index.planned("r1", 0.5, 0.5, T0) is poses[14]
    assert index.planned("r1", 0.5, 0.5, T0 + 42 * 10**8) is poses[12]
    # no pose at that x, y: the newest captured by then
    assert index.planned("r1", 9.0, 9.0, T0 + 5 * 10**8) is poses[5]


def test_index_answers_as_the_linear_definitions_do_on_random_recordings():
    rng = random.Random(7)
    for trial in range(30):
        poses = []
        for k in range(rng.randint(1, 60)):
            stamp = T0 + rng.randint(0, 50) * 10**7  # repeats and disorder
            x, y = rng.choice([(0.0, 0.0), (0.1, 0.0), (0.1, 0.2)]) if rng.random() < 0.6 else (rng.random(), 0.3)
            poses.append(pose(stamp, x, y, rng.uniform(-3, 3), k))
        index = PoseIndex(RunRecord(poses={"r1": poses}))
        for _ in range(40):
            stamp = T0 + rng.randint(-5, 55) * 10**7
            assert index.at("r1", stamp) is newest_by(poses, stamp), trial
            p = rng.choice(poses)
            x, y = (p.x, p.y) if rng.random() < 0.8 else (5.0, 5.0)
            assert index.planned("r1", x, y, stamp) is planned_by(poses, x, y, stamp), trial
