"""The bridge's collision guard: the other robots' newest poses, and every driving command
filtered by common/guard.py before it reaches the robot.

Neighbours come from the tracker's poses of every robot (robot/*/pose). Each is inflated by its
uncertainty bound r_j and by how far it can have moved since its capture stamp: from its speed
over its recent poses, accelerating at most at NEIGHBOUR_ACCEL and never faster than the
fastest its bridge drives it (neighbour_v_max), until its own bridge finds that pose stale
(bridge.pose_timeout, the stale-pose rule) and brakes it at the AmigoBot's deceleration; and
its corners by how far it can have turned, from its turn rate over those poses, speeding up
at NEIGHBOUR_ROT_ACCEL up to bridge.omega_max, braking at the AmigoBot's ROTDECEL after
pose_timeout (neighbour_travel, neighbour_turn). Where a neighbour's bridge's records
(robot/*/cmd) since before its pose are known without a gap, its drive and turn are bounded
tighter by the commands they say it was sent (common.guard.commanded_reach), and its body is
placed where they leave it (known_travel, place_neighbour); one whose records say it has stood
for STILL_FOR s, while this robot is in a jam, by common.guard.held_travel too. A robot of the lab never seen at all could
be anywhere: the guard then lets nothing drive ("collision_guard").
Times are wall-clock ns: stamps the tracker's clock, receipts and now this machine's.

A neighbour's pose is judged by its origin on this clock (common.trust.clock.origin_ns): its
stamp turned into this clock by the tracker's offset, never later than its receipt. Every pose
comes from the one tracker, so that offset is the one the own pose stream measures (the own
pose's origin − stamp, BridgeGuard.pose_offset), which a pose on another robot's key cannot
move. Its newest pose is the one made last by this clock, and its age is measured from then:
a pose stamped ahead of the tracker's clock (a rogue, a broken clock) ages from its receipt,
and the first true pose captured after it arrived replaces it. An envelope of the neighbour's
own stream (a StampChannel per neighbour) would not do: the rogue's stamp drags it down by its
lead, every true pose after it then looks that much older than the rogue, and the rogue stands
as newest until its stamp has passed, as it did when poses were ordered by stamp.
"""
from __future__ import annotations

import bisect
import collections
import math
from collections.abc import Callable, Sequence
from dataclasses import replace

from common.bodies import Body
from common.guard import (HELD_OMEGA, HELD_V, PINNED_AFTER, RECORD_FLOOR, CollisionGuard, GuardLimits, HeldClocks,
                          Neighbour, commanded_reach, held_travel)
from common.trust.clock import StampChannel, age_s, check_stamp, origin_ns
from common.files.lab import LabConfig, stop_margin
from common.wire.messages import RobotPose, WheelCommand, now_ns as wall_clock_ns
from services.robot_bridge.feedback import braking_limit, feedback_law, heading_error
from services.robot_bridge.safety import BridgeController, DriveDecision, predict_pose

# m/s²: how fast a neighbour may speed up beyond its measured speed. The AmigoBot's FLASH
# TRANSACC is 500 mm/s² (the bridges never raise it); twice that, for margin.
NEIGHBOUR_ACCEL = 1.0
# rad/s²: how fast a neighbour's turn may speed up beyond its measured turn rate (neighbour_turn)
# or, held still by its bridge, start (held_travel): twice the AmigoBot's FLASH ROTACC of
# 300 °/s² (the emulator's default; as NEIGHBOUR_ACCEL is twice TRANSACC), its ROTACCTOP
NEIGHBOUR_ROT_ACCEL = math.radians(600)
ROT_DECEL = math.radians(300)   # rad/s²: the AmigoBot's FLASH ROTDECEL, a neighbour's without bridge.rot_decel
SPEED_BASELINE = 0.2      # s of poses a neighbour's speed is measured over (tracker noise averages out)
HISTORY = 16              # poses kept per neighbour
GUARDED_REASONS = ("drive", "turn", "region", "teleop")  # every command that moves the robot (a turn swings its corners)
# ns: stamps (integers) at least SPEED_BASELINE apart are at least this far apart
_BASELINE_NS = math.ceil(SPEED_BASELINE * 1e9)


