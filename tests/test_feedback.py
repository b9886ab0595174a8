"""The chapter's feedback law (coverage-math §4) and the unicycle ↔ wheel mapping."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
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
