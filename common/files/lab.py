"""The lab file: one TOML file, read once and shared by every service.

It says where the region is, which robots exist (marker, serial port, sensing, uncertainty),
how the tracker sees them, how the planner and the bridges behave, and how Zenoh connects.
Every section but the ones a command needs is optional: `covfleet tracker detect` needs only
[tracker] and [[robots]]; the planner also needs [region].

A bad file is refused with the field and the reason (LabConfigError), never half-loaded.
Every number has a strict type and physical bounds (common.files.specs): sizes, speeds, rates and
timeouts are held to what keeps a robot safe (pose and target timeouts of at most
MAX_STALE_TIMEOUT s, a keep-alive well inside the AmigoBot's 2 s watchdog), marker ids to the
dictionary, start poses to Ω, patterns to what the scheme can use, robots to what the
planner's snapshot carries.
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from common.bodies import BodySpec
from common.errors import CovfleetError, describe_field_errors
from common.coverage.region import Region, make_region
from common.coverage.types import Scheme
from common.files.specs import (MAX_AGENTS, MAX_VERTICES, UNION_TAGS, Angle, DiskPattern, Int, Point, Real,
                                SensingPatternSpec, file_region, read_file_text)
from common.wire.messages import BATTERY_RANGE_V, BATTERY_WARN_MARGIN_V

# The chapter's experiment (§2.5): common sensing radius and the measured ArUco error bound.
EXPERIMENT_SENSING_RADIUS = 0.3
EXPERIMENT_UNCERTAINTY = 0.032

ARUCO_DICTIONARIES = tuple(
    f"DICT_{s}_{n}" for s in ("4X4", "5X5", "6X6", "7X7") for n in (50, 100, 250, 1000)
) + ("DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h10",
     "DICT_APRILTAG_36h11", "DICT_ARUCO_MIP_36h12")
# Markers each dictionary has (ids 0 .. n-1), as OpenCV's predefined dictionaries define them.
DICTIONARY_SIZES = {**{f"DICT_{s}_{n}": n for s in ("4X4", "5X5", "6X6", "7X7") for n in (50, 100, 250, 1000)},
                    "DICT_ARUCO_ORIGINAL": 1024, "DICT_APRILTAG_16h5": 30, "DICT_APRILTAG_25h9": 35,
                    "DICT_APRILTAG_36h10": 2320, "DICT_APRILTAG_36h11": 587, "DICT_ARUCO_MIP_36h12": 250}

# Safety bounds (s). The AmigoBot's watchdog stops it 2 s after its last command: a keep-alive
# of at most half that still feeds it when one command is lost. A stale pose or target must
# stop a robot within a few seconds, or "stale" means nothing.
ROBOT_WATCHDOG = 2.0
MAX_KEEPALIVE = ROBOT_WATCHDOG / 2
MAX_STALE_TIMEOUT = 3.0
MIN_PERIOD = 0.01       # s: 100 Hz; a control period below the serial link's round trip is noise
MAX_PERIOD = 1.0
AMIGOBOT_BAUDS = (9600, 19200, 38400, 57600, 115200)


# s an AmigoBot may take to act on a command (its servo/SIP cycle is 100 ms)
ROBOT_CYCLE = 0.1


def stop_margin(lab: "LabConfig") -> float:
    """s left to brake when the planner dies: stop_bound minus the newest target's age (a planner
    period), target_timeout, one bridge period to notice and one robot cycle to act."""
    b = lab.bridge
    return b.stop_bound - b.target_timeout - lab.planner.period - b.period - ROBOT_CYCLE


class LabConfigError(CovfleetError, ValueError):
    """The lab file cannot be used; the message names the file, the field and the reason."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class RegionSection(_Section):
    vertices: list[Point] = Field(min_length=3, max_length=MAX_VERTICES)

    @field_validator("vertices")
    @classmethod
    def _convex(cls, v: list[Point]) -> list[Point]:
        file_region(v, field="vertices")
        return v


