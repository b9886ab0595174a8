"""Robot health and teleop, applied on top of the bridge's safety rules (pure, no I/O).

The bridge asks its BridgeController for the command (e-stop, pose, target, region rules and
the feedback law), then RobotGuard.apply() may replace it:

1. the controller said "estop"                          -> that, unchanged (e-stop always wins)
2. battery below the stop threshold                     -> zero, "battery_low"; latched until the
   battery is back above the warn threshold (a loaded battery's voltage recovers when it rests,
   and a robot must not creep on by stop-and-go)
3. motors disabled (SIP flag) for MOTORS_OFF_DEBOUNCE s -> zero, "motors_disabled" (the robot
   would otherwise lurch to its last setpoint when someone re-enables them)
4. a wheel stalled (SIP stall bits; the simulator's contacts stall too) -> zero, "stalled",
   for STALL_HOLD s after the last stalled SIP
5. teleop active (a TeleopCommand in the last TELEOP_HOLD s, not released):
   the controller's rules before its target rules still apply (e-stop, "no_pose", "stale_pose"
   win: only a target reason is replaced); no key for DEADMAN s
   -> zero, "teleop_deadman"; else the operator's (v, ω), clamped to the bridge's limits and
   cut to turning only ("region") when the stopping distance would take the robot out of Ω.
   Targets are ignored while teleop is active: the robot is the operator's.
6. otherwise the controller's command.

Thresholds (V): the lab file's bridge.battery_warn / battery_stop, else the robot's CONFIGpac
LOWBATTERY / SHUTDOWNVOLTS (0.1 V units; 0 = not reported, a value beyond what RobotState carries
is ignored), else DEFAULT_BATTERY_*. A warn not above stop is put BATTERY_WARN_MARGIN_V above it.
Times: SIP times are the link's monotonic receive times (s); stamps are wall-clock ns.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass, replace

from common.trust.clock import StampChannel, age_s
from common.files.lab import BridgeSection
from common.wire.messages import (BATTERY_RANGE_V, BATTERY_WARN_MARGIN_V, TELEOP_DEADMAN, TELEOP_HOLD,
                                  TeleopCommand)
from services.robot_bridge.robot import clamp_unicycle
from services.robot_bridge.safety import BridgeController, DriveDecision, predict_pose

# V: the emulator's CONFIGpac LOWBATTERY (110) and SHUTDOWNVOLTS (100), used when neither the
# lab file nor the robot gives thresholds (an AmigoBot's 12 V lead-acid pack)
DEFAULT_BATTERY_WARN = 11.0
DEFAULT_BATTERY_STOP = 10.0
STALL_HOLD = 1.0            # s of zero after the last stalled SIP
MOTORS_OFF_DEBOUNCE = 0.25  # s: the SIPs around ENABLE 1 at connect may still say "off"
DEADMAN = TELEOP_DEADMAN    # s without a teleop command -> zero
TELEOP_MAX_AGE = DEADMAN    # s: a teleop command older than this (by this clock, common/trust/clock.py) is not fresh

STOP_REASONS = frozenset({"battery_low", "motors_disabled", "stalled", "teleop_deadman"})
# the controller's reasons that are about the target only: teleop replaces them; any other
# (e-stop, no or stale pose, and any rule added before the target rules) stops teleop too
TARGET_REASONS = frozenset({"no_target", "stale_target", "region", "arrived", "drive", "turn"})


@dataclass(frozen=True)
class Thresholds:
    warn: float   # V
    stop: float   # V
    source: str   # "lab file", "CONFIGpac" or "default"


def battery_thresholds(settings: BridgeSection, config=None) -> Thresholds:
    """(warn, stop) volts: the lab file's, else the CONFIGpac's (LOWBATTERY, SHUTDOWNVOLTS in
    0.1 V), else the defaults. Each value is taken from the first source that has it."""
    cfg_warn = configpac_volts(config.lowbattery if config is not None else None, BATTERY_RANGE_V)
    cfg_stop = configpac_volts(config.shutdownvolts if config is not None else None,
                               BATTERY_RANGE_V - BATTERY_WARN_MARGIN_V)
    warn = settings.battery_warn or cfg_warn or DEFAULT_BATTERY_WARN
    stop = settings.battery_stop or cfg_stop or DEFAULT_BATTERY_STOP
    if settings.battery_warn is not None or settings.battery_stop is not None:
        source = "lab file"
    elif cfg_warn or cfg_stop:
        source = "CONFIGpac"
    else:
        source = "default"
    if stop >= warn:  # a robot reporting odd values: keep stop, warn a little above it
        warn = stop + BATTERY_WARN_MARGIN_V
    return Thresholds(warn, stop, source)


def configpac_volts(tenths: int | None, limit: float) -> float | None:
    """A CONFIGpac threshold in V from its 0.1 V units; None for 0 ("not reported") and for a
    value beyond `limit` (V), which no battery of the robot has and RobotState cannot carry."""
    if not tenths or tenths / 10.0 > limit:
        return None
    return tenths / 10.0


class HealthGuard:
    """Battery, stall and motor state of one robot from its SIPs (RobotStatus objects)."""

    def __init__(self, settings: BridgeSection) -> None:
        self.settings = settings
        self.thresholds = battery_thresholds(settings)
        self.battery: float | None = None      # V, newest SIP (None: not reported)
        self.battery_low = False
        self.stalled_until = -math.inf         # monotonic s
        self.motors_off_since: float | None = None
        self.stall_episodes = 0
        self._was_stalled = False
        # the status and thresholds last fed: every command feeds the newest SIP's status, SIPs
        # come at 10 Hz and commands at the camera's 15 Hz, and one status fed again changes nothing
        self._fed: tuple[object, Thresholds] | None = None

    def configure(self, config) -> Thresholds:
        """Thresholds from the robot's CONFIGpac (after the handshake)."""
        self.thresholds = battery_thresholds(self.settings, config)
        return self.thresholds

    def update(self, status) -> None:
        """Feed the newest fresh RobotStatus (battery V, stall bits, motors flag, received_at s)."""
        fed = self._fed
        if fed is not None and fed[0] is status and fed[1] is self.thresholds:
            return   # the same status (frozen) by the same thresholds again: the same state as after it
        self._fed = (status, self.thresholds)
        t = status.received_at
        if status.battery > 0:  # 0: the robot does not report its battery
            self.battery = status.battery
            if status.battery < self.thresholds.stop:
                self.battery_low = True
            elif status.battery >= self.thresholds.warn:
                self.battery_low = False
        stalled = bool(status.left_stalled or status.right_stalled)
        if stalled:
            self.stalled_until = t + STALL_HOLD
            if not self._was_stalled:
                self.stall_episodes += 1
        self._was_stalled = stalled
        if status.motors_enabled:
            self.motors_off_since = None
        elif self.motors_off_since is None:
            self.motors_off_since = t

    def stop_reason(self, now_mono: float) -> str | None:
        if self.battery_low:
            return "battery_low"
        if self.motors_off_since is not None and now_mono - self.motors_off_since >= MOTORS_OFF_DEBOUNCE:
            return "motors_disabled"
        if now_mono < self.stalled_until:
            return "stalled"
        return None

    def level(self) -> str:
        """unknown | ok | battery_warn | battery_low (for the status and RobotState.health)."""
        if self.battery is None:
            return "unknown"
        if self.battery_low:
            return "battery_low"
        return "battery_warn" if self.battery < self.thresholds.warn else "ok"


