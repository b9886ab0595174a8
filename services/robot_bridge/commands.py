"""`covfleet robot info|drive|emulate` and `covfleet bridge --robot ID` (one robot's bridge
service: target + pose -> ARCOS commands).

Light module: serial, emulator and Zenoh code is imported inside the handlers.
"""
from __future__ import annotations

import argparse
import math
import signal
import sys

from services.arguments import log_level


def register(subparsers) -> None:
    robot = subparsers.add_parser("robot", help="talk to one AmigoBot (or run emulated ones)",
                                  description="Talk to one AmigoBot over its serial port, or emulate robots on ptys.")
    sub = robot.add_subparsers(dest="robot_command", metavar="ACTION")

    def _link_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--port", default="/dev/ttyUSB0", help="serial port (default /dev/ttyUSB0)")
        p.add_argument("--baud", type=int, default=9600, help="starting baud rate (default 9600)")
        p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the robot (default 5)")
        p.add_argument("--switch-baud", action="store_true", help="switch to 38400 baud after connecting")
        p.add_argument("--verbose", "-v", action="store_true", help="print connection progress")

    info = sub.add_parser("info", help="connect, print identity, battery and pose, disconnect")
    _link_args(info)
    info.set_defaults(func=_info)

    drive = sub.add_parser("drive", help="drive at a fixed velocity for some seconds, then stop")
    _link_args(drive)
    drive.add_argument("--v", type=float, required=True, help="translational velocity, m/s")
    drive.add_argument("--w", type=float, default=0.0, help="rotational velocity, rad/s (+ = CCW)")
    drive.add_argument("--seconds", type=float, required=True, help="how long to drive, s")
    drive.add_argument("--motion", choices=("vel_rvel", "vel2"), default="vel_rvel")
    drive.add_argument("--v-max", type=float, default=1.0, help="m/s limit (default 1.0)")
    drive.add_argument("--w-max", type=float, default=math.radians(100), help="rad/s limit (default 100°/s)")
    drive.set_defaults(func=_drive)

    emulate = sub.add_parser("emulate", help="run emulated AmigoBots on ptys in the foreground")
    emulate.add_argument("--robots", type=int, default=1, help="number of robots (default 1)")
    emulate.add_argument("--subclass", choices=("amigo-sh", "amigo"), default="amigo-sh")
    emulate.add_argument("--pose", action="append", default=[], metavar="X,Y,THETA",
                         help="initial floor pose (m, m, rad), once per robot; default spaced along x")
    emulate.add_argument("--dir", default=None, help="directory for the pty symlinks (default: a temp dir)")
    emulate.add_argument("--verbose", "-v", action="store_true", help="log protocol events")
    emulate.set_defaults(func=_emulate)

    robot.set_defaults(func=lambda args: (robot.print_help(), 2)[1])

    p = subparsers.add_parser("bridge", help="drive one robot: target + pose -> feedback law -> ARCOS serial commands")
    p.add_argument("--robot", required=True, metavar="ID", help="robot id from the lab file's [[robots]]")
    p.add_argument("--config", metavar="LAB.toml", required=True, help="lab file")
    p.add_argument("--log-level", type=log_level, default="INFO", help="DEBUG, INFO, WARNING, ERROR (default INFO)")
    p.set_defaults(func=_bridge)


def _bridge(args) -> int:
    from services.robot_bridge.service import run
    return run(args)


def _sigterm_exits() -> None:
    """SIGTERM unwinds like Ctrl-C, so the `finally` blocks disconnect cleanly."""
    def handler(signum, frame):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, handler)


def _log(args):
    if getattr(args, "verbose", False):
        return lambda msg: print(msg, file=sys.stderr, flush=True)
    return None


# AmigoLink's parameter names -> the options that set them, so a refusal names the option typed
_OPTION_OF = {"baud": "--baud", "connect_timeout": "--timeout", "v_max": "--v-max", "omega_max": "--w-max",
              "motion": "--motion"}


def _make_link(args, **kw):
    from common.errors import UsageError
    from services.robot_bridge.link import AmigoLink

    try:
        return AmigoLink(args.port, baud=args.baud, connect_timeout=args.timeout,
                         switch_baud=args.switch_baud, log=_log(args), **kw)
    except ValueError as exc:
        param, _, why = str(exc).partition(": ")
        raise UsageError(f"{_OPTION_OF[param]}: {why}" if param in _OPTION_OF else str(exc)) from exc


def _connect(link, action: str):
    """The robot's identity, or None after saying on stderr why no robot answered."""
    from services.robot_bridge.link import LinkError

    try:
        return link.connect()
    except LinkError as exc:
        print(f"covfleet robot {action}: {exc}", file=sys.stderr)
        return None


