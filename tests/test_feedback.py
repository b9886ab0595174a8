"""The chapter's feedback law (coverage-math §4) and the unicycle ↔ wheel mapping."""
from __future__ import annotations

import math

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from services.robot_bridge.feedback import feedback_law, heading_error
from services.robot_bridge.robot import (AMIGO_TRACK_M, DEFAULT_OMEGA_MAX, clamp_unicycle, clamp_wheels,
                                         unicycle_to_wheels, wheels_to_unicycle)

coord = st.floats(-5, 5, allow_nan=False)
angle = st.floats(-10, 10, allow_nan=False)


def test_defaults_are_the_amigobot_limits():
    assert DEFAULT_OMEGA_MAX == pytest.approx(math.radians(100))
    assert AMIGO_TRACK_M == pytest.approx(0.18182, abs=1e-5)
    v, w = feedback_law((0, 0, 0), (10, 0))
    assert (v, w) == (pytest.approx(1.0), pytest.approx(0.0))


def test_at_the_target_the_command_is_zero():
    assert feedback_law((0.3, -0.2, 1.0), (0.3, -0.2)) == (0.0, 0.0)


def test_near_target_ahead_speed_is_distance_over_period():
    v, w = feedback_law((0, 0, 0), (0.05, 0), period=0.1)
    assert v == pytest.approx(0.5) and w == pytest.approx(0.0)


def test_target_to_the_left_turns_at_most_omega_max_without_moving():
    v, w = feedback_law((0, 0, 0), (0, 1.0))
    assert v == pytest.approx(0.0, abs=1e-12)
    assert w == pytest.approx(math.radians(100))
    v, w = feedback_law((0, 0, 0), (0, -1.0))
    assert w == pytest.approx(-math.radians(100))


def test_small_heading_error_follows_the_formula():
    d = 0.05
    v, w = feedback_law((0, 0, 0), (math.cos(d), math.sin(d)), period=0.1)
    assert v == pytest.approx(1.0 * math.cos(d))
    assert w == pytest.approx(d / 0.1 * math.sin(d))


def test_target_behind_reverses():
    v, w = feedback_law((0, 0, 0), (-0.03, 0))
    assert v == pytest.approx(-0.3) and w == pytest.approx(0.0, abs=1e-12)


def test_heading_error_wraps_across_pi():
    # heading 179°, target direction -179°: the error is +2°, not -358°
    pose = (0.0, 0.0, math.radians(179))
    target = (math.cos(math.radians(-179)), math.sin(math.radians(-179)))
    assert heading_error(pose, target) == pytest.approx(math.radians(2))
    assert feedback_law(pose, target)[1] > 0


@given(coord, coord, angle, coord, coord)
def test_commands_respect_the_limits(x, y, th, tx, ty):
    v, w = feedback_law((x, y, th), (tx, ty), v_max=0.4, omega_max=1.2)
    assert abs(v) <= 0.4 + 1e-12 and abs(w) <= 1.2 + 1e-12


@given(coord, coord, angle, coord, coord)
def test_mirror_image_gives_mirrored_command(x, y, th, tx, ty):
    v, w = feedback_law((x, y, th), (tx, ty))
    vm, wm = feedback_law((x, -y, -th), (tx, -ty))
    assert vm == pytest.approx(v, abs=1e-9) and wm == pytest.approx(-w, abs=1e-9)


@settings(max_examples=50, deadline=None)
@given(coord, coord, angle, coord, coord)
def test_closed_loop_reaches_the_target(x, y, th, tx, ty):
    """Integrating a unicycle under the law at T_s = 0.1 s ends within d_t = 0.02 m."""
    px, py, pth = x, y, th
    for _ in range(400):
        if math.hypot(tx - px, ty - py) < 0.02:
            break
        v, w = feedback_law((px, py, pth), (tx, ty))
        for _ in range(10):                      # 10 ms integration steps within one period
            pth += w * 0.01
            px += v * math.cos(pth) * 0.01
            py += v * math.sin(pth) * 0.01
    assert math.hypot(tx - px, ty - py) < 0.02


