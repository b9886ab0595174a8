"""AmigoBot emulator: the robot side of the ARCOS protocol on pseudo-terminals.

Each EmulatedRobot owns a raw-mode pty and appears to a client exactly as a USB serial adapter
would: the client opens `pty_path` (a stable symlink to the current /dev/pts/N, like
/dev/serial/by-id) with pyserial and speaks ARCOS. The driver (link.py) cannot tell it from a
real robot, and nothing in the driver knows about the emulator.

Behaviour (spec arcos-protocol §2–§6): SYNC0/1/2 echoes with name / "Pioneer" / subclass,
OPEN, CLOSE, PULSE, ENABLE, CONFIG (CONFIGpac), VEL, RVEL, VEL2, STOP, E_STOP, SETO, SETV,
SETRV, SETA, SETRA, SONAR, HOSTBAUD; unknown commands are ignored. While open it sends a SIP every
`sip_period` s on a monotonic schedule, integrates differential-drive motion with trapezoidal
acceleration limits and velocity caps, stops the drives after `watchdog` s without a valid
command (and resumes the old setpoints on the next one, as the firmware does), and stalls
when pushed against the configured wall.

Frames: the TRUE pose (x, y, θ) is in the floor frame (m, rad) from the given initial pose;
the SIP reports odometry in the robot's own frame (origin at power-up or the last SETO).

Fault switches for tests: drop_fraction / corrupt_fraction (per byte, both directions),
corrupt_next_sips(...) (chosen bytes of the next SIPs), silent_for(seconds), disappear() /
reappear() (the pty goes away and comes back at the same path, as an unplugged USB adapter does).
"""
from __future__ import annotations

import collections
import math
import os
import random
import select
import shutil
import tempfile
import threading
import time
import tty
from dataclasses import dataclass
from typing import Callable, Sequence

from common.angles import wrap_angle
from common.coverage.region import Region, make_region
from services.robot_bridge import arcos
from services.robot_bridge.arcos import Cmd, RobotConfig, SyncIdentity, SipRaw

PHYSICS_STEP = 0.01          # s, integration sub-step
SONAR_MAX_RANGE_MM = 5000
SONAR_POSES_MM_DEG = {        # disc → (x mm, y mm, heading deg), robot body frame (spec §5)
    "amigo": ((76, 100, 90), (125, 75, 41), (150, 30, 15), (150, -30, -15), (125, -75, -41),
              (76, -100, -90), (-140, -58, -145), (-140, 58, 145)),
    "amigo-sh": ((70, 100, 90), (125, 75, 41), (144, 30, 15), (144, -30, -15), (120, -75, -41),
                 (70, -100, -90), (-146, -58, -145), (-146, 58, 145)),
}


@dataclass
class FlashSettings:
    """The robot's FLASH parameters (robot units: mm/s, deg/s, mm/s², deg/s², ms)."""
    transveltop: int = 1000
    rotveltop: int = 300
    transacctop: int = 2000
    rotacctop: int = 600
    transvelmax: int = 1000
    rotvelmax: int = 300
    transacc: int = 500
    transdecel: int = 500
    rotacc: int = 300
    rotdecel: int = 300
    watchdog_ms: int = 2000
    sip_cycle_ms: int = 100
    autobaud: int = 2


def _approach(current: float, target: float, acc: float, dec: float, dt: float) -> float:
    """One trapezoidal-profile step: move `current` towards `target` by at most the accel
    (speeding up) or decel (slowing down) limit times dt."""
    if current == target:
        return current
    speeding_up = abs(target) > abs(current) and (current == 0 or (current > 0) == (target > 0))
    step = (acc if speeding_up else dec) * dt
    if abs(target - current) <= step:
        return target
    return current + math.copysign(step, target - current)


