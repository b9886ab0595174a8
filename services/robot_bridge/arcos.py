"""ARCOS / AmigoSH client-server protocol: packet framing, a resyncing stream parser, command
encoding, and SIP / SYNC2 / CONFIGpac decoding (and encoding, for the emulator).

Pure: no I/O, no clocks (callers pass times in). Both the driver (link.py) and the robot
emulator (emulator.py) use this module, so the two ends cannot disagree about the wire format.

Wire format (both directions): ``FA FB COUNT payload... CHK_HI CHK_LO`` where payload =
``[id, args...]``, COUNT = len(payload) + 2, and the checksum is the big-endian pair sum of the
payload with an odd trailing byte XORed into the low byte. Data integers are little-endian.

Units: the robot speaks mm, mm/s, deg/s and "robot units"; everything this module returns to
callers is SI (metres, radians, seconds, m/s, rad/s, volts) in the robot's *odometric* frame
(origin and heading at power-up or the last SETO).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum

from common.errors import CovfleetError
from common.angles import wrap_angle  # noqa: F401  (the driver's headings use the core's wrap)

HEADER = b"\xfa\xfb"
MAX_SEND_PACKET = 200          # bytes on the wire; the manuals' limit for what we send
MIN_COUNT = 3                  # an id byte plus two checksum bytes

ARG_INT = 0x3B                 # positive int, 2 bytes LE
ARG_NINT = 0x1B                # negative int, 2 bytes LE magnitude
ARG_STR = 0x2B                 # length-prefixed string


class Cmd(IntEnum):
    """Client → robot command numbers (ARIA ArCommands.h)."""
    SYNC0 = 0
    PULSE = 0
    SYNC1 = 1
    OPEN = 1
    SYNC2 = 2
    CLOSE = 2
    POLLING = 3
    ENABLE = 4
    SETA = 5
    SETV = 6
    SETO = 7
    MOVE = 8
    ROTATE = 9
    SETRV = 10
    VEL = 11
    HEAD = 12
    DHEAD = 13
    SAY = 15
    CONFIG = 18
    ENCODER = 19
    RVEL = 21
    SETRA = 23
    SONAR = 28
    STOP = 29
    VEL2 = 32
    HOSTBAUD = 50
    E_STOP = 55


class PacketType(IntEnum):
    """Robot → client packet types (id byte)."""
    SYNC0 = 0x00
    SYNC1 = 0x01
    SYNC2 = 0x02
    CONFIG = 0x20
    SIP_STOPPED = 0x32
    SIP_MOVING = 0x33


SIP_TYPES = (PacketType.SIP_STOPPED, PacketType.SIP_MOVING)

# HOSTBAUD codes (0=9600 ... 4=115200).
BAUD_CODES = {9600: 0, 19200: 1, 38400: 2, 57600: 3, 115200: 4}


class ArcosError(CovfleetError, ValueError):
    """A packet or argument that cannot be encoded/decoded; the message names the field and value."""


# ------------------------------------------------------------------ framing

def checksum(payload: bytes) -> int:
    """ARCOS checksum of a payload (id byte + args): big-endian pair sum, odd byte XORed in."""
    c = 0
    n = len(payload)
    i = 0
    while n > 1:
        c = (c + ((payload[i] << 8) | payload[i + 1])) & 0xFFFF
        i += 2
        n -= 2
    if n == 1:
        c ^= payload[i]
    return c


def frame(payload: bytes) -> bytes:
    """Wrap a payload (id byte + args) into a complete packet with header, COUNT and checksum."""
    if not payload:
        raise ArcosError("payload: empty (needs at least the id byte)")
    if len(payload) + 2 > 255:
        raise ArcosError(f"payload: {len(payload)} bytes does not fit COUNT (max 253)")
    c = checksum(payload)
    return HEADER + bytes([len(payload) + 2]) + payload + bytes([(c >> 8) & 0xFF, c & 0xFF])


def int_arg(value: int) -> bytes:
    """Sign-magnitude ARCOS int argument: 0x3B + LE value, or 0x1B + LE |value| when negative."""
    value = int(value)
    if not -0xFFFF <= value <= 0xFFFF:
        raise ArcosError(f"int argument: {value} outside ±65535")
    if value >= 0:
        return bytes([ARG_INT]) + struct.pack("<H", value)
    return bytes([ARG_NINT]) + struct.pack("<H", -value)


def command(cmd: int, arg: int | None = None) -> bytes:
    """Complete packet for command `cmd` with no argument or one int argument."""
    if not 0 <= int(cmd) <= 255:
        raise ArcosError(f"command number: {cmd} outside 0..255")
    payload = bytes([int(cmd)]) + (b"" if arg is None else int_arg(arg))
    return frame(payload)


def command_str(cmd: int, text: str | bytes) -> bytes:
    """Complete packet for a string-argument command (length byte, then the characters)."""
    data = text.encode("ascii") if isinstance(text, str) else bytes(text)
    if len(data) > MAX_SEND_PACKET - 8:
        raise ArcosError(f"string argument: {len(data)} characters, max {MAX_SEND_PACKET - 8}")
    return frame(bytes([int(cmd), ARG_STR, len(data)]) + data)


def decode_int_arg(args: bytes) -> int | None:
    """Value of an int argument (the bytes after the command byte), None when there is none.

    Accepts 0x3B/0x1B sign-magnitude; anything else (or too short) is None, as firmware ignores it.
    """
    if len(args) < 3 or args[0] not in (ARG_INT, ARG_NINT):
        return None
    magnitude = args[1] | (args[2] << 8)
    return -magnitude if args[0] == ARG_NINT else magnitude


def vel2_arg(left_mm_s: float, right_mm_s: float, divisor: float = 20.0) -> int:
    """Signed 16-bit VEL2 argument: high byte = LEFT, low byte = RIGHT, each int8 in `divisor` mm/s."""
    left = max(-127, min(127, round(left_mm_s / divisor)))
    right = max(-127, min(127, round(right_mm_s / divisor)))
    v16 = ((left & 0xFF) << 8) | (right & 0xFF)
    return v16 - 0x10000 if v16 & 0x8000 else v16


def decode_vel2(value: int, divisor: float = 20.0) -> tuple[float, float]:
    """(left, right) wheel speeds in mm/s from a VEL2 int argument (inverse of vel2_arg)."""
    v16 = value & 0xFFFF
    right = struct.unpack("b", bytes([v16 & 0xFF]))[0]
    left = struct.unpack("b", bytes([v16 >> 8]))[0]
    return left * divisor, right * divisor


# ------------------------------------------------------------------ stream parser

class PacketParser:
    """Finds packets in an arbitrary byte stream and returns their payloads (id byte + data).

    Hunts for FA FB, reads COUNT, waits for COUNT bytes, verifies the checksum. On a bad
    checksum or impossible COUNT it drops only the first header byte and rescans, so a valid
    packet hidden inside garbage that looked like a header is still found. Never raises.

    A partial candidate that never completes (e.g. garbage ``FA FB FF`` followed by silence)
    is abandoned by `flush()`, or automatically when `feed(..., now=t)` sees that more than
    `stale_after` seconds passed since the previous data (ARIA drops a packet after 100 ms).

    With `resync_inside` (the default), a partial candidate is also abandoned as soon as a
    complete, checksum-valid packet lies inside the bytes it is waiting for: its header was
    false (line noise, or a SIP whose COUNT byte was hit). Waiting for its COUNT bytes would
    hold every packet behind it hostage, up to 258 bytes: nearly eight 33-byte SIPs, 0.8 s, in
    a stream with no quiet gap. The price is a genuine packet that carries a whole valid packet
    in its data and arrives in pieces (an FA FB in the data and a 16-bit checksum that matches
    by chance); the rescan after a bad checksum already takes that risk. `resyncs` counts these.
    """

    def __init__(self, stale_after: float = 0.1, resync_inside: bool = True) -> None:
        self.stale_after = stale_after
        self.resync_inside = resync_inside
        self._buf = bytearray()
        self._last_data: float | None = None
        self.packets = 0          # valid packets returned
        self.bad_checksums = 0    # complete candidates whose checksum failed
        self.garbage_bytes = 0    # bytes skipped while hunting for a header
        self.resyncs = 0          # partial candidates dropped for a valid packet inside them

    def feed(self, data: bytes, now: float | None = None) -> list[bytes]:
        """Add received bytes; return the payloads of all packets completed by them, in order."""
        out: list[bytes] = []
        if now is not None and self._buf and self._last_data is not None \
                and now - self._last_data > self.stale_after:
            out.extend(self.flush())
        if data:
            self._buf.extend(data)
            if now is not None:
                self._last_data = now
        out.extend(self._scan(final=False))
        return out

    def flush(self) -> list[bytes]:
        """End of data: abandon incomplete candidates, return any packets found behind them."""
        return self._scan(final=True)

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a candidate packet."""
        return len(self._buf)

    def _skip(self, n: int) -> None:
        del self._buf[:n]
        self.garbage_bytes += n

    def _scan(self, final: bool) -> list[bytes]:
        out: list[bytes] = []
        buf = self._buf
        while buf:
            start = buf.find(0xFA)
            if start < 0:
                self._skip(len(buf))
                break
            if start:
                self._skip(start)
            if len(buf) < 2:
                if final:
                    self._skip(len(buf))
                break
            if buf[1] != 0xFB:
                self._skip(1)
                continue
            if len(buf) < 3:
                if final:
                    self._skip(len(buf))
                break
            count = buf[2]
            if count < MIN_COUNT:
                self._skip(1)
                continue
            total = count + 3
            if len(buf) < total:
                if final:            # this candidate can never complete: rescan behind it
                    self._skip(1)
                    continue
                inside = self._valid_packet_inside(buf) if self.resync_inside else -1
                if inside > 0:       # a false header: resume at the packet it would swallow
                    self.resyncs += 1
                    self._skip(inside)
                    continue
                break
            payload = bytes(buf[3:total - 2])
            if checksum(payload) == ((buf[total - 2] << 8) | buf[total - 1]):
                del buf[:total]
                self.packets += 1
                out.append(payload)
            else:
                self.bad_checksums += 1
                self._skip(1)
        return out

    @staticmethod
    def _valid_packet_inside(buf: bytearray) -> int:
        """Offset of the first complete, checksum-valid packet that starts after buf[0], or -1."""
        pos = 1
        n = len(buf)
        while True:
            pos = buf.find(HEADER, pos)
            if pos < 0 or pos + 3 > n:
                return -1
            end = pos + 3 + buf[pos + 2]
            if buf[pos + 2] >= MIN_COUNT and end <= n \
                    and checksum(bytes(buf[pos + 3:end - 2])) == ((buf[end - 2] << 8) | buf[end - 1]):
                return pos
            pos += 1