def test_bad_input_names_the_field():
    with pytest.raises(ValueError, match="pose.theta: nan"):
        feedback_law((0, 0, float("nan")), (1, 1))
    with pytest.raises(ValueError, match="target.x: inf"):
        feedback_law((0, 0, 0), (float("inf"), 1))
    with pytest.raises(ValueError, match="period: 0"):
        feedback_law((0, 0, 0), (1, 1), period=0)


def test_wheels_for_straight_spin_and_arc():
    assert unicycle_to_wheels(0.2, 0.0) == (0.2, 0.2)
    left, right = unicycle_to_wheels(0.0, 1.0)
    assert right == pytest.approx(AMIGO_TRACK_M / 2) and left == pytest.approx(-AMIGO_TRACK_M / 2)
    left, right = unicycle_to_wheels(0.3, 0.5, track=0.2)
    assert (left, right) == (pytest.approx(0.25), pytest.approx(0.35))


@given(st.floats(-2, 2), st.floats(-5, 5))
def test_wheel_mapping_round_trips(v, w):
    back = wheels_to_unicycle(*unicycle_to_wheels(v, w))
    assert back == (pytest.approx(v, abs=1e-12), pytest.approx(w, abs=1e-9))


def test_clamps():
    assert clamp_unicycle(2.0, -9.0, 1.0, 1.5) == (1.0, -1.5)
    left, right = clamp_wheels(1.5, 0.5, 1.0)
    assert (left, right) == (pytest.approx(1.0), pytest.approx(1 / 3))   # same turn radius
    assert clamp_wheels(0.2, -0.1, 1.0) == (0.2, -0.1)


# -- pose targets: drive to the point, then turn in place to the heading ----------------------
from services.robot_bridge.feedback import (RESUME_FACTOR, braking_limit, period_braking_cap, pose_target_law,  # noqa: E402
                                            turn_error, turn_law)


def test_turn_law_takes_the_shorter_way_and_respects_omega_max():
    assert turn_law(3.0, -3.0) > 0            # +0.28 rad across ±π, not −6 rad
    assert turn_law(-3.0, 3.0) < 0
    assert turn_law(0.0, 0.05) == pytest.approx(0.5)            # |e| / T_s
    assert turn_law(0.0, 2.0) == pytest.approx(DEFAULT_OMEGA_MAX)  # capped
    assert turn_law(1.0, 1.0) == 0.0
    assert turn_error(3.0, -3.0) == pytest.approx(2 * math.pi - 6.0)


def test_pose_target_phases():
    kw = dict(position_tolerance=0.005, heading_tolerance=0.03)
    v, w, phase = pose_target_law((0.0, 0.0, 0.0), (0.2, 0.0), 1.5, **kw)
    assert phase == "drive" and v > 0 and w == pytest.approx(0.0)   # the point first, heading ignored
    v, w, phase = pose_target_law((0.199, 0.0, 0.0), (0.2, 0.0), 1.5, **kw)
    assert phase == "turn" and v == 0.0 and w == pytest.approx(DEFAULT_OMEGA_MAX)
    v, w, phase = pose_target_law((0.199, 0.0, 1.49), (0.2, 0.0), 1.5, **kw)
    assert (v, w, phase) == (0.0, 0.0, "arrived")
    # at the point, a drift below RESUME_FACTOR · tolerance keeps turning, beyond it drives again
    off = (0.2 + 0.8 * RESUME_FACTOR * 0.005, 0.0, 0.0)
    assert pose_target_law(off, (0.2, 0.0), 1.5, **kw)[2] == "drive"
    assert pose_target_law(off, (0.2, 0.0), 1.5, at_point=True, **kw)[2] == "turn"
    far = (0.2 + 1.2 * RESUME_FACTOR * 0.005, 0.0, 0.0)
    assert pose_target_law(far, (0.2, 0.0), 1.5, at_point=True, **kw)[2] == "drive"