def neighbour_turn(age: float, omega: float, omega_max: float, pose_timeout: float, rot_decel: float) -> float:
    """How far (rad) a neighbour's heading can have turned `age` s after its pose's capture: its
    turn rate speeds up from |omega| (rad/s, measured over its recent poses) at
    NEIGHBOUR_ROT_ACCEL rad/s² up to omega_max (the fastest its bridge turns it) until its own
    bridge finds that pose stale (pose_timeout s) and then brakes at rot_decel rad/s² until it
    stands. The angle of the fastest profile (accelerate to omega_max, hold it, brake), exactly:
    no turn within those limits turns farther."""
    w0 = min(abs(omega), omega_max)
    moving = min(age, pose_timeout)
    ramp = (omega_max - w0) / NEIGHBOUR_ROT_ACCEL    # s until omega_max
    if moving <= ramp:
        w_end = w0 + NEIGHBOUR_ROT_ACCEL * moving
        angle = w0 * moving + 0.5 * NEIGHBOUR_ROT_ACCEL * moving * moving
    else:
        w_end = omega_max
        angle = omega_max * moving - 0.5 * NEIGHBOUR_ROT_ACCEL * ramp * ramp
    if age > pose_timeout:
        braking = min(age - pose_timeout, w_end / rot_decel)   # s braking, until it stands
        angle += w_end * braking - 0.5 * rot_decel * braking * braking
    return angle


def neighbour_travel(age: float, speed: float, v_max: float, pose_timeout: float, decel: float, *,
                     omega: float, omega_max: float, reach: float, rot_decel: float) -> float:
    """How far (m, floor frame) any point of a neighbour's body can be from where its pose (at
    that pose's heading) put it, `age` s after its capture. The translation: its robot point
    speeds up from `speed` (m/s, measured) at NEIGHBOUR_ACCEL up to v_max until its own bridge
    finds that pose stale (pose_timeout, the stale-pose rule every bridge applies) and then
    brakes at `decel` m/s². The turn: a body point b (|b| ≤ `reach` m from the robot point, in
    the body frame) is at q + R(θ)·b, so it moves by Δq + (R(θ + Δθ) − R(θ))·b, whose second
    term has length 2·|b|·sin(|Δθ|/2) ≤ reach·|Δθ| (the chord, never more than the arc), with
    |Δθ| ≤ neighbour_turn(age, omega, omega_max, pose_timeout, rot_decel) (rad; omega its
    measured turn rate, rad/s). Summed (triangle inequality): translation + the chord of the
    turn (at most 2·reach, half a turn). Assumed as for the translation: its bridge applies the
    stale-pose rule at pose_timeout (the robot's own latency is in neither term)."""
    return (neighbour_drive(age, speed, v_max, pose_timeout, decel)
            + swing(reach, neighbour_turn(age, omega, omega_max, pose_timeout, rot_decel)))


def neighbour_drive(age: float, speed: float, v_max: float, pose_timeout: float, decel: float) -> float:
    """neighbour_travel's translation (m): from `speed` (m/s, measured) up at NEIGHBOUR_ACCEL to
    v_max until pose_timeout, then braking at `decel` m/s²."""
    moving = min(age, pose_timeout)
    v_end = min(v_max, speed + NEIGHBOUR_ACCEL * moving)
    travel = min(v_max * moving, speed * moving + 0.5 * NEIGHBOUR_ACCEL * moving * moving)
    if age > pose_timeout:
        braking = age - pose_timeout
        travel += min(v_end * v_end / (2.0 * decel), v_end * braking)
    return travel


