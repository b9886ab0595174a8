"""AmigoLink: one robot's ARCOS connection over a serial port (pyserial).

The same class drives a real AmigoBot on /dev/ttyUSB0 and an emulated one on a pty: it only
opens a port path. Typical use::

    link = AmigoLink("/dev/ttyUSB0", on_link=lambda up, why: print(up, why))
    identity = link.connect()            # handshake, OPEN, CONFIG, ENABLE, zero velocity
    link.set_velocity(0.2, 0.0)          # m/s, rad/s (clamped to the limits)
    status = link.state                  # latest SIP in SI units (odometric frame)
    link.close()                         # zero velocity, ENABLE 0, CLOSE, close the port

After connect() a background thread reads SIPs, re-sends the active setpoint at least every
`keepalive` s (the robot's watchdog stops it after ~2 s without a command), detects a lost link
(port error, or no SIP for `sip_timeout` s), reports it through on_link(False, reason), and
keeps trying to reconnect; on every (re)connect the first thing sent is zero velocity, because
the robot otherwise resumes its last setpoint, and the setpoint stays zero until the caller
commands again.

AmigoLink installs no signal handlers: a process that owns one should turn SIGTERM into a normal
exit (e.g. raise KeyboardInterrupt/SystemExit) so close() runs; an atexit hook also calls
close() on a normal interpreter exit.
"""
from __future__ import annotations

import atexit
import fcntl
import math
import os
import select
import threading
import time
from dataclasses import replace
from typing import Callable

from common.errors import CovfleetError
from services.robot_bridge import arcos
from services.robot_bridge.arcos import Cmd, PacketType, RobotConfig, RobotParams, RobotStatus
from services.robot_bridge.robot import (LinkCounters, RobotIdentity, SentCommand, clamp_unicycle, clamp_wheels,  # noqa: F401
                                         unicycle_to_wheels, wheels_to_unicycle)

MOTION_MODES = ("vel_rvel", "vel2")
READ_TIMEOUT = 0.05            # s, one blocking read while connecting (select inside pyserial)
# s, the longest the connected link's reader sleeps without bytes: it wakes for the next SIP,
# the keep-alive or the SIP timeout, whichever is first, and close() wakes it at once
IDLE_WAIT = 1.0
SYNC_REPLY_TIMEOUT = 0.5       # s to wait for each handshake echo
CONFIG_TIMEOUT = 1.0           # s to wait for the CONFIGpac
OTHER_BAUDS = (9600, 38400, 115200, 19200, 57600)   # where a CLOSE may reach a robot left at another baud


class LinkError(CovfleetError):
    """The robot could not be reached or refused the session; the message names the port and
    what was tried."""

    exit_status = 1  # an operational condition (cannot reach it), not bad input


