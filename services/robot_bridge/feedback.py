"""The chapter's point-to-point feedback law and the braking cap the bridge puts on it.

Pure functions, no I/O. Units: metres, radians, seconds; poses (x, y, θ) and targets (x, y) are
in one common planar frame (the floor frame when fed from the tracker), θ measured from +x,
counter-clockwise positive.

Feedback law (Papatheodorou & Tzes 2018, §2.5; spec coverage-math §4), with
dθ = ∠(q_t − q) − θ wrapped to (−π, π]:
    v = min(‖q_t − q‖ / T_s, v_max) · cos dθ
    ω = min(|dθ| / T_s, ω_max) · sin dθ
"""
from __future__ import annotations

import math

from common.angles import wrap_angle  # the one (−π, π] wrap, as the driver's SIP headings
from services.robot_bridge.robot import DEFAULT_OMEGA_MAX, DEFAULT_V_MAX


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name}: {value!r} is not a finite number")
    return v


def heading_error(pose: tuple[float, float, float], target: tuple[float, float]) -> float:
    """dθ = ∠(target − position) − θ, wrapped to (−π, π] (rad); 0 when already at the target."""
    x, y, theta = pose
    dx, dy = target[0] - x, target[1] - y
    if dx == 0.0 and dy == 0.0:
        return 0.0
    return wrap_angle(math.atan2(dy, dx) - theta)


def feedback_law(pose: tuple[float, float, float], target: tuple[float, float], *,
                 period: float = 0.1, v_max: float = DEFAULT_V_MAX,
                 omega_max: float = DEFAULT_OMEGA_MAX) -> tuple[float, float]:
    """(v m/s, ω rad/s) that drive a unicycle at `pose` (x m, y m, θ rad) towards `target` (x, y m).

    `period` is the control period T_s (s). At the target (distance 0) the command is (0, 0).
    A target straight behind (dθ = π) gives a pure reverse, as the law's cos/sin imply.
    """
    x = _finite("pose.x", pose[0])
    y = _finite("pose.y", pose[1])
    theta = _finite("pose.theta", pose[2])
    tx = _finite("target.x", target[0])
    ty = _finite("target.y", target[1])
    if not period > 0:
        raise ValueError(f"period: {period!r} must be > 0 s")
    if not v_max >= 0:
        raise ValueError(f"v_max: {v_max!r} must be ≥ 0 m/s")
    if not omega_max >= 0:
        raise ValueError(f"omega_max: {omega_max!r} must be ≥ 0 rad/s")
    distance = math.hypot(tx - x, ty - y)
    if distance == 0.0:
        return 0.0, 0.0
    d_theta = heading_error((x, y, theta), (tx, ty))
    v = min(distance / period, v_max) * math.cos(d_theta)
    omega = min(abs(d_theta) / period, omega_max) * math.sin(d_theta)
    return v, omega


def braking_limit(v: float, omega: float, distance: float, d_theta: float, *,
                  decel: float | None, rot_decel: float | None) -> tuple[float, float]:
    """(v, ω) capped so the robot can still stop on the target: |v| ≤ √(2·decel·distance),
    |ω| ≤ √(2·rot_decel·|dθ|) (decel m/s², rot_decel rad/s²; None = no cap).

    The chapter's law assumes the robot reaches the commanded speed at once and so reaches
    the target in one period; a real AmigoBot ramps at its FLASH accelerations
    (TRANSDECEL, ROTDECEL), so at v = d/T_s it needs v²/(2·decel) to stop and overshoots
    short targets, and the robots circle them. With this cap it arrives and stops."""
    if decel is not None and decel > 0:
        cap = math.sqrt(2.0 * decel * max(distance, 0.0))
        v = max(-cap, min(cap, v))
    if rot_decel is not None and rot_decel > 0:
        cap = math.sqrt(2.0 * rot_decel * abs(d_theta))
        omega = max(-cap, min(cap, omega))
    return v, omega


# -- pose targets (anisotropic scheme): the point, then the heading --------------------------
# A pose target is reached in two phases: the chapter's law above drives to the point (it
# turns the robot to face the point, so it cannot also hold a heading), then the robot turns
# in place to the target heading. Turning in place keeps the robot point where it is, so the
# position stays reached. Three things the point-target law never meets need care:
# - the next round's point lies at any bearing from the heading just turned to, often abeam,
#   and there the chapter's law orbits a near point (ω saturates at ω_max while
#   v = d/T_s·cos dθ keeps the turn radius near d: measured in the loopback lab, 5 s circling
#   at 3-4 cm). So while the point is more than ALIGN_ANGLE off the robot's axis, the robot
#   first turns in place to face it ("align");
# - a point behind the robot is driven to in reverse (the chapter's law applied to the
#   robot's rear, as the AmigoBot backs up as well as it drives), so no align turn exceeds π/2
#   and a small overshoot of the point does not cost a half turn;
# - turns and the drive are braked with the command period in the stopping distance
#   (period_braking_cap): the plain cap √(2·α·d) assumes the command changes the moment it
#   is needed, but it holds for T_s, and the robot overshot by ω·T_s (v·T_s) and came back.
# Once the point is reached the robot counts as "at the point" until it drifts RESUME_FACTOR
# times the position tolerance away (tracker noise must not send a robot that is turning
# back to drive, which would turn it away from its heading again).
RESUME_FACTOR = 3.0
ALIGN_ANGLE = math.radians(15)
# a point this far off the robot's axis (front or rear) and within RESUME_FACTOR times the
# position tolerance counts as reached: a unicycle moves a few mm sideways only by a quarter
# turn, a drive and a quarter turn back (a reverse that stopped 6.7 mm abeam of its point took
# 2.6 s more for it: tests/test_feedback.py), and a robot at its point is left there until it
# is that far off anyway
ABEAM_ANGLE = math.radians(45)

