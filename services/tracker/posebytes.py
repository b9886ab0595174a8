"""A RobotPose's wire bytes written straight from the tracker's numbers, for the control path.

`encode(RobotPose(...))` (pydantic: validate, then serialise) is the wire format and stays it:
`pose_bytes` writes the same bytes, field for field, when every value is plainly inside the
model's bounds, and returns None otherwise, so that the caller builds the model, whose
validation then refuses the pose (or encodes it, e.g. a tiny heading whose JSON needs pydantic's
exponent form). Just after detectMarkers, with the caches cold, building and encoding the
model took about 90 µs of CPU for a frame's first pose and this about 25 (the put itself 40).
tests/test_tracker_posebytes.py holds the two to the same bytes and the same refusals.

Units as RobotPose's: stamp and sent ns since the UTC epoch, x, y, uncertainty m, theta rad.
Pure: no I/O.
"""
from __future__ import annotations

from pydantic import ValidationError

from common.wire.messages import (
    ANGLE_LIMIT,
    COORD_LIMIT,
    INT64_MAX,
    MARKER_MAX,
    RADIUS_LIMIT,
    STAMP_MAX,
    STAMP_MIN,
    RobotPose,
    encode,
)

# the order pose_bytes writes; a change to the model's fields must change pose_bytes too
FIELDS = ("stamp", "seq", "robot", "x", "y", "theta", "uncertainty", "marker", "quality", "predicted", "sent")
if tuple(RobotPose.model_fields) != FIELDS:  # pragma: no cover - fails at import, loudly
    raise ImportError(f"RobotPose's fields are {tuple(RobotPose.model_fields)}, pose_bytes writes {FIELDS}: "
                      "update services/tracker/posebytes.py")

_ROBOT_JSON: dict[str, str] = {}  # robot id -> its JSON string, once the model accepted it


def _robot_json(robot: str) -> str | None:
    """The id's JSON string as the model writes it, or None when the model refuses the id."""
    if robot not in _ROBOT_JSON:
        try:
            pose = RobotPose(stamp=STAMP_MIN, seq=0, robot=robot, x=0.0, y=0.0, theta=0.0, uncertainty=0.0, marker=0)
        except (ValidationError, TypeError):
            return None
        # the model's own bytes for the id: the text between "robot": and ,"x":
        text = encode(pose).decode()
        _ROBOT_JSON[robot] = text[text.index('"robot":') + 8:text.index(',"x":')]
    return _ROBOT_JSON[robot]


def _plain(v, limit: float, low: float) -> str | None:
    # a float within [low, limit] whose repr is pydantic's JSON too: Python writes 1e-05 where
    # pydantic writes 0.00001 (and both write exponents differently), so an exponent form is left
    # to the model; NaN and inf fail the bounds
    if type(v) is not float or not low <= v <= limit:
        return None
    s = repr(v)
    return None if "e" in s else s


def pose_bytes(stamp: int, seq: int, robot: str, x: float, y: float, theta: float, uncertainty: float,
               marker: int, quality: float, predicted: bool, sent: int) -> bytes | None:
    """encode(RobotPose(stamp=stamp, ..., sent=sent)) when every value is plainly valid (Python
    floats and ints, inside the model's bounds, sent not before stamp), else None: then build the
    model (its validation says what is wrong)."""
    r = _ROBOT_JSON.get(robot) or _robot_json(robot)
    sx = _plain(x, COORD_LIMIT, -COORD_LIMIT)
    sy = _plain(y, COORD_LIMIT, -COORD_LIMIT)
    st = _plain(theta, ANGLE_LIMIT, -ANGLE_LIMIT)
    su = _plain(uncertainty, RADIUS_LIMIT, 0.0)
    sq = _plain(quality, 1.0, 0.0)
    if (r is None or sx is None or sy is None or st is None or su is None or sq is None
            or type(stamp) is not int or type(seq) is not int or type(marker) is not int or type(sent) is not int
            or type(predicted) is not bool or not STAMP_MIN <= stamp <= sent <= STAMP_MAX
            or not 0 <= seq <= INT64_MAX or not 0 <= marker <= MARKER_MAX):
        return None
    return (f'{{"stamp":{stamp},"seq":{seq},"robot":{r},"x":{sx},"y":{sy},"theta":{st},"uncertainty":{su},'
            f'"marker":{marker},"quality":{sq},"predicted":{"true" if predicted else "false"},"sent":{sent}}}'
            ).encode()