class TeleopState:
    """The newest teleop command of one robot and when it arrived (monotonic s)."""

    def __init__(self, robot: str, settings: BridgeSection | None = None) -> None:
        settings = settings or BridgeSection()
        self.robot = robot
        self.command: TeleopCommand | None = None
        self.received = -math.inf
        self.commands = 0
        self.refused_old = 0
        self.refused_stamp = 0
        # the teleop client's clock as seen here: ages by this clock, whatever its offset
        self.channel = StampChannel(settings.future_tolerance, settings.clock_window)

    def on_command(self, cmd: TeleopCommand, now_mono: float, now_ns: int) -> bool:
        """Keep a command of this robot with a usable stamp, not older than the held one and
        made within TELEOP_MAX_AGE of now (by this clock: a command delayed on the way is not
        taken); True if kept. A release ends teleop at once."""
        if cmd.robot != self.robot:
            return False
        if self.channel.accept(cmd.stamp, now_ns) is not None:
            self.refused_stamp += 1
            return False
        if self.command is not None and cmd.stamp < self.command.stamp:
            return False
        if age_s(now_ns, self.channel.origin(cmd.stamp, now_ns, now_ns)) > TELEOP_MAX_AGE:
            self.refused_old += 1
            return False
        self.command = cmd
        self.received = now_mono
        self.commands += 1
        return True

    def active(self, now_mono: float) -> bool:
        return (self.command is not None and not self.command.release
                and now_mono - self.received < TELEOP_HOLD)


