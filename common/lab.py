"""The lab file: one TOML file, read once and shared by every service.

It says where the region is, which robots exist (marker, serial port, sensing, uncertainty),
how the tracker sees them, how the planner and the bridges behave, and how Zenoh connects.
Every section but the ones a command needs is optional: `covfleet tracker detect` needs only
[tracker] and [[robots]]; the planner also needs [region].

A bad file is refused with the field and the reason (LabConfigError), never half-loaded.
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from common.region import Region, RegionError, make_region
from common.specs import Point, SensingPatternSpec

# The chapter's experiment (§2.5): common sensing radius and the measured ArUco error bound.
EXPERIMENT_SENSING_RADIUS = 0.3
EXPERIMENT_UNCERTAINTY = 0.032

ARUCO_DICTIONARIES = tuple(
    f"DICT_{s}_{n}" for s in ("4X4", "5X5", "6X6", "7X7") for n in (50, 100, 250, 1000)
) + ("DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h10",
     "DICT_APRILTAG_36h11", "DICT_ARUCO_MIP_36h12")


class LabConfigError(ValueError):
    """The lab file cannot be used; the message names the file, the field and the reason."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class RegionSection(_Section):
    vertices: list[Point] = Field(min_length=3)

    @field_validator("vertices")
    @classmethod
    def _convex(cls, v: list[Point]) -> list[Point]:
        try:
            make_region(v, field="vertices")
        except RegionError as exc:
            raise ValueError(str(exc)) from None
        return v


class RobotSection(_Section):
    id: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_-]+$")
    marker: int = Field(ge=0)
    offset: Point = (0.0, 0.0)          # marker centre → robot point, robot body frame (m)
    yaw: float = 0.0                     # marker +x → robot heading (rad)
    port: str = Field(default="/dev/ttyUSB0", min_length=1)  # serial port of the AmigoBot's USB adapter
    baud: int = 9600
    sensing_radius: float = Field(default=EXPERIMENT_SENSING_RADIUS, gt=0)
    uncertainty: float = Field(default=EXPERIMENT_UNCERTAINTY, ge=0)
    pattern: SensingPatternSpec | None = None
    gain: float = Field(default=1.0, gt=0)
    rotation_gain: float = Field(default=1.0, ge=0)

    @model_validator(mode="after")
    def _uncertainty_below_radius(self) -> "RobotSection":
        if self.uncertainty >= self.sensing_radius:
            raise ValueError(
                f"uncertainty {self.uncertainty} m must be smaller than sensing_radius {self.sensing_radius} m"
            )
        return self


class ReferenceMarker(_Section):
    id: int = Field(ge=0)
    position: Point                       # marker centre on the floor (m)
    size: float = Field(gt=0)             # side of the black square (m)
    yaw: float = 0.0                      # rad; 0 = marker +x along floor +x


class TrackerSection(_Section):
    dictionary: str = "DICT_4X4_50"
    camera: str | None = None             # FileStorage YAML, relative to the lab file
    marker_size: float = Field(default=0.10, gt=0)
    marker_height: float = Field(default=0.15, ge=0)
    corner_refinement: Literal["none", "subpix", "contour", "apriltag"] = "subpix"
    source: str = "synthetic"             # "synthetic" | "v4l2:/dev/video0" | video file | image folder
    width: int = Field(default=1280, gt=0)
    height: int = Field(default=720, gt=0)
    fps: float = Field(default=30.0, gt=0)
    coast_time: float = Field(default=0.3, ge=0)     # s a lost marker is predicted before it is absent
    max_speed: float = Field(default=1.5, gt=0)      # m/s; faster jumps are rejected
    reference: list[ReferenceMarker] = Field(default_factory=list)

    @field_validator("dictionary")
    @classmethod
    def _known_dictionary(cls, v: str) -> str:
        if v not in ARUCO_DICTIONARIES:
            raise ValueError(f"unknown ArUco dictionary {v!r}; use one of {', '.join(ARUCO_DICTIONARIES)}")
        return v


class PlannerSection(_Section):
    scheme: Literal["power", "awgv", "anisotropic"] = "awgv"
    period: float = Field(default=0.1, gt=0)          # T_s (s)
    target_tolerance: float = Field(default=0.02, gt=0)  # d_t (m)
    mode: Literal["experiment", "continuous"] = "experiment"
    step: float = Field(default=0.1, gt=0)            # s of law integrated per target
    pose_timeout: float = Field(default=0.5, gt=0)