class RobotSection(_Section):
    id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    marker: Int = Field(ge=0)            # within tracker.dictionary (checked by LabConfig)
    offset: tuple[Real, Real] = (0.0, 0.0)  # marker centre → robot point, robot body frame (m)
    yaw: Angle = 0.0                     # marker +x → robot heading (rad)
    port: str = Field(default="/dev/ttyUSB0", min_length=1, max_length=4096)  # serial port of the AmigoBot's USB adapter
    baud: Literal[AMIGOBOT_BAUDS] = 9600  # type: ignore[valid-type]
    sensing_radius: Real = Field(default=EXPERIMENT_SENSING_RADIUS, gt=0, le=100.0)  # m
    uncertainty: Real = Field(default=EXPERIMENT_UNCERTAINTY, ge=0, le=100.0)        # m
    pattern: SensingPatternSpec | None = None
    gain: Real = Field(default=1.0, gt=0, le=1e3)
    rotation_gain: Real = Field(default=1.0, ge=0, le=1e3)
    body: BodySpec = Field(default_factory=BodySpec)  # footprint about the robot point; default AmigoBot

    @field_validator("offset")
    @classmethod
    def _offset_on_the_robot(cls, v: tuple[float, float]) -> tuple[float, float]:
        if math.hypot(*v) > 2.0:
            raise ValueError(f"offset {list(v)} m: the marker must be on the robot (within 2 m of it)")
        return v

    @model_validator(mode="after")
    def _uncertainty_below_radius(self) -> "RobotSection":
        if self.uncertainty >= self.sensing_radius:
            raise ValueError(
                f"uncertainty {self.uncertainty} m must be smaller than sensing_radius {self.sensing_radius} m"
            )
        return self


class ReferenceMarker(_Section):
    id: Int = Field(ge=0)                 # within tracker.dictionary (checked by LabConfig)
    position: Point                       # marker centre on the floor (m)
    size: Real = Field(gt=0, le=10.0)     # side of the black square (m)
    yaw: Angle = 0.0                      # rad; 0 = marker +x along floor +x


class TrackerSection(_Section):
    dictionary: str = "DICT_4X4_50"
    camera: str | None = None             # FileStorage YAML, relative to the lab file
    marker_size: Real = Field(default=0.10, gt=0, le=2.0)    # m
    marker_height: Real = Field(default=0.15, ge=0, le=5.0)  # m
    corner_refinement: Literal["none", "subpix", "contour", "apriltag"] = "subpix"
    source: str = "synthetic"             # "synthetic" | "v4l2:/dev/video0" | video file | image folder
    width: Int = Field(default=1280, ge=16, le=16384)        # px
    height: Int = Field(default=720, ge=16, le=16384)        # px
    fps: Real = Field(default=30.0, ge=0.5, le=1000.0)
    coast_time: Real = Field(default=0.3, ge=0, le=MAX_STALE_TIMEOUT)  # s a lost marker is predicted before it is absent
    max_speed: Real = Field(default=1.5, gt=0, le=10.0)      # m/s; faster jumps are rejected
    reference: list[ReferenceMarker] = Field(default_factory=list, max_length=64)

    @field_validator("dictionary")
    @classmethod
    def _known_dictionary(cls, v: str) -> str:
        if v not in ARUCO_DICTIONARIES:
            raise ValueError(f"unknown ArUco dictionary {v!r}; use one of {', '.join(ARUCO_DICTIONARIES)}")
        return v


class PlannerSection(_Section):
    scheme: Scheme = "awgv"
    period: Real = Field(default=0.1, ge=MIN_PERIOD, le=MAX_PERIOD)  # T_s (s)
    target_tolerance: Real = Field(default=0.02, gt=0, le=1.0)      # d_t (m)
    mode: Literal["experiment", "continuous"] = "experiment"
    step: Real = Field(default=0.1, gt=0, le=10.0)                  # s of law integrated per target
    # move each round's targets the least so the robots' bodies standing on them keep
    # common.bodies.BODY_CLEARANCE + their uncertainty bounds apart and off the wall (the rule
    # common.coverage.planning.BodyRule, which `covfleet simulate` of a scenario with bodies
    # applies too: its `separate_bodies`); false: the chapter's bare targets, for experiments
    # (the collision guard, if on, still keeps the bodies apart on the way)
    separate_bodies: bool = True
    pose_timeout: Real = Field(default=0.5, gt=0, le=MAX_STALE_TIMEOUT)
    # time and trust (common/trust/clock.py, docs/time-and-trust.md): a stamp further ahead of this
    # machine's clock than future_tolerance s is refused; senders' offsets over clock_window s
    future_tolerance: Real = Field(default=5.0, gt=0, le=60)
    clock_window: Real = Field(default=5.0, ge=0.5, le=60)