def _info(args) -> int:
    _sigterm_exits()
    link = _make_link(args)
    identity = _connect(link, "info")
    if identity is None:
        return 1
    try:
        status = link.state
        print(f"port:      {identity.port} at {identity.baud} baud")
        print(f"name:      {identity.name}")
        print(f"class:     {identity.robot_class}")
        print(f"subclass:  {identity.subclass}")
        if identity.config is not None:
            c = identity.config
            print(f"firmware:  {c.firmware}  serial {c.serial}  watchdog {c.watchdog_ms} ms  "
                  f"top {c.transveltop} mm/s, {c.rotveltop} deg/s")
        if status is not None:
            print(f"battery:   {status.battery:.1f} V")
            print(f"pose:      x {status.x:+.3f} m  y {status.y:+.3f} m  theta {math.degrees(status.theta):+.1f} deg "
                  f"(odometric frame)")
            print(f"motors:    {'enabled' if status.motors_enabled else 'disabled'}"
                  f"{'  STALLED' if status.stalled else ''}")
        v_max, w_max = link.limits
        print(f"limits:    {v_max:.3f} m/s, {math.degrees(w_max):.1f} deg/s")
    finally:
        link.close()
    return 0


def _drive(args) -> int:
    import time

    from common.errors import UsageError

    for name, value in (("--v", args.v), ("--w", args.w), ("--seconds", args.seconds)):
        if not math.isfinite(value):
            raise UsageError(f"{name}: {value!r} is not a finite number")
    if args.seconds < 0:
        raise UsageError(f"--seconds: {args.seconds!r} must be ≥ 0")
    _sigterm_exits()
    link = _make_link(args, motion=args.motion, v_max=args.v_max, omega_max=args.w_max)
    identity = _connect(link, "drive")
    if identity is None:
        return 1
    try:
        start = link.state
        sent = link.set_velocity(args.v, args.w)
        print(f"{identity.name}: driving v {sent.v:+.3f} m/s, w {sent.omega:+.3f} rad/s "
              f"(wheels {sent.left:+.3f}/{sent.right:+.3f} m/s){' [clamped]' if sent.clamped else ''} "
              f"for {args.seconds:g} s", flush=True)
        end = time.monotonic() + args.seconds
        while time.monotonic() < end:
            time.sleep(min(0.1, max(0.0, end - time.monotonic())))
            if not link.link_up:
                print(f"covfleet robot drive: link lost: {link.down_reason}", file=sys.stderr)
                return 1
        link.stop()
        # let it decelerate so the printed pose is where it stopped
        settle = time.monotonic() + 2.0
        while time.monotonic() < settle:
            time.sleep(0.1)
            s = link.state
            if s is not None and not s.moving and abs(s.v) < 1e-3 and abs(s.omega) < 1e-3:
                break
        final = link.state
        if start is not None and final is not None:
            dist = math.hypot(final.x - start.x, final.y - start.y)
            print(f"moved {dist:.3f} m, turned {math.degrees(final.theta - start.theta):+.1f} deg; "
                  f"pose x {final.x:+.3f} y {final.y:+.3f} theta {math.degrees(final.theta):+.1f} deg "
                  f"(odometric frame)")
    except KeyboardInterrupt:
        print("interrupted; stopping", file=sys.stderr)
        return 130
    finally:
        link.close()
    return 0


def _parse_pose(text: str) -> tuple[float, float, float]:
    from common.errors import UsageError

    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise UsageError(f"--pose: {text!r} is not X,Y,THETA (three numbers: m, m, rad)")
    return values  # type: ignore[return-value]


def _emulate(args) -> int:
    import threading

    from common.errors import UsageError
    from services.robot_bridge.emulator import EmulatorFleet

    if args.robots < 1:
        raise UsageError(f"--robots: {args.robots} must be ≥ 1")
    poses = [_parse_pose(p) for p in args.pose]
    if poses and len(poses) != args.robots:
        raise UsageError(f"--pose: given {len(poses)} times for --robots {args.robots}")
    if not poses:
        poses = [(0.5 * k, 0.0, 0.0) for k in range(args.robots)]
    log = _log(args)
    if args.dir:
        import os
        os.makedirs(args.dir, exist_ok=True)
    _sigterm_exits()
    fleet = EmulatorFleet(poses, subclass=args.subclass, directory=args.dir, log=log)
    fleet.start()
    try:
        for robot in fleet.robots:
            print(f"{robot.label} {robot.pty_path} {robot.subclass}", flush=True)
        print("ready", flush=True)
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        fleet.stop()
    return 0