class EmulatedRobot:
    """One emulated AmigoBot on its own pty (see the module docstring).

    Args:
        label: short id used for the pty symlink name and logs ("robot0").
        initial_pose: true floor pose (x m, y m, θ rad) at power-up.
        subclass: "amigo-sh" (default) or "amigo"; picks the conversion factors.
        wall: optional convex region (Region or vertex list, floor frame, m) the robot cannot
            leave; pushing against it stalls the wheels.
        body_radius: m kept between the robot's centre and the wall.
        directory: where the pty symlink is created (default: a new temp dir).
        robot_name: the NAME string in SYNC2 / CONFIGpac (default "covfleet-<label>").
        seed: random seed for the byte faults.
        contact: optional contact model (services/sim/contact.ContactModel, or anything with
            set_pose(label, pose) and blocked(label, old, new, t)); with it, bodies stop on
            other bodies and on the wall (the model's), and the wheels stall there.
    """

    def __init__(self, label: str = "robot0", initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0), *,
                 subclass: str = "amigo-sh", wall: Region | Sequence[Sequence[float]] | None = None,
                 body_radius: float = 0.0, directory: str | None = None, robot_name: str | None = None,
                 battery_volts: float = 12.6, flash: FlashSettings | None = None, seed: int | None = None,
                 log: Callable[[str], None] | None = None, contact=None) -> None:
        self.label = label
        self.params = arcos.params_for_subclass(subclass)
        self.subclass = self.params.subclass
        self.identity = SyncIdentity(robot_name or f"covfleet-{label}", "Pioneer", self.subclass)
        self.flash = flash or FlashSettings()
        self.wall: Region | None = None
        if wall is not None:
            self.wall = wall if isinstance(wall, Region) else make_region(wall, field=f"{label}.wall")
        self.body_radius = float(body_radius)
        self._own_dir = directory is None
        self.directory = directory or tempfile.mkdtemp(prefix="covfleet-emu-")
        self.pty_path = os.path.join(self.directory, label)
        self.battery_volts = battery_volts
        self._log = log or (lambda msg: None)
        self._rng = random.Random(seed)
        # fault switches (fractions of bytes, applied in both directions)
        self.drop_fraction = 0.0
        self.corrupt_fraction = 0.0
        self._silent_until = 0.0
        self._sip_edits: collections.deque[dict[int, int]] = collections.deque()

        self._lock = threading.RLock()
        x, y, th = (float(v) for v in initial_pose)
        self._pose = [x, y, wrap_angle(th)]
        self.contact = contact
        if contact is not None:
            contact.set_pose(label, self._pose)
        self._odom_origin = (x, y, wrap_angle(th))
        self._v = 0.0          # actual translational speed, m/s
        self._w = 0.0          # actual turn rate, rad/s
        self._reset_session()
        self._last_physics = time.monotonic()
        self._last_command = self._last_physics
        self.stalled = False
        self.blocked_until = 0.0  # monotonic s: something in front of the robot until then (sim fault)
        self.watchdog_tripped = False
        self.watchdog_tripped_at: float | None = None     # monotonic time of the last trip
        self.commands: collections.deque[tuple[float, int, int | None]] = collections.deque(maxlen=2000)
        self.bad_checksums = 0
        self.sips_sent = 0
        self.bytes_in = 0
        self.bytes_out = 0

        self._master: int | None = None
        self._slave: int | None = None
        self.device_path: str | None = None
        self._parser = self._new_parser()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._requests: collections.deque[tuple[str, threading.Event]] = collections.deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------ lifecycle

    def start(self) -> "EmulatedRobot":
        """Create the pty and start the robot's thread; returns self."""
        if self._thread is not None:
            return self
        self._open_pty()
        self._thread = threading.Thread(target=self._run, name=f"emulator-{self.label}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread, close the pty, remove the symlink (and the temp dir if it is ours)."""
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1
        if self._own_dir:
            shutil.rmtree(self.directory, ignore_errors=True)

    def __enter__(self) -> "EmulatedRobot":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------ observation (thread-safe)

    def true_pose(self) -> tuple[float, float, float]:
        """True floor pose (x m, y m, θ rad in (−π, π]), advanced to now."""
        with self._lock:
            self._advance(time.monotonic())
            return (self._pose[0], self._pose[1], self._pose[2])

    def odometry_pose(self) -> tuple[float, float, float]:
        """The pose the robot reports: odometric frame (m, rad), origin at power-up / last SETO."""
        with self._lock:
            self._advance(time.monotonic())
            return self._odom()

    def velocity(self) -> tuple[float, float]:
        """Actual (v m/s, ω rad/s)."""
        with self._lock:
            self._advance(time.monotonic())
            return self._v, self._w

    @property
    def is_open(self) -> bool:
        """True while a client session is open (SIPs flowing)."""
        return self._open

    @property
    def motors_enabled(self) -> bool:
        return self._motors

    @property
    def setpoint(self) -> tuple[float, float]:
        """Current (v m/s, ω rad/s) setpoints the robot is driving towards."""
        return self._v_set, self._w_set

    @property
    def present(self) -> bool:
        """False between disappear() and reappear()."""
        return self._master is not None

    def commands_since(self, t: float) -> list[tuple[float, int, int | None]]:
        """(monotonic time, command number, int arg) of the valid commands received after t."""
        return [c for c in list(self.commands) if c[0] > t]

    # ------------------------------------------------------------ faults

    def corrupt_next_sips(self, *edits: dict[int, int]) -> None:
        """Damage the next len(edits) SIPs on the wire, one edit each, in order: {offset from the
        0xFA: XOR mask} (an empty edit sends that SIP intact). E.g. {2: 0xE1} turns a 33-byte
        SIP's COUNT 0x1E into 0xFF; {10: 1} spoils its checksum."""
        for edit in edits:
            for offset, mask in edit.items():
                if not (isinstance(offset, int) and offset >= 0):
                    raise ValueError(f"corrupt_next_sips: offset {offset!r} is not a byte offset >= 0")
                if not (isinstance(mask, int) and 0 <= mask <= 255):
                    raise ValueError(f"corrupt_next_sips: mask {mask!r} at offset {offset} is not 0..255")
        with self._lock:
            self._sip_edits.extend(dict(e) for e in edits)

    def silent_for(self, seconds: float) -> None:
        """Stop answering (send nothing, discard everything received) for `seconds`."""
        self._silent_until = time.monotonic() + float(seconds)
        self._wake()

    def disappear(self) -> None:
        """Close the pty and remove its path, as an unplugged USB adapter. The robot keeps its
        session state and keeps moving until its watchdog stops it."""
        self._request("disappear")

    def reappear(self) -> None:
        """Bring the port back (a new pty behind the same `pty_path`)."""
        self._request("reappear")

    def _request(self, what: str) -> None:
        done = threading.Event()
        self._requests.append((what, done))
        self._wake()
        if self._thread is None:
            self._handle_requests()
        done.wait(timeout=5.0)

    # ------------------------------------------------------------ pty

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)        # the client sets its own termios too; raw from the start
        tty.setraw(master)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.device_path = os.ttyname(slave)
        tmp = f"{self.pty_path}.tmp"
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        os.symlink(self.device_path, tmp)
        os.replace(tmp, self.pty_path)
        self._parser = self._new_parser()
        self._log(f"{self.label}: pty {self.device_path} at {self.pty_path}")

    @staticmethod
    def _new_parser() -> arcos.PacketParser:
        # The spec describes no firmware receiver (only ARIA's, the client's: wait for COUNT
        # bytes, drop after 100 ms quiet). The robot keeps the receiver it had, without the
        # link's early resync: a corrupted command costs it what it cost before, and the
        # watchdog tests do not get easier.
        return arcos.PacketParser(resync_inside=False)

    def _close_pty(self) -> None:
        try:
            os.unlink(self.pty_path)
        except FileNotFoundError:
            pass
        # The slave stays open while we run so the master never sees EIO when a client closes;
        # closing the master hangs up any client that still has the slave open.
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def _handle_requests(self) -> None:
        while self._requests:
            what, done = self._requests.popleft()
            if what == "disappear" and self._master is not None:
                self._close_pty()
                self._log(f"{self.label}: port gone")
            elif what == "reappear" and self._master is None:
                self._open_pty()
            done.set()

    # ------------------------------------------------------------ main loop

    def _run(self) -> None:
        period = self.flash.sip_cycle_ms / 1000.0
        next_sip = time.monotonic() + period
        while not self._stop.is_set():
            now = time.monotonic()
            timeout = max(0.0, min(next_sip - now, 0.1)) if self._open else 0.1
            fds = [self._wake_r] + ([self._master] if self._master is not None else [])
            try:
                readable, _, _ = select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                readable = []
            if self._wake_r in readable:
                try:
                    os.read(self._wake_r, 4096)
                except OSError:
                    pass
            self._handle_requests()
            now = time.monotonic()
            if self._master is not None and self._master in readable:
                try:
                    data = os.read(self._master, 4096)
                except (BlockingIOError, InterruptedError):
                    data = b""
                except OSError:
                    data = b""
                if data:
                    self._receive(data, now)
            with self._lock:
                self._advance(now)      # also runs the watchdog
            if self._open:
                if now >= next_sip:
                    self._send_sip()
                    next_sip += period
                    if next_sip < now:   # fell behind (busy machine): skip, don't burst
                        next_sip = now + period
            else:
                next_sip = now + period

    def _receive(self, data: bytes, now: float) -> None:
        if now < self._silent_until:
            return
        data = self._apply_faults(data)
        self.bytes_in += len(data)
        before = self._parser.bad_checksums
        for payload in self._parser.feed(data, now):
            try:
                self._handle(payload, now)
            except Exception as exc:        # a malformed command is logged and dropped
                self._log(f"{self.label}: dropped command {payload[:8].hex()}: {exc!r}")
        self.bad_checksums += self._parser.bad_checksums - before

    def _apply_faults(self, data: bytes) -> bytes:
        if not (self.drop_fraction or self.corrupt_fraction):
            return data
        out = bytearray()
        for b in data:
            r = self._rng.random()
            if r < self.drop_fraction:
                continue
            if r < self.drop_fraction + self.corrupt_fraction:
                b ^= self._rng.randrange(1, 256)
            out.append(b)
        return bytes(out)

    def _send(self, packet: bytes) -> None:
        if self._master is None or time.monotonic() < self._silent_until:
            return
        packet = self._apply_faults(packet)
        try:
            n = os.write(self._master, packet)
            self.bytes_out += n
        except (BlockingIOError, InterruptedError):
            pass            # nobody is reading and the tty buffer is full: the bytes are lost
        except OSError:
            pass

    # ------------------------------------------------------------ protocol

    def _reset_session(self) -> None:
        """Power-up / CLOSE state: not open, motors off, working parameters back to FLASH."""
        f = getattr(self, "flash", None) or FlashSettings()
        self._open = False
        self._sync_stage = 0
        self._motors = False
        self._sonar = False
        self._v_set = 0.0
        self._w_set = 0.0
        self._trans_vel_max = f.transvelmax / 1000.0
        self._rot_vel_max = math.radians(f.rotvelmax)
        self._trans_acc = f.transacc / 1000.0
        self._trans_decel = f.transdecel / 1000.0
        self._rot_acc = math.radians(f.rotacc)
        self._rot_decel = math.radians(f.rotdecel)

    def _handle(self, payload: bytes, now: float) -> None:
        cmd = payload[0]
        arg = arcos.decode_int_arg(payload[1:])
        with self._lock:
            self._advance(now)
            self.commands.append((now, cmd, arg))
            if not self._open:
                self._handle_closed(cmd)
                return
            self._last_command = now
            if self.watchdog_tripped:
                self.watchdog_tripped = False
                self._log(f"{self.label}: command after watchdog stop; resuming setpoints")
            self._handle_open(cmd, arg)

    def _handle_closed(self, cmd: int) -> None:
        """Handshake: echo SYNC0/SYNC1, answer SYNC2 with the identity strings, then OPEN."""
        if cmd == Cmd.SYNC0:
            self._sync_stage = 1
            self._send(arcos.frame(bytes([0])))
        elif cmd == Cmd.SYNC1 and self._sync_stage == 1:
            self._sync_stage = 2
            self._send(arcos.frame(bytes([1])))
        elif cmd == Cmd.SYNC2 and self._sync_stage == 2:
            self._sync_stage = 3
            self._send(arcos.encode_sync2(self.identity))
        elif cmd == Cmd.OPEN and self._sync_stage == 3:
            self._open = True
            self._last_command = time.monotonic()
            self._log(f"{self.label}: open")
        # anything else before the handshake is ignored

    def _handle_open(self, cmd: int, arg: int | None) -> None:
        f = self.flash
        if cmd == Cmd.CLOSE:
            self._reset_session()
            self._log(f"{self.label}: closed")
        elif cmd == Cmd.ENABLE:
            self._motors = bool(arg)
        elif cmd == Cmd.CONFIG:
            self._send(arcos.encode_config(self._config()))
        elif cmd == Cmd.VEL and arg is not None:
            self._v_set = max(-self._trans_vel_max, min(self._trans_vel_max, arg / 1000.0))
        elif cmd == Cmd.RVEL and arg is not None:
            w = math.radians(arg)
            self._w_set = max(-self._rot_vel_max, min(self._rot_vel_max, w))
        elif cmd == Cmd.VEL2 and arg is not None:
            left, right = arcos.decode_vel2(arg, self.params.vel2_divisor)
            v = (left + right) / 2000.0
            w = (right - left) / 1000.0 / self.params.track_m
            self._v_set = max(-self._trans_vel_max, min(self._trans_vel_max, v))
            self._w_set = max(-self._rot_vel_max, min(self._rot_vel_max, w))
        elif cmd == Cmd.STOP:
            self._v_set = self._w_set = 0.0
        elif cmd == Cmd.E_STOP:
            # very high deceleration: stopped at once, and stays so until a new VEL/RVEL/VEL2
            self._v_set = self._w_set = 0.0
            self._v = self._w = 0.0
        elif cmd == Cmd.SETO:
            self._odom_origin = (self._pose[0], self._pose[1], self._pose[2])
        elif cmd == Cmd.SETV and arg is not None:
            self._trans_vel_max = min(abs(arg), f.transveltop) / 1000.0
        elif cmd == Cmd.SETRV and arg is not None:
            self._rot_vel_max = math.radians(min(abs(arg), f.rotveltop))
        elif cmd == Cmd.SETA and arg:
            if arg > 0:
                self._trans_acc = min(arg, f.transacctop) / 1000.0
            else:
                self._trans_decel = min(-arg, f.transacctop) / 1000.0
        elif cmd == Cmd.SETRA and arg:
            if arg > 0:
                self._rot_acc = math.radians(min(arg, f.rotacctop))
            else:
                self._rot_decel = math.radians(min(-arg, f.rotacctop))
        elif cmd == Cmd.SONAR and arg is not None:
            self._sonar = bool(arg)
        # PULSE, HOSTBAUD (a pty has no baud) and unknown commands: only the watchdog reset

    def _config(self) -> RobotConfig:
        f = self.flash
        return RobotConfig(
            robot_class="Pioneer", subclass=self.subclass, serial=f"EMU-{self.label}", four_mots=0,
            rotveltop=f.rotveltop, transveltop=f.transveltop, rotacctop=f.rotacctop,
            transacctop=f.transacctop, pwmmax=1000, name=self.identity.name,
            sip_cycle_ms=f.sip_cycle_ms, hostbaud=0, aux1baud=0, hasgripper=0, front_sonar=1,
            rear_sonar=0, lowbattery=110, revcount=16000, watchdog_ms=f.watchdog_ms, normal_mpacs=0,
            stallval=300, stallcount=0, joyvel=300, joyrvel=50, rotvelmax=f.rotvelmax,
            transvelmax=f.transvelmax, rotacc=f.rotacc, rotdecel=f.rotdecel, rotkp=40, rotkv=20,
            rotki=0, transacc=f.transacc, transdecel=f.transdecel, transkp=30, transkv=20, transki=0,
            frontbumps=0, rearbumps=0, charger=0, sonarcycle_ms=40, autobaud=f.autobaud, hasgyro=0,
            driftfactor=0, aux2baud=0, aux3baud=0, ticksmm=33, shutdownvolts=100,
            firmware="covfleet-emulator 1")

    # ------------------------------------------------------------ physics

    def _advance(self, now: float) -> None:
        """Integrate the true pose from the last physics time to `now` in small sub-steps.

        The watchdog is applied per sub-step, so a thread that was starved on a busy machine
        still stops the drives `watchdog` s after the last command, as the firmware would."""
        t = self._last_physics
        dt_total = now - t
        if dt_total <= 0:
            return
        self._last_physics = now
        watchdog_s = self.flash.watchdog_ms / 1000.0
        steps = max(1, math.ceil(dt_total / PHYSICS_STEP))
        dt = dt_total / steps
        for _ in range(steps):
            t += dt
            if self._open and not self.watchdog_tripped and t - self._last_command > watchdog_s:
                self.watchdog_tripped = True
                self.watchdog_tripped_at = t
                self._log(f"{self.label}: watchdog: no command for {self.flash.watchdog_ms} ms, stopping")
            driving = self._open and self._motors and not self.watchdog_tripped
            v_target = self._v_set if driving else 0.0
            w_target = self._w_set if driving else 0.0
            self._v = _approach(self._v, v_target, self._trans_acc, self._trans_decel, dt)
            self._w = _approach(self._w, w_target, self._rot_acc, self._rot_decel, dt)
            x, y, th = self._pose
            th_mid = th + self._w * dt / 2.0
            nx = x + self._v * math.cos(th_mid) * dt
            ny = y + self._v * math.sin(th_mid) * dt
            nth = wrap_angle(th + self._w * dt)
            if self._v != 0.0 and t < self.blocked_until:  # an obstacle (sim fault stall=): the wheels stall
                self.stalled = True
                self._v = 0.0
                nx, ny, nth = x, y, th
            elif self.contact is not None:
                # bodies: a step into another body or across the wall is not taken; wheels stall
                if (self._v != 0.0 or self._w != 0.0) and self.contact.blocked(self.label, (x, y, th), (nx, ny, nth), t):
                    self.stalled = True
                    self._v = self._w = 0.0
                    nx, ny, nth = x, y, th
                elif self.stalled and (self._v != 0.0 or self._w != 0.0 or (v_target == 0.0 and w_target == 0.0)):
                    self.stalled = False
            elif self.wall is not None and self._v != 0.0 and self._blocked(x, y, nx, ny):
                self.stalled = True
                self._v = 0.0
                nx, ny = x, y
            elif self.stalled and (self._v != 0.0 or v_target == 0.0):
                self.stalled = False
            self._pose = [nx, ny, nth]
            if self.contact is not None:
                self.contact.set_pose(self.label, self._pose)

    def set_motors(self, enabled: bool) -> None:
        """The Motors button: motor power on or off, as ENABLE 1/0 would set it."""
        with self._lock:
            self._motors = bool(enabled)

    def _blocked(self, x: float, y: float, nx: float, ny: float) -> bool:
        assert self.wall is not None
        new_clear = self.wall.signed_distance((nx, ny))
        if new_clear >= self.body_radius:
            return False
        return new_clear < self.wall.signed_distance((x, y))   # moving away from the wall is allowed

    def _odom(self) -> tuple[float, float, float]:
        ox, oy, oth = self._odom_origin
        dx, dy = self._pose[0] - ox, self._pose[1] - oy
        c, s = math.cos(oth), math.sin(oth)
        return (c * dx + s * dy, -s * dx + c * dy, wrap_angle(self._pose[2] - oth))

    def _sonar_ranges(self) -> tuple[tuple[int, int], ...]:
        poses = SONAR_POSES_MM_DEG[self.subclass]
        x, y, th = self._pose
        c, s = math.cos(th), math.sin(th)
        out = []
        for disc, (sx, sy, sdeg) in enumerate(poses):
            px = x + (c * sx - s * sy) / 1000.0
            py = y + (s * sx + c * sy) / 1000.0
            heading = th + math.radians(sdeg)
            rng = SONAR_MAX_RANGE_MM
            if self.wall is not None:
                d = _ray_to_polygon(px, py, heading, self.wall.vertices)
                if d is not None:
                    rng = min(rng, int(round(d * 1000.0)))
            out.append((disc, rng))
        return tuple(out)

    def _send_sip(self) -> None:
        with self._lock:
            p = self.params
            ox, oy, oth = self._odom()
            track = p.track_m
            left = self._v - self._w * track / 2.0
            right = self._v + self._w * track / 2.0
            if self.stalled:    # stalled wheels do not turn
                left = right = 0.0
            stall = 0x0101 if self.stalled else 0
            flags = (0x01 if self._motors else 0) | (0x02 if self._sonar else 0)
            battery = int(round(self.battery_volts * 10))
            sip = SipRaw(
                moving=abs(self._v) > 1e-4 or abs(self._w) > 1e-4,
                x=int(round(ox * 1000.0 / p.dist_conv)) & 0x7FFF,
                y=int(round(oy * 1000.0 / p.dist_conv)) & 0x7FFF,
                th=int(round(oth / p.angle_conv)) % 4096,
                left_vel=int(round(left * 1000.0 / p.vel_conv)),
                right_vel=int(round(right * 1000.0 / p.vel_conv)),
                battery=battery, stall_bumpers=stall, control=0, flags=flags, compass=0,
                sonar=self._sonar_ranges() if self._sonar else (),
                grip_state=0, anport=1, analog=0, digin=0, digout=0, battery_x10=battery,
                charge_state=0)
            edit = self._sip_edits.popleft() if self._sip_edits else None
        packet = arcos.encode_sip(sip)
        if edit:
            wire = bytearray(packet)
            for offset, mask in edit.items():
                if offset < len(wire):
                    wire[offset] ^= mask
            packet = bytes(wire)
        self._send(packet)
        self.sips_sent += 1