class BridgeSection(_Section):
    motion: Literal["vel_rvel", "vel2"] = "vel_rvel"
    v_max: Real = Field(default=1.0, gt=0, le=1.0)                      # m/s: the AmigoBot's top speed
    omega_max: Real = Field(default=math.radians(100), gt=0, le=math.radians(360))  # rad/s
    period: Real = Field(default=0.1, ge=MIN_PERIOD, le=MAX_PERIOD)
    pose_timeout: Real = Field(default=0.5, gt=0, le=MAX_STALE_TIMEOUT)
    # s: older target -> zero. A dead planner must have every robot truly still within
    # stop_bound: its newest target may be a planner period old, the bridge notices within a
    # period, the robot takes up to a cycle to act and then brakes (the speed cap below)
    target_timeout: Real = Field(default=0.5, gt=0, le=MAX_STALE_TIMEOUT)
    keepalive: Real = Field(default=0.5, ge=MIN_PERIOD, le=MAX_KEEPALIVE)  # s, below the 2 s watchdog
    switch_baud: bool = False
    # decelerations the feedback law must respect (m/s², rad/s²); unset: the robot's CONFIGpac
    # TRANSDECEL/ROTDECEL, else 0.5 m/s² and 300 deg/s² (AmigoBot FLASH defaults)
    decel: Real | None = Field(default=None, gt=0, le=20.0)
    rot_decel: Real | None = Field(default=None, gt=0, le=100.0)
    # filter every command so no body reaches another or the wall (common/guard.py); false: the
    # chapter's bare law, for experiments (the simulator still counts every contact)
    collision_guard: bool = True
    # time and trust (common/trust/clock.py, docs/time-and-trust.md)
    future_tolerance: Real = Field(default=5.0, gt=0, le=60)   # s a stamp may be ahead of this clock
    clock_window: Real = Field(default=5.0, ge=0.5, le=60)     # s of offset history per sender
    clock_bound: Real = Field(default=0.1, gt=0, le=1.0)       # s: larger offset spread -> "clock_offset"
    latency_floor: Real = Field(default=0.05, ge=0, le=0.5)    # s of fastest camera->bridge delay the pose rule leaves
    # s from the planner's death to every robot truly still: caps the forward speed at
    # decel * (stop_bound - target_timeout - planner.period - period - ROBOT_CYCLE)
    stop_bound: Real = Field(default=1.0, gt=0, le=10)
    serial_share: Real = Field(default=0.8, gt=0, le=1.0)      # share of the link's bytes/s commands may use
    # battery thresholds (V): below warn the status and `up` say so; below stop the bridge
    # commands zero ("battery_low") until the battery is back above warn. Unset: the robot's
    # CONFIGpac LOWBATTERY / SHUTDOWNVOLTS, else services/robot_bridge/health.py's defaults
    battery_warn: Real | None = Field(default=None, gt=0, le=BATTERY_RANGE_V)
    battery_stop: Real | None = Field(default=None, gt=0, le=BATTERY_RANGE_V)

    @model_validator(mode="after")
    def _battery_order(self) -> "BridgeSection":
        if self.battery_warn is not None and self.battery_stop is not None and self.battery_stop >= self.battery_warn:
            raise ValueError(f"battery_stop {self.battery_stop} V must be below battery_warn {self.battery_warn} V")
        # with no warn of its own, warn may be put BATTERY_WARN_MARGIN_V above stop (health.py):
        # that must stay within what a RobotState carries (common/wire/messages.py)
        top = BATTERY_RANGE_V - BATTERY_WARN_MARGIN_V
        if self.battery_warn is None and self.battery_stop is not None and self.battery_stop > top:
            raise ValueError(f"battery_stop {self.battery_stop} V without battery_warn must be at most {top} V "
                             f"(warn may be put {BATTERY_WARN_MARGIN_V} V above it, and a robot's state carries "
                             f"at most {BATTERY_RANGE_V:g} V)")
        return self


class TlsSection(_Section):
    root_ca_certificate: str
    certificate: str
    private_key: str


# Zenoh locators whose address is host:port (a unix socket's is a path).
_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


def check_endpoint(value: str) -> str:
    """`value` if it is a Zenoh endpoint `proto/address` (host:port for tcp, udp, tls, quic,
    ws); ValueError naming the value otherwise (Zenoh's own error names no field)."""
    proto, _, address = str(value).partition("/")
    address = address.split("?", 1)[0].split("#", 1)[0]
    host, _, port = address.rpartition(":")
    ok = bool(proto and address) and (proto not in _HOST_PORT_PROTOCOLS or
                                      (bool(host) and port.isdigit() and int(port) <= 65535))
    if not ok:
        raise ValueError(f"endpoint {value!r} is not of the form proto/host:port (e.g. tcp/127.0.0.1:7447)")
    return value