# ------------------------------------------------------------------ robot parameters

@dataclass(frozen=True)
class RobotParams:
    """Conversion factors and absolute limits of one robot subclass (ARIA params/*.p).

    dist_conv: mm per position unit; vel_conv: (mm/s) per velocity unit; angle_conv: rad per
    heading unit; diff_conv: 1/mm (2/diff_conv is the effective track); range_conv: mm per
    sonar unit; vel2_divisor: mm/s per VEL2 byte unit; max_velocity mm/s; max_rvelocity deg/s.
    """
    subclass: str
    dist_conv: float
    vel_conv: float
    angle_conv: float = 2 * math.pi / 4096
    diff_conv: float = 0.011
    range_conv: float = 1.0
    vel2_divisor: float = 20.0
    max_velocity: float = 1000.0
    max_rvelocity: float = 300.0
    switch_to_baud: int = 38400

    @property
    def track_m(self) -> float:
        """Effective wheel track in metres (2 / DiffConvFactor mm ≈ 0.182 m)."""
        return 2.0 / self.diff_conv / 1000.0


AMIGO = RobotParams("amigo", dist_conv=0.5083, vel_conv=0.6154)
AMIGO_SH = RobotParams("amigo-sh", dist_conv=1.0, vel_conv=1.0)


def params_for_subclass(subclass: str) -> RobotParams:
    """RobotParams for a SYNC2/CONFIG subclass (case-insensitive; amigo-sh-* variants → amigo-sh)."""
    s = subclass.strip().lower()
    if s.startswith("amigo-sh"):
        return AMIGO_SH
    if s == "amigo":
        return AMIGO
    raise ArcosError(f"robot subclass: {subclass!r} is not an AmigoBot (known: amigo, amigo-sh)")


