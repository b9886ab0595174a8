"""Wire messages: one pydantic v2 model per message on the bus, and the registry that maps
a Zenoh encoding string (`application/json;<ModelName>`) to its model and JSON schema.

Conventions shared by every message:
- `stamp` is the first field: int nanoseconds of `time.time_ns()` (wall clock, UTC epoch),
  so machines with synchronised clocks agree; the recorder uses it as MCAP publish_time.
- Positions are metres and angles radians in the lab's floor frame unless a field says
  otherwise (RobotState's odometry is in the robot's own odometric frame).
- Every float must be finite, unknown keys are refused, strings and lists are bounded, and a
  payload larger than MAX_PAYLOAD_BYTES is refused before it is parsed.
- Every number has a range the JSON schema states (`minimum`/`maximum`): stamps are int64 ns
  within the years 2000..2200, counters and sequence numbers fit int64, positions lie within
  COORD_LIMIT of the floor origin, speeds, angles, radii and durations within physical limits.
  A value outside is refused like any other schema error, so no receiver (the recorder's MCAP
  writer packs stamps into 64 bits) ever sees 10^20.
- Fields that one sender stamps on one clock keep their order: a RobotPose's `sent` (published)
  is not earlier than its `stamp` (captured), a Target's heading comes with its tolerance.

Pure: no I/O, no Zenoh.
"""
from __future__ import annotations

import time
from typing import Annotated, Literal

import math

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, JsonValue, ValidationError, model_validator

from common.errors import CovfleetError, describe_field_errors
from common.coverage.types import Scheme

# A CoverageSnapshot of 256 robots with detailed cells stays well below this.
MAX_PAYLOAD_BYTES = 1 << 20
ENCODING_PREFIX = "application/json;"

INT64_MAX = 2**63 - 1
INT64_MIN = -(2**63)
# 2000-01-01 and 2200-01-01 UTC in ns: a wall-clock stamp outside is a broken clock or a forgery.
STAMP_MIN = 946_684_800 * 10**9
STAMP_MAX = 7_258_118_400 * 10**9
# m: every position (floor frame) within 10 km of the origin; lab and scenario files are held to
# the same limit, so a valid file can only produce valid messages.
COORD_LIMIT = 1e4
ODOMETRY_LIMIT = 1e6        # m: odometric position (a robot's own frame drifts with distance driven)
ANGLE_LIMIT = 2 * math.pi   # rad: headings are wrapped to (−π, π]; one turn either way is accepted
SPEED_LIMIT = 10.0          # m/s: ten times an AmigoBot's top speed
SIP_SPEED_LIMIT = 32.768    # m/s: an ARCOS SIP's int16 mm/s
TURN_RATE_LIMIT = 50.0      # rad/s
DURATION_LIMIT = 3600.0     # s: a planner step or a measured duration
RADIUS_LIMIT = COORD_LIMIT  # m: sensing and uncertainty radii
MARKER_MAX = 999            # largest id of the largest ArUco dictionary (DICT_*_1000)
PID_MAX = 2**22             # Linux pid_max limit

Id = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")]
Stamp = Annotated[int, Field(ge=STAMP_MIN, le=STAMP_MAX,
                             description="ns since the UTC epoch (time.time_ns()), years 2000..2200")]
Seq = Annotated[int, Field(ge=0, le=INT64_MAX)]
Count = Annotated[int, Field(ge=0, le=INT64_MAX)]
Text = Annotated[str, Field(max_length=256)]
Coord = Annotated[float, Field(ge=-COORD_LIMIT, le=COORD_LIMIT, description="m, floor frame")]
Odometry = Annotated[float, Field(ge=-ODOMETRY_LIMIT, le=ODOMETRY_LIMIT, description="m, odometric frame")]
Angle = Annotated[float, Field(ge=-ANGLE_LIMIT, le=ANGLE_LIMIT, description="rad")]
Speed = Annotated[float, Field(ge=-SPEED_LIMIT, le=SPEED_LIMIT, description="m/s")]
TurnRate = Annotated[float, Field(ge=-TURN_RATE_LIMIT, le=TURN_RATE_LIMIT, description="rad/s")]
Radius = Annotated[float, Field(ge=0, le=RADIUS_LIMIT, description="m")]
Percent = Annotated[float, Field(ge=0, le=1e9, description="percent (above 100 only with a density > 1)")]
Point = tuple[Coord, Coord]
Ring = Annotated[list[Point], Field(min_length=3, max_length=4096)]