class NetworkSection(_Section):
    """How this machine joins the lab's Zenoh bus (see common/bus.py zenoh_config)."""

    mode: Literal["peer", "client", "router"] = "client"
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = Field(default_factory=list)
    router_listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    multicast_scouting: bool = False
    lease_ms: Int = Field(default=3000, ge=100, le=600_000)
    tls: TlsSection | None = None
    user: str | None = None
    password: str | None = None
    config_file: str | None = None       # Zenoh JSON5 base config (e.g. access_control), relative to the lab file
    router_config_file: str | None = None  # base config of the router only (e.g. deploy/zenoh/router.json5 with access_control); replaces config_file there

    @field_validator("connect", "listen", "router_listen")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        return [check_endpoint(e) for e in v]

    @model_validator(mode="after")
    def _user_with_password(self) -> "NetworkSection":
        if (self.user is None) != (self.password is None):
            raise ValueError("user and password must be given together")
        return self


class SimSection(_Section):
    initial_poses: dict[str, tuple[Real, Real, Angle]] = Field(default_factory=dict, max_length=MAX_AGENTS)  # id → x, y, θ
    subclass: Literal["amigo", "amigo-sh"] = "amigo-sh"


class RecorderSection(_Section):
    directory: str = "runs"
    rotate_bytes: Int = Field(default=512 * 1024 * 1024, ge=1024, le=1 << 40)
    rotate_seconds: Real = Field(default=3600.0, ge=1.0, le=7 * 86400.0)
    flush_seconds: Real = Field(default=1.0, ge=0.01, le=60.0)


class ViewSection(_Section):
    """The live Foxglove view (`covfleet view`) and the tracker's frames for it."""

    host: str = "127.0.0.1"               # anything else exposes the view to the lab network
    port: int = Field(default=8765, ge=0, le=65535)
    camera_rate: float = Field(default=2.0, ge=0)      # Hz of JPEG frames on the bus (0: none)
    camera_width: int = Field(default=640, ge=0, le=8192)  # px of the JPEGs; 0 = the camera's own width
    jpeg_quality: int = Field(default=80, ge=10, le=100)


class TrialSection(_Section):
    """Trials (services/planner/trial.py): a real lab's planner starts idle until `covfleet
    trial start`; the generated loopback lab starts its trial by itself (autostart)."""

    autostart: bool = False
    name: str = Field(default="trial", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.+-]+$")