# ------------------------------------------------------------------ SYNC2 identity

@dataclass(frozen=True)
class SyncIdentity:
    """Who answered the handshake: the three SYNC2 strings (subclass lower-cased)."""
    name: str
    robot_class: str
    subclass: str


def _split_strings(data: bytes, n: int) -> tuple[list[str], int]:
    """Up to n NUL-terminated ASCII strings from data; returns them and the bytes consumed."""
    out: list[str] = []
    pos = 0
    while len(out) < n and pos <= len(data):
        end = data.find(b"\x00", pos)
        if end < 0:
            end = len(data)
        out.append(data[pos:end].decode("ascii", "replace"))
        pos = end + 1
    return out, min(pos, len(data))


def encode_sync2(identity: SyncIdentity) -> bytes:
    """Robot-side SYNC2 reply packet: id 0x02 then name, class, subclass as NUL-terminated strings."""
    data = b"".join(s.encode("ascii") + b"\x00" for s in (identity.name, identity.robot_class, identity.subclass))
    return frame(bytes([PacketType.SYNC2]) + data)


def decode_sync2(payload: bytes) -> SyncIdentity:
    """SyncIdentity from a SYNC2 reply payload (missing strings become empty)."""
    if not payload or payload[0] != PacketType.SYNC2:
        raise ArcosError(f"SYNC2 reply: id {payload[:1].hex() or 'none'} is not 02")
    strings, _ = _split_strings(payload[1:], 3)
    strings += [""] * (3 - len(strings))
    return SyncIdentity(strings[0], strings[1], strings[2].lower())