def now_ns() -> int:
    """Wall-clock stamp for a message: ns since the UTC epoch."""
    return time.time_ns()


class Message(BaseModel):
    """Base of every wire message: strict (finite floats, no extra keys), immutable."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class RobotPose(Message):
    """A robot's pose seen by the tracker, floor frame (m, rad), stamped with the frame's capture time."""

    stamp: Stamp                      # capture time of the camera frame
    seq: Seq                          # tracker frame sequence number
    robot: Id
    x: Coord
    y: Coord
    theta: Angle                      # heading (rad), counter-clockwise from floor +x
    uncertainty: Radius               # r: bound on the position error (m)
    marker: int = Field(ge=0, le=MARKER_MAX)  # ArUco id the pose came from
    quality: float = Field(default=1.0, ge=0, le=1)  # detection score, 1 = best
    predicted: bool = False           # True when coasted (marker not seen in this frame)
    # when the tracker published it (its clock, ns): receivers estimate its clock offset from
    # this, whose delivery floor is the bus alone, not the camera pipeline (common/trust/clock.py)
    sent: Stamp | None = Field(default=None, description="ns since the UTC epoch when the tracker published "
                               "the pose (its clock), not earlier than stamp")

    @model_validator(mode="after")
    def _sent_not_before_capture(self) -> "RobotPose":
        # one clock (the tracker's) writes both: a pose published before its frame was captured is
        # a forgery or a broken clock, and its `sent` would bend the receiver's offset estimate
        if self.sent is not None and self.sent < self.stamp:
            raise ValueError(f"sent = {self.sent} is earlier than stamp = {self.stamp} (ns): a pose cannot be "
                             "published before its frame was captured")
        return self


class Target(Message):
    """A planner's target for one robot (floor frame, m), valid until `valid_until` (ns).

    With `heading` (rad, floor frame, CCW from +x) it is a pose target: the robot turns to it
    once at the point, and has arrived when within `heading_tolerance` (rad) of it too. Both
    are given together or not at all; without them the target is a point, as in the chapter."""

    stamp: Stamp
    seq: Seq                          # plan sequence number (one per planner step)
    robot: Id
    x: Coord
    y: Coord
    valid_until: Stamp
    heading: Angle | None = None      # rad, floor frame; None: any heading will do
    heading_tolerance: float | None = Field(default=None, gt=0, le=math.pi)  # rad

    @model_validator(mode="after")
    def _heading_with_tolerance(self) -> "Target":
        if (self.heading is None) != (self.heading_tolerance is None):
            raise ValueError("heading and heading_tolerance must be given together")
        return self


CommandReason = Literal[
    "drive",          # moving toward the target
    "turn",           # turning in place: to face a pose target's point, or at it to its heading
    "arrived",        # within tolerance of the target: zero velocity
    "stale_target",   # newest target older than the target timeout
    "stale_pose",     # newest pose older than the pose timeout
    "clock_offset",   # the pose sender's clock offset cannot be bounded well enough (common/trust/clock.py)
    "no_target",      # no target received yet
    "no_pose",        # no pose received yet
    "estop",          # fleet e-stop engaged
    "region",         # command would leave the region
    "collision_guard",  # no command is known to keep the body off the other robots and the wall: stopped
    "make_way",       # parked at (or held short of) its target, it backs off for a neighbour pinned against it (common/guard.py)
    "link_lost",      # serial link to the robot lost
    "connect",        # zero velocity sent first on (re)connect
    "keepalive",      # repeat of the last command to feed the robot's watchdog
    "shutdown",       # service stopping
    # robot health and teleop (services/robot_bridge/health.py)
    "battery_low",    # battery below the stop threshold (until it is back above the warn threshold)
    "stalled",        # a wheel reported stalled (pushing against something): zero for a hold time
    "motors_disabled",  # the robot's motors are off (Motors button): zero, so it cannot lurch on re-enable
    "teleop",         # driven by `covfleet teleop` (through the same safety rules)
    "teleop_deadman",  # teleop: no key for the dead-man time -> zero
]


class WheelCommand(Message):
    """The command a bridge sent to its robot (m/s, rad/s) and why."""

    stamp: Stamp
    robot: Id
    v: Speed                          # forward speed (m/s)
    omega: TurnRate                   # turn rate (rad/s), counter-clockwise positive
    left: Speed                       # left wheel speed (m/s)
    right: Speed                      # right wheel speed (m/s)
    reason: CommandReason
    pose_stamp: Stamp | None = None   # capture stamp of the pose this command was computed from
    target_seq: Seq | None = None     # plan seq of the target this command drives to
    # this bridge's record count, one more per record: a gap shows a record lost on the bus (the
    # other bridges bound a neighbour's reach from its records only while there is none, common.guard.HeldClocks)
    seq: Seq | None = None


LinkStatus = Literal["connecting", "up", "lost", "closed"]


# Why a bridge refused an e-stop (its status counts each as rejected_estop_<kind>; see
# docs/time-and-trust.md, rule 6): a stamp outside int64 ns or more than future_tolerance ahead of
# the bridge's clock, a release with nothing engaged, one made before the engage arrived, one
# stamped more than future_tolerance in the bridge's past (a replay, or the sender's clock behind)
EStopRefusal = Literal["stamp_out_of_range", "stamp_future", "release_not_engaged", "release_not_newer",
                       "release_too_old"]
CLOCK_GAP_LIMIT = 1e10  # s: two stamps of the years 2000..2200 lie at most this far apart


class EStopVerdict(Message):
    """What a bridge made of one e-stop it decoded: the e-stop (its stamp, by its sender's
    clock, and its source) and the bridge's answer, so the sender learns why a release did not
    take (`covfleet estop` reports it per robot)."""

    estop_stamp: Stamp                # the EStop's stamp (its sender's clock)
    source: Text                      # the EStop's source
    engaged: bool                     # what the EStop asked (True: engage, False: release)
    latched: bool                     # the bridge's e-stop after it (True: engaged: the robot is held)
    refused: EStopRefusal | None = None  # None: taken (or an engage while engaged already)
    # s: receive time by the bridge's clock minus the EStop's stamp (positive: stamped in the
    # bridge's past, a sender's clock behind; negative: ahead), and the bound it is held to
    behind: float = Field(ge=-CLOCK_GAP_LIMIT, le=CLOCK_GAP_LIMIT, description="s")
    future_tolerance: float = Field(ge=0, le=DURATION_LIMIT, description="s")


BATTERY_RANGE_V = 100.0   # V: what RobotState carries of a battery reading and its thresholds
BATTERY_WARN_MARGIN_V = 0.5   # V: a warn threshold not above the stop one is put this far above it


class RobotState(Message):
    """A robot's own report (ARCOS SIP) in SI units, plus the bridge's link status and counters."""

    stamp: Stamp
    robot: Id
    x: Odometry = 0.0                 # odometric position (m), robot's odometry frame
    y: Odometry = 0.0
    theta: Angle = 0.0                # odometric heading (rad)
    # measured wheel speeds (m/s): whatever a SIP's int16 mm/s can carry, so a glitching robot's
    # report is still published (and recorded) rather than failing the bridge's state tick
    left_speed: float = Field(default=0.0, ge=-SIP_SPEED_LIMIT, le=SIP_SPEED_LIMIT)
    right_speed: float = Field(default=0.0, ge=-SIP_SPEED_LIMIT, le=SIP_SPEED_LIMIT)
    battery: float = Field(default=0.0, ge=0, le=BATTERY_RANGE_V)  # volts (a SIP's byte of 0.1 V: at most 25.5)
    left_stalled: bool = False
    right_stalled: bool = False
    motors_enabled: bool = False
    sonar: list[Annotated[float, Field(ge=0, le=100)]] = Field(default_factory=list, max_length=32)  # m
    link: LinkStatus = "connecting"
    sip_count: Count = 0              # SIPs received on this connection
    bad_packets: Count = 0            # checksum/framing errors
    reconnects: Count = 0
    commands_sent: Count = 0
    # the bridge's reading of the robot's health (services/robot_bridge/health.py) and its battery thresholds (V)
    health: Literal["unknown", "ok", "battery_warn", "battery_low", "stalled", "motors_disabled"] = "unknown"
    battery_warn: float | None = Field(default=None, ge=0, le=BATTERY_RANGE_V)
    battery_stop: float | None = Field(default=None, ge=0, le=BATTERY_RANGE_V)
    # the bridge's answer to the newest e-stop of each of its last few sources, newest last
    estops: list[EStopVerdict] = Field(default_factory=list, max_length=8)


class PolygonRings(Message):
    """One polygon piece: exterior ring and holes, floor frame (m); rings are not closed (last != first)."""

    exterior: Ring
    holes: list[Ring] = Field(default_factory=list, max_length=64)


class RobotCell(Message):
    """One robot's entry in a CoverageSnapshot."""

    robot: Id
    cell: list[PolygonRings] = Field(default_factory=list, max_length=64)  # pieces (empty cell allowed)
    x: Coord                          # position used for this step (m)
    y: Coord
    guaranteed_radius: Radius         # radius of the guaranteed sensing disk (m)
    held: bool = False                # left out of this step
    # why it is held: its pose is stale, its bridge has no liveliness token, or teleop took it
    held_because: Literal["stale_pose", "no_bridge", "teleop"] | None = None


