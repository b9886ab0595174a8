"""The bridge's safety rules: every stale or bad input ends in zero velocity with its reason."""
import math

import pytest
from pydantic import ValidationError

from common.files.lab import BridgeSection
from common.wire.messages import EStop, RobotPose, RobotState, Target
from common.coverage.region import CHAPTER_REGION_VERTICES, make_region
from services.robot_bridge.health import Thresholds
from services.robot_bridge.safety import BridgeController

S = 1_000_000_000
T0 = 1_700_000_000 * S


def pose(t, x=0.0, y=0.0, th=0.0, robot="r1"):
    return RobotPose(stamp=t, seq=1, robot=robot, x=x, y=y, theta=th, uncertainty=0.032, marker=10)


def target(t, x=0.1, y=0.0, seq=1, robot="r1", valid=1.0):
    return Target(stamp=t, seq=seq, robot=robot, x=x, y=y, valid_until=t + int(valid * S))


@pytest.fixture
def ctl():
    return BridgeController("r1", make_region(CHAPTER_REGION_VERTICES), 0.032, BridgeSection())


def test_drives_toward_a_fresh_target(ctl):
    ctl.on_pose(pose(T0))
    ctl.on_target(target(T0))
    d = ctl.decide(T0 + S // 10)
    assert d.reason == "drive" and d.v > 0 and abs(d.omega) < 1e-9
    assert d.pose_stamp == T0 and d.target_seq == 1


@pytest.mark.parametrize("setup,now,reason", [
    ("none", T0, "no_pose"),
    ("pose", T0, "no_target"),
    ("both", T0 + int(0.51 * S), "stale_pose"),
])
def test_missing_or_stale_inputs_stop(ctl, setup, now, reason):
    if setup in ("pose", "both"):
        ctl.on_pose(pose(T0))
    if setup == "both":
        ctl.on_target(target(T0 + int(0.5 * S)))
    d = ctl.decide(now)
    assert (d.v, d.omega, d.reason) == (0.0, 0.0, reason)


def test_stale_target_stops_even_with_fresh_pose(ctl):
    ctl.on_target(target(T0))
    ctl.on_pose(pose(T0 + int(1.05 * S)))
    d = ctl.decide(T0 + int(1.06 * S))
    assert (d.v, d.omega, d.reason) == (0.0, 0.0, "stale_target")


def test_estop_overrides_until_released(ctl):
    ctl.on_pose(pose(T0))
    ctl.on_target(target(T0))
    ctl.on_estop(EStop(stamp=T0, engaged=True, reason="test"))
    assert ctl.decide(T0 + 1).reason == "estop"
    ctl.on_estop(EStop(stamp=T0 + 2, engaged=False))
    assert ctl.decide(T0 + 3).reason == "drive"


def test_target_outside_shrunk_region_is_refused(ctl):
    ctl.on_pose(pose(T0, x=0.4, y=0.0))
    ctl.on_target(target(T0, x=0.49, y=0.0))  # inside Ω but closer than r to its edge
    d = ctl.decide(T0 + 1)
    assert (d.v, d.reason) == (0.0, "region")


def test_never_drives_out_of_the_region(ctl):
    # a robot already at the edge facing out, with a target behind the planner's back
    ctl.on_pose(pose(T0, x=0.499, y=0.0, th=0.0))
    ctl.on_target(target(T0, x=0.45, y=0.0))
    d = ctl.decide(T0 + 1)
    assert d.v <= 0.0  # backing in or turning, never forward out


def test_a_step_that_would_leave_the_region_keeps_only_the_turn(ctl):
    # at the right edge heading +y, where the edge bends inwards; the target is inside Ω ⊖ r and
    # the law alone would drive at 0.9 m/s, whose next period ends outside Ω
    ctl.on_pose(pose(T0, x=0.499, y=0.1, th=math.pi / 2))
    ctl.on_target(target(T0, x=0.40, y=0.3))
    unbounded = BridgeController("r1", None, 0.032, BridgeSection())
    unbounded.on_pose(pose(T0, x=0.499, y=0.1, th=math.pi / 2))
    unbounded.on_target(target(T0, x=0.40, y=0.3))
    free, d = unbounded.decide(T0 + 1), ctl.decide(T0 + 1)
    assert free.reason == "drive" and free.v > 0.1
    assert (d.v, d.reason) == (0.0, "region") and d.omega == pytest.approx(free.omega) and d.omega > 0


def test_target_timeout_stops_even_while_the_target_is_valid(ctl):
    # valid_until 5 s ahead, but a target older than bridge.target_timeout (0.5 s) is stale:
    # a dead planner stops every robot within bridge.stop_bound (1 s)
    ctl.on_target(target(T0, x=0.1, valid=5.0))
    ctl.on_pose(pose(T0 + int(0.45 * S)))
    assert ctl.decide(T0 + int(0.46 * S)).reason == "drive"
    ctl.on_pose(pose(T0 + int(0.55 * S)))
    d = ctl.decide(T0 + int(0.56 * S))
    assert (d.v, d.omega, d.reason) == (0.0, 0.0, "stale_target")


def test_other_robots_and_older_messages_are_ignored(ctl):
    assert not ctl.on_pose(pose(T0, robot="r2"))
    ctl.on_pose(pose(T0 + 10))
    assert not ctl.on_pose(pose(T0))
    assert ctl.rejected["pose_wrong_robot"] == 1 and ctl.rejected["pose_old"] == 1


def test_arrived_is_zero(ctl):
    ctl.on_pose(pose(T0, x=0.1))
    ctl.on_target(target(T0, x=0.101))
    d = ctl.decide(T0 + 1)
    assert (d.v, d.omega, d.reason) == (0.0, 0.0, "arrived")


def test_pose_is_predicted_to_now_with_the_measured_speed(ctl):
    from services.robot_bridge.safety import predict_pose

    p = pose(T0, x=0.0, y=0.0, th=0.0)
    x, y, th = predict_pose(p, T0 + S // 10, (0.5, 0.0), horizon=0.5)
    assert x == pytest.approx(0.05) and y == pytest.approx(0.0) and th == pytest.approx(0.0)
    # capped at the horizon, never backwards
    assert predict_pose(p, T0 + 5 * S, (0.5, 0.0), horizon=0.5)[0] == pytest.approx(0.25)
    assert predict_pose(p, T0 - S, (0.5, 0.0), horizon=0.5)[0] == 0.0
    # a robot already moving at the target's distance per period is told to slow down
    ctl.on_pose(p)
    ctl.on_target(target(T0, x=0.06))
    still = ctl.decide(T0 + S // 10)
    moving = ctl.decide(T0 + S // 10, velocity=(0.5, 0.0))
    assert moving.v < still.v


def test_a_pose_outside_the_region_is_dropped_and_never_moves_the_robot(ctl):
    ctl.on_target(target(T0, x=0.1))
    assert not ctl.on_pose(pose(T0, x=3.0, y=0.0))
    assert ctl.rejected["pose_outside_region"] == 1
    assert ctl.decide(T0 + 1).reason == "no_pose"


def test_speed_is_capped_so_the_robot_can_stop_on_the_target(ctl):
    from services.robot_bridge.feedback import braking_limit

    assert braking_limit(0.3, 0.0, 0.03, 0.0, decel=0.5, rot_decel=None)[0] == pytest.approx(math.sqrt(0.03))
    assert braking_limit(0.1, 0.0, 0.03, 0.0, decel=0.5, rot_decel=None)[0] == 0.1  # already slow enough
    assert braking_limit(0.3, 2.0, 0.03, 0.5, decel=None, rot_decel=1.0) == (0.3, 1.0)
    ctl.on_pose(pose(T0))
    ctl.on_target(target(T0, x=0.03))
    free = ctl.decide(T0 + 1)
    ctl.decel = 0.5
    braked = ctl.decide(T0 + 1)
    assert free.v == pytest.approx(0.3) and braked.v == pytest.approx(math.sqrt(2 * 0.5 * 0.03))


@pytest.mark.parametrize("bridge_section,config,decel,rot_decel_deg", [
    ({}, None, 0.5, 300),                                        # no CONFIGpac: AmigoBot FLASH defaults
    ({}, {"transdecel": 800, "rotdecel": 200}, 0.8, 200),        # the robot's own
    ({}, {"transdecel": 0, "rotdecel": None}, 0.5, 300),         # unknown fields: defaults
    ({"decel": 0.3, "rot_decel": 1.0}, {"transdecel": 800, "rotdecel": 200}, 0.3, math.degrees(1.0)),  # lab file wins
])
def test_bridge_brakes_at_the_lab_files_then_the_robots_then_the_default_deceleration(
        bridge_section, config, decel, rot_decel_deg):
    import logging

    from common.files.lab import parse_lab
    from services.robot_bridge.arcos import RobotConfig
    from services.robot_bridge.service import Bridge

    lab = parse_lab({"region": {"vertices": CHAPTER_REGION_VERTICES}, "bridge": bridge_section,
                     "robots": [{"id": "r1", "marker": 10}]})
    bridge = Bridge(lab, "r1", link=None, publish_cmd=None, publish_state=None, log=logging.getLogger("test"))
    bridge.set_braking(RobotConfig(**config) if config is not None else None)
    assert bridge.controller.decel == pytest.approx(decel)
    assert math.degrees(bridge.controller.rot_decel) == pytest.approx(rot_decel_deg)


# -- pose targets (a heading with its own tolerance) ------------------------------------------
def pose_target(t, x=0.1, y=0.0, heading=1.0, tol=0.03, seq=1, valid=1.0):
    return Target(stamp=t, seq=seq, robot="r1", x=x, y=y, valid_until=t + int(valid * S), heading=heading,
                  heading_tolerance=tol)


def test_a_pose_target_drives_to_the_point_then_turns_then_arrives(ctl):
    ctl.decel, ctl.rot_decel = 0.5, math.radians(300)
    ctl.on_pose(pose(T0, x=0.0, th=0.0))
    ctl.on_target(pose_target(T0, x=0.1, heading=1.0))
    d = ctl.decide(T0 + 1)
    assert d.reason == "drive" and d.v > 0
    ctl.on_pose(pose(T0 + 2, x=0.098, th=0.0))
    d = ctl.decide(T0 + 3)
    assert d.reason == "turn" and d.v == 0.0 and d.omega > 0 and d.target_seq == 1
    ctl.on_pose(pose(T0 + 4, x=0.108, th=0.5))  # 8 mm off while turning: tracker noise, keep turning
    assert ctl.decide(T0 + 5).reason == "turn"
    ctl.on_pose(pose(T0 + 6, x=0.099, th=0.98))
    d = ctl.decide(T0 + 7)
    assert (d.v, d.omega, d.reason) == (0.0, 0.0, "arrived")
    ctl.on_pose(pose(T0 + 8, x=0.099, th=0.90))  # off the heading again (pushed): turns back
    d = ctl.decide(T0 + 9)
    assert d.reason == "turn" and d.omega > 0
    ctl.on_pose(pose(T0 + 10, x=0.13, th=0.98))  # pushed 3 cm away: faces the point (rear first) ...
    d = ctl.decide(T0 + 11)
    assert (d.v, d.reason) == (0.0, "turn") and d.omega < 0
    ctl.on_pose(pose(T0 + 12, x=0.13, th=0.05))  # ... and backs up to it
    d = ctl.decide(T0 + 13)
    assert d.reason == "drive" and d.v < 0


@pytest.mark.parametrize("heading,tol", [(float("nan"), 0.03), (float("inf"), 0.03), (-float("inf"), 0.03),
                                         (1.0, 0.0), (1.0, -0.1), (1.0, float("nan")), (1.0, None)])
def test_a_pose_target_with_a_bad_heading_is_refused_and_counted(ctl, heading, tol):
    # the wire model refuses these when decoding (tests/test_heading.py sends them to a real
    # bridge); a Target built without validation must be refused by the controller as well
    with pytest.raises(ValueError):
        pose_target(T0, heading=heading, tol=tol)
    ctl.on_pose(pose(T0))
    assert ctl.on_target(target(T0, x=0.0))  # a good target the robot has arrived at
    bad = Target.model_construct(stamp=T0 + 1, seq=2, robot="r1", x=0.3, y=0.0, valid_until=T0 + S,
                                 heading=heading, heading_tolerance=tol)
    assert not ctl.on_target(bad)
    assert ctl.rejected["target_bad_heading"] == 1
    d = ctl.decide(T0 + 2)
    assert (d.v, d.omega, d.reason, d.target_seq) == (0.0, 0.0, "arrived", 1)


def test_a_pose_target_keeps_the_region_rule(ctl):
    # 1 cm outside the right edge (a pose within the tracker's tolerance), facing the point
    # 11° to its left: the law's next period would end further outside Ω
    ctl.on_pose(pose(T0, x=0.51, y=0.1, th=1.65))
    ctl.on_target(pose_target(T0, x=0.428, y=0.389, heading=0.0))
    d = ctl.decide(T0 + 1)
    assert (d.v, d.reason) == (0.0, "region") and d.omega > 0
    ctl.on_target(pose_target(T0 + 1, x=5.0, y=5.0, heading=0.0))  # outside Ω ⊖ r: refused
    assert ctl.decide(T0 + 2).reason == "region" and ctl.rejected["target_outside_region"] >= 1


def test_a_target_without_heading_drives_exactly_as_before(ctl):
    """The point target's command is the chapter's law with the braking caps, bit for bit, on a
    grid of poses and targets (what the bridge computed before pose targets existed)."""
    from services.robot_bridge.feedback import braking_limit, feedback_law, heading_error

    ctl.decel, ctl.rot_decel = 0.5, math.radians(300)
    n = 0
    for k, (x, y, th) in enumerate([(0.0, 0.0, 0.0), (-0.2, 0.1, 2.5), (0.1, -0.3, -1.0), (0.3, 0.2, 3.1)]):
        for tx, ty in [(0.0, 0.004), (0.05, 0.0), (-0.1, 0.1), (0.2, -0.2), (-0.3, -0.25)]:
            ctl.on_pose(pose(T0 + 2 * n, x=x, y=y, th=th))
            ctl.on_target(target(T0 + 2 * n, x=tx, y=ty, seq=n))
            d = ctl.decide(T0 + 2 * n + 1)
            dist = math.hypot(tx - x, ty - y)
            if dist <= 0.005:
                assert (d.v, d.omega, d.reason) == (0.0, 0.0, "arrived")
            else:
                want = braking_limit(*feedback_law((x, y, th), (tx, ty)), dist, heading_error((x, y, th), (tx, ty)),
                                     decel=0.5, rot_decel=math.radians(300))
                assert d.reason in ("drive", "region") and d.omega == want[1]
                assert d.v == (want[0] if d.reason == "drive" else 0.0)
            n += 1
    assert n == 20


# ----------------------------------------------------------------------------- time and trust (issue 10)
FAR = 10**15  # ns: the rogue stamps, 11.6 days ahead


def test_an_engage_stops_whatever_its_stamp_says_and_an_honest_release_still_releases(ctl):
    """An operator machine whose clock runs far ahead must still stop the fleet: the engage is
    honoured and its bad stamp only counted; the stamp orders nothing (the latch keeps the
    arrival by this clock), so a release made afterwards by an honest clock releases."""
    now = T0
    assert ctl.on_estop(EStop(stamp=now + FAR, engaged=True, source="fast"), receive_ns=now)
    assert ctl.latch.engaged and ctl.decide(now).reason == "estop"
    assert ctl.rejected["estop_engage_stamp_future"] == 1 and ctl.rejected["estop_stamp_future"] == 0
    assert ctl.verdicts["fast"].refused is None and ctl.verdicts["fast"].latched
    # the same source's release, stamped by a clock put right: taken
    assert ctl.on_estop(EStop(stamp=now + 10**8, engaged=False, source="fast"), receive_ns=now + 2 * 10**8)
    assert not ctl.latch.engaged


def test_future_and_out_of_range_stamps_are_refused_and_counted(ctl):
    now = T0
    assert not ctl.on_target(target(now + FAR), receive_ns=now)
    assert not ctl.on_pose(pose(now + FAR), receive_ns=now)
    assert not ctl.on_estop(EStop(stamp=now + FAR, engaged=False), receive_ns=now)
    assert ctl.rejected["target_stamp_future"] == ctl.rejected["pose_stamp_future"] == 1
    assert ctl.rejected["estop_stamp_future"] == 1
    # a stamp the receiver's int64 cannot hold (the model itself allows any int >= 0)
    big = RobotPose.model_construct(stamp=2**64, seq=1, robot="r1", x=0.0, y=0.0, theta=0.0, uncertainty=0.0,
                                    marker=1, quality=1.0, predicted=False)
    assert not ctl.on_pose(big, receive_ns=now)
    assert ctl.rejected["pose_stamp_out_of_range"] == 1
    # the planner's next, honest target and pose are taken and drive the robot
    assert ctl.on_target(target(now), receive_ns=now + 1_000_000)
    assert ctl.on_pose(pose(now), receive_ns=now + 1_000_000)
    assert ctl.decide(now + 2_000_000).reason == "drive"


def test_a_future_stamp_within_tolerance_ages_from_its_arrival(ctl):
    # a target 2 s ahead (inside the 5 s tolerance) is never fresh for longer than target_timeout
    ctl.on_pose(pose(T0), receive_ns=T0)
    assert ctl.on_target(target(T0 + 2 * S, valid=10.0), receive_ns=T0)
    for k in range(1, 6):
        ctl.on_pose(pose(T0 + k * S // 10), receive_ns=T0 + k * S // 10)
    assert ctl.decide(T0 + int(0.45 * S)).reason == "drive"
    ctl.on_pose(pose(T0 + int(0.55 * S)), receive_ns=T0 + int(0.55 * S))
    assert ctl.decide(T0 + int(0.56 * S)).reason == "stale_target"


@pytest.mark.parametrize("shift", [-2.0, +2.0])
def test_a_shifted_sender_clock_neither_stops_nor_keeps_old_poses_alive(ctl, shift):
    """The tracker's and planner's clocks off by ±2 s: driving goes on with fresh poses, and no
    pose truly older than pose_timeout (0.5 s) is driven on."""
    off = int(shift * S)  # sender clock - this clock
    latency = 20_000_000
    t = T0
    for k in range(30):  # 3 s of 10 Hz poses and targets, 20 ms delivery
        t = T0 + k * S // 10
        assert ctl.on_pose(pose(t + off), receive_ns=t + latency)
        assert ctl.on_target(target(t + off, x=0.3, valid=1.0), receive_ns=t + latency)
        assert ctl.decide(t + latency + 1).reason == "drive"
    # the camera freezes: its last pose was captured at t (true); the planner keeps sending
    last = t
    for k in range(1, 10):
        now = last + k * S // 20
        ctl.on_target(target(now + off, x=0.3, valid=1.0), receive_ns=now + latency)
        reason = ctl.decide(now + latency).reason
        true_age = (now + latency - last) / S
        # judged age = true age - the fastest delivery (20 ms <= latency_floor): never drives on a
        # pose truly older than pose_timeout, stops as soon as the judged age passes 0.45 s
        assert reason in ("drive", "stale_pose")
        assert reason == "stale_pose" if true_age > 0.45 + 0.02 + 1e-9 else reason == "drive", (true_age, reason)
        assert reason != "drive" or true_age <= 0.5


def test_estop_engage_wins_and_release_needs_an_engaged_newer_state(ctl):
    ctl.on_pose(pose(T0), receive_ns=T0)
    ctl.on_target(target(T0), receive_ns=T0)
    # a release 2 s ahead (inside the tolerance) with nothing engaged: no state to release
    assert not ctl.on_estop(EStop(stamp=T0 + 2 * S, engaged=False, source="rogue"), receive_ns=T0)
    assert ctl.rejected["estop_release_not_engaged"] == 1
    # a later engage from another source wins regardless of the stamps
    assert ctl.on_estop(EStop(stamp=T0 + S // 10, engaged=True, source="cli"), receive_ns=T0 + S // 10)
    assert ctl.decide(T0 + S // 5).reason == "estop"
    # the rogue's future-stamped release again: its origin (by this clock) is not after the engage
    assert not ctl.on_estop(EStop(stamp=T0 + 2 * S, engaged=False, source="rogue"), receive_ns=T0 + S // 5)
    assert ctl.rejected["estop_release_not_newer"] == 1
    assert ctl.decide(T0 + S // 4).reason == "estop"
    # a release made (and received) after the engage releases
    assert ctl.on_estop(EStop(stamp=T0 + S // 2, engaged=False, source="cli"), receive_ns=T0 + S // 2 + 1000)
    ctl.on_pose(pose(T0 + S // 2), receive_ns=T0 + S // 2)
    ctl.on_target(target(T0 + S // 2), receive_ns=T0 + S // 2)
    assert ctl.decide(T0 + S // 2 + 2000).reason == "drive"


def test_a_replayed_release_is_refused_also_after_the_clock_window(ctl):
    """A rogue replays one recorded release (a fixed stamp) every 0.5 s for 20 s after an
    engage: refused as not newer at first, and as too old once the release is older than
    future_tolerance by this clock, so the offset estimate's window never makes it fresh."""
    tol = int(ctl.settings.future_tolerance * S)
    recorded = EStop(stamp=T0, engaged=False, source="cli")
    assert ctl.on_estop(EStop(stamp=T0 + S, engaged=True, source="cli"), receive_ns=T0 + S)
    for k in range(40):
        receive = T0 + S + (k + 1) * S // 2
        assert not ctl.on_estop(recorded, receive_ns=receive), k
        assert ctl.latch.engaged
    assert ctl.rejected["estop_release_too_old"] >= 40 - 2 * tol // S
    assert ctl.rejected["estop_release_not_newer"] + ctl.rejected["estop_release_too_old"] == 40
    # a fresh release from the operator still releases
    now = T0 + 25 * S
    assert ctl.on_estop(EStop(stamp=now, engaged=False, source="cli"), receive_ns=now + 1000)
    assert not ctl.latch.engaged


def test_each_estop_gets_a_verdict_the_operator_reads_per_robot(ctl):
    """The bridge keeps its answer to the newest e-stop of each source (RobotState.estops) and
    `covfleet estop` turns it into words: a release stamped 7.2 s before the bridge's clock is
    refused as too old, says by how much and the bound, and the robot stays held."""
    from services.lab.console import estop_answer

    tol = ctl.settings.future_tolerance
    assert ctl.on_estop(EStop(stamp=T0, engaged=True, source="cli@op"), receive_ns=T0 + 1000)
    v = ctl.verdicts["cli@op"]
    assert (v.estop_stamp, v.engaged, v.latched, v.refused) == (T0, True, True, None)
    assert estop_answer("r2", v, engaged=True, wait=1.0) == (True, "engaged")
    late = T0 + 10 * S
    assert not ctl.on_estop(EStop(stamp=late - int(7.2 * S), engaged=False, source="cli@op"), receive_ns=late)
    v = ctl.verdicts["cli@op"]
    assert (v.engaged, v.latched, v.refused) == (False, True, "release_too_old") and v.behind == pytest.approx(7.2)
    ok, words = estop_answer("r2", v, engaged=False, wait=1.0)
    assert not ok and words == ("release refused: stamped 7.2 s before r2's clock (future_tolerance "
                                f"{tol:g} s); check the operator machine's clock"), words
    # an engage stamped beyond the tolerance ahead is honoured (a stop is always safe), and the
    # operator is told the clock is off
    assert not ctl.on_estop(EStop(stamp=late + 6 * S, engaged=True, source="ahead"), receive_ns=late)  # held already
    assert ctl.verdicts["ahead"].refused is None and ctl.verdicts["ahead"].latched
    ok, words = estop_answer("r2", ctl.verdicts["ahead"], engaged=True, wait=1.0)
    assert ok and words.startswith("engaged (stamped 6.0 s after r2's clock"), words
    # an honest release releases; the answer for the same source is replaced, newest last
    assert ctl.on_estop(EStop(stamp=late, engaged=False, source="cli@op"), receive_ns=late + 1000)
    assert list(ctl.verdicts) == ["ahead", "cli@op"]
    assert estop_answer("r2", ctl.verdicts["cli@op"], engaged=False, wait=1.0) == (True, "released")
    assert estop_answer("r2", None, engaged=False, wait=1.0)[0] is False
    # a flood of invented sources keeps the list within RobotState's bound
    for k in range(50):
        ctl.on_estop(EStop(stamp=late, engaged=False, source=f"s{k}"), receive_ns=late)
    assert len(ctl.verdicts) == 8 and "s49" in ctl.verdicts


def test_a_pose_sender_whose_clock_steps_is_refused_with_clock_offset(ctl):
    for k in range(20):
        t = T0 + k * S // 10
        ctl.on_pose(pose(t), receive_ns=t + 10_000_000)
        ctl.on_target(target(t), receive_ns=t)
    assert ctl.decide(T0 + 19 * S // 10 + 20_000_000).reason == "drive"
    # the tracker's clock jumps 1 s ahead: the envelope moves by 1 s inside the window
    t = T0 + 2 * S
    ctl.on_pose(pose(t + S), receive_ns=t)
    ctl.on_target(target(t), receive_ns=t)
    d = ctl.decide(t + 1000)
    assert d.reason == "clock_offset" and d.v == 0 and d.omega == 0


def test_at_most_one_pose_per_frame_period_is_taken():
    ctl = BridgeController("r1", make_region(CHAPTER_REGION_VERTICES), 0.032, BridgeSection(), frame_period=1 / 30)
    taken = sum(ctl.on_pose(pose(T0 + k * 100_000), receive_ns=T0 + k * 100_000, mono_s=k * 1e-4)
                for k in range(10_000))  # 10 000 poses in 1 s
    assert taken <= 30 + 2 and ctl.rejected["pose_rate"] == 10_000 - taken


def test_speed_is_capped_so_a_dead_planner_leaves_the_robot_still_in_time():
    from common.files.lab import parse_lab, stop_margin

    lab = parse_lab({"region": {"vertices": CHAPTER_REGION_VERTICES}, "robots": [{"id": "r1", "marker": 10}]})
    margin = stop_margin(lab)
    assert margin == pytest.approx(0.2)
    ctl = BridgeController("r1", make_region(CHAPTER_REGION_VERTICES), 0.032, lab.bridge, stop_margin=margin)
    ctl.decel = 0.5
    ctl.on_pose(pose(T0))
    ctl.on_target(target(T0, x=0.4))
    assert ctl.decide(T0 + 1).v == pytest.approx(0.5 * margin)
    with pytest.raises(Exception, match="stop_bound"):
        parse_lab({"bridge": {"stop_bound": 0.7}})


def test_the_target_area_test_from_the_signed_distance_answers_as_shapely_does(ctl):
    """BridgeController._covers (the region's signed distance, shapely only within µm of an edge)
    against target_area.covers for points everywhere, on the edges and µm either side of them."""
    import random

    import shapely

    rnd = random.Random(16)
    region = ctl.region
    xmin, ymin, xmax, ymax = region.bounds
    points = [(rnd.uniform(xmin - 0.1, xmax + 0.1), rnd.uniform(ymin - 0.1, ymax + 0.1)) for _ in range(2000)]
    area = region.shrunk(0.032)
    ring = list(area.exterior.coords)
    for (ax, ay), (bx, by) in zip(ring, ring[1:]):
        nx, ny = by - ay, ax - bx
        norm = math.hypot(nx, ny)
        for _ in range(50):   # on each edge of Ω ⊖ disk(r), and 0.5, 1, 1.5, 3 µm off it either way
            t = rnd.random()
            for off in (0.0, 5e-7, -5e-7, 1e-6, -1e-6, 1.5e-6, -1.5e-6, 3e-6, -3e-6):
                points.append((ax + t * (bx - ax) + off * nx / norm, ay + t * (by - ay) + off * ny / norm))
    got = [ctl._covers(x, y) for x, y in points]
    want = [bool(ctl.target_area.covers(shapely.Point(x, y))) for x, y in points]
    assert got == want
    assert 0 < sum(got) < len(got)


@pytest.mark.parametrize("bridge_section, warn, refused", [({}, 11.0, None), ({"battery_stop": 99.5}, 100.0, None),
                                                            ({"battery_warn": 5.0}, 10.5, None),
                                                            ({}, 101.0, Thresholds(101.0, 100.0, "test"))])
def test_the_tick_publishes_the_state_with_its_health_fields_as_one_model(bridge_section, warn, refused):
    """The state is built once with its health fields, the values as when they were copied in
    after it: a stop threshold at the lab file's top leaves its derived warn within the model's
    range, so the state validates. A threshold the model refuses (only a bridge's own bug could
    make one now) is published as it always was, unvalidated, not lost to a failed tick."""
    import logging
    import time

    from common.files.lab import parse_lab
    from services.robot_bridge.link import AmigoLink
    from services.robot_bridge.service import Bridge

    lab = parse_lab({"region": {"vertices": CHAPTER_REGION_VERTICES}, "bridge": bridge_section,
                     "robots": [{"id": "r1", "marker": 10}]})
    published = []
    bridge = Bridge(lab, "r1", link=AmigoLink("/dev/null"), publish_cmd=None, publish_state=published.append,
                    log=logging.getLogger("test"))
    if refused is not None:
        bridge.health.health.thresholds = refused
    bridge.last_act = time.monotonic() + 60   # no command due: the tick publishes the state only
    bridge.tick()
    (state,) = published
    assert state.battery_warn == warn and state.health == "unknown" and state.link == "connecting"
    if refused is None:
        assert RobotState.model_validate(state.model_dump()) == state
    else:
        with pytest.raises(ValidationError, match="battery_warn"):
            RobotState.model_validate(state.model_dump())
    before = bridge.state_message().model_copy(update=bridge.health.health_fields())
    assert state.model_dump(exclude={"stamp"}) == before.model_dump(exclude={"stamp"})