# ------------------------------------------------------------------ CONFIGpac

# CONFIGpac fields in wire order: (name, kind) with kind s=str, b=byte, u=uint16, i=int16.
CONFIG_LAYOUT: tuple[tuple[str, str], ...] = (
    ("robot_class", "s"), ("subclass", "s"), ("serial", "s"), ("four_mots", "b"),
    ("rotveltop", "u"), ("transveltop", "u"), ("rotacctop", "u"), ("transacctop", "u"),
    ("pwmmax", "u"), ("name", "s"), ("sip_cycle_ms", "b"), ("hostbaud", "b"), ("aux1baud", "b"),
    ("hasgripper", "u"), ("front_sonar", "u"), ("rear_sonar", "b"), ("lowbattery", "u"),
    ("revcount", "u"), ("watchdog_ms", "u"), ("normal_mpacs", "b"), ("stallval", "u"),
    ("stallcount", "u"), ("joyvel", "u"), ("joyrvel", "u"), ("rotvelmax", "u"),
    ("transvelmax", "u"), ("rotacc", "u"), ("rotdecel", "u"), ("rotkp", "u"), ("rotkv", "u"),
    ("rotki", "u"), ("transacc", "u"), ("transdecel", "u"), ("transkp", "u"), ("transkv", "u"),
    ("transki", "u"), ("frontbumps", "b"), ("rearbumps", "b"), ("charger", "b"),
    ("sonarcycle_ms", "b"), ("autobaud", "b"), ("hasgyro", "b"), ("driftfactor", "i"),
    ("aux2baud", "b"), ("aux3baud", "b"), ("ticksmm", "u"), ("shutdownvolts", "u"),
    ("firmware", "s"),
)