class CoverageSnapshot(Message):
    """The planner's step: every robot's cell and the coverage metrics."""

    stamp: Stamp
    seq: Seq
    scheme: Scheme
    robots: list[RobotCell] = Field(max_length=256)
    H: float = Field(ge=0, le=1e12)   # coverage objective (φ units · m²)
    Hr: Percent                       # H normalised by the region's measure (%)
    Ha: Percent                       # covered area fraction (%)
    step_duration: float = Field(ge=0, le=DURATION_LIMIT)  # s spent computing this step
    plan_round: Count = 0             # target rounds issued so far (experiment protocol)
    converged: bool = False           # the last round moved every target less than the convergence step


class EStop(Message):
    """Fleet emergency stop: engaged=True stops every robot until a release (engaged=False)."""

    stamp: Stamp
    engaged: bool
    reason: Text = ""
    source: Text = ""


class TruePose(Message):
    robot: Id
    x: Coord
    y: Coord
    theta: Angle


class TruePoses(Message):
    """The simulator's ground truth (floor frame), for the synthetic camera and analysis."""

    stamp: Stamp
    poses: list[TruePose] = Field(max_length=256)


class Contact(Message):
    """One contact the simulator saw between two bodies, or a body and the wall (floor frame, m):
    published when it starts, while it lasts (every 0.5 s) and when it ends."""

    stamp: Stamp
    a: Id                              # robot
    b: Id                              # the other robot, or "wall"
    x: Coord                           # where: the middle of the touching region
    y: Coord
    depth: Radius                      # deepest penetration so far (m); 0 = touching, pushed back
    duration: float = Field(ge=0, le=1e9, description="s")  # since it started
    started: Stamp
    ended: bool = False
    count: Count = 0                   # contacts seen so far in this simulator run


