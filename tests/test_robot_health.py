"""Robot health and teleop rules on top of the bridge's safety rules (services/robot_bridge/health.py):
battery thresholds and their sources, stall and motors-disabled stops, the teleop dead-man and
the region wall for teleop. Pure: the real BridgeController, no bus."""
import math

import pytest

from common.files.lab import BridgeSection, LabConfigError, parse_lab
from common.wire.messages import EStop, RobotPose, Target, TeleopCommand
from common.coverage.region import CHAPTER_REGION_VERTICES, make_region
from services.robot_bridge.arcos import RobotConfig, RobotStatus
from services.robot_bridge.health import (DEADMAN, DEFAULT_BATTERY_STOP, DEFAULT_BATTERY_WARN, MOTORS_OFF_DEBOUNCE,
                                         STALL_HOLD, TELEOP_HOLD, RobotGuard, battery_thresholds)
from services.robot_bridge.safety import BridgeController

S = 1_000_000_000
T0 = 1_700_000_000 * S


def status(t, battery=12.6, stalled=False, motors=True):
    return RobotStatus(x=0, y=0, theta=0, v=0, omega=0, left=0, right=0, battery=battery, left_stalled=stalled,
                       right_stalled=False, motors_enabled=motors, sonar_on=False, moving=False, received_at=t)


@pytest.fixture
def setup():
    ctl = BridgeController("r1", make_region(CHAPTER_REGION_VERTICES), 0.032, BridgeSection())
    ctl.decel = 0.5
    ctl.on_pose(RobotPose(stamp=T0, seq=1, robot="r1", x=0.0, y=0.0, theta=0.0, uncertainty=0.032, marker=10))
    ctl.on_target(Target(stamp=T0, seq=1, robot="r1", x=0.1, y=0.0, valid_until=T0 + S))
    return ctl, RobotGuard("r1", BridgeSection())