@dataclass
class RobotConfig:
    """CONFIGpac contents in the robot's units (deg/s, mm/s, deg/s², mm/s², ms, 0.1 V).

    Fields the packet did not carry stay None (older firmware sends shorter packets).
    """
    robot_class: str | None = None
    subclass: str | None = None
    serial: str | None = None
    four_mots: int | None = None
    rotveltop: int | None = None
    transveltop: int | None = None
    rotacctop: int | None = None
    transacctop: int | None = None
    pwmmax: int | None = None
    name: str | None = None
    sip_cycle_ms: int | None = None
    hostbaud: int | None = None
    aux1baud: int | None = None
    hasgripper: int | None = None
    front_sonar: int | None = None
    rear_sonar: int | None = None
    lowbattery: int | None = None
    revcount: int | None = None
    watchdog_ms: int | None = None
    normal_mpacs: int | None = None
    stallval: int | None = None
    stallcount: int | None = None
    joyvel: int | None = None
    joyrvel: int | None = None
    rotvelmax: int | None = None
    transvelmax: int | None = None
    rotacc: int | None = None
    rotdecel: int | None = None
    rotkp: int | None = None
    rotkv: int | None = None
    rotki: int | None = None
    transacc: int | None = None
    transdecel: int | None = None
    transkp: int | None = None
    transkv: int | None = None
    transki: int | None = None
    frontbumps: int | None = None
    rearbumps: int | None = None
    charger: int | None = None
    sonarcycle_ms: int | None = None
    autobaud: int | None = None
    hasgyro: int | None = None
    driftfactor: int | None = None
    aux2baud: int | None = None
    aux3baud: int | None = None
    ticksmm: int | None = None
    shutdownvolts: int | None = None
    firmware: str | None = None


def encode_config(config: RobotConfig) -> bytes:
    """Robot-side CONFIGpac packet (type 0x20); None fields are sent as 0 / empty strings."""
    out = bytearray([PacketType.CONFIG])
    for name, kind in CONFIG_LAYOUT:
        value = getattr(config, name)
        if kind == "s":
            out += (value or "").encode("ascii") + b"\x00"
        elif kind == "b":
            out += struct.pack("<B", int(value or 0) & 0xFF)
        elif kind == "u":
            out += struct.pack("<H", int(value or 0) & 0xFFFF)
        else:
            out += struct.pack("<h", int(value or 0))
    return frame(bytes(out))


def decode_config(payload: bytes) -> RobotConfig:
    """RobotConfig from a CONFIGpac payload; stops quietly where a short packet ends."""
    if not payload or payload[0] != PacketType.CONFIG:
        raise ArcosError(f"CONFIGpac: id {payload[:1].hex() or 'none'} is not 20")
    data = payload[1:]
    pos = 0
    values: dict[str, object] = {}
    for name, kind in CONFIG_LAYOUT:
        if kind == "s":
            if pos >= len(data):
                break
            end = data.find(b"\x00", pos)
            if end < 0:
                values[name] = data[pos:].decode("ascii", "replace")
                break
            values[name] = data[pos:end].decode("ascii", "replace")
            pos = end + 1
        else:
            size = 1 if kind == "b" else 2
            if pos + size > len(data):
                break
            fmt = {"b": "<B", "u": "<H", "i": "<h"}[kind]
            values[name] = struct.unpack_from(fmt, data, pos)[0]
            pos += size
    return RobotConfig(**values)  # type: ignore[arg-type]


# ------------------------------------------------------------------ SIP