def _finite_json(value: JsonValue) -> JsonValue:
    # pydantic's JsonValue accepts NaN/Infinity in JSON input; the bus does not.
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{value} is not a finite number")
    if isinstance(value, int) and not isinstance(value, bool) and not INT64_MIN <= value <= INT64_MAX:
        raise ValueError(f"{value} is outside the int64 range")
    if isinstance(value, dict):
        for v in value.values():
            _finite_json(v)
    elif isinstance(value, list):
        for v in value:
            _finite_json(v)
    return value


FiniteJson = Annotated[JsonValue, AfterValidator(_finite_json)]


class ServiceStatus(Message):
    """What a service's status queryable answers."""

    stamp: Stamp
    service: Id
    instance: Id
    version: Text
    started: Stamp
    lab: Id = "sim"
    pid: int = Field(default=0, ge=0, le=PID_MAX)
    # int64 either way: a counter may be a signed estimate (a clock offset in ns)
    counters: dict[Annotated[str, Field(max_length=64)], Annotated[int, Field(ge=INT64_MIN, le=INT64_MAX)]] = \
        Field(default_factory=dict, max_length=256)
    config: dict[Annotated[str, Field(max_length=64)], FiniteJson] = Field(default_factory=dict, max_length=256)


class AliveChange(Message):
    """A liveliness token appeared (alive=True) or went (alive=False); recorded by the recorder."""

    stamp: Stamp
    key: Annotated[str, Field(max_length=512)]
    service: Id | None = None
    instance: Id | None = None
    alive: bool


# -- lab sessions: trials and teleop (issue 14) -----------------------------------------------
TrialName = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.+-]+$")]
TrialEventKind = Literal[
    "start",    # a trial opened: the fleet is armed, start poses recorded
    "stop",     # the trial closed: every robot holds where it is
    "home",     # driving every robot back to the start poses
    "homed",    # every robot is within d_t of its start pose, holding there
]