def test_pose_target_turn_is_braked_to_stop_on_the_heading():
    # 0.1 rad to go at 300 deg/s², holding the command for T_s = 0.1 s first:
    # s·0.1 + s²/(2·5.24) = 0.1  ->  s = 0.63 rad/s (the plain cap sqrt(2·5.24·0.1) = 1.02 overshoots)
    a = math.radians(300)
    _, w, phase = pose_target_law((0, 0, 0), (0, 0), 0.1, position_tolerance=0.005, heading_tolerance=0.01,
                                  rot_decel=a)
    assert phase == "turn" and w == pytest.approx(period_braking_cap(0.1, a, 0.1))
    assert w * 0.1 + w * w / (2 * a) == pytest.approx(0.1) and w < math.sqrt(2 * a * 0.1)
    assert period_braking_cap(0.1, None, 0.1) == math.inf
    # facing the point: the chapter's law with the point target's braking caps, v also within
    # the period cap (0.3 m at 0.5 m/s²: 0.5 m/s, where the plain cap allows 0.548 m/s)
    v, w, phase = pose_target_law((0, 0, 0), (0.3, 0.0), 0.0, position_tolerance=0.005, heading_tolerance=0.01,
                                  decel=0.5, rot_decel=5.0)
    plain = braking_limit(*feedback_law((0, 0, 0), (0.3, 0.0)), 0.3, 0.0, decel=0.5, rot_decel=5.0)
    assert phase == "drive" and w == plain[1] and v == pytest.approx(period_braking_cap(0.3, 0.5, 0.1))
    assert v < plain[0]


def test_pose_target_faces_the_point_first_and_backs_up_to_a_point_behind():
    kw = dict(position_tolerance=0.005, heading_tolerance=0.03)
    v, w, phase = pose_target_law((0, 0, 0), (0.0, 0.05), 0.0, **kw)      # abeam: turn to face it
    assert (v, phase) == (0.0, "align") and w > 0
    # abeam within RESUME_FACTOR times the tolerance: reached, it turns to its heading
    v, w, phase = pose_target_law((0, 0, 0.5), (0.0, 0.012), 0.0, **kw)
    assert (v, phase) == (0.0, "turn") and w < 0
    assert pose_target_law((0, 0, 0), (0.0, 0.012), 0.0, **kw)[2] == "arrived"
    # ... but not when it lies nearly along the axis (it drives the last centimetre) or further
    assert pose_target_law((0, 0, 0), (0.012, 0.002), 0.0, **kw)[2] == "drive"
    assert pose_target_law((0, 0, 0), (0.0, 0.016), 0.0, **kw)[2] == "align"
    v, w, phase = pose_target_law((0, 0, 0), (-0.05, 0.001), 0.0, **kw)   # behind: reverse to it
    assert phase == "drive" and v < 0
    v, w, phase = pose_target_law((0, 0, 0), (-0.05, -0.03), 0.0, **kw)   # behind, 31° off the rear axis
    assert (v, phase) == (0.0, "align") and w > 0                          # turns the rear towards it
    # reversing is the chapter's law for the robot's rear: mirror of the forward command
    vf, wf, _ = pose_target_law((0, 0, math.pi), (-0.05, 0.01), 0.0, **kw)
    vr, wr, _ = pose_target_law((0, 0, 0), (-0.05, 0.01), 0.0, **kw)
    assert vr == pytest.approx(-vf) and wr == pytest.approx(wf)


def test_pose_target_bad_tolerances_name_the_field():
    for tol in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="heading_tolerance"):
            pose_target_law((0, 0, 0), (1, 1), 0.0, position_tolerance=0.005, heading_tolerance=tol)
    with pytest.raises(ValueError, match="heading: nan"):
        pose_target_law((0, 0, 0), (0, 0), float("nan"), position_tolerance=0.005, heading_tolerance=0.1)