@dataclass(frozen=True)
class SipRaw:
    """A standard SIP's fields in raw robot units, exactly as on the wire."""
    moving: bool
    x: int                 # 15-bit position counter
    y: int
    th: int                # heading units (4096 per turn)
    left_vel: int          # wheel velocity units
    right_vel: int
    battery: int           # 0.1 V
    stall_bumpers: int     # low byte bit0 = left stall, high byte bit0 = right stall
    control: int
    flags: int             # bit0 motors enabled, bit1 sonar on
    compass: int
    sonar: tuple[tuple[int, int], ...] = ()     # (disc number, range units)
    grip_state: int | None = None
    anport: int | None = None
    analog: int | None = None
    digin: int | None = None
    digout: int | None = None
    battery_x10: int | None = None
    charge_state: int | None = None
    rotvel_x10: int | None = None


SIP_FIXED_BYTES = 20   # payload bytes up to and including SONAR COUNT (id at payload[0])


def encode_sip(sip: SipRaw) -> bytes:
    """Robot-side standard SIP packet. Optional tail fields are written up to the last one set."""
    out = bytearray([PacketType.SIP_MOVING if sip.moving else PacketType.SIP_STOPPED])
    out += struct.pack("<HHhhhBHhHBB", sip.x & 0x7FFF, sip.y & 0x7FFF, _s16(sip.th),
                       _s16(sip.left_vel), _s16(sip.right_vel), sip.battery & 0xFF,
                       sip.stall_bumpers & 0xFFFF, _s16(sip.control), sip.flags & 0xFFFF,
                       sip.compass & 0xFF, len(sip.sonar))
    for number, rng in sip.sonar:
        out += struct.pack("<BH", number & 0xFF, rng & 0xFFFF)
    tail = [("<B", sip.grip_state), ("<B", sip.anport), ("<B", sip.analog), ("<B", sip.digin),
            ("<B", sip.digout), ("<H", sip.battery_x10), ("<B", sip.charge_state), ("<h", sip.rotvel_x10)]
    last = max((k for k, (_, v) in enumerate(tail) if v is not None), default=-1)
    for fmt, value in tail[:last + 1]:
        out += struct.pack(fmt, int(value or 0))
    return frame(bytes(out))


def _s16(v: int) -> int:
    v = int(v) & 0xFFFF
    return v - 0x10000 if v & 0x8000 else v


def decode_sip(payload: bytes) -> SipRaw:
    """SipRaw from a standard SIP payload (type 0x32/0x33); the optional tail is read by length."""
    if not payload or payload[0] not in SIP_TYPES:
        raise ArcosError(f"SIP: id {payload[:1].hex() or 'none'} is not 32/33")
    if len(payload) < SIP_FIXED_BYTES:
        raise ArcosError(f"SIP: {len(payload)} payload bytes, need at least {SIP_FIXED_BYTES}")
    (x, y, th, lvel, rvel, battery, stall, control, flags, compass,
     nsonar) = struct.unpack_from("<HHhhhBHhHBB", payload, 1)
    pos = SIP_FIXED_BYTES
    sonar = []
    for _ in range(nsonar):
        if pos + 3 > len(payload):
            break
        number, rng = struct.unpack_from("<BH", payload, pos)
        sonar.append((number, rng))
        pos += 3
    tail: dict[str, int] = {}
    for name, fmt, size in (("grip_state", "<B", 1), ("anport", "<B", 1), ("analog", "<B", 1),
                            ("digin", "<B", 1), ("digout", "<B", 1), ("battery_x10", "<H", 2),
                            ("charge_state", "<B", 1), ("rotvel_x10", "<h", 2)):
        if pos + size > len(payload):
            break
        tail[name] = struct.unpack_from(fmt, payload, pos)[0]
        pos += size
    return SipRaw(moving=payload[0] == PacketType.SIP_MOVING, x=x & 0x7FFF, y=y & 0x7FFF, th=th,
                  left_vel=lvel, right_vel=rvel, battery=battery, stall_bumpers=stall,
                  control=control, flags=flags, compass=compass, sonar=tuple(sonar), **tail)