class RobotGuard:
    """Health + teleop of one robot around its BridgeController (see the module docstring)."""

    def __init__(self, robot: str, settings: BridgeSection) -> None:
        self.settings = settings
        self.health = HealthGuard(settings)
        self.teleop = TeleopState(robot, settings)
        self.lock = threading.Lock()
        self.last_reason = ""

    def on_teleop(self, cmd: TeleopCommand, now_mono: float, now_ns: int) -> bool:
        with self.lock:
            return self.teleop.on_command(cmd, now_mono, now_ns)

    def apply(self, base: DriveDecision, ctl: BridgeController, status, now_ns: int, now_mono: float,
              velocity: tuple[float, float] | None) -> DriveDecision:
        """The command to send, given the controller's `base` decision and the newest fresh
        RobotStatus (None when there is none)."""
        with self.lock:
            if status is not None:
                self.health.update(status)
            decision = self._decide(base, ctl, now_ns, now_mono, velocity)
            self.last_reason = decision.reason
            return decision

    def _decide(self, base: DriveDecision, ctl: BridgeController, now_ns: int, now_mono: float,
                velocity: tuple[float, float] | None) -> DriveDecision:
        if base.reason == "estop":
            return base
        why = self.health.stop_reason(now_mono)
        if why is not None:
            return replace(base, v=0.0, omega=0.0, reason=why)
        if not self.teleop.active(now_mono):
            return base
        if base.reason not in TARGET_REASONS:  # a safety stop before the target rules wins over teleop
            return base
        if now_mono - self.teleop.received > DEADMAN:
            return replace(base, v=0.0, omega=0.0, reason="teleop_deadman")
        cmd = self.teleop.command
        assert cmd is not None and ctl.pose is not None
        v, omega = clamp_unicycle(cmd.v, cmd.omega, self.settings.v_max, self.settings.omega_max)
        if ctl.region is not None and v != 0.0:
            x, y, theta = predict_pose(ctl.pose, now_ns, velocity, self.settings.pose_timeout,
                                       origin=ctl.poses.origin(ctl.robot_id, now_ns))
            # where the robot would come to rest if told to stop after this period
            decel = ctl.decel or 0.5
            reach = abs(v) * self.settings.period + v * v / (2.0 * decel)
            sign = 1.0 if v > 0 else -1.0
            ahead = (x + sign * reach * math.cos(theta), y + sign * reach * math.sin(theta))
            now_margin = ctl.region.signed_distance((x, y))
            next_margin = ctl.region.signed_distance(ahead)
            if next_margin < 0 and next_margin < now_margin:
                return replace(base, v=0.0, omega=omega, reason="region")
        return replace(base, v=v, omega=omega, reason="teleop")

    def counters(self) -> dict[str, int]:
        with self.lock:
            h, t = self.health, self.teleop
            level = h.level()
            out = {"battery_mv": int(round((h.battery or 0.0) * 1000)),
                   "battery_warn_mv": int(round(h.thresholds.warn * 1000)),
                   "battery_stop_mv": int(round(h.thresholds.stop * 1000)),
                   "health_battery_warn": int(level == "battery_warn"),
                   "health_battery_low": int(h.battery_low),
                   "stall_episodes": h.stall_episodes,
                   "teleop_commands": t.commands, "teleop_refused_old": t.refused_old,
                   "teleop_refused_stamp": t.refused_stamp}
            return out

    def health_fields(self) -> dict:
        """Fields for RobotState: health and the battery thresholds (V)."""
        with self.lock:
            level = self.health.level()
            if self.last_reason in ("motors_disabled", "stalled"):  # what the robot is stopped for now
                level = self.last_reason
            return {"health": level, "battery_warn": self.health.thresholds.warn,
                    "battery_stop": self.health.thresholds.stop}