def _ramp(current: float, wanted: float, acc: float, dt: float) -> float:
    step = acc * dt
    return wanted if abs(wanted - current) <= step else current + math.copysign(step, wanted - current)


@settings(max_examples=60, deadline=None)
@given(coord, coord, angle, coord, coord, angle)
# found in a full run: it reversed 0.25 m, stopped 6.7 mm abeam of its point and turned ~100°
# to face it and ~110° back (4.0 s); a point abeam that near counts as reached (ABEAM_ANGLE)
@example(0.25, 0.0, 0.25, 0.0, 0.0, 0.0)
def test_closed_loop_reaches_point_and_heading_on_a_ramping_robot_seen_late(x, y, th, tx, ty, heading):
    """A unicycle that ramps to its commands at the AmigoBot's 0.5 m/s², 300 deg/s² (as the
    emulator and the real robot do), commanded every T_s = 0.1 s from a pose 0.1 s old
    predicted to now at its measured speeds (as the bridge does), ends within both tolerances
    and at rest, in simulated time near the robot's limits: turning π at 100°/s alone takes 1.9 s."""
    acc, rot, lag = 0.5, math.radians(300), 10   # lag in 10 ms steps
    px, py, pth, v, w = x, y, th, 0.0, 0.0
    seen = [(px, py, pth)] * (lag + 1)
    at_point, phase, k = False, "drive", 0
    for k in range(2000):
        if k % 10 == 0:
            ox, oy, oth = seen[-1 - lag]
            mid = oth + 0.5 * w * lag * 0.01
            now = (ox + v * lag * 0.01 * math.cos(mid), oy + v * lag * 0.01 * math.sin(mid), oth + w * lag * 0.01)
            cv, cw, phase = pose_target_law(now, (tx, ty), heading, position_tolerance=0.005,
                                            heading_tolerance=0.035, at_point=at_point, decel=acc, rot_decel=rot)
            at_point = phase in ("turn", "arrived")
            if phase == "arrived" and abs(v) < 1e-9 and abs(w) < 1e-9:
                break
        v, w = _ramp(v, cv, acc, 0.01), _ramp(w, cw, rot, 0.01)
        pth += w * 0.01
        px += v * math.cos(pth) * 0.01
        py += v * math.sin(pth) * 0.01
        seen.append((px, py, pth))
    assert phase == "arrived" and abs(v) < 1e-9 and abs(w) < 1e-9
    assert math.hypot(tx - px, ty - py) <= RESUME_FACTOR * 0.005
    assert abs(turn_error(pth, heading)) <= 0.035 + 0.02   # + what the ramp-down turns after "arrived"
    # within twice what the robot's limits allow for the turns and the drive it needs, plus 1 s
    # (the chapter's law alone took a median 7.7 s for 1-10 cm targets: bench/pose_targets.py)
    d = math.hypot(tx - x, ty - y)
    bearing = turn_error(th, math.atan2(ty - y, tx - x)) if d > 0.005 else 0.0
    off = turn_error(0.0, bearing - math.pi) if abs(bearing) > math.pi / 2 else bearing
    least = (_least_time(abs(off) if abs(off) > math.radians(15) else 0.0, DEFAULT_OMEGA_MAX, rot)
             + _least_time(d if d > 0.005 else 0.0, 1.0, acc)
             + _least_time(abs(turn_error(th + off, heading)), DEFAULT_OMEGA_MAX, rot))
    assert k * 0.01 <= 2.0 * least + 1.0, f"took {k * 0.01:.1f} s; the limits allow {least:.2f} s"


def _least_time(distance: float, top: float, acc: float) -> float:
    """Shortest time (s) to cover `distance` from rest to rest at speed ≤ top and acceleration ≤ acc."""
    if distance <= top * top / acc:
        return 2.0 * math.sqrt(distance / acc)
    return distance / top + top / acc