@dataclass(frozen=True)
class RobotStatus:
    """Latest robot state in SI units, odometric frame (origin at power-up / last SETO).

    x, y: m; theta: rad in (-π, π]; v: m/s; omega: rad/s (+ = counter-clockwise);
    left, right: wheel speeds m/s; battery: V; sonar: disc number → range m (latest reading
    of each disc seen so far); received_at: the caller's clock (time.monotonic() in link.py), s.
    """
    x: float
    y: float
    theta: float
    v: float
    omega: float
    left: float
    right: float
    battery: float
    left_stalled: bool
    right_stalled: bool
    motors_enabled: bool
    sonar_on: bool
    moving: bool
    sonar: dict[int, float] = field(default_factory=dict)
    received_at: float = 0.0
    sequence: int = 0

    @property
    def stalled(self) -> bool:
        """Either wheel stalled (pushing against something)."""
        return self.left_stalled or self.right_stalled

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x m, y m, θ rad) in the odometric frame."""
        return (self.x, self.y, self.theta)


WRAP_15 = 0x8000
WRAP_JUMP = 0x1000   # a jump of more than this many units in one SIP is a counter roll-over


class Odometry:
    """Accumulates SIP position counters into an unwrapped odometric pose (ARIA's 15-bit rule).

    The first SIP initialises the pose from the counters; later SIPs add the differences, with a
    change of more than 4096 units read as a wrap of the 15-bit counter.
    """

    def __init__(self, params: RobotParams) -> None:
        self.params = params
        self._last: tuple[int, int, int] | None = None
        self.x_mm = 0.0
        self.y_mm = 0.0
        self.th_units = 0
        self.sonar: dict[int, float] = {}
        self.sequence = 0

    def reset(self) -> None:
        """Forget the last counters (after SETO or a reconnect): the next SIP re-initialises."""
        self._last = None
        self.sonar = {}

    def update(self, sip: SipRaw, received_at: float = 0.0) -> RobotStatus:
        """Fold one SIP in and return the resulting RobotStatus (SI units)."""
        p = self.params
        x, y, th = sip.x & 0x7FFF, sip.y & 0x7FFF, sip.th
        if self._last is None:
            self.x_mm = _signed15(x) * p.dist_conv
            self.y_mm = _signed15(y) * p.dist_conv
            self.th_units = th
        else:
            lx, ly, lth = self._last
            self.x_mm += _unwrap15(x - lx) * p.dist_conv
            self.y_mm += _unwrap15(y - ly) * p.dist_conv
            self.th_units += th - lth
        self._last = (x, y, th)
        for number, rng in sip.sonar:
            self.sonar[number] = rng * p.range_conv / 1000.0
        self.sequence += 1
        left = sip.left_vel * p.vel_conv / 1000.0
        right = sip.right_vel * p.vel_conv / 1000.0
        if sip.rotvel_x10 is not None:
            omega = math.radians(sip.rotvel_x10 / 10.0)
        else:
            omega = (sip.right_vel - sip.left_vel) / 2.0 * p.vel_conv * p.diff_conv
        battery = (sip.battery_x10 if sip.battery_x10 else sip.battery) / 10.0
        return RobotStatus(
            x=self.x_mm / 1000.0, y=self.y_mm / 1000.0,
            theta=wrap_angle(self.th_units * p.angle_conv),
            v=(left + right) / 2.0, omega=omega, left=left, right=right, battery=battery,
            left_stalled=bool(sip.stall_bumpers & 0x0001),
            right_stalled=bool(sip.stall_bumpers & 0x0100),
            motors_enabled=bool(sip.flags & 0x0001), sonar_on=bool(sip.flags & 0x0002),
            moving=sip.moving, sonar=dict(self.sonar), received_at=received_at,
            sequence=self.sequence)


def _unwrap15(d: int) -> int:
    if d > WRAP_JUMP:
        d -= WRAP_15
    elif d < -WRAP_JUMP:
        d += WRAP_15
    return d


def _signed15(v: int) -> int:
    """Initial counter read as a signed 15-bit value, so a start just below 0 is not +32 m."""
    return v - WRAP_15 if v & 0x4000 else v
