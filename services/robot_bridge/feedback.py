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