def _ray_to_polygon(px: float, py: float, heading: float, vertices) -> float | None:
    """Distance (m) from (px, py) along `heading` to the first polygon edge, None if no hit."""
    dx, dy = math.cos(heading), math.sin(heading)
    best: float | None = None
    n = len(vertices)
    for k in range(n):
        ax, ay = float(vertices[k][0]), float(vertices[k][1])
        bx, by = float(vertices[(k + 1) % n][0]), float(vertices[(k + 1) % n][1])
        ex, ey = bx - ax, by - ay
        denom = dx * ey - dy * ex
        if abs(denom) < 1e-12:
            continue
        t = ((ax - px) * ey - (ay - py) * ex) / denom     # along the ray
        u = ((ax - px) * dy - (ay - py) * dx) / denom     # along the edge
        if t >= 0 and 0 <= u <= 1 and (best is None or t < best):
            best = t
    return best


class EmulatorFleet:
    """N emulated robots in one process, each on its own pty in one directory.

    Args:
        initial_poses: true floor poses (x m, y m, θ rad), one per robot.
        subclass: "amigo-sh" or "amigo" for all robots.
        wall: optional region (floor frame) every robot stalls against.
        labels: pty names (default robot0, robot1, ...).
        directory: where the pty symlinks go (default: a new temp dir, removed by stop()).
        robot_kwargs: passed to each EmulatedRobot.
    """

    def __init__(self, initial_poses: Sequence[tuple[float, float, float]], *, subclass: str = "amigo-sh",
                 wall: Region | Sequence[Sequence[float]] | None = None, labels: Sequence[str] | None = None,
                 directory: str | None = None, **robot_kwargs) -> None:
        poses = list(initial_poses)
        if not poses:
            raise ValueError("initial_poses: empty; give one (x, y, θ) per robot")
        labels = list(labels) if labels is not None else [f"robot{k}" for k in range(len(poses))]
        if len(labels) != len(poses):
            raise ValueError(f"labels: {len(labels)} labels for {len(poses)} initial poses")
        self._own_dir = directory is None
        self.directory = directory or tempfile.mkdtemp(prefix="covfleet-emu-")
        region = None
        if wall is not None:
            region = wall if isinstance(wall, Region) else make_region(wall, field="wall")
        self.robots = [EmulatedRobot(label, pose, subclass=subclass, wall=region, directory=self.directory,
                                     **robot_kwargs)
                       for label, pose in zip(labels, poses)]

    def start(self) -> "EmulatorFleet":
        for robot in self.robots:
            robot.start()
        return self

    def stop(self) -> None:
        for robot in self.robots:
            robot.stop()
        if self._own_dir:
            shutil.rmtree(self.directory, ignore_errors=True)

    def __enter__(self) -> "EmulatorFleet":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def __getitem__(self, label: str) -> EmulatedRobot:
        for robot in self.robots:
            if robot.label == label:
                return robot
        raise KeyError(f"no emulated robot {label!r} (have {', '.join(r.label for r in self.robots)})")