def swing(reach: float, angle: float) -> float:
    """m: how far a turn by `angle` rad moves a body point `reach` m from the robot point (the
    chord 2·reach·sin(angle/2), at most 2·reach: half a turn)."""
    return 2.0 * reach * math.sin(0.5 * min(math.pi, angle))


# s a neighbour's records must have said it stands, and this robot must have stood (or be making
# way, rules 3-4), before the tighter bound is used: a jam, not the ordinary traffic of a
# crossing, which keeps the full bound it was tuned with. Measured in the pure crossing
# (tests/test_guard_crossing.py): with the bound for every neighbour from its first still record
# the arrival times changed at 0.2-0.4 s (one robot 73 s instead of 41 s at 0.4 s with the cap),
# for neighbours still 6 s still at 0.2 s (v_max) and 0.3 s (the cap); only in a jam so, they are
# the same as without the bound at every delay 0-0.5 s (docs/bodies.md)
STILL_FOR = 6.0


def known_travel(age: float, speed: float, v_max: float, pose_timeout: float, decel: float, *,
                 omega: float, steady: tuple[float, float, float, float] | None, jammed: bool, reach: float,
                 omega_max: float, rot_decel: float, floor: float, latency: float = 0.1,
                 trail: Sequence[tuple[float, float, float]] = (), now: float = 0.0,
                 needed: Callable[[float], bool] | None = None) -> tuple[float, float, float]:
    """(m, m, rad): how far any point of a neighbour's body can be from where it is placed, `age` s
    after its pose's capture, by what is known of it, and that placement: `ahead` m along, and
    `turn` rad (counter-clockwise) beyond, the pose's heading θ (place_neighbour); (travel, 0, 0)
    is at the pose.

    neighbour_travel's drive and turn (`omega` its measured turn rate, rad/s), each the smaller
    of itself and what the neighbour's bridge's records bound (common.guard.commanded_reach:
    `trail` = HeldClocks.trail, its gapless run of sent commands, `now` s by the clock of the
    trail's `made`; empty: nothing known): path length d, at most F forward and B back, the
    turn Δθ ∈ [−cw, ccw]; the smaller of two bounds that each hold is one that holds. With
    ch(x) = 2·sin(min(π, x)/2) (the chord per unit radius), a body point b (|b| ≤ reach, body
    frame) is at q + R(θ)·b; where it is placed, the largest distance:
    - at the pose: |Δq| + |R(θ + Δθ)·b − R(θ)·b| ≤ d + reach·ch(|Δθ|), |Δθ| ≤ min(full,
      max(ccw, cw));
    - turned to φ = θ + (ccw − cw)/2, the middle of the turns the records allow (every heading
      since the capture within ±h of it, h = (ccw + cw)/2): d + reach·ch(h);
    - and moved on to q + a·e_φ, a = (F − B)/2: Δq − a·e_φ = ∫v·(e_θ(t) − e_φ)dt + (∫v dt − a)·e_φ,
      |e_θ(t) − e_φ| ≤ ch(h) and ∫v dt ∈ [−B, F], so (F + B)/2 + (d + reach)·ch(h).
    The smallest is taken: a neighbour driving and turning as commanded is placed about where it
    is, bounded by how much its commands leave open, not by the whole of its motion. Then, where
    the neighbour's bridge is known to hold it still, common.guard.held_travel's bound (at the
    pose) if tighter: `steady` = HeldClocks.steady (s its gapless run of still records has
    lasted, s since the newest was made, the run's largest |v| m/s and |ω| rad/s; None: not
    known), only in a jam (this robot `jammed`, CollisionGuard.jammed, and the neighbour still
    for STILL_FOR s). `reach` its body's (m), omega_max (rad/s) and rot_decel (rad/s²) its
    turn's limits, floor (s) the fastest delivery a record's origin may hide
    (common.guard.RECORD_FLOOR), latency (s) the serial delay and the robot's cycle.

    `needed(spread)`, when given, is asked before the records' bound is worked out (tens to
    hundreds of µs against the full bound's 2), with spread = twice the full bound (m): the
    bound returned is never more than the full one, and a placement `ahead` never further than
    it (|ahead| = |F − B|/2 is taken only below it), so wherever the records place the
    neighbour its body so inflated lies within its body at the pose grown by spread (the turn
    is about its robot point). False: the caller's use of it cannot tell the two
    (common.guard.CollisionGuard.ignores), and the full bound is returned at the pose, as with
    an empty trail; sound either way."""
    drive = neighbour_drive(age, speed, v_max, pose_timeout, decel)
    angle = neighbour_turn(age, omega, omega_max, pose_timeout, rot_decel)
    ahead = turn = 0.0
    if trail and needed is not None and not needed(2.0 * (drive + swing(reach, angle))):
        trail = ()
    if trail:
        r = commanded_reach(now, now - age, trail, v_max=v_max, omega_max=omega_max, accel=NEIGHBOUR_ACCEL,
                            rot_accel=NEIGHBOUR_ROT_ACCEL, decel=decel, rot_decel=rot_decel,
                            pose_timeout=pose_timeout, floor=floor, latency=latency)
        drive = min(drive, r.distance, r.forward + r.back)
        full = drive + swing(reach, min(angle, max(r.ccw, r.cw)))
        half = 0.5 * (r.ccw + r.cw)
        turned = drive + swing(reach, half)
        moved = 0.5 * (r.forward + r.back) + swing(drive + reach, half)
        if moved < full and moved <= turned:
            full, ahead, turn = moved, 0.5 * (r.forward - r.back), 0.5 * (r.ccw - r.cw)
        elif turned < full:
            full, turn = turned, 0.5 * (r.ccw - r.cw)
    else:
        full = drive + swing(reach, angle)
    if steady is None or not jammed or steady[0] < STILL_FOR:
        return full, ahead, turn
    held = held_travel(age, steady[0], steady[1], reach, v_max=v_max, accel=NEIGHBOUR_ACCEL,
                       rot_accel=NEIGHBOUR_ROT_ACCEL, settle=latency + v_max / decel + omega_max / rot_decel,
                       floor=floor, v_held=steady[2], omega_held=steady[3])
    return (held, 0.0, 0.0) if held is not None and held < full else (full, ahead, turn)