class TrialEvent(Message):
    """A trial marker on covfleet/<lab>/trial/event (recorded like any message): the trial's
    metadata travels with its start marker. Poses in the floor frame (m, rad)."""

    stamp: Stamp
    trial: TrialName
    event: TrialEventKind
    who: Text = ""                    # user@host of whoever asked (or "planner" for autostart)
    lab_file: Text = ""               # path of the lab file the planner runs
    lab: Id = "sim"
    robots: list[Id] = Field(default_factory=list, max_length=256)  # robots in the trial
    poses: list[TruePose] = Field(default_factory=list, max_length=256)  # start poses, or home targets
    reason: Text = ""


class RobotTrialStats(Message):
    """One robot's part of a TrialSummary: how often and why its bridge commanded zero."""

    robot: Id
    stops: dict[Annotated[str, Field(max_length=32)], Count] = Field(default_factory=dict, max_length=32)
    contacts: Count = 0               # stall episodes reported by the robot (SIP stall bits)
    min_battery: float | None = Field(default=None, ge=0, le=100)  # V


class TrialSummary(Message):
    """Published when a trial closes (covfleet/<lab>/trial/summary): H_a start -> end (%),
    duration (s), stops by reason (bridge commands that entered a stop reason) and contacts."""

    stamp: Stamp
    trial: TrialName
    started: Stamp
    ended: Stamp
    duration: float = Field(ge=0, le=1e7)  # s
    Ha_start: Percent | None = None
    Ha_end: Percent | None = None
    plan_rounds: Count = 0
    robots: list[RobotTrialStats] = Field(default_factory=list, max_length=256)
    reason: Text = ""                 # why it closed (operator stop, planner shutdown, ...)


TrialAction = Literal["start", "stop", "home", "state"]


class TrialRequest(Message):
    """A request to the planner's trial queryable (covfleet/<lab>/trial/control)."""

    stamp: Stamp
    action: TrialAction
    name: TrialName | None = None
    who: Text = ""
    allow_missing: bool = False       # start/home: robots without a bridge or pose are left out


class TrialReply(Message):
    """The planner's answer to a TrialRequest: accepted or refused, with the reason."""

    stamp: Stamp
    ok: bool
    state: Literal["idle", "running", "holding", "homing", "homed"]
    trial: TrialName | None = None
    reason: Text = ""
    robots: list[Id] = Field(default_factory=list, max_length=256)
    poses: list[TruePose] = Field(default_factory=list, max_length=256)
    teleop: list[Id] = Field(default_factory=list, max_length=256)  # robots taken out by teleop now


TELEOP_DEADMAN = 0.3   # s without a TeleopCommand -> the bridge commands zero
TELEOP_HOLD = 10.0     # s without one -> the robot is back on its targets (and in its trial)


class TeleopCommand(Message):
    """`covfleet teleop` -> one bridge (covfleet/<lab>/robot/<id>/teleop): drive at (v m/s,
    omega rad/s). The bridge applies its safety rules and a dead-man: no command for 0.3 s ->
    zero. release=True hands the robot back to its targets at once."""

    stamp: Stamp
    robot: Id
    seq: Seq = 0
    v: float = Field(default=0.0, ge=-2.0, le=2.0)
    omega: float = Field(default=0.0, ge=-10.0, le=10.0)
    release: bool = False
    source: Text = ""


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (RobotPose, Target, WheelCommand, RobotState, CoverageSnapshot, EStop, TruePoses,
                ServiceStatus, AliveChange, Contact, TrialEvent, TrialSummary, TrialRequest, TrialReply,
                TeleopCommand)
}


class DecodeError(CovfleetError, ValueError):
    """A payload cannot be used. `kind` is one of not_json | schema | too_large | unknown_type."""

    KINDS = ("not_json", "schema", "too_large", "unknown_type")

    def __init__(self, kind: str, detail: str) -> None:
        assert kind in self.KINDS, kind
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


def encoding_of(model: type[Message] | Message) -> str:
    """The Zenoh encoding string of a model class or instance: `application/json;<ModelName>`."""
    cls = model if isinstance(model, type) else type(model)
    return ENCODING_PREFIX + cls.__name__


def model_name_of(encoding: str) -> str | None:
    """The model name an encoding string carries (`application/json;RobotPose` -> RobotPose), or None."""
    if encoding.startswith(ENCODING_PREFIX):
        return encoding[len(ENCODING_PREFIX):] or None
    return None


def model_for_encoding(encoding: str) -> type[Message] | None:
    """The registered model of an encoding string, or None when it names no known model."""
    name = model_name_of(encoding)
    return MESSAGE_TYPES.get(name) if name else None