class AmigoLink:
    """One robot's ARCOS connection (see the module docstring).

    Args:
        port: serial port path (/dev/ttyUSB0, or an emulator's pty path).
        baud: starting baud rate (the robot's FLASH HOSTBAUD, normally 9600).
        motion: "vel_rvel" (VEL mm/s + RVEL deg/s) or "vel2" (independent wheel speeds).
        v_max: m/s, translational limit (also capped by the robot's CONFIGpac TRANSVELTOP).
        omega_max: rad/s, rotational limit (also capped by ROTVELTOP).
        keepalive: s, the longest gap between two commands sent while connected.
        connect_timeout: s, how long one connection attempt may take before LinkError.
        switch_baud: switch to 38400 baud after CONFIG when the robot supports it (AUTOBAUD 2).
        on_state: called with each new RobotStatus (from the link's thread).
        on_link: called with (up: bool, reason: str) when the link goes down or comes back.
        log: called with human-readable progress lines (default: silent).
        sip_timeout: s without a SIP after which the link counts as lost.
        reconnect_interval: s between reconnection attempts.
    """

    def __init__(self, port: str, *, baud: int = 9600, motion: str = "vel_rvel", v_max: float = 1.0,
                 omega_max: float = math.radians(100), keepalive: float = 0.5, connect_timeout: float = 5.0,
                 switch_baud: bool = False, on_state: Callable[[RobotStatus], None] | None = None,
                 on_link: Callable[[bool, str], None] | None = None, log: Callable[[str], None] | None = None,
                 sip_timeout: float = 1.0, reconnect_interval: float = 0.5) -> None:
        if motion not in MOTION_MODES:
            raise ValueError(f"motion: {motion!r} is not one of {', '.join(MOTION_MODES)}")
        if baud not in arcos.BAUD_CODES:
            raise ValueError(f"baud: {baud!r} is not one of {', '.join(map(str, arcos.BAUD_CODES))}")
        for name, value in (("v_max", v_max), ("omega_max", omega_max), ("keepalive", keepalive),
                            ("connect_timeout", connect_timeout), ("sip_timeout", sip_timeout),
                            ("reconnect_interval", reconnect_interval)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: {value!r} must be a positive number")
        self.port = port
        self.start_baud = baud
        self.motion = motion
        self.requested_v_max = float(v_max)
        self.requested_omega_max = float(omega_max)
        self.keepalive = float(keepalive)
        self.connect_timeout = float(connect_timeout)
        self.switch_baud = switch_baud
        self.sip_timeout = float(sip_timeout)
        self.reconnect_interval = float(reconnect_interval)
        self._on_state = on_state
        self._on_link = on_link
        self._log = log or (lambda msg: None)

        self._ser = None                 # serial.Serial while a port is open
        self._nonblocking = False        # its descriptor is O_NONBLOCK: writes go straight to os.write
        self._baud = baud
        self._write_lock = threading.RLock()   # also guards _setpoint_packets
        self._state_lock = threading.Lock()
        self._parser = arcos.PacketParser()
        self._params: RobotParams = arcos.AMIGO_SH
        self._odometry = arcos.Odometry(self._params)
        self._identity: RobotIdentity | None = None
        self._config: RobotConfig | None = None
        self._state: RobotStatus | None = None
        self._up = False
        self._down_reason = "not connected"
        self._v_limit = self.requested_v_max
        self._omega_limit = self.requested_omega_max
        self._setpoint_packets = b""
        self._last_send = 0.0
        self._last_sip = 0.0
        self._counters = LinkCounters()
        # bytes written, and read, packets and SIPs, outside _counters: a frozen dataclass rebuilt per
        # command or read cost more than the rest of its bookkeeping (folded in by the counters property)
        self._bytes_out = 0
        self._bytes_in = 0
        self._packets_in = 0
        self._sips = 0
        # close() writes a byte here so that the reader, asleep until its next SIP, keep-alive or
        # SIP timeout (IDLE_WAIT at most), stops at once (created by connect, closed by close)
        self._wake: tuple[int, int] | None = None
        # the last _encode's request and result: a parked robot is sent the same (v, ω) = (0, 0) at
        # every pose (most of the lab's commands), whose encoding is then a tuple compare
        self._encoded: tuple[tuple, SentCommand] | None = None
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_reconnect_error = ""

    # ------------------------------------------------------------ public API

    def connect(self) -> RobotIdentity:
        """Open the port and establish a session; start the background thread.

        Handshake (SYNC0/1/2 with retries; a robot still open from an earlier session is sent
        CLOSE and the handshake restarts), OPEN, CONFIG (limits from the CONFIGpac), optional
        38400-baud switch, ENABLE 1 and zero velocity. Raises LinkError naming the port and
        what was tried when no robot answers within `connect_timeout` s.
        """
        if self._thread is not None:
            raise LinkError(f"{self.port}: already connected")
        self._closing.clear()
        identity = self._establish(time.monotonic() + self.connect_timeout)
        if self._wake is None:
            self._wake = os.pipe()
            for fd in self._wake:
                os.set_blocking(fd, False)
        self._set_up(True, f"connected to {identity.name} ({identity.subclass}) at {identity.baud} baud")
        self._thread = threading.Thread(target=self._run, name=f"amigolink-{self.port}", daemon=True)
        self._thread.start()
        atexit.register(self.close)
        return identity

    def set_velocity(self, v: float, omega: float) -> SentCommand:
        """Command body speed v (m/s, + forward) and turn rate ω (rad/s, + counter-clockwise).

        Clamped to the limits (requested and the robot's), quantised to the protocol's units
        (VEL mm/s and RVEL deg/s, or VEL2 20 mm/s per wheel) and sent at once; the link re-sends
        it every `keepalive` s until the next command. Returns what was sent; with the link
        down nothing is sent (sent=False) and the setpoint is not remembered.
        """
        for name, value in (("v", v), ("omega", omega)):
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name}: {value!r} is not a finite number")
        cmd = self._encode(float(v), float(omega))   # sent=True
        if self._up and self._send_setpoint(cmd.packets):
            return cmd
        return replace(cmd, sent=False)

    def stop(self) -> None:
        """Zero velocity with the robot's normal deceleration (as ARIA's stop(): VEL 0, RVEL 0)."""
        self.set_velocity(0.0, 0.0)

    def estop(self) -> None:
        """Emergency stop: E_STOP (very high deceleration); the setpoint becomes zero, so the
        robot stays stopped until the caller commands a new velocity."""
        with self._write_lock:
            self._setpoint_packets = self._encode_zero()
            if self._up:
                self._write(arcos.command(Cmd.E_STOP))

    def set_sonar(self, enabled: bool) -> bool:
        """Turn the sonar ring on or off (SONAR 1/0); readings then arrive in state.sonar (m).
        Returns False when the link is down (nothing sent)."""
        return self._up and self._write(arcos.command(Cmd.SONAR, 1 if enabled else 0))

    def close(self) -> None:
        """Clean disconnect: zero velocity, ENABLE 0, CLOSE, close the port. Idempotent."""
        self._closing.set()
        thread, self._thread = self._thread, None
        wake = self._wake
        if wake is not None:
            try:
                os.write(wake[1], b"x")
            except OSError:   # full (woken already) or closed
                pass
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=self.connect_timeout + 2.0)
        if wake is not None and (thread is None or not thread.is_alive()):
            self._wake = None
            for fd in wake:
                os.close(fd)
        try:
            atexit.unregister(self.close)
        except Exception:
            pass
        if self._ser is not None and self._up:
            self._write(self._encode_zero())
            self._write(arcos.command(Cmd.ENABLE, 0))
            time.sleep(0.1)
            self._write(arcos.command(Cmd.CLOSE, 1))
            self._drain_output()
        self._close_port()
        if self._up:
            self._set_up(False, "closed")

    def __enter__(self) -> "AmigoLink":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def state(self) -> RobotStatus | None:
        """Latest robot status from a SIP (SI units, odometric frame, received_at = monotonic s)."""
        return self._state

    @property
    def link_up(self) -> bool:
        """True while a session is established and SIPs are arriving."""
        return self._up

    @property
    def down_reason(self) -> str:
        """Why the link is (or last was) down."""
        return self._down_reason

    @property
    def identity(self) -> RobotIdentity | None:
        return self._identity

    @property
    def config(self) -> RobotConfig | None:
        """The robot's CONFIGpac from the last connect, if it sent one."""
        return self._config

    @property
    def params(self) -> RobotParams:
        """Conversion factors for the connected subclass."""
        return self._params

    @property
    def baud(self) -> int:
        """Baud rate in use now."""
        return self._baud

    @property
    def limits(self) -> tuple[float, float]:
        """Effective (v_max m/s, ω_max rad/s): the requested limits capped by the robot's."""
        return self._v_limit, self._omega_limit

    @property
    def counters(self) -> LinkCounters:
        """Snapshot of traffic and health counters (bad checksums include every parser's)."""
        # every field by name (the bridge reads this at each 10 Hz state; dataclasses.replace
        # walks the fields generically and cost several times as much)
        with self._state_lock:
            c, p = self._counters, self._parser
            return LinkCounters(bytes_in=c.bytes_in + self._bytes_in, bytes_out=c.bytes_out + self._bytes_out,
                                packets_in=c.packets_in + self._packets_in, sips=c.sips + self._sips,
                                bad_checksums=c.bad_checksums + p.bad_checksums,
                                garbage_bytes=c.garbage_bytes + p.garbage_bytes, resyncs=c.resyncs + p.resyncs,
                                link_losses=c.link_losses, reconnects=c.reconnects)

    # ------------------------------------------------------------ encoding

    def _encode(self, v: float, omega: float) -> SentCommand:
        # everything the result depends on: the request, the limits and the robot's parameters
        # (both change at connect), the motion commands
        key = (v, omega, self._v_limit, self._omega_limit, self._params, self.motion)
        last = self._encoded
        if last is not None and last[0] == key:
            return last[1]
        cmd = self._encode_new(v, omega)
        self._encoded = (key, cmd)
        return cmd

    def _encode_new(self, v: float, omega: float) -> SentCommand:
        track = self._params.track_m
        cv, cw = clamp_unicycle(v, omega, self._v_limit, self._omega_limit)
        clamped = (cv, cw) != (v, omega)
        if self.motion == "vel_rvel":
            vel_mm = int(round(cv * 1000.0))
            rvel_deg = int(round(math.degrees(cw)))
            packets = arcos.command(Cmd.VEL, vel_mm) + arcos.command(Cmd.RVEL, rvel_deg)
            sv, sw = vel_mm / 1000.0, math.radians(rvel_deg)
            left, right = unicycle_to_wheels(sv, sw, track)
        else:
            left, right = unicycle_to_wheels(cv, cw, track)
            left, right = clamp_wheels(left, right, self._v_limit)
            arg = arcos.vel2_arg(left * 1000.0, right * 1000.0, self._params.vel2_divisor)
            packets = arcos.command(Cmd.VEL2, arg)
            lq, rq = arcos.decode_vel2(arg, self._params.vel2_divisor)
            left, right = lq / 1000.0, rq / 1000.0
            sv, sw = wheels_to_unicycle(left, right, track)
        return SentCommand(sv, sw, left, right, packets, clamped, True)

    # ------------------------------------------------------------ port I/O

    def _open_port(self) -> None:
        import serial   # imported here so the pure modules never need pyserial

        self._close_port()
        try:
            ser = serial.Serial(self.port, baudrate=self.start_baud, bytesize=8, parity="N", stopbits=1,
                                timeout=READ_TIMEOUT, write_timeout=1.0, xonxoff=False, rtscts=False,
                                dsrdtr=False, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"{self.port}: cannot open the port ({exc})") from exc
        self._ser = ser
        self._nonblocking = bool(fcntl.fcntl(ser.fd, fcntl.F_GETFL) & os.O_NONBLOCK)
        self._baud = self.start_baud
        try:
            ser.reset_input_buffer()   # bytes queued before we opened belong to an older session
        except Exception:
            pass
        with self._state_lock:
            self._fold_parser()
            self._parser = arcos.PacketParser()

    def _close_port(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:
                pass

    def _fold_parser(self) -> None:
        """Move the current parser's counts into the totals before replacing it."""
        self._counters = replace(self._counters,
                                 bad_checksums=self._counters.bad_checksums + self._parser.bad_checksums,
                                 garbage_bytes=self._counters.garbage_bytes + self._parser.garbage_bytes,
                                 resyncs=self._counters.resyncs + self._parser.resyncs)

    def _send_setpoint(self, packets: bytes) -> bool:
        """Make `packets` the active setpoint and send it, atomically with respect to the
        keep-alive (which must never re-send an older setpoint after a newer one)."""
        with self._write_lock:
            self._setpoint_packets = packets
            return self._write(packets)

    def _write(self, data: bytes) -> bool:
        ser = self._ser
        if ser is None:
            return False
        with self._write_lock:
            try:
                # the port is non-blocking (pyserial opens it so): one os.write takes a command
                # whole into the kernel's buffer; pyserial's write adds a select() and its timeout
                # objects per call, and is only needed for what a full buffer leaves
                n = os.write(ser.fd, data) if self._nonblocking else 0
                if n < len(data):
                    ser.write(data[n:])
            except BlockingIOError:    # the buffer is full: pyserial waits up to its write_timeout
                try:
                    ser.write(data)
                except Exception as exc:
                    self._log(f"{self.port}: write failed: {exc}")
                    return False
            except Exception as exc:   # port gone or stuck: the reader notices and reconnects
                self._log(f"{self.port}: write failed: {exc}")
                return False
            self._last_send = time.monotonic()
            with self._state_lock:
                self._bytes_out += len(data)
        return True

    def _drain_output(self) -> None:
        ser = self._ser
        if ser is not None:
            try:
                ser.flush()
            except Exception:
                pass

    def _read_packets(self, timeout: float = READ_TIMEOUT) -> list[bytes]:
        """Read whatever arrives within `timeout` s; return complete packet payloads.
        SIPs and CONFIGpacs are processed here. Raises OSError/SerialException if the port died."""
        ser = self._ser
        if ser is None:
            raise OSError("port closed")
        data = self._read(ser, timeout)
        now = time.monotonic()
        with self._state_lock:
            payloads = self._parser.feed(data, now)
            self._bytes_in += len(data)
            self._packets_in += len(payloads)
        for payload in payloads:
            if payload[0] in arcos.SIP_TYPES:
                self._handle_sip(payload, now)
            elif payload[0] == PacketType.CONFIG:
                try:
                    self._config = arcos.decode_config(payload)
                except arcos.ArcosError as exc:
                    self._log(f"{self.port}: dropped a bad CONFIGpac: {exc}")
        return payloads

    def _read(self, ser, timeout: float) -> bytes:
        """The bytes that arrive within `timeout` s, every one there once the first is: one wake-up
        per burst. pyserial's read(max(1, in_waiting)) took a SIP that arrived while it waited as
        one byte, then the rest in a second call, each with its ioctl, select and timeout objects,
        and its timeout was the connected link's only clock (a third wake-up per SIP at 10 Hz).
        On the non-blocking descriptor pyserial opens: one select (the port, and close()'s wake)
        and one os.read; the port gone reads as the error pyserial raises for it."""
        if not self._nonblocking or self._wake is None:
            return ser.read(max(1, ser.in_waiting))   # pyserial's READ_TIMEOUT
        fd, wake = ser.fd, self._wake[0]
        ready = select.select([fd, wake], [], [], max(0.0, timeout))[0]
        if wake in ready:
            try:
                os.read(wake, 64)
            except OSError:
                pass
        if fd not in ready:
            return b""
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:    # readiness without bytes that a select may report: none yet
            return b""
        if not data:
            # what pyserial raises here: a device that is readable and gives nothing is gone
            raise OSError("device reports readiness to read but returned no data "
                          "(device disconnected or multiple access on port?)")
        return data

    def _handle_sip(self, payload: bytes, now: float) -> None:
        try:
            sip = arcos.decode_sip(payload)
        except arcos.ArcosError as exc:
            self._log(f"{self.port}: dropped a malformed SIP: {exc}")
            return
        status = self._odometry.update(sip, now)
        self._state = status
        self._last_sip = now
        with self._state_lock:
            self._sips += 1
        if self._on_state is not None and self._identity is not None:
            try:
                self._on_state(status)
            except Exception as exc:   # a caller's bug must not kill the link
                self._log(f"{self.port}: on_state callback failed: {exc!r}")

    def _wait_for(self, wanted: Callable[[bytes], bool], timeout: float) -> bytes | None:
        """Read until a payload with wanted(payload) arrives (returned) or timeout s pass (None)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self._closing.is_set():
            for payload in self._read_packets():
                if wanted(payload):
                    return payload
        return None

    # ------------------------------------------------------------ session set-up

    def _establish(self, deadline: float) -> RobotIdentity:
        """Open the port and run the whole connection sequence; raise LinkError on failure."""
        tried: list[str] = []
        self._open_port()
        tried.append(f"opened at {self.start_baud} baud")
        try:
            # Zero velocity before anything else: a robot still open from an earlier session
            # would take our SYNC0 as PULSE and resume its last setpoint.
            self._write(self._encode_zero())
            sync = self._sync(deadline, tried)
            self._params = arcos.params_for_subclass(sync.subclass)
            self._odometry = arcos.Odometry(self._params)
            time.sleep(0.1)                                  # ARIA waits one cycle before OPEN
            self._write(arcos.command(Cmd.OPEN, 1))
            self._write(self._encode_zero())
            self._config = None
            self._write(arcos.command(Cmd.CONFIG, 1))
            self._last_sip = time.monotonic()
            self._wait_for(lambda p: p[0] == PacketType.CONFIG,
                           min(CONFIG_TIMEOUT, max(0.2, deadline - time.monotonic())))
            self._apply_limits(self._config)
            if self.switch_baud:
                self._maybe_switch_baud(tried)
            self._write(arcos.command(Cmd.ENABLE, 1))
            self._send_setpoint(self._encode_zero())
            if self._wait_for(lambda p: p[0] in arcos.SIP_TYPES, max(0.3, self.sip_timeout)) is None:
                raise LinkError(f"{self.port}: handshake done but no SIP arrived after OPEN "
                                f"(tried: {', '.join(tried)})")
        except arcos.ArcosError as exc:
            self._close_port()
            raise LinkError(f"{self.port}: {exc}") from exc
        except LinkError:
            self._close_port()
            raise
        except Exception as exc:   # port errors during the sequence
            self._close_port()
            raise LinkError(f"{self.port}: connection failed: {exc} (tried: {', '.join(tried)})") from exc
        self._identity = RobotIdentity(sync.name, sync.robot_class, sync.subclass, self.port, self._baud,
                                       self._config)
        return self._identity

    def _encode_zero(self) -> bytes:
        """Zero velocity in the configured motion mode (VEL 0 + RVEL 0, or VEL2 0)."""
        return self._encode(0.0, 0.0).packets

    def _sync(self, deadline: float, tried: list[str]) -> arcos.SyncIdentity:
        """SYNC0 → SYNC1 → SYNC2, each sent after the previous echo (ARIA's algorithm)."""
        state = 0
        misses = 0
        sent = 0
        closes_for_open_robot = 0
        furthest = -1                    # highest SYNC echo seen
        bytes_before = self.counters.bytes_in
        while time.monotonic() < deadline:
            if self._closing.is_set():
                raise LinkError(f"{self.port}: closed while connecting")
            self._write(arcos.frame(bytes([state])))
            sent += 1
            reply = self._wait_for(lambda p: True, min(SYNC_REPLY_TIMEOUT, max(0.01, deadline - time.monotonic())))
            if reply is None:
                misses += 1
                state = 0
                if misses == 2:
                    self._close_at_all_bauds()
                    tried.append("CLOSE at " + "/".join(map(str, OTHER_BAUDS)) + " baud")
                elif misses == 3:
                    self._write(arcos.command(Cmd.OPEN, 1))     # dislodge a connected-but-not-open robot
                    tried.append("OPEN to dislodge")
                continue
            rid = reply[0]
            if rid == state:
                furthest = max(furthest, state)
                state += 1
                if state == 3:
                    return arcos.decode_sync2(reply)
            elif (rid & 0xF0) == 0x30:
                # still open from an earlier session (SIPs instead of echoes): CLOSE, drain, retry
                closes_for_open_robot += 1
                if closes_for_open_robot == 1:
                    tried.append("CLOSE to a robot still open")
                    self._log(f"{self.port}: robot still open from an earlier session; closing it")
                self._close_open_robot()
                state = 0
            else:
                state = 0
        tried.append(f"SYNC0/1/2 sent {sent} times")
        received = self.counters.bytes_in - bytes_before
        if furthest >= 0:
            heard = f"the handshake got as far as the SYNC{furthest} echo"
        elif received:
            heard = (f"received {received} bytes but no valid packet: wrong baud rate "
                     f"(the robot's HOSTBAUD) or not an ARCOS robot?")
        else:
            heard = "received nothing: robot off, wrong port, or cable/adapter problem?"
        raise LinkError(f"{self.port}: no robot answered within {self.connect_timeout:g} s; {heard} "
                        f"(tried: {', '.join(tried)})")

    def _close_open_robot(self) -> None:
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            self._write(arcos.command(Cmd.CLOSE, 1))
            self._wait_for(lambda p: False, 0.1)        # drain
        ser = self._ser
        if ser is not None:
            ser.reset_input_buffer()
        with self._state_lock:
            self._fold_parser()
            self._parser = arcos.PacketParser()

    def _close_at_all_bauds(self) -> None:
        ser = self._ser
        if ser is None:
            return
        for baud in OTHER_BAUDS:
            try:
                ser.baudrate = baud
                ser.write(arcos.command(Cmd.CLOSE, 1))
                ser.flush()
            except Exception:
                pass
            time.sleep(0.003)
        try:
            ser.baudrate = self._baud
        except Exception:
            pass

    def _apply_limits(self, config: RobotConfig | None) -> None:
        v_top = self._params.max_velocity / 1000.0
        w_top = math.radians(self._params.max_rvelocity)
        if config is not None:
            if config.transveltop:
                v_top = min(v_top, config.transveltop / 1000.0)
            if config.rotveltop:
                w_top = min(w_top, math.radians(config.rotveltop))
        self._v_limit = min(self.requested_v_max, v_top)
        self._omega_limit = min(self.requested_omega_max, w_top)

    def _maybe_switch_baud(self, tried: list[str]) -> None:
        target = self._params.switch_to_baud
        cfg = self._config
        if cfg is None or cfg.autobaud != 2 or target <= self._baud or self._ser is None:
            return
        old = self._baud
        self._wait_for(lambda p: False, 0.05)
        self._write(arcos.command(Cmd.HOSTBAUD, arcos.BAUD_CODES[target]))
        self._drain_output()
        time.sleep(0.01)
        self._ser.baudrate = target
        self._baud = target
        time.sleep(0.01)
        end = time.monotonic() + 0.9
        while time.monotonic() < end:
            self._write(arcos.command(Cmd.PULSE))
            if self._wait_for(lambda p: True, 0.1) is not None:
                tried.append(f"switched to {target} baud")
                self._log(f"{self.port}: switched to {target} baud")
                return
        self._ser.baudrate = old
        self._baud = old
        tried.append(f"switch to {target} baud failed, stayed at {old}")
        self._log(f"{self.port}: no answer at {target} baud; staying at {old}")

    # ------------------------------------------------------------ background thread

    def _set_up(self, up: bool, reason: str) -> None:
        was = self._up
        self._up = up
        if not up:
            self._down_reason = reason
        if up != was:
            self._log(f"{self.port}: link {'up' if up else 'down'}: {reason}")
            if self._on_link is not None:
                try:
                    self._on_link(up, reason)
                except Exception as exc:
                    self._log(f"{self.port}: on_link callback failed: {exc!r}")

    def _run(self) -> None:
        while not self._closing.is_set():
            if self._up:
                self._service_link()
            else:
                self._try_reconnect()

    def _service_link(self) -> None:
        # asleep until bytes come, the keep-alive is due or the SIPs are late (_last_send only moves
        # on, so a command sent meanwhile makes this wait no shorter than needed, never too long)
        now = time.monotonic()
        due = min(self._last_send + self._keepalive_now(), self._last_sip + self.sip_timeout) - now
        try:
            self._read_packets(min(IDLE_WAIT, max(0.0, due) + 0.001))
        except Exception as exc:
            self._lose(f"port error: {exc}")
            return
        now = time.monotonic()
        if now - self._last_sip > self.sip_timeout:
            self._lose(f"no SIP for {self.sip_timeout:g} s")
            return
        if now - self._last_send >= self._keepalive_now():
            with self._write_lock:
                ok = self._write(self._setpoint_packets or arcos.command(Cmd.PULSE))
            if not ok:
                self._lose("write failed")

    def _keepalive_now(self) -> float:
        """The keep-alive period: as configured, but at most half the robot's watchdog."""
        cfg = self._config
        if cfg is not None and cfg.watchdog_ms:
            return min(self.keepalive, cfg.watchdog_ms / 2000.0)
        return self.keepalive

    def _lose(self, reason: str) -> None:
        self._close_port()
        with self._state_lock:
            self._counters = replace(self._counters, link_losses=self._counters.link_losses + 1)
        with self._write_lock:
            self._setpoint_packets = self._encode_zero()
        self._set_up(False, reason)

    def _try_reconnect(self) -> None:
        if self._closing.wait(self.reconnect_interval):
            return
        try:
            identity = self._establish(time.monotonic() + self.connect_timeout)
        except LinkError as exc:
            if str(exc) != self._last_reconnect_error:   # log each new reason once, not every 0.5 s
                self._last_reconnect_error = str(exc)
                self._log(f"{self.port}: reconnect failed: {exc}")
            return
        self._last_reconnect_error = ""
        with self._state_lock:
            self._counters = replace(self._counters, reconnects=self._counters.reconnects + 1)
        self._set_up(True, f"reconnected to {identity.name}")