def place_neighbour(pose: tuple[float, float, float], ahead: float, turn: float) -> tuple[float, float, float]:
    """The pose (x m, y m, θ rad; floor frame) turned by `turn` rad and moved `ahead` m along the
    new heading: where known_travel places a neighbour's body."""
    if not ahead and not turn:
        return pose
    heading = pose[2] + turn
    return (pose[0] + ahead * math.cos(heading), pose[1] + ahead * math.sin(heading), heading)


def neighbour_v_max(lab: LabConfig) -> float:
    """The fastest (m/s) any bridge of the lab drives its robot forward or back. Every bridge caps
    its guarded commands (drive, turn, teleop, the guard's own retreats) at decel · stop_margin,
    the dead-planner cap (BridgeGuard.apply); with the lab's bridge.decel that is one number for
    the whole fleet. Without it each bridge brakes at its own robot's TRANSDECEL, unknown here:
    then only v_max bounds a neighbour. Under load poses arrive late, and a neighbour driving at
    0.1 m/s that may reach v_max = 1 m/s is inflated by 0.12 m at 0.4 s where the cap of 0.1 m/s
    bounds it at 0.04 m: enough to hold a four-way crossing jammed (tests/test_guard_crossing.py)."""
    b = lab.bridge
    if b.decel:
        return min(b.v_max, b.decel * stop_margin(lab))
    return b.v_max


