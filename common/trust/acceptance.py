"""Which poses a service takes in: one set of checks shared by the bridge, the planner and
`covfleet analyze` (so the analysis uses only what the services would have used). Pure.

A pose is refused, in this order, when it names a robot the receiver does not handle
(`unknown_robot`), lies outside Ω by more than POSE_OUTSIDE_TOLERANCE (`outside_region`),
has a stamp outside int64 ns or too far in the future (`stamp_out_of_range`, `stamp_future`),
comes sooner than one per frame period would allow (`rate`, when a gate is set), or was made
(by the receiver's clock, common.trust.clock.origin_ns) before the pose already held (`old`).
Times: receive_ns is the receiver's wall clock (ns), mono_s any monotonic clock (s).
"""
from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

from common.trust.clock import RateGate, StampChannel, origin_ns
from common.wire.messages import RobotPose
from common.coverage.planning import POSE_OUTSIDE_TOLERANCE

POSE_REFUSALS = ("unknown_robot", "outside_region", "stamp_out_of_range", "stamp_future", "rate", "old")


@dataclass
class HeldPose:
    pose: RobotPose
    receive_ns: int


class PoseIntake:
    """The newest acceptable pose of each robot, and why the others were refused.

    robots: the ids taken in; region: a common.coverage.region.Region (None: no region check);
    frame_period: s, at most one pose per robot per period on average (None: no gate)."""

    def __init__(self, robots: Collection[str], region, *, future_tolerance: float, clock_window: float,
                 frame_period: float | None = None) -> None:
        self.robots = frozenset(robots)
        self.region = region
        self.channels = {r: StampChannel(future_tolerance, clock_window) for r in self.robots}
        self.gates = {r: RateGate(frame_period) for r in self.robots} if frame_period else {}
        self.held: dict[str, HeldPose] = {}
        self.refused = {k: 0 for k in POSE_REFUSALS}

    def refusal(self, pose: RobotPose, receive_ns: int, mono_s: float) -> str | None:
        """Why `pose` is not taken (one of POSE_REFUSALS), or None when it is now the held one."""
        why = self._check(pose, receive_ns, mono_s)
        if why is not None:
            self.refused[why] += 1
        return why

    def _check(self, pose: RobotPose, receive_ns: int, mono_s: float) -> str | None:
        if pose.robot not in self.robots:
            return "unknown_robot"
        if self.region is not None and self.region.signed_distance((pose.x, pose.y)) < -POSE_OUTSIDE_TOLERANCE:
            return "outside_region"  # not a place this robot can be: a bad message, never a reason to move
        channel = self.channels[pose.robot]
        why = channel.accept(pose.stamp, receive_ns, pose.sent)
        if why is not None:
            return why
        gate = self.gates.get(pose.robot)
        if gate is not None and not gate.admit(mono_s):
            return "rate"
        held = self.held.get(pose.robot)
        if held is not None:
            # both origins by the one estimate at receive_ns (StampChannel.origin asks it each time)
            offset = channel.estimate(receive_ns).offset
            if origin_ns(pose.stamp, receive_ns, offset) < origin_ns(held.pose.stamp, held.receive_ns, offset):
                return "old"
        self.held[pose.robot] = HeldPose(pose, receive_ns)
        return None

    def origin(self, robot: str, now_ns: int) -> int | None:
        """When the held pose of `robot` was captured, by the receiver's clock (ns); None: no pose."""
        held = self.held.get(robot)
        if held is None:
            return None
        return self.channels[robot].origin(held.pose.stamp, held.receive_ns, now_ns)