class BridgeSection(_Section):
    motion: Literal["vel_rvel", "vel2"] = "vel_rvel"
    v_max: float = Field(default=1.0, gt=0)                      # m/s
    omega_max: float = Field(default=math.radians(100), gt=0)    # rad/s
    period: float = Field(default=0.1, gt=0)
    pose_timeout: float = Field(default=0.5, gt=0)
    # s: older target -> zero. 0.9, not 1.0: the newest target can be one planner period old when
    # the planner dies, and a dead planner must have every robot stopped within 1 s
    target_timeout: float = Field(default=0.9, gt=0)
    keepalive: float = Field(default=0.5, gt=0)
    switch_baud: bool = False
    # decelerations the feedback law must respect (m/s², rad/s²); unset: the robot's CONFIGpac
    # TRANSDECEL/ROTDECEL, else 0.5 m/s² and 300 deg/s² (AmigoBot FLASH defaults)
    decel: float | None = Field(default=None, gt=0)
    rot_decel: float | None = Field(default=None, gt=0)
    # battery thresholds (V): below warn the status and `up` say so; below stop the bridge
    # commands zero ("battery_low") until the battery is back above warn. Unset: the robot's
    # CONFIGpac LOWBATTERY / SHUTDOWNVOLTS, else services/robot_bridge/guard.py's defaults
    battery_warn: float | None = Field(default=None, gt=0)
    battery_stop: float | None = Field(default=None, gt=0)

    @model_validator(mode="after")
    def _battery_order(self) -> "BridgeSection":
        if self.battery_warn is not None and self.battery_stop is not None and self.battery_stop >= self.battery_warn:
            raise ValueError(f"battery_stop {self.battery_stop} V must be below battery_warn {self.battery_warn} V")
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
    lease_ms: int = Field(default=3000, gt=0)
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
    initial_poses: dict[str, tuple[float, float, float]] = Field(default_factory=dict)  # id → x, y, θ
    subclass: Literal["amigo", "amigo-sh"] = "amigo-sh"


class RecorderSection(_Section):
    directory: str = "runs"
    rotate_bytes: int = Field(default=512 * 1024 * 1024, gt=0)
    rotate_seconds: float = Field(default=3600.0, gt=0)
    flush_seconds: float = Field(default=1.0, gt=0)


class TrialSection(_Section):
    """Trials (services/planner/trial.py): a real lab's planner starts idle until `covfleet
    trial start`; the generated loopback lab starts its trial by itself (autostart)."""

    autostart: bool = False
    name: str = Field(default="trial", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.+-]+$")


class LabConfig(_Section):
    name: str = Field(default="sim", pattern=r"^[A-Za-z0-9_-]+$")
    region: RegionSection | None = None
    robots: list[RobotSection] = Field(default_factory=list)
    tracker: TrackerSection = Field(default_factory=TrackerSection)
    planner: PlannerSection = Field(default_factory=PlannerSection)
    bridge: BridgeSection = Field(default_factory=BridgeSection)
    network: NetworkSection = Field(default_factory=NetworkSection)
    sim: SimSection = Field(default_factory=SimSection)
    recorder: RecorderSection = Field(default_factory=RecorderSection)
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
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = err["msg"].removeprefix("Value error, ")
        if "input" in err and err["type"] not in ("missing",) and not isinstance(err["input"], dict):
            lines.append(f"{source}: {loc} = {err['input']!r}: {msg}")
        else:
            lines.append(f"{source}: {loc}: {msg}")
    return "\n".join(lines)


def parse_lab(data: dict, *, source: str = "lab file", base_dir: str | Path = ".") -> LabConfig:
    """Validate an already-parsed lab document; raises LabConfigError naming field and reason."""
    try:
        return LabConfig.model_validate({**data, "base_dir": str(base_dir)})
    except ValidationError as exc:
        raise LabConfigError(_format_errors(source, exc)) from None


def load_lab(path: str | Path) -> LabConfig:
    """Read and validate a lab TOML file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise LabConfigError(f"{path}: cannot read the lab file ({exc.strerror or exc})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise LabConfigError(f"{path}: not valid TOML ({exc})") from None
    return parse_lab(data, source=str(path), base_dir=path.resolve().parent)