def json_schema(model: type[Message]) -> dict:
    """The JSON schema (draft 2020-12, pydantic's) used as the MCAP channel schema."""
    return model.model_json_schema()


def encode(message: Message) -> bytes:
    """JSON bytes of a message (compact, fields in declared order: `stamp` first)."""
    # the model's own serializer, the bytes of model_dump_json() without its str round trip
    # (1.2 against 2.1 µs for a RobotPose): every pose, command and record goes through here
    return type(message).__pydantic_serializer__.to_json(message)


def _describe(exc: ValidationError, model: type[Message]) -> str:
    return f"{model.__name__}: " + "; ".join(describe_field_errors(exc.errors(), width=60, limit=5))


def decode(encoding: str, payload: bytes | bytearray | memoryview | str,
           expected: type[Message] | None = None, *, max_bytes: int = MAX_PAYLOAD_BYTES) -> Message:
    """Parse and validate a payload.

    The model is the one the encoding names; when `expected` is given the encoding must name
    that model (or be plain `application/json`, which is then read as `expected`).
    Raises DecodeError with kind too_large, unknown_type, not_json or schema.
    """
    size = len(payload)
    if size > max_bytes:
        raise DecodeError("too_large", f"payload of {size} bytes exceeds the {max_bytes}-byte limit")
    model = model_for_encoding(encoding)
    if expected is not None:
        if model is None and encoding in ("application/json", ""):
            model = expected
        elif model is not expected:
            raise DecodeError("unknown_type", f"encoding {encoding!r} is not {encoding_of(expected)!r}")
    if model is None:
        raise DecodeError("unknown_type", f"encoding {encoding!r} names no known message model")
    try:
        return model.__pydantic_validator__.validate_json(payload)  # model_validate_json's own call
    except ValidationError as exc:
        if any(e["type"] == "json_invalid" for e in exc.errors()):
            raise DecodeError("not_json", f"{model.__name__}: {exc.errors()[0]['msg']}") from None
        raise DecodeError("schema", _describe(exc, model)) from None


# -- camera frames (issue 13): the tracker's low-rate JPEGs for the live view and the recording --
MAX_FRAME_JPEG_BYTES = 600_000  # base64 in JSON: ~800 kB, under MAX_PAYLOAD_BYTES
Pixel = Annotated[float, Field(ge=-1e5, le=1e5, description="px, OpenCV convention (pixel centres at integers)")]
CameraMatrixEntry = Annotated[float, Field(ge=-1e7, le=1e7, description="px (K) or 1 (distortion)")]
PoseEntry = Annotated[float, Field(ge=-1e6, le=1e6, description="m (position) or 1 (quaternion)")]


class MarkerDetection(Message):
    """One ArUco marker found in a CameraFrame: its id and corners (px of that frame's image,
    OpenCV order: top-left, top-right, bottom-right, bottom-left of the marker)."""

    id: int = Field(ge=0, le=65535)
    corners: Annotated[list[tuple[Pixel, Pixel]], Field(min_length=4, max_length=4)]
    role: Literal["reference", "robot", "unknown"] = "unknown"
    robot: Id | None = None


class CameraFrame(Message):
    """A tracker frame as JPEG (downscaled to width x height px) with the markers detected in
    it and the camera intrinsics scaled to that size (K row-major 3x3 px, D OpenCV plumb_bob
    or rational coefficients). In JSON `jpeg` is base64."""

    model_config = ConfigDict(ser_json_bytes="base64", val_json_bytes="base64")

    stamp: Stamp                      # capture time of the frame
    seq: Seq                          # tracker frame number
    width: int = Field(gt=0, le=8192)
    height: int = Field(gt=0, le=8192)
    jpeg: bytes = Field(max_length=MAX_FRAME_JPEG_BYTES)
    markers: list[MarkerDetection] = Field(default_factory=list, max_length=256)
    K: Annotated[list[CameraMatrixEntry], Field(min_length=9, max_length=9)] | None = None
    D: list[CameraMatrixEntry] = Field(default_factory=list, max_length=14)
    floor_ok: bool = False            # the tracker had a floor calibration for this frame
    # the camera's optical frame (+x right, +y down, +z forward) in the floor frame, from the
    # floor calibration: x, y, z (m), qx, qy, qz, qw; None without a floor calibration
    camera_pose: Annotated[list[PoseEntry], Field(min_length=7, max_length=7)] | None = None


MESSAGE_TYPES[CameraFrame.__name__] = CameraFrame