PosePhase = str  # "align" | "drive" | "turn" | "arrived"


def turn_error(theta: float, heading: float) -> float:
    """heading − θ wrapped to (−π, π] (rad): the signed turn that brings θ to `heading`."""
    return wrap_angle(_finite("heading", heading) - _finite("pose.theta", theta))


def period_braking_cap(remaining: float, decel: float | None, period: float) -> float:
    """Largest speed (m/s or rad/s) from which the robot, holding it for one command period
    (s) and then decelerating at `decel` (m/s² or rad/s²), stops within `remaining` (m or rad):
    s·T + s²/(2·decel) ≤ remaining. Infinite when decel is None (no cap)."""
    if decel is None or not decel > 0:
        return math.inf
    a, r = decel, max(remaining, 0.0)
    return a * (math.sqrt(period * period + 2.0 * r / a) - period)


def turn_law(theta: float, heading: float, *, period: float = 0.1, omega_max: float = DEFAULT_OMEGA_MAX,
             rot_decel: float | None = None) -> float:
    """ω (rad/s) of a turn in place from θ to `heading` (rad): the rotational half of the
    chapter's law with the robot at its point, ω = sign(e)·min(|e| / T_s, ω_max,
    period_braking_cap(|e|)), e = heading − θ wrapped to (−π, π]; the shorter way round."""
    if not period > 0:
        raise ValueError(f"period: {period!r} must be > 0 s")
    if not omega_max >= 0:
        raise ValueError(f"omega_max: {omega_max!r} must be ≥ 0 rad/s")
    e = turn_error(theta, heading)
    if e == 0.0:
        return 0.0
    return math.copysign(min(abs(e) / period, omega_max, period_braking_cap(abs(e), rot_decel, period)), e)


def pose_target_law(pose: tuple[float, float, float], target: tuple[float, float], heading: float, *,
                    position_tolerance: float, heading_tolerance: float, at_point: bool = False,
                    period: float = 0.1, v_max: float = DEFAULT_V_MAX, omega_max: float = DEFAULT_OMEGA_MAX,
                    decel: float | None = None, rot_decel: float | None = None
                    ) -> tuple[float, float, PosePhase]:
    """(v m/s, ω rad/s, phase) that bring a unicycle at `pose` (x m, y m, θ rad, floor frame)
    to the pose target (x, y m; `heading` rad).

    Away from the point (farther than position_tolerance m, or with at_point than
    RESUME_FACTOR times it), with dθ the point's bearing from the robot's front, or from its
    rear when the point is behind (|dθ| > π/2):
    phase "align": |dθ| > ALIGN_ANGLE: v = 0, turn_law to face the point (front or rear);
    phase "drive": feedback_law capped by braking_limit, as for a point target, and v by
    period_braking_cap (in reverse: the law for the robot's rear, v negated).
    A point within RESUME_FACTOR times position_tolerance and more than ABEAM_ANGLE off both
    ends of the robot's axis counts as reached (only two quarter turns would bring it nearer).
    At the point: phase "turn" while more than heading_tolerance (rad) off the heading: v = 0
    and turn_law to it; phase "arrived" within it: (0, 0). decel, rot_decel: the robot's
    decelerations (m/s², rad/s²; None = no cap)."""
    if not (position_tolerance > 0 and math.isfinite(position_tolerance)):
        raise ValueError(f"position_tolerance: {position_tolerance!r} must be a finite number > 0 m")
    if not (heading_tolerance > 0 and math.isfinite(heading_tolerance)):
        raise ValueError(f"heading_tolerance: {heading_tolerance!r} must be a finite number > 0 rad")
    x, y, theta = (_finite("pose.x", pose[0]), _finite("pose.y", pose[1]), _finite("pose.theta", pose[2]))
    tx, ty = _finite("target.x", target[0]), _finite("target.y", target[1])
    distance = math.hypot(tx - x, ty - y)
    reach = position_tolerance * (RESUME_FACTOR if at_point else 1.0)
    if distance > reach:
        bearing = heading_error((x, y, theta), (tx, ty))
        reverse = abs(bearing) > math.pi / 2
        front = wrap_angle(theta + math.pi) if reverse else theta  # the end of the robot that leads
        off = wrap_angle(bearing - math.pi) if reverse else bearing
        abeam = abs(off) > ABEAM_ANGLE and distance <= position_tolerance * RESUME_FACTOR
        if not abeam:
            if abs(off) > ALIGN_ANGLE:
                return 0.0, turn_law(front, front + off, period=period, omega_max=omega_max,
                                     rot_decel=rot_decel), "align"
            v, omega = feedback_law((x, y, front), (tx, ty), period=period, v_max=v_max, omega_max=omega_max)
            v, omega = braking_limit(v, omega, distance, off, decel=decel, rot_decel=rot_decel)
            v = math.copysign(min(abs(v), period_braking_cap(distance, decel, period)), v)
            return (-v if reverse else v), omega, "drive"
    e = turn_error(theta, heading)
    if abs(e) <= heading_tolerance:
        return 0.0, 0.0, "arrived"
    return 0.0, turn_law(theta, heading, period=period, omega_max=omega_max, rot_decel=rot_decel), "turn"
