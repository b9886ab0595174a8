"""The target protocol's pure parts (common.coverage.planning): law targets capped and kept in
Ω ⊖ disk(r_i), the projection behind them, and when a new round starts."""
from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from common.coverage.planning import PlanSettings, TargetProtocol, law_targets, project_into, round_displacement
from common.coverage.region import CHAPTER_REGION_VERTICES, make_region

REGION = make_region(CHAPTER_REGION_VERTICES)


@settings(max_examples=60, deadline=None)
@given(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(0.0, 0.2))
def test_projection_lands_strictly_inside_the_shrunk_region(x, y, margin):
    allowed = REGION.shrunk(margin)
    got = project_into(REGION, (x, y), margin)
    assert allowed.covers(shapely.Point(got))
    if allowed.covers(shapely.Point(x, y)):
        assert tuple(got) == (x, y)  # an allowed point is left exactly where it is
    else:  # the nearest allowed point, nudged at most 1 nm inwards
        assert np.hypot(got[0] - x, got[1] - y) == pytest.approx(allowed.distance(shapely.Point(x, y)), abs=1e-8)


def test_projection_with_no_room_goes_to_the_centroid():
    c = REGION.polygon.centroid
    assert tuple(project_into(REGION, (0.4, 0.4), 5.0)) == pytest.approx((c.x, c.y))


def test_law_targets_are_capped_and_constrained():
    s = PlanSettings(step=0.1, max_displacement=0.05)
    positions = np.array([[0.0, 0.0], [0.0, 0.0], [0.45, 0.0]])
    u = np.array([[0.1, 0.0], [10.0, 0.0], [1.0, 0.0]])   # small, huge, and out through ∂Ω
    targets = law_targets(REGION, positions, u, np.array([0.0, 0.0, 0.03]), s)
    assert targets[0] == pytest.approx([0.01, 0.0])       # step·u, under the cap
    assert targets[1] == pytest.approx([0.05, 0.0])       # capped at max_displacement
    assert REGION.shrunk(0.03).covers(shapely.Point(targets[2]))
    assert REGION.signed_distance(targets[2]) == pytest.approx(0.03, abs=1e-8)  # stopped on ∂Ω_i^s


def test_experiment_rounds_wait_for_every_robot():
    proto = TargetProtocol(PlanSettings(mode="experiment", tolerance=0.02, replan_timeout=5.0))
    assert proto.due({"a": (0, 0)}, now=0.0)               # no round yet
    proto.start_round({"a": (0.1, 0.0), "b": (0.0, 0.1)}, now=0.0)
    assert not proto.due({"a": (0.1, 0.0), "b": (0.0, 0.0)}, now=1.0)   # b is 0.1 m short
    assert proto.due({"a": (0.1, 0.0), "b": (0.0, 0.09)}, now=1.0)      # both within d_t
    assert proto.due({"a": (0.1, 0.0), "c": (0.3, 0.0)}, now=1.0)      # c joined the fleet
    assert proto.due({"a": (0.0, 0.0), "b": (0.0, 0.0)}, now=5.0)       # replan timeout
    assert proto.rounds == 1


def test_a_robot_held_for_a_moment_is_still_one_of_its_round_and_one_held_longer_has_left():
    proto = TargetProtocol(PlanSettings(mode="experiment", tolerance=0.02, replan_timeout=5.0, hold_grace=1.0))
    proto.start_round({"a": (0.1, 0.0), "b": (0.0, 0.1)}, now=0.0)
    # b held (a stale pose) while a has arrived: the round waits for b, whose target is kept
    assert not proto.due({"a": (0.1, 0.0)}, now=1.0)
    assert not proto.due({"a": (0.1, 0.0)}, now=1.9)
    assert proto.targets["b"].tolist() == [0.0, 0.1]
    # back within hold_grace, still on its way: the round goes on; arrived: a new round
    assert not proto.due({"a": (0.1, 0.0), "b": (0.0, 0.0)}, now=1.95)
    assert proto.due({"a": (0.1, 0.0), "b": (0.0, 0.095)}, now=2.0)
    # held longer than hold_grace: b has left, and the others' next round is planned without it,
    # also when it is back by the time the planner looks (seen() is told every period)
    proto.start_round({"a": (0.1, 0.0), "b": (0.0, 0.1)}, now=2.0)
    proto.seen(["a"], now=2.5)
    assert not proto.due({"a": (0.0, 0.0)}, now=2.6)
    proto.seen([], now=3.5)   # nobody active: nothing to plan, but the absence is counted
    assert proto.due({"a": (0.0, 0.0), "b": (0.0, 0.0)}, now=3.6)
    proto.start_round({"a": (0.1, 0.0), "b": (0.0, 0.1)}, now=3.6)
    assert not proto.due({"a": (0.0, 0.0), "b": (0.0, 0.0)}, now=3.7) and not proto.absent and not proto.left


def test_round_displacement_is_the_largest_move():
    assert round_displacement({"a": (0, 0), "b": (1, 1)}, {"a": (0.003, 0.004), "b": (1, 1), "c": (9, 9)}) \
        == pytest.approx(0.005)


def test_heading_targets_integrate_the_rotation_law_capped_and_wrapped():
    from common.coverage.planning import heading_targets

    s = PlanSettings(step=0.1, max_rotation=0.5)
    out = heading_targets(np.array([0.0, 1.0, 3.1, -3.1]), np.array([2.0, -30.0, 1.0, 0.0]), s)
    assert out[0] == pytest.approx(0.2)                   # θ + step·ω
    assert out[1] == pytest.approx(0.5)                   # capped at max_rotation
    assert out[2] == pytest.approx(3.2 - 2 * np.pi)       # wrapped to (−π, π]
    assert out[3] == pytest.approx(-3.1)


def test_a_pose_target_round_waits_for_the_heading_too():
    from common.coverage.planning import round_rotation

    proto = TargetProtocol(PlanSettings(mode="experiment", tolerance=0.02, heading_tolerance=0.05))
    proto.start_round({"a": (0.1, 0.0), "b": (0.0, 0.1)}, now=0.0, headings={"a": 3.1})
    assert not proto.due({"a": (0.1, 0.0, 2.9), "b": (0.0, 0.1, 0.0)}, now=1.0)   # a is 0.2 rad short
    assert not proto.due({"a": (0.1, 0.0), "b": (0.0, 0.1)}, now=1.0)             # a's heading unknown
    assert proto.due({"a": (0.1, 0.0, -3.14), "b": (0.0, 0.1, 2.0)}, now=1.0)     # within d_θ across ±π
    assert round_rotation({"a": 3.1, "b": 0.0}, {"a": -3.1, "b": 0.01}) == pytest.approx(2 * np.pi - 6.2)


def test_the_rotation_law_is_evaluated_at_the_sent_heading_while_a_robot_is_still_turning():
    from common.coverage.planning import reference_headings

    ref = reference_headings({"a": 1.0, "b": 0.5, "c": 3.12, "d": 0.2}, {"a": 1.02, "b": -0.7, "c": -3.14}, 0.05)
    assert ref["a"] == 1.0            # within d_θ of what it was sent: as measured
    assert ref["b"] == -0.7           # 1.2 rad off (turned aside to drive): the heading it is going to
    assert ref["c"] == 3.12           # 0.023 rad away across ±π: as measured
    assert ref["d"] == 0.2            # never sent one
