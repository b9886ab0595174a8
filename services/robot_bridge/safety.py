"""What a bridge commands, and why: the safety rules around the feedback law (pure, no I/O).

Rules, in order (spec system.md "Time and safety rules"):
1. fleet e-stop engaged                    -> zero, reason "estop"
2. no pose yet / pose older than pose_timeout (by its capture stamp) -> zero, "no_pose" / "stale_pose"
3. no target yet / target older than target_timeout or past valid_until -> zero, "no_target" / "stale_target"
4. target outside the region shrunk by r   -> zero, "region" (the planner never sends one; refuse it)
5. within the arrival tolerance            -> zero, "arrived" (a pose target, one with a heading:
   within its heading_tolerance too; at the point but off the heading -> turn in place, "turn")
6. otherwise the chapter's feedback law, its speeds capped so the robot can stop on the
   target at its own decelerations, applied to the pose predicted to now: the camera's
   pose is from its capture time, typically 50-150 ms ago, and the robot has moved since at
   the speeds its own SIPs report; without this the law, which assumes the robot reaches the
   target in one period T_s, overshoots by the latency and the robots circle their targets.
   If the next period's motion would take the robot
   out of Ω (or further out), the forward speed is cut to zero and only turning is kept ("region").
Times are wall-clock nanoseconds (time.time_ns()), matching the message stamps.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import shapely

from common.lab import BridgeSection
from common.messages import EStop, RobotPose, Target
from common.planning import ARRIVAL_TOLERANCE, POSE_OUTSIDE_TOLERANCE
from common.region import Region
from services.robot_bridge.feedback import braking_limit, feedback_law, heading_error, pose_target_law, wrap_angle


@dataclass(frozen=True)
class DriveDecision:
    v: float                 # m/s
    omega: float             # rad/s
    reason: str              # a common.messages.CommandReason
    pose_stamp: int | None = None
    target_seq: int | None = None


class BridgeController:
    """Holds the newest pose, target and e-stop of one robot and decides its command."""

    def __init__(self, robot_id: str, region: Region | None, uncertainty: float,
                 settings: BridgeSection, *, arrival_tolerance: float = ARRIVAL_TOLERANCE) -> None:
        self.robot_id = robot_id
        self.region = region
        # targets must lie in Ω ⊖ disk(r) (17); a micrometre of slack absorbs float rounding
        self.target_area = region.shrunk(uncertainty).buffer(1e-6) if region is not None else None
        if self.target_area is not None:
            shapely.prepare(self.target_area)  # one covers() per command
        self.settings = settings
        self.arrival_tolerance = arrival_tolerance
        # the robot's decelerations (m/s², rad/s²): the law's speed is capped so it can stop on
        # the target (see feedback.braking_limit); the bridge sets them from the CONFIGpac
        self.decel: float | None = settings.decel
        self.rot_decel: float | None = settings.rot_decel
        self.pose: RobotPose | None = None
        self.target: Target | None = None
        self.estop: EStop | None = None
        self.rejected = {"pose_wrong_robot": 0, "target_wrong_robot": 0, "pose_old": 0, "target_old": 0,
                         "target_outside_region": 0, "pose_outside_region": 0, "target_bad_heading": 0}
        self._at_point: tuple[float, float] | None = None  # pose target whose point was reached (x, y)

    def on_pose(self, pose: RobotPose) -> bool:
        """Keep the pose if it is this robot's and newer than the one held; True if kept."""
        if pose.robot != self.robot_id:
            self.rejected["pose_wrong_robot"] += 1
            return False
        if self.pose is not None and pose.stamp < self.pose.stamp:
            self.rejected["pose_old"] += 1
            return False
        if self.region is not None and self.region.signed_distance((pose.x, pose.y)) < -POSE_OUTSIDE_TOLERANCE:
            # not a place this robot can be: a bad message, never a reason to move
            self.rejected["pose_outside_region"] += 1
            return False
        self.pose = pose
        return True

    def on_target(self, target: Target) -> bool:
        if target.robot != self.robot_id:
            self.rejected["target_wrong_robot"] += 1
            return False
        if self.target is not None and target.stamp < self.target.stamp:
            self.rejected["target_old"] += 1
            return False
        if target.heading is not None and not _usable_heading(target):
            # the wire model refuses these; a target built in-process without validation must not drive
            self.rejected["target_bad_heading"] += 1
            return False
        self.target = target
        return True

    def on_estop(self, estop: EStop) -> None:
        if self.estop is None or estop.stamp >= self.estop.stamp:
            self.estop = estop

    def decide(self, now_ns: int, velocity: tuple[float, float] | None = None) -> DriveDecision:
        """The command for now. velocity: the robot's measured (v m/s, ω rad/s), used to
        predict the pose from its capture time to now (None: use the pose as it is)."""
        pose, target = self.pose, self.target
        pose_stamp = pose.stamp if pose else None
        target_seq = target.seq if target else None

        def stop(reason: str) -> DriveDecision:
            return DriveDecision(0.0, 0.0, reason, pose_stamp, target_seq)

        if self.estop is not None and self.estop.engaged:
            return stop("estop")
        if pose is None:
            return stop("no_pose")
        if now_ns - pose.stamp > self.settings.pose_timeout * 1e9:
            return stop("stale_pose")
        if target is None:
            return stop("no_target")
        if now_ns - target.stamp > self.settings.target_timeout * 1e9 or now_ns > target.valid_until:
            return stop("stale_target")
        if self.target_area is not None and not self.target_area.covers(shapely.Point(target.x, target.y)):
            self.rejected["target_outside_region"] += 1
            return stop("region")
        x, y, theta = predict_pose(pose, now_ns, velocity, self.settings.pose_timeout)
        reason = "drive"
        if target.heading is not None:
            v, omega, reason = self._pose_target(target, (x, y, theta))
            if reason == "arrived":
                return stop("arrived")
        else:  # a point target: the chapter's law, exactly as before headings existed
            if math.hypot(target.x - x, target.y - y) <= self.arrival_tolerance:
                return stop("arrived")
            v, omega = feedback_law((x, y, theta), (target.x, target.y),
                                    period=self.settings.period, v_max=self.settings.v_max,
                                    omega_max=self.settings.omega_max)
            v, omega = braking_limit(v, omega, math.hypot(target.x - x, target.y - y),
                                     heading_error((x, y, theta), (target.x, target.y)),
                                     decel=self.decel, rot_decel=self.rot_decel)
        if self.region is not None and v != 0.0:
            now_margin = self.region.signed_distance((x, y))
            ahead = (x + v * self.settings.period * math.cos(theta), y + v * self.settings.period * math.sin(theta))
            next_margin = self.region.signed_distance(ahead)
            if next_margin < 0 and next_margin < now_margin:
                return DriveDecision(0.0, omega, "region", pose_stamp, target_seq)
        return DriveDecision(v, omega, reason, pose_stamp, target_seq)

    def _pose_target(self, target: Target, pose: tuple[float, float, float]) -> tuple[float, float, str]:
        """(v, ω, reason "drive" | "turn" | "arrived") towards a pose target (feedback.pose_target_law),
        remembering that its point was reached so the turn is not undone by tracker noise."""
        point = (target.x, target.y)
        v, omega, phase = pose_target_law(
            pose, point, target.heading, position_tolerance=self.arrival_tolerance,
            heading_tolerance=target.heading_tolerance, at_point=self._at_point == point,
            period=self.settings.period, v_max=self.settings.v_max, omega_max=self.settings.omega_max,
            decel=self.decel, rot_decel=self.rot_decel)
        self._at_point = point if phase in ("turn", "arrived") else None
        return v, omega, "turn" if phase == "align" else phase  # facing the point is a turn in place too


def _usable_heading(target: Target) -> bool:
    tol = target.heading_tolerance
    return (isinstance(target.heading, (int, float)) and math.isfinite(target.heading)
            and isinstance(tol, (int, float)) and math.isfinite(tol) and 0 < tol <= math.pi)


def predict_pose(pose: RobotPose, now_ns: int, velocity: tuple[float, float] | None,
                 horizon: float) -> tuple[float, float, float]:
    """The pose advanced from its capture stamp to now_ns at constant (v, ω) (floor frame, m, rad).

    The prediction spans at most `horizon` s (a pose older than that is stale anyway) and
    never runs backwards; with no velocity it is the pose itself."""
    if velocity is None:
        return pose.x, pose.y, pose.theta
    dt = min(max((now_ns - pose.stamp) / 1e9, 0.0), horizon)
    v, omega = velocity
    heading = pose.theta + 0.5 * omega * dt  # midpoint rule: exact enough over 0.1 s arcs
    return pose.x + v * dt * math.cos(heading), pose.y + v * dt * math.sin(heading), wrap_angle(pose.theta + omega * dt)
