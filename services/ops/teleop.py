"""`covfleet teleop --robot r1`: drive one robot from a terminal through its bridge.

Keys: arrows or W/A/S/D drive (forward, left turn, back, right turn), + / - step the speed,
space stops, q (or Ctrl-C) quits. Every key press sends one TeleopCommand to the robot's
bridge, which drives through its safety rules (region walls, e-stop, stale pose, battery,
stall) and commands zero when no command came for 0.3 s (its dead-man): a held key keeps the
robot going only while the terminal's key repeat sends it (set the repeat delay below 0.3 s,
e.g. `xset r rate 250 30`, or the robot stops briefly after the first press). On exit the
robot is released back to its targets (none while no trial runs).

Teleop is refused while a trial runs with that robot (stop it first, `covfleet trial stop`),
unless --take: then the robot is out of the trial while you drive it, the planner holds it
(left out of the coverage) and the others go on; quitting hands it back.
"""
from __future__ import annotations

import os
import select
import socket
import sys
import threading
import time

from common.wire.keys import cmd_key, pose_key, state_key, teleop_key
from common.wire.messages import RobotPose, RobotState, TeleopCommand, WheelCommand, now_ns

SPEED_STEPS = (0.05, 0.1, 0.15, 0.2, 0.3, 0.5)   # m/s
TURN_PER_SPEED = 4.0                              # rad/s of turn per m/s of speed step (0.6 rad/s at 0.15)

KEYS = {
    "w": (1, 0), "\x1b[A": (1, 0),
    "s": (-1, 0), "\x1b[B": (-1, 0),
    "a": (0, 1), "\x1b[D": (0, 1),
    "d": (0, -1), "\x1b[C": (0, -1),
    " ": (0, 0),
}


class TeleopClient:
    """Publishes TeleopCommands for one robot and keeps what its bridge reports (thread-safe)."""

    def __init__(self, bus, lab_name: str, robot: str, *, speed_index: int = 2) -> None:
        self.robot = robot
        self.pub = bus.publisher(teleop_key(lab_name, robot), TeleopCommand)
        self.seq = 0
        self.speed_index = speed_index
        self.source = f"teleop@{socket.gethostname()}"[:256]
        self.lock = threading.Lock()
        self.pose: RobotPose | None = None
        self.state: RobotState | None = None
        self.cmd: WheelCommand | None = None
        bus.subscribe(pose_key(lab_name, robot), RobotPose, self._on_pose)
        bus.subscribe(state_key(lab_name, robot), RobotState, self._on_state)
        bus.subscribe(cmd_key(lab_name, robot), WheelCommand, self._on_cmd)

    def _on_pose(self, m, _k) -> None:
        with self.lock:
            self.pose = m

    def _on_state(self, m, _k) -> None:
        with self.lock:
            self.state = m

    def _on_cmd(self, m, _k) -> None:
        with self.lock:
            self.cmd = m

    @property
    def speed(self) -> float:
        return SPEED_STEPS[self.speed_index]

    def send(self, v: float, omega: float, *, release: bool = False) -> TeleopCommand:
        self.seq += 1
        msg = TeleopCommand(stamp=now_ns(), robot=self.robot, seq=self.seq, v=v, omega=omega, release=release,
                            source=self.source)
        self.pub.put(msg)
        return msg

    def key(self, k: str) -> bool:
        """Act on one key; False when it means quit."""
        if k in ("q", "\x03", "\x04"):
            return False
        if k in ("+", "="):
            self.speed_index = min(len(SPEED_STEPS) - 1, self.speed_index + 1)
        elif k in ("-", "_"):
            self.speed_index = max(0, self.speed_index - 1)
        elif k.lower() in KEYS or k in KEYS:
            fwd, turn = KEYS.get(k, KEYS.get(k.lower(), (0, 0)))
            self.send(fwd * self.speed, turn * self.speed * TURN_PER_SPEED)
        return True

    def line(self) -> str:
        with self.lock:
            pose, st, cmd = self.pose, self.state, self.cmd
        p = (f"pose ({pose.x:+.3f}, {pose.y:+.3f}) m {pose.theta:+.2f} rad, {(now_ns() - pose.stamp) / 1e9:.1f} s old"
             if pose else "pose -")
        c = f"cmd v {cmd.v:+.2f} m/s w {cmd.omega:+.2f} rad/s ({cmd.reason})" if cmd else "cmd -"
        b = f"battery {st.battery:.1f} V {st.health}" if st else "battery -"
        return f"{self.robot}  step {self.speed:.2f} m/s  {p}  {c}  {b}"


def _read_keys(fd: int, timeout: float) -> list[str] | None:
    """Key presses available within `timeout` s (escape sequences of arrows kept whole);
    None at the end of the input (a closed pipe)."""
    r, _, _ = select.select([fd], [], [], timeout)
    if not r:
        return []
    raw = os.read(fd, 64)
    if not raw:
        return None
    data = raw.decode("utf-8", "replace")
    keys, i = [], 0
    while i < len(data):
        if data[i] == "\x1b" and data[i + 1:i + 2] == "[" and i + 2 < len(data):
            keys.append(data[i:i + 3])
            i += 3
        else:
            keys.append(data[i])
            i += 1
    return keys


def run_teleop(lab, robot: str, *, keys_from=None, out=None) -> int:
    """The interactive loop on the controlling terminal (or `keys_from`, a file descriptor);
    out: where it prints, sys.stderr at the call when None."""
    out = out if out is not None else sys.stderr
    import termios
    import tty

    from common.bus import open_bus

    fd = keys_from if keys_from is not None else sys.stdin.fileno()
    interactive = os.isatty(fd)
    old = termios.tcgetattr(fd) if interactive else None
    with open_bus(lab, retry_for=2.0) as bus:
        client = TeleopClient(bus, lab.name, robot)
        print(f"covfleet teleop: driving {robot} on covfleet/{lab.name}: arrows/WASD drive, +/- speed, "
              "space stops, q quits (dead-man: no key for 0.3 s stops the robot)", file=out)
        try:
            if interactive:
                tty.setcbreak(fd)
            last_draw = 0.0
            while True:
                keys = _read_keys(fd, 0.05)
                if keys is None:
                    break  # end of the input: quit (and release the robot)
                if any(not client.key(k) for k in keys):
                    break
                if time.monotonic() - last_draw > 0.2:
                    out.write("\r" + client.line()[:200].ljust(150))
                    out.flush()
                    last_draw = time.monotonic()
        except KeyboardInterrupt:
            pass
        finally:
            if old is not None:
                termios.tcsetattr(fd, termios.TCSADRAIN, old)
            client.send(0.0, 0.0, release=True)
            time.sleep(0.05)  # let it leave before the session closes
            out.write("\n")
    return 0