def decide(ctl, guard, t_mono, st=None, now=T0 + S // 20):
    return guard.apply(ctl.decide(now), ctl, st, now, t_mono, None)


def test_battery_threshold_sources():
    th = battery_thresholds(BridgeSection())
    assert (th.warn, th.stop, th.source) == (DEFAULT_BATTERY_WARN, DEFAULT_BATTERY_STOP, "default")
    cfg = RobotConfig(lowbattery=115, shutdownvolts=105)
    th = battery_thresholds(BridgeSection(), cfg)
    assert (th.warn, th.stop, th.source) == (11.5, 10.5, "CONFIGpac")
    th = battery_thresholds(BridgeSection(battery_warn=12.0, battery_stop=11.0), cfg)
    assert (th.warn, th.stop, th.source) == (12.0, 11.0, "lab file")
    # 0 in the CONFIGpac means "not reported": the defaults
    th = battery_thresholds(BridgeSection(), RobotConfig(lowbattery=0, shutdownvolts=0))
    assert (th.warn, th.stop) == (DEFAULT_BATTERY_WARN, DEFAULT_BATTERY_STOP)
    # a CONFIGpac value no battery has (its u16 reads up to 6553.5 V) is not reported either, so
    # the thresholds stay within what a RobotState carries; at the top, warn goes just above stop
    th = battery_thresholds(BridgeSection(), RobotConfig(lowbattery=1001, shutdownvolts=65535))
    assert (th.warn, th.stop, th.source) == (DEFAULT_BATTERY_WARN, DEFAULT_BATTERY_STOP, "default")
    th = battery_thresholds(BridgeSection(), RobotConfig(lowbattery=1000, shutdownvolts=996))
    assert (th.warn, th.stop, th.source) == (100.0, DEFAULT_BATTERY_STOP, "CONFIGpac")
    th = battery_thresholds(BridgeSection(), RobotConfig(lowbattery=100, shutdownvolts=995))
    assert (th.warn, th.stop) == (100.0, 99.5)


def test_lab_file_refuses_stop_above_warn():
    with pytest.raises(LabConfigError, match="battery_stop 11.5 V must be below battery_warn 11.0 V"):
        parse_lab({"bridge": {"battery_warn": 11.0, "battery_stop": 11.5}})
    with pytest.raises(LabConfigError, match="bridge.battery_stop"):
        parse_lab({"bridge": {"battery_stop": -1}})
    # a stop whose derived warn (0.5 V above it) would leave what a RobotState carries (100 V)
    with pytest.raises(LabConfigError, match=r"bridge: battery_stop 100.0 V without battery_warn must be at most 99.5 V"):
        parse_lab({"bridge": {"battery_stop": 100}})
    lab = parse_lab({"bridge": {"battery_stop": 99.9, "battery_warn": 100}})  # a warn of its own: no margin needed
    assert (lab.bridge.battery_stop, lab.bridge.battery_warn) == (99.9, 100)


def test_battery_below_stop_stops_until_back_above_warn(setup):
    ctl, guard = setup
    assert decide(ctl, guard, 1.0, status(1.0, battery=12.6)).reason == "drive"
    assert guard.health_fields()["health"] == "ok"
    assert decide(ctl, guard, 1.1, status(1.1, battery=10.8)).reason == "drive"  # below warn only
    assert guard.health_fields()["health"] == "battery_warn"
    d = decide(ctl, guard, 1.2, status(1.2, battery=9.9))
    assert (d.v, d.omega, d.reason) == (0.0, 0.0, "battery_low")
    assert guard.counters()["health_battery_low"] == 1
    # a resting battery recovers a little: still stopped until it is back above warn
    assert decide(ctl, guard, 1.3, status(1.3, battery=10.6)).reason == "battery_low"
    assert decide(ctl, guard, 1.4, status(1.4, battery=11.2)).reason == "drive"
    # no reading (battery 0 = not reported) never stops a robot
    g2 = RobotGuard("r1", BridgeSection())
    assert decide(ctl, g2, 1.0, status(1.0, battery=0.0)).reason == "drive"


def test_estop_wins_over_health(setup):
    ctl, guard = setup
    ctl.on_estop(EStop(stamp=T0, engaged=True))
    assert decide(ctl, guard, 1.0, status(1.0, battery=9.0)).reason == "estop"


def test_stall_stops_for_the_hold_time(setup):
    ctl, guard = setup
    d = decide(ctl, guard, 1.0, status(1.0, stalled=True))
    assert (d.v, d.reason) == (0.0, "stalled")
    assert decide(ctl, guard, 1.0 + STALL_HOLD * 0.9, status(1.0 + STALL_HOLD * 0.9)).reason == "stalled"
    assert decide(ctl, guard, 1.0 + STALL_HOLD * 1.1, status(1.0 + STALL_HOLD * 1.1)).reason == "drive"
    decide(ctl, guard, 5.0, status(5.0, stalled=True))
    assert guard.counters()["stall_episodes"] == 2


def test_motors_disabled_stops_after_the_debounce(setup):
    ctl, guard = setup
    assert decide(ctl, guard, 1.0, status(1.0, motors=False)).reason == "drive"  # a SIP from before ENABLE 1
    d = decide(ctl, guard, 1.0 + MOTORS_OFF_DEBOUNCE + 0.01, status(1.0 + MOTORS_OFF_DEBOUNCE + 0.01, motors=False))
    assert (d.v, d.reason) == (0.0, "motors_disabled")
    assert guard.health_fields()["health"] == "motors_disabled"
    assert decide(ctl, guard, 2.0, status(2.0, motors=True)).reason == "drive"


def teleop(t_ns, v=0.15, omega=0.0, release=False, seq=1):
    return TeleopCommand(stamp=t_ns, robot="r1", seq=seq, v=v, omega=omega, release=release)


def test_teleop_drives_then_deadman_then_hands_back(setup):
    ctl, guard = setup
    now = T0 + S // 20
    assert guard.on_teleop(teleop(now), 10.0, now)
    d = decide(ctl, guard, 10.05, now=now)
    assert (d.v, d.reason) == (0.15, "teleop")
    assert decide(ctl, guard, 10.0 + DEADMAN * 0.9, now=now).reason == "teleop"
    d = decide(ctl, guard, 10.0 + DEADMAN + 0.01, now=now)
    assert (d.v, d.omega, d.reason) == (0.0, 0.0, "teleop_deadman")
    # targets stay ignored while teleop holds the robot, then it goes back to them
    assert decide(ctl, guard, 10.0 + TELEOP_HOLD - 0.1, now=now).reason == "teleop_deadman"
    assert decide(ctl, guard, 10.0 + TELEOP_HOLD + 0.1, now=now).reason == "drive"


def test_teleop_release_and_old_commands(setup):
    ctl, guard = setup
    now = T0 + S // 20
    guard.on_teleop(teleop(now), 10.0, now)
    guard.on_teleop(teleop(now + 1, release=True, seq=2), 10.05, now + 1)
    assert decide(ctl, guard, 10.1, now=now).reason == "drive"
    # a command delayed on the way by more than the dead-man is not fresh: refused, counted
    # (its age by this clock, from the client's offset seen in the commands before it)
    guard = RobotGuard("r1", BridgeSection())
    assert guard.on_teleop(teleop(now, seq=3), 11.0, now)
    late = now + int((DEADMAN + 0.2) * S)
    assert not guard.on_teleop(teleop(now + S // 10, seq=4), 11.5, late)
    assert guard.counters()["teleop_refused_old"] == 1
    # a client whose clock is 5 s behind this one is fine: ages are by this clock
    guard = RobotGuard("r1", BridgeSection())
    assert guard.on_teleop(teleop(now - 5 * S, seq=5), 12.0, now)
    assert not guard.on_teleop(TeleopCommand(stamp=now, robot="r2", v=0.1), 11.0, now)


def test_teleop_keeps_the_pose_rules_and_is_clamped(setup):
    ctl, _ = setup
    limits = BridgeSection(v_max=0.1, omega_max=1.0)
    guard = RobotGuard("r1", limits)
    now = T0 + S // 20
    guard.on_teleop(teleop(now, v=1.9, omega=9.0), 10.0, now)
    d = decide(ctl, guard, 10.05, now=now)
    assert (d.reason, d.v, d.omega) == ("teleop", 0.1, 1.0)
    stale = T0 + int(0.6 * S)
    guard.on_teleop(teleop(stale, seq=2), 10.1, stale)
    assert guard.apply(ctl.decide(stale), ctl, None, stale, 10.15, None).reason == "stale_pose"


def test_teleop_cannot_drive_out_of_the_region(setup):
    ctl, guard = setup
    region = ctl.region
    # a robot near the edge, facing out: forward is cut (turning kept), backward allowed
    xs = [x for x, _ in CHAPTER_REGION_VERTICES]
    x_edge = max(xs)
    y = 0.0
    x = x_edge - 0.03
    while region.signed_distance((x, y)) < 0.01:
        x -= 0.005
    ctl.on_pose(RobotPose(stamp=T0 + 1, seq=2, robot="r1", x=x, y=y, theta=0.0, uncertainty=0.032, marker=10))
    now = T0 + S // 20
    guard.on_teleop(teleop(now, v=0.3, omega=0.5), 10.0, now)
    d = decide(ctl, guard, 10.05, now=now)
    assert (d.v, d.reason) == (0.0, "region") and d.omega == 0.5
    guard.on_teleop(teleop(now + 1, v=-0.3, seq=2), 10.06, now + 1)
    assert decide(ctl, guard, 10.07, now=now).reason == "teleop"
    assert math.isfinite(d.omega)


def test_a_status_fed_again_changes_nothing_but_new_thresholds_are_applied_to_it(setup):
    """Every command feeds the newest SIP's status, which a command at 15 Hz often finds again
    (SIPs at 10 Hz): one stall is one episode however often its status is fed, and a status fed
    again after configure() (new thresholds at a reconnect) is judged by the new thresholds."""
    ctl, guard = setup
    guard.health.thresholds = battery_thresholds(BridgeSection(battery_warn=12.0, battery_stop=11.0))
    st = status(1.0, battery=10.8, stalled=True)
    for _ in range(3):
        assert decide(ctl, guard, 1.0, st).reason == "battery_low"    # 10.8 V: below the stop of 11 V
    assert guard.health.stall_episodes == 1
    guard.health.configure(RobotConfig(lowbattery=105, shutdownvolts=100))   # warn 10.5, stop 10.0
    assert decide(ctl, guard, 1.0, st).reason == "stalled"           # no longer low: above the new warn
    assert guard.health.stall_episodes == 1
