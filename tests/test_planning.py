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
    assert proto.due({"a": (0.1, 0.0)}, now=1.0)                        # b left the fleet
    assert proto.due({"a": (0.0, 0.0), "b": (0.0, 0.0)}, now=5.0)       # replan timeout
    assert proto.rounds == 1


def test_round_displacement_is_the_largest_move():
    assert round_displacement({"a": (0, 0), "b": (1, 1)}, {"a": (0.003, 0.004), "b": (1, 1), "c": (9, 9)}) \
        == pytest.approx(0.005)
