"""The robot model the driver and the bridge share: an AmigoBot's differential-drive
kinematics and limits, and RobotLink, the interface the bridge drives a robot through.

Pure (no I/O). Units: metres, radians, seconds; body speed v (+ forward), turn rate ω
(+ counter-clockwise), wheel speeds (left, right) in m/s.

RobotLink is to the bridge what python-can's BusABC is to its users: the serial AmigoLink
(services/robot_bridge/link.py) satisfies it, talking ARCOS to a real robot or to the emulator
on a pty alike, and a test may hand the bridge anything else that does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:  # pragma: no cover
    from services.robot_bridge.arcos import RobotConfig, RobotStatus

AMIGO_TRACK_M = 2.0 / 0.011 / 1000.0    # effective track of an AmigoBot: 2/DiffConvFactor mm ≈ 0.182 m
DEFAULT_V_MAX = 1.0                     # m/s (AmigoBot, chapter §2.5)
DEFAULT_OMEGA_MAX = math.radians(100.0)  # rad/s


def unicycle_to_wheels(v: float, omega: float, track: float = AMIGO_TRACK_M) -> tuple[float, float]:
    """(left, right) wheel speeds in m/s for body speed v (m/s) and turn rate ω (rad/s, CCW +).

    `track` is the effective wheel separation in metres.
    """
    if not track > 0:
        raise ValueError(f"track: {track!r} must be > 0 m")
    half = omega * track / 2.0
    return v - half, v + half


def wheels_to_unicycle(left: float, right: float, track: float = AMIGO_TRACK_M) -> tuple[float, float]:
    """(v m/s, ω rad/s) from wheel speeds (m/s); inverse of unicycle_to_wheels."""
    if not track > 0:
        raise ValueError(f"track: {track!r} must be > 0 m")
    return (left + right) / 2.0, (right - left) / track


def clamp_unicycle(v: float, omega: float, v_max: float, omega_max: float) -> tuple[float, float]:
    """(v, ω) each clamped to ±its limit (m/s, rad/s), as the robot firmware clamps VEL and RVEL."""
    return max(-v_max, min(v_max, v)), max(-omega_max, min(omega_max, omega))


def clamp_wheels(left: float, right: float, wheel_max: float) -> tuple[float, float]:
    """Wheel speeds (m/s) scaled down together so neither exceeds wheel_max; keeps the turn radius."""
    peak = max(abs(left), abs(right))
    if peak <= wheel_max or peak == 0.0:
        return left, right
    k = wheel_max / peak
    return left * k, right * k


@dataclass(frozen=True)
class SentCommand:
    """What a link's set_velocity sent: quantised (v m/s, ω rad/s), wheel speeds (left, right m/s),
    the bytes written, whether the request was clamped, and whether it went out (False: link down).
    (Not the wire model common.wire.messages.WheelCommand, which the bridge publishes.)"""
    v: float
    omega: float
    left: float
    right: float
    packets: bytes
    clamped: bool
    sent: bool


@dataclass(frozen=True)
class RobotIdentity:
    """Who answered: SYNC2 strings, the port and baud in use, and the CONFIGpac if one came."""
    name: str
    robot_class: str
    subclass: str
    port: str
    baud: int
    config: RobotConfig | None = None


@dataclass(frozen=True)
class LinkCounters:
    """Traffic and health counters since the AmigoLink was created."""
    bytes_in: int = 0
    bytes_out: int = 0
    packets_in: int = 0
    sips: int = 0
    bad_checksums: int = 0
    garbage_bytes: int = 0
    resyncs: int = 0          # false headers the parser left early for a valid packet inside them
    link_losses: int = 0
    reconnects: int = 0


class RobotLink(Protocol):
    """One robot's connection as the bridge uses it (AmigoLink is the implementation)."""

    def connect(self) -> RobotIdentity:
        """Open the session (raises LinkError, a CovfleetError, naming the port and what was tried)."""

    def set_velocity(self, v: float, omega: float) -> SentCommand:
        """Command (v m/s, ω rad/s), clamped and quantised; says what was sent."""

    def estop(self) -> None:
        """Stop at once (emergency deceleration); the setpoint becomes zero."""

    def close(self) -> None:
        """Stop the robot and end the session cleanly."""

    @property
    def state(self) -> "RobotStatus | None":
        """The latest status from the robot (received_at: monotonic s), None before the first."""

    @property
    def link_up(self) -> bool:
        """True while a session is established and status packets arrive."""

    @property
    def config(self) -> "RobotConfig | None":
        """The robot's configuration from the last connect, if it sent one."""

    @property
    def counters(self) -> LinkCounters:
        """Traffic and health counters."""