def tracker_offset(controller: BridgeController, now_ns: int) -> int | None:
    """ns, the tracker's clock -> this clock, as the own pose stream measures it: the held own
    pose's origin − its stamp, i.e. the offset estimate δ̂ (common.trust.clock), or less when
    that pose says the tracker is slower (its receipt − stamp, for an old pose or no estimate):
    origins then earlier, ages longer. None: no own pose held."""
    held = controller.poses.held.get(controller.robot_id)
    if held is None:
        return None
    return controller.poses.origin(controller.robot_id, now_ns) - held.pose.stamp


class BridgeGuard:
    """One bridge's view of the other robots and its guard (see the module docstring)."""

    def __init__(self, lab: LabConfig, robot_id: str) -> None:
        me = lab.robot(robot_id)
        self.robot_id = robot_id
        self.uncertainty = me.uncertainty
        self.v_max = lab.bridge.v_max
        self.settings = lab.bridge
        self.neighbour_v_max = neighbour_v_max(lab)
        # one Body object per footprint (the guard's tables are made once per body, and a fleet
        # of one footprint is one batch)
        shared: dict[tuple, Body] = {}

        def body_of(robot) -> Body:
            b = robot.body.body()
            return shared.setdefault(b.vertices, b)

        own_body = body_of(me)
        self.others = {r.id: (body_of(r), r.uncertainty) for r in lab.robots if r.id != robot_id}
        self.history: dict[str, collections.deque[RobotPose]] = {rid: collections.deque(maxlen=HISTORY)
                                                                  for rid in self.others}
        self.stamps: dict[str, collections.deque[int]] = {rid: collections.deque(maxlen=HISTORY)
                                                          for rid in self.others}   # the history's stamps
        # per robot, updated as each of its poses comes in (not on every command, which reads one
        # tuple per robot): its newest pose's stamp and receipt (this clock), its body, that pose
        # (x, y, θ), its uncertainty bound (the lab's or the pose's, the larger) and its speed and
        # turn rate over its history
        self.newest: dict[str, tuple[int, int, Body, tuple[float, float, float], float, float, float]] = {}
        # ns, the tracker's clock -> this clock, as the own pose stream measures it (set by apply,
        # under the bridge's lock, read by on_pose on the thread that drains the neighbours'
        # poses: one int); None until the own pose is known: a pose's origin is then its receipt
        self.pose_offset: int | None = None
        # the neighbours' poses queued in Zenoh (the bridge's drained subscriber; None: they come
        # by on_pose alone). With it, a command takes them when it first reads a neighbour, and
        # settle() takes the rest once it is written: a parked robot's command, which reads none
        # (most of the lab's), no longer decodes a frame's other poses before its bytes go out.
        # Either way each is judged by the offset of the command before (apply leaves it to
        # settle), as when every one was taken before the command
        self.take_poses: Callable[[], int] | None = None
        self._next_offset: int | None = None
        decel = lab.bridge.decel or 0.5
        self.neighbour_decel = decel
        self.core = CollisionGuard(robot_id, own_body, lab.region_polygon(),
                                   GuardLimits(lab.bridge.v_max, lab.bridge.omega_max, lab.bridge.period, decel))
        # since when each neighbour's bridge has held it (its published commands, by this clock)
        self.holds = HeldClocks()
        # per neighbour its records' clock (stamp checks, offset envelope), as the own pose's
        self.cmd_channels = {rid: StampChannel(lab.bridge.future_tolerance, lab.bridge.clock_window)
                             for rid in self.others}
        self.rot_decel = lab.bridge.rot_decel or ROT_DECEL
        self.own_still_since: float | None = None   # s (wall clock): since when its own commands stand
        self.counters = {"guard_absent_neighbour": 0, "guard_neighbour_poses": 0, "guard_neighbour_pose_refused": 0}
        self.closest = math.inf  # m: smallest margin the guard has seen (status, in mm)

    def set_decel(self, decel: float | None) -> None:
        if decel:
            self.core.limits = replace(self.core.limits, decel=decel)

    def on_pose(self, pose: RobotPose, _key: str = "", receive_ns: int | None = None) -> None:
        """A neighbour's pose (robot/<id>/pose), received at receive_ns (this clock, ns; default
        now). A stamp further ahead of this clock than bridge.future_tolerance is refused, as the
        own pose's intake refuses it (common.trust.clock.check_stamp). The pose is taken when it
        was made (its origin on this clock, pose_offset) after the one held; one that was, whose
        stamp is not later than the history's, shows that theirs were ahead of the tracker's clock
        (made, by their stamps, after a pose captured once they had arrived): they leave the
        history, so the neighbour's speed is measured over the true poses."""
        h = self.history.get(pose.robot)
        if h is None:
            return  # our own pose (the controller has it) or a robot the lab does not have
        receive = wall_clock_ns() if receive_ns is None else receive_ns
        if check_stamp(pose.stamp, receive, self.settings.future_tolerance) is not None:
            self.counters["guard_neighbour_pose_refused"] += 1
            return
        offset = self.pose_offset
        held = self.newest.get(pose.robot)
        if held is not None:
            made, held_made = origin_ns(pose.stamp, receive, offset), origin_ns(held[0], held[1], offset)
            if made < held_made or (made == held_made and pose.stamp <= held[0]):
                return   # made no later (an equal origin: two receipts at one ns, or no offset yet)
        stamps = self.stamps[pose.robot]
        while stamps and stamps[-1] >= pose.stamp:
            stamps.pop()
            h.pop()
        h.append(pose)
        stamps.append(pose.stamp)
        body, unc = self.others[pose.robot]
        self.newest[pose.robot] = (pose.stamp, receive, body, (pose.x, pose.y, pose.theta),
                                   max(unc, pose.uncertainty), *self._speed(h, stamps))
        self.counters["guard_neighbour_poses"] += 1

    def on_command(self, cmd: WheelCommand, _key: str = "") -> None:
        """A neighbour's bridge's command (robot/<id>/cmd): whether it is held, timed by this
        machine's clock at receipt (another bridge's stamps are its own clock's), and when it was
        made by this clock (its origin, common/trust/clock.py), for the reach of a neighbour that
        stands (known_travel). A record whose stamp is refused, or without a seq, is not known
        to follow the one before (HeldClocks.steady then starts again)."""
        channel = self.cmd_channels.get(cmd.robot)
        if channel is None:
            return
        receive = wall_clock_ns()
        ok = channel.accept(cmd.stamp, receive) is None
        made = channel.origin(cmd.stamp, receive, receive) / 1e9 if ok else None
        self.holds.on_command(cmd.robot, receive / 1e9, cmd.v, cmd.omega, cmd.reason,
                              seq=cmd.seq if ok else None, made=made)

    def _speed(self, h: collections.deque[RobotPose], stamps: collections.deque[int]) -> tuple[float, float]:
        """(m/s, rad/s): the neighbour's speed and |turn rate| from the newest pose at least
        SPEED_BASELINE older to the newest, the headings unwrapped pose by pose (each step's
        change taken in (−π, π]: a tracker's 10-30 Hz poses of a robot turning at most ω_max)."""
        newest = h[-1]
        # the newest pose at least SPEED_BASELINE older (stamps increase along the history), else the oldest
        i = bisect.bisect_right(stamps, newest.stamp - _BASELINE_NS) - 1
        i = max(i, 0)
        older = h[i]
        dt = (newest.stamp - older.stamp) / 1e9
        if dt <= 0:
            return self.v_max, self.settings.omega_max  # one pose: nothing says it is slow
        turned, before = 0.0, older.theta
        for k in range(i + 1, len(h)):
            theta = h[k].theta
            turned += math.remainder(theta - before, math.tau)
            before = theta
        return (min(self.v_max, math.hypot(newest.x - older.x, newest.y - older.y) / dt),
                min(self.settings.omega_max, abs(turned) / dt))

    def neighbours(self, now_ns: int, offset_ns: int | None = 0,
                   own: tuple[tuple[float, float, float], float, tuple[float, float] | None] | None = None
                   ) -> list[Neighbour] | None:
        """The other robots as the guard must assume them now; None when one was never seen.
        Each is aged from its newest pose's origin on this clock: its stamp + offset_ns (the
        tracker's clock -> this clock, pose_offset), never later than its receipt (None: its
        receipt; common.trust.clock.origin_ns). A neighbour that stands, by its bridge's records,
        while this robot is in a jam, by the tighter bound of known_travel. `own`: (pose,
        uncertainty, target) of the command they are for; a neighbour beyond every range of the
        guard's rules there, by its full bound (CollisionGuard.ignores), keeps that bound at its
        pose, the records' bound not worked out (known_travel's `needed`): the same command,
        for a few µs instead of tens to hundreds. None: the records' bound for every neighbour."""
        newest = self.newest
        if len(newest) < len(self.others):   # its keys are robots of self.others
            return None
        out = []
        v_max, timeout, decel = self.neighbour_v_max, self.settings.pose_timeout, self.neighbour_decel
        now_s, holds, w_max, rot_decel = now_ns / 1e9, self.holds, self.settings.omega_max, self.rot_decel
        jammed = self.core.jammed(0.0 if self.own_still_since is None else now_s - self.own_still_since, STILL_FOR)
        for rid in self.others:              # the lab's order
            stamp, receive, body, pose, unc, speed, omega = newest[rid]
            age = age_s(now_ns, origin_ns(stamp, receive, offset_ns))
            steady = holds.steady(rid, now_s) if jammed else None
            needed = None if own is None else self._needed(rid, own, pose, body.reach + unc)
            travel, ahead, turn = known_travel(age, speed, v_max, timeout, decel, omega=omega, steady=steady,
                                               jammed=jammed, reach=body.reach, omega_max=w_max, rot_decel=rot_decel,
                                               floor=RECORD_FLOOR, trail=holds.trail(rid), now=now_s, needed=needed)
            # placed where its commands leave it (known_travel): the bound is about that pose
            out.append(Neighbour(rid, body, place_neighbour(pose, ahead, turn), unc + travel, speed))
        return out

    def _needed(self, rid: str, own: tuple, pose: tuple[float, float, float], grown: float) -> Callable[[float], bool]:
        """known_travel's `needed` for neighbour rid at `pose` (its body's reach + uncertainty
        `grown` m): whether its records' bound can change the guard's command `own` is for."""
        q, uncertainty, target = own
        return lambda spread: not self.core.ignores(rid, q, uncertainty, target, pose, grown + spread)

    def apply(self, decision: DriveDecision, controller: BridgeController, now_ns: int,
              velocity: tuple[float, float] | None) -> DriveDecision:
        """The decision with its (v, ω) filtered; a stop with reason collision_guard when no
        command is known to be safe (QP infeasible, a neighbour never seen, or this body inside
        a neighbour's worst-case reach). Stops of the safety rules pass unchanged. Notes since
        when the commands stand (CollisionGuard.jammed)."""
        offset = tracker_offset(controller, now_ns)
        if offset is not None:
            # for the neighbours' poses that come before the next command (with take_poses: those
            # queued now are this command's or settle's first, by the offset they found)
            if self.take_poses is None:
                self.pose_offset = offset
            else:
                self._next_offset = offset
        out = self._apply(decision, controller, now_ns, velocity, offset)
        if abs(out.v) < HELD_V and abs(out.omega) < HELD_OMEGA:
            if self.own_still_since is None:
                self.own_still_since = now_ns / 1e9
        else:
            self.own_still_since = None
        return out

    def settle(self) -> None:
        """After a command is written: the neighbours' poses queued meanwhile (take_poses), judged
        by the offset before that command, then its offset for those that come after."""
        if self.take_poses is not None:
            self.take_poses()
        offset, self._next_offset = self._next_offset, None
        if offset is not None:
            self.pose_offset = offset

    def _apply(self, decision: DriveDecision, controller: BridgeController, now_ns: int,
               velocity: tuple[float, float] | None, offset: int | None) -> DriveDecision:
        pose, target = controller.pose, controller.target
        # parked at its target, or away from it making way: a neighbour pinned against it?
        parked = decision.reason == "arrived" or (decision.reason == "drive" and target is not None
                                                  and self.core.away_for((target.x, target.y)))
        if not parked and (decision.reason not in GUARDED_REASONS or (decision.v == 0.0 and decision.omega == 0.0)):
            return decision
        if pose is None or target is None or offset is None:   # offset: None only without a pose
            return decision
        held_for = self.holds.all_held(now_ns / 1e9)
        if decision.reason == "arrived" and not self.core.away_for((target.x, target.y)) \
                and max(held_for.values(), default=0.0) < PINNED_AFTER:
            return decision  # parked, nobody pinned long enough to make way for: no guard work per pose
        origin = pose.stamp + offset  # capture time by this clock (tracker_offset)
        q = predict_pose(pose, now_ns, velocity, self.settings.pose_timeout, origin=origin)
        uncertainty = max(self.uncertainty, pose.uncertainty)
        s = self.settings
        # the dead-planner speed cap of the safety rules holds for the guarded command too (set
        # first: which neighbours the rules can see depends on it, CollisionGuard.ignores)
        cap = s.v_max
        if controller.stop_margin is not None and controller.decel:
            cap = min(cap, controller.decel * controller.stop_margin)
        if cap != self.core.limits.v_max:
            self.core.limits = replace(self.core.limits, v_max=cap)
        if self.take_poses is not None:
            self.take_poses()   # every neighbour pose that has arrived, before one is read
        neighbours = self.neighbours(now_ns, offset, (q, uncertainty, (target.x, target.y)))
        if neighbours is None:
            if decision.reason == "arrived":
                return decision
            self.counters["guard_absent_neighbour"] += 1
            return DriveDecision(0.0, 0.0, "collision_guard", decision.pose_stamp, decision.target_seq)
        if parked:
            res = self.core.make_way(now_ns / 1e9, q, uncertainty, (target.x, target.y), neighbours, held_for)
            if res is not None:
                self.closest = min(self.closest, res.closest)
                return DriveDecision(res.v, res.omega, "make_way", decision.pose_stamp, decision.target_seq)
            if decision.reason == "arrived":
                return decision

        def law(p, t):
            v, w = feedback_law(p, t, period=s.period, v_max=cap, omega_max=s.omega_max)
            v, w = braking_limit(v, w, math.hypot(t[0] - p[0], t[1] - p[1]), heading_error(p, t),
                                 decel=controller.decel, rot_decel=controller.rot_decel)
            return max(-cap, min(cap, v)), w

        # a detour only replaces driving to a point; a turn in place (heading) or a region cut is only filtered
        driving = decision.reason == "drive"
        res = self.core.command(now_ns / 1e9, q, uncertainty, (decision.v, decision.omega), neighbours,
                                (target.x, target.y) if driving else None, law if driving else None, held_for)
        self.closest = min(self.closest, res.closest)
        if res.status == "infeasible":
            return DriveDecision(0.0, 0.0, "collision_guard", decision.pose_stamp, decision.target_seq)
        # a safe command exists, also when it is (almost) zero: the law's reason stands and the
        # status counts guard_filtered / guard_stopped (the robot waits, it is not in a fault)
        # field by field, not dataclasses.replace (which costs more than the whole constraint
        # batch); tests/test_bodies.py checks these are all of DriveDecision's fields
        return DriveDecision(res.v, res.omega, decision.reason, decision.pose_stamp, decision.target_seq)

    def status_counters(self) -> dict[str, int]:
        closest_mm = int(round(self.closest * 1000)) if math.isfinite(self.closest) else -1
        return {**self.counters, **self.core.counters, "guard_closest_margin_mm": closest_mm}