class LabConfig(_Section):
    name: str = Field(default="sim", max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    region: RegionSection | None = None
    robots: list[RobotSection] = Field(default_factory=list, max_length=MAX_AGENTS)  # the snapshot's limit
    tracker: TrackerSection = Field(default_factory=TrackerSection)
    planner: PlannerSection = Field(default_factory=PlannerSection)
    bridge: BridgeSection = Field(default_factory=BridgeSection)
    network: NetworkSection = Field(default_factory=NetworkSection)
    sim: SimSection = Field(default_factory=SimSection)
    recorder: RecorderSection = Field(default_factory=RecorderSection)
    view: ViewSection = Field(default_factory=ViewSection)
    trial: TrialSection = Field(default_factory=TrialSection)
    base_dir: str = "."  # folder of the lab file; relative paths in it are resolved from here

    @model_validator(mode="after")
    def _unique_ids(self) -> "LabConfig":
        seen: dict[str, int] = {}
        for k, r in enumerate(self.robots):
            if r.id in seen:
                raise ValueError(f"robots[{k}].id {r.id!r} is used twice (also robots[{seen[r.id]}])")
            seen[r.id] = k
        markers: dict[int, str] = {}
        for k, r in enumerate(self.robots):
            if r.marker in markers:
                raise ValueError(f"robots[{k}].marker {r.marker} is also robot {markers[r.marker]!r}'s marker")
            markers[r.marker] = f"robots[{k}]"
        for k, ref in enumerate(self.tracker.reference):
            if ref.id in markers:
                raise ValueError(f"tracker.reference[{k}].id {ref.id} is also used by {markers[ref.id]}")
            markers[ref.id] = f"tracker.reference[{k}]"
        return self

    @model_validator(mode="after")
    def _markers_in_dictionary(self) -> "LabConfig":
        size = DICTIONARY_SIZES[self.tracker.dictionary]
        for where, marker in ([(f"robots[{k}].marker", r.marker) for k, r in enumerate(self.robots)]
                              + [(f"tracker.reference[{k}].id", m.id) for k, m in enumerate(self.tracker.reference)]):
            if marker >= size:
                raise ValueError(f"{where} = {marker}: {self.tracker.dictionary} has markers 0..{size - 1} only")
        return self

    @model_validator(mode="after")
    def _patterns_the_scheme_uses(self) -> "LabConfig":
        scheme = self.planner.scheme
        for k, r in enumerate(self.robots):
            if scheme != "anisotropic" and r.pattern is not None and not isinstance(r.pattern, DiskPattern):
                raise ValueError(f"robots[{k}].pattern: kind {r.pattern.kind!r} needs planner.scheme 'anisotropic', "
                                 f"not {scheme!r} (the {scheme} scheme uses sensing disks)")
        return self

    @model_validator(mode="after")
    def _timing(self) -> "LabConfig":
        # a planner slower than the bridges' target timeout would have every target stale on arrival
        if self.planner.period >= self.bridge.target_timeout:
            raise ValueError(f"planner.period = {self.planner.period}: must be shorter than bridge.target_timeout "
                             f"({self.bridge.target_timeout} s), or every target is stale when it arrives")
        return self

    @model_validator(mode="after")
    def _start_poses_inside(self) -> "LabConfig":
        ids = {r.id for r in self.robots}
        region = make_region(self.region.vertices) if self.region is not None else None
        for rid, (x, y, _theta) in self.sim.initial_poses.items():
            if ids and rid not in ids:
                raise ValueError(f"sim.initial_poses.{rid}: no robot with this id (known: {', '.join(sorted(ids))})")
            if region is not None and not region.contains((x, y), tolerance=1e-9):
                raise ValueError(f"sim.initial_poses.{rid} = ({x}, {y}): outside the region")
        if region is not None and self.sim.initial_poses:
            from common.bodies import pose_problems  # bodies: no two in contact, none across the wall

            robots = {r.id: r for r in self.robots}
            poses = {rid: p for rid, p in self.sim.initial_poses.items() if rid in robots}
            problems = pose_problems(poses, {rid: robots[rid].body.body() for rid in poses}, region)
            if problems:
                raise ValueError("sim.initial_poses: " + "; ".join(problems))
        return self

    @model_validator(mode="after")
    def _time_bounds(self) -> "LabConfig":
        b = self.bridge
        margin = stop_margin(self)
        if margin <= 0:
            raise ValueError(
                f"bridge.stop_bound {b.stop_bound} s leaves no time to brake: it must exceed bridge.target_timeout "
                f"{b.target_timeout} + planner.period {self.planner.period} + bridge.period {b.period} + "
                f"{ROBOT_CYCLE} s (the robot's cycle)")
        if b.latency_floor >= b.pose_timeout:
            raise ValueError(f"bridge.latency_floor {b.latency_floor} s must be below bridge.pose_timeout {b.pose_timeout} s")
        return self

    # -- helpers services use -------------------------------------------------
    def region_polygon(self) -> Region:
        """The validated region; raises LabConfigError when the file has none."""
        if self.region is None:
            raise LabConfigError("region: this command needs a [region] section with vertices")
        return make_region(self.region.vertices)

    def robot(self, robot_id: str) -> RobotSection:
        for r in self.robots:
            if r.id == robot_id:
                return r
        known = ", ".join(r.id for r in self.robots) or "none"
        raise LabConfigError(f"robots: no robot with id {robot_id!r} (known: {known})")

    def resolve(self, path: str) -> Path:
        """A path from the lab file, relative to the lab file's folder."""
        p = Path(path).expanduser()
        return p if p.is_absolute() else Path(self.base_dir) / p


def _format_errors(source: str, exc: ValidationError) -> str:
    return "\n".join(f"{source}: {line}" for line in describe_field_errors(exc.errors(), skip=UNION_TAGS))


def parse_lab(data: dict, *, source: str = "lab file", base_dir: str | Path = ".") -> LabConfig:
    """Validate an already-parsed lab document; raises LabConfigError naming field and reason."""
    try:
        return LabConfig.model_validate({**data, "base_dir": str(base_dir)})
    except ValidationError as exc:
        raise LabConfigError(_format_errors(source, exc)) from None


def load_lab(path: str | Path) -> LabConfig:
    """Read and validate a lab TOML file."""
    path = Path(path)
    text = read_file_text(path, "lab file", LabConfigError)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise LabConfigError(f"{path}: not valid TOML ({exc})") from None
    return parse_lab(data, source=str(path), base_dir=path.resolve().parent)
