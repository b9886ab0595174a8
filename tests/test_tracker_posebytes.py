"""pose_bytes (the tracker's RobotPose bytes without the model) against the model itself: the
same bytes for every pose the model accepts and pose_bytes writes, None for every pose the
model refuses, over random poses of every magnitude and the bounds' edges."""
from __future__ import annotations

import math
import random

import pytest
from pydantic import ValidationError

from common.wire.messages import (
    ANGLE_LIMIT,
    COORD_LIMIT,
    MARKER_MAX,
    RADIUS_LIMIT,
    STAMP_MAX,
    STAMP_MIN,
    RobotPose,
    encode,
)
from services.tracker.posebytes import FIELDS, pose_bytes

STAMP = 1_797_566_738_959_274_905


def _model_bytes(**kw) -> bytes | None:
    try:
        return encode(RobotPose(**kw))
    except ValidationError:
        return None


def _pose(**over):
    kw = dict(stamp=STAMP, seq=7, robot="r0", x=0.25, y=-0.5, theta=1.0, uncertainty=0.032, marker=3, quality=1.0,
              predicted=False, sent=STAMP + 250_000)
    kw.update(over)
    return kw


def _check(kw) -> bytes | None:
    """pose_bytes agrees with the model: its bytes when it writes any, and never bytes for a pose
    the model refuses. Returns pose_bytes' answer."""
    fast = pose_bytes(*(kw[f] for f in FIELDS))
    model = _model_bytes(**kw)
    if fast is not None:
        assert fast == model, kw
    if model is None:
        assert fast is None, kw
    return fast


def test_the_fields_are_the_models_in_its_order():
    assert FIELDS == tuple(RobotPose.model_fields)


def test_a_lab_pose_is_written_as_the_model_encodes_it():
    kw = _pose()
    assert pose_bytes(*(kw[f] for f in FIELDS)) == encode(RobotPose(**kw))
    kw = _pose(predicted=True, quality=0.0, theta=-math.pi, x=-0.0, robot="robot_7-b", marker=MARKER_MAX)
    assert pose_bytes(*(kw[f] for f in FIELDS)) == encode(RobotPose(**kw))


def test_random_poses_of_every_magnitude_give_the_models_bytes():
    rng = random.Random(16)
    written = 0
    for _ in range(20000):
        def num(limit, decades):
            # magnitudes from `decades` below the limit (an exponent in JSON below 1e-4) to just past it
            return rng.choice((-1, 1)) * limit * 10 ** rng.uniform(-decades, 0.02)
        kw = _pose(x=num(COORD_LIMIT, 9.5), y=num(COORD_LIMIT, 9.5), theta=num(ANGLE_LIMIT, 6),
                   uncertainty=abs(num(1.0, 5)), quality=rng.uniform(-0.02, 1.02), seq=rng.randrange(0, 2**40),
                   marker=rng.randrange(0, 1010), predicted=rng.random() < 0.5,
                   sent=STAMP + rng.randrange(-10, 10**9))
        written += _check(kw) is not None
    assert written > 5000  # the comparison above ran on thousands of written poses, not only refusals


@pytest.mark.parametrize("field,values", [
    ("x", [COORD_LIMIT, -COORD_LIMIT, math.nextafter(COORD_LIMIT, math.inf), math.nan, math.inf, -math.inf]),
    ("y", [COORD_LIMIT, math.nextafter(-COORD_LIMIT, -math.inf), math.nan]),
    ("theta", [ANGLE_LIMIT, -ANGLE_LIMIT, math.nextafter(ANGLE_LIMIT, math.inf), 1e-5, -3e-7, 0.0001, 0.0]),
    ("uncertainty", [0.0, -0.0, -1e-3, RADIUS_LIMIT, math.nextafter(RADIUS_LIMIT, math.inf)]),
    ("quality", [0.0, 1.0, math.nextafter(1.0, 2.0), -1e-9, math.nan]),
    ("marker", [0, MARKER_MAX, MARKER_MAX + 1, -1]),
    ("seq", [0, 2**63 - 1, 2**63, -1]),
    ("stamp", [STAMP_MIN, STAMP_MIN - 1, STAMP + 250_000, STAMP + 250_001]),  # the last: after sent
    ("sent", [STAMP, STAMP - 1, STAMP_MAX, STAMP_MAX + 1]),
    ("robot", ["", "a" * 64, "a" * 65, "r 1", 'r"1', "r\\1", "ρ1"]),
])
def test_the_bounds_edges_agree_with_the_model(field, values):
    for v in values:
        _check(_pose(**{field: v}))


def test_what_is_not_plainly_valid_is_left_to_the_model():
    # the model refuses these: pose_bytes must not write them
    for kw in (_pose(x=2 * COORD_LIMIT), _pose(theta=math.nan), _pose(sent=STAMP - 1), _pose(robot="r 1"),
               _pose(marker=MARKER_MAX + 1)):
        assert _model_bytes(**kw) is None and pose_bytes(*(kw[f] for f in FIELDS)) is None
    # the model accepts these, but its JSON differs from Python's repr or types: left to the model
    import numpy as np
    for kw in (_pose(theta=1e-5), _pose(x=np.float64(0.25)), _pose(x=1), _pose(predicted=1), _pose(marker=np.int64(3))):
        assert _model_bytes(**kw) is not None and pose_bytes(*(kw[f] for f in FIELDS)) is None
