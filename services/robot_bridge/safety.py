"""What a bridge commands, and why: the safety rules around the feedback law (pure, no I/O).

Rules, in order (spec system.md "Time and safety rules"):
1. fleet e-stop engaged                    -> zero, reason "estop"
2. no pose yet / pose older than pose_timeout - latency_floor (aged by this clock, see
   common/trust/clock.py) -> zero, "no_pose" / "stale_pose"; the pose sender's clock offset not
   bounded (its spread above clock_bound) -> zero, "clock_offset"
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
Times are wall-clock nanoseconds of THIS machine (time.time_ns()); message stamps are their
senders' clocks, turned into this one by common.trust.clock (docs/time-and-trust.md).
The forward speed is also capped at decel * stop_margin, so a robot whose planner dies is
truly still within bridge.stop_bound.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import shapely

from common.angles import wrap_angle
from common.coverage.planning import ARRIVAL_TOLERANCE
from common.coverage.region import Region
from common.files.lab import BridgeSection
from common.trust.acceptance import PoseIntake
from common.trust.clock import EStopLatch, OffsetEstimate, StampChannel, age_s, check_stamp, origin_ns
from common.wire.messages import CLOCK_GAP_LIMIT, EStop, EStopVerdict, RobotPose, Target
from services.robot_bridge.feedback import braking_limit, feedback_law, heading_error, pose_target_law


MAX_VERDICTS = 8  # sources whose last e-stop verdict a bridge keeps (RobotState.estops' bound)


@dataclass(frozen=True)
class DriveDecision:
    v: float                 # m/s
    omega: float             # rad/s
    reason: str              # a common.wire.messages.CommandReason
    pose_stamp: int | None = None
    target_seq: int | None = None


class BridgeController:
    """Holds the newest pose, target and e-stop of one robot and decides its command.

    Every input carries its receive time by this machine's clock (receive_ns; None: the stamp
    itself, i.e. a sender on this clock with no delay, as in unit tests). Stamps are judged by
    common.trust.clock: refused when out of range or too far ahead, aged by the receiver's clock."""

    def __init__(self, robot_id: str, region: Region | None, uncertainty: float,
                 settings: BridgeSection, *, arrival_tolerance: float = ARRIVAL_TOLERANCE,
                 frame_period: float | None = None, stop_margin: float | None = None) -> None:
        self.robot_id = robot_id
        self.region = region
        # targets must lie in Ω ⊖ disk(r) (17); a micrometre of slack absorbs float rounding
        self.target_area = region.shrunk(uncertainty).buffer(1e-6) if region is not None else None
        if self.target_area is not None:
            shapely.prepare(self.target_area)  # one covers() per command
        self._area_depth = max(0.0, uncertainty)   # m: how far inside Ω the target area begins
        self.settings = settings
        self.arrival_tolerance = arrival_tolerance
        # the robot's decelerations (m/s², rad/s²): the law's speed is capped so it can stop on
        # the target (see feedback.braking_limit); the bridge sets them from the CONFIGpac
        self.decel: float | None = settings.decel
        self.rot_decel: float | None = settings.rot_decel
        # s left to brake after a dead planner's target goes stale (common.files.lab.stop_margin):
        # the forward speed is capped at decel * stop_margin so the robot is still in time
        self.stop_margin = stop_margin
        self.poses = PoseIntake([robot_id], region, future_tolerance=settings.future_tolerance,
                                clock_window=settings.clock_window, frame_period=frame_period)
        self.target_channel = StampChannel(settings.future_tolerance, settings.clock_window)
        self.target: Target | None = None
        self.target_received: int = 0
        self.estop_channels: dict[str, StampChannel] = {}  # per EStop.source, newest last
        self.latch = EStopLatch()
        self.estop: EStop | None = None  # the last e-stop that changed the latch
        # the answer to the newest e-stop of each recent source, newest last (RobotState.estops)
        self.verdicts: dict[str, EStopVerdict] = {}
        self.rejected = {"pose_wrong_robot": 0, "target_wrong_robot": 0, "pose_old": 0, "target_old": 0,
                         "target_outside_region": 0, "pose_outside_region": 0, "pose_rate": 0,
                         "pose_stamp_future": 0, "pose_stamp_out_of_range": 0,
                         "target_stamp_future": 0, "target_stamp_out_of_range": 0,
                         "estop_stamp_future": 0, "estop_stamp_out_of_range": 0,
                         "estop_engage_stamp_future": 0, "estop_engage_stamp_out_of_range": 0,
                         "estop_release_not_engaged": 0, "estop_release_not_newer": 0, "estop_release_too_old": 0, "target_bad_heading": 0}
        self._at_point: tuple[float, float] | None = None  # pose target whose point was reached (x, y)
        # (target, whether its point lies in target_area): a target is immutable and every pose
        # of its period asks the same question (a shapely Point and covers() per command)
        self._target_in_area: tuple[Target, bool] | None = None

    @property
    def pose(self) -> RobotPose | None:
        held = self.poses.held.get(self.robot_id)
        return held.pose if held else None

    def on_pose(self, pose: RobotPose, receive_ns: int | None = None, mono_s: float | None = None) -> bool:
        """Keep the pose if common.trust.acceptance takes it (this robot's, in Ω, within the frame
        rate, a usable stamp, not older than the one held); True if kept."""
        receive = pose.stamp if receive_ns is None else receive_ns
        why = self.poses.refusal(pose, receive, receive / 1e9 if mono_s is None else mono_s)
        if why is None:
            return True
        self.rejected["pose_wrong_robot" if why == "unknown_robot" else f"pose_{why}"] += 1
        return False

    def on_target(self, target: Target, receive_ns: int | None = None) -> bool:
        receive = target.stamp if receive_ns is None else receive_ns
        if target.robot != self.robot_id:
            self.rejected["target_wrong_robot"] += 1
            return False
        if target.heading is not None and not _usable_heading(target):
            # the wire model refuses these; a target built in-process without validation must not drive
            self.rejected["target_bad_heading"] += 1
            return False
        why = self.target_channel.accept(target.stamp, receive) or check_stamp(target.valid_until, receive, 1e9)
        if why is not None:
            self.rejected[f"target_{why}"] += 1
            return False
        if self.target is not None:
            offset = self.target_channel.estimate(receive).offset   # one estimate for both origins
            if origin_ns(target.stamp, receive, offset) < origin_ns(self.target.stamp, self.target_received, offset):
                self.rejected["target_old"] += 1
                return False
        self.target, self.target_received = target, receive
        return True

    def on_estop(self, estop: EStop, receive_ns: int | None = None) -> bool:
        """Engage always wins; a release needs an engaged latch, must have been made after the
        engage arrived (by this clock) and be no older than future_tolerance by this clock (a
        replay). True when the latch changed. The answer is kept for its source (`verdicts`)."""
        receive = estop.stamp if receive_ns is None else receive_ns
        was = self.latch.engaged
        why = self._judge_estop(estop, receive)
        if why is not None:
            self.rejected[f"estop_{why}"] += 1
        self.verdicts.pop(estop.source, None)
        self.verdicts[estop.source] = EStopVerdict(
            estop_stamp=estop.stamp, source=estop.source, engaged=estop.engaged, latched=self.latch.engaged,
            refused=why, behind=max(-CLOCK_GAP_LIMIT, min(CLOCK_GAP_LIMIT, (receive - estop.stamp) / 1e9)),
            future_tolerance=self.settings.future_tolerance)
        while len(self.verdicts) > MAX_VERDICTS:
            self.verdicts.pop(next(iter(self.verdicts)))
        if self.latch.engaged != was:
            self.estop = estop
            return True
        return False

    def _judge_estop(self, estop: EStop, receive: int) -> str | None:
        """Apply one e-stop to the latch; why it was refused (an EStopRefusal) or None."""
        ch = self.estop_channels.pop(estop.source, None) or StampChannel(self.settings.future_tolerance,
                                                                          self.settings.clock_window)
        self.estop_channels[estop.source] = ch
        while len(self.estop_channels) > 32:  # a flood of invented sources costs no memory
            self.estop_channels.pop(next(iter(self.estop_channels)))
        why = ch.accept(estop.stamp, receive)
        if estop.engaged:
            # a stop is safe to act on whatever its stamp says: an operator machine whose clock
            # runs ahead must still stop the fleet. The latch keeps this clock's receive time, so
            # the stamp orders nothing; a bad one is only counted (estop_engage_<why>)
            self.latch.on_engage(receive)
            if why is not None:
                self.rejected[f"estop_engage_{why}"] += 1
            return None
        if why is not None:
            return why
        if receive - estop.stamp > self.settings.future_tolerance * 1e9:
            # older by this clock than any clock may differ from it (the same bound as a future
            # stamp's): a replay, which the offset estimate would otherwise come to take as
            # fresh once its window holds nothing else from that source
            return "release_too_old"
        return self.latch.on_release(ch.origin(estop.stamp, receive, receive))

    def pose_offset(self, now_ns: int) -> OffsetEstimate:
        """The pose sender's clock offset as seen here (common.trust.clock.OffsetEstimate)."""
        return self.poses.channels[self.robot_id].estimate(now_ns)

    def decide(self, now_ns: int, velocity: tuple[float, float] | None = None) -> DriveDecision:
        """The command for now (this machine's wall clock, ns). velocity: the robot's measured
        (v m/s, ω rad/s), used to predict the pose from its capture time to now (None: use the
        pose as it is)."""
        held, target = self.poses.held.get(self.robot_id), self.target
        pose = held.pose if held is not None else None
        pose_stamp = pose.stamp if pose else None
        target_seq = target.seq if target else None

        def stop(reason: str) -> DriveDecision:
            return DriveDecision(0.0, 0.0, reason, pose_stamp, target_seq)

        if self.latch.engaged:
            return stop("estop")
        if pose is None:
            return stop("no_pose")
        settings = self.settings
        # the pose's origin and the clock rule from one estimate at now_ns (poses.origin and
        # pose_offset each ask it)
        est = self.poses.channels[self.robot_id].estimate(now_ns)
        origin = origin_ns(pose.stamp, held.receive_ns, est.offset)
        # the age by this clock can be short of the true one by the fastest delivery: leave it
        if age_s(now_ns, origin) > settings.pose_timeout - settings.latency_floor:
            return stop("stale_pose")
        if not est.bounded(settings.clock_bound, 1):
            return stop("clock_offset")
        if target is None:
            return stop("no_target")
        t_offset = self.target_channel.estimate(now_ns).offset
        t_origin = origin_ns(target.stamp, self.target_received, t_offset)
        valid_until = target.valid_until + (t_offset or 0)  # the planner's clock -> this one
        if age_s(now_ns, t_origin) > settings.target_timeout or now_ns > valid_until:
            return stop("stale_target")
        if self.target_area is not None and not self._in_target_area(target):
            self.rejected["target_outside_region"] += 1
            return stop("region")
        x, y, theta = predict_pose(pose, now_ns, velocity, settings.pose_timeout, origin=origin)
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
        if self.stop_margin is not None and self.decel:
            cap = self.decel * self.stop_margin
            v = max(-cap, min(cap, v))
        if self.region is not None and v != 0.0:
            now_margin = self.region.signed_distance((x, y))
            ahead = (x + v * self.settings.period * math.cos(theta), y + v * self.settings.period * math.sin(theta))
            next_margin = self.region.signed_distance(ahead)
            if next_margin < 0 and next_margin < now_margin:
                return DriveDecision(0.0, omega, "region", pose_stamp, target_seq)
        return DriveDecision(v, omega, reason, pose_stamp, target_seq)

    def _in_target_area(self, target: Target) -> bool:
        known = self._target_in_area
        if known is None or known[0] is not target:
            known = self._target_in_area = (target, self._covers(target.x, target.y))
        return known[1]

    def _covers(self, x: float, y: float) -> bool:
        """target_area.covers((x, y)): Ω ⊖ disk(r) of the convex Ω is where Ω's signed distance
        is at least r (Region.shrunk), grown by 1e-6 m; a point clearly inside or outside it is
        answered from Region.signed_distance (plain Python inside Ω), only one within a few µm
        of its edge by shapely (a shapely Point and covers() cost some 10 µs, a new target
        comes every planner period)."""
        if self.region is not None:
            slack = self.region.signed_distance((x, y)) - self._area_depth
            if slack > 1e-9:
                return True
            if slack < -2e-6:
                return False
        return bool(self.target_area.covers(shapely.Point(x, y)))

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
                 horizon: float, *, origin: int | None = None) -> tuple[float, float, float]:
    """The pose advanced from its capture stamp to now_ns at constant (v, ω) (floor frame, m, rad).

    The prediction spans at most `horizon` s (a pose older than that is stale anyway) and
    never runs backwards; with no velocity it is the pose itself. origin: the capture time by
    this clock (common.trust.clock.origin_ns; None: the stamp)."""
    if velocity is None:
        return pose.x, pose.y, pose.theta
    dt = min(max((now_ns - (pose.stamp if origin is None else origin)) / 1e9, 0.0), horizon)
    v, omega = velocity
    heading = pose.theta + 0.5 * omega * dt  # midpoint rule: exact enough over 0.1 s arcs
    return pose.x + v * dt * math.cos(heading), pose.y + v * dt * math.sin(heading), wrap_angle(pose.theta + omega * dt)
