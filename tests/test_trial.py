"""The planner's trial states (services/planner/trial.py) on a real Planner, without a bus:
idle publishes no target, arming is refused with the reason (e-stop, stale pose, no pose,
missing bridge), stop holds, home drives to the start poses and reports homed, a closed
trial's summary counts stops by reason, and teleop takes a robot out."""

import time

import pytest

from common.files.lab import parse_lab
from common.wire.messages import EStop, RobotPose, RobotState, TeleopCommand, TrialRequest, WheelCommand, now_ns
from services.planner.service import Planner
from services.planner.trial import POINT_STALL, TrialManager

LAB = {"name": "t", "region": {"vertices": [[-1, -1], [1, -1], [1, 1], [-1, 1]]},
       "robots": [{"id": "r1", "marker": 1}, {"id": "r2", "marker": 2}],
       "sim": {"initial_poses": {"r1": [-0.5, 0.0, 0.0], "r2": [0.5, 0.0, 0.0]}}}


def make(autostart=False):
    lab = parse_lab({**LAB, "trial": {"autostart": autostart}})
    planner = Planner(lab)
    events, summaries = [], []
    mgr = TrialManager(lab, planner, lab_file="/x/lab.toml", publish_event=events.append,
                       publish_summary=summaries.append)
    return lab, planner, mgr, events, summaries


def pose(robot, x, y, stamp=None, theta=0.0):
    return RobotPose(stamp=stamp or now_ns(), seq=1, robot=robot, x=x, y=y, theta=theta, uncertainty=0.03, marker=1)


def feed(planner, positions, alive=("r1", "r2"), stamp=None):
    """positions: robot -> (x, y) or (x, y, theta)."""
    for rid, (x, y, *theta) in positions.items():
        p = pose(rid, x, y, stamp, *theta)
        planner.on_pose(p, "", receive_ns=p.stamp)  # a sender on this clock, no delay
    for rid in alive:
        planner.on_bridge_alive(f"covfleet/t/alive/bridge/{rid}", True)


def req(action, **kw):
    return TrialRequest(stamp=now_ns(), action=action, who="tester@here", **kw)


def period(planner, mgr):
    targets, snap = planner.step()
    return mgr.gate(targets, snap), snap


def test_idle_planner_publishes_cells_but_no_target():
    _lab, planner, mgr, events, _ = make()
    feed(planner, {"r1": (-0.2, 0.0), "r2": (0.2, 0.0)})
    out, snap = period(planner, mgr)
    assert out == {} and len(snap.robots) == 2 and snap.Ha > 0
    assert mgr.handle(req("state")).state == "idle" and not events


@pytest.mark.parametrize("situation,reason", [
    ("estop", "the e-stop is engaged by op (drill)"),
    ("estop_by_bridge", "bridges of r2 report it"),
    ("stale", "r2: pose is stale"),
    ("nopose", "r2: no pose yet"),
    ("nobridge", "r2: no bridge is alive"),
])
def test_arming_refused_with_the_reason(situation, reason):
    _lab, planner, mgr, events, _ = make()
    feed(planner, {"r1": (-0.2, 0.0)}, alive=("r1",) if situation == "nobridge" else ("r1", "r2"))
    if situation != "nopose":
        stamp = now_ns() - (2_000_000_000 if situation == "stale" else 0)
        planner.on_pose(pose("r2", 0.2, 0.0, stamp), "", receive_ns=stamp)
    if situation == "estop":
        mgr.on_estop(EStop(stamp=now_ns(), engaged=True, reason="drill", source="op"))
    if situation == "estop_by_bridge":
        mgr.on_cmd(WheelCommand(stamp=now_ns(), robot="r2", v=0, omega=0, left=0, right=0, reason="estop"))
    reply = mgr.handle(req("start", name="a"))
    assert not reply.ok and reason in reply.reason and reply.state == "idle"
    assert not events
    if situation in ("stale", "nopose", "nobridge"):  # --allow-missing leaves r2 out
        reply = mgr.handle(req("start", name="a", allow_missing=True))
        assert reply.ok and reply.robots == ["r1"]


def test_trial_runs_stops_holds_and_homes():
    _lab, planner, mgr, events, summaries = make()
    feed(planner, {"r1": (-0.2, 0.0), "r2": (0.2, 0.0)})
    reply = mgr.handle(req("start", name="one"))
    assert reply.ok and reply.state == "running" and [p.robot for p in reply.poses] == ["r1", "r2"]
    assert events[-1].event == "start" and events[-1].who == "tester@here" and events[-1].lab_file == "/x/lab.toml"
    assert not mgr.handle(req("start", name="two")).ok  # one at a time
    out, _ = period(planner, mgr)
    assert set(out) == {"r1", "r2"}
    mgr.on_cmd(WheelCommand(stamp=now_ns(), robot="r1", v=0, omega=0, left=0, right=0, reason="drive"))
    mgr.on_cmd(WheelCommand(stamp=now_ns(), robot="r1", v=0, omega=0, left=0, right=0, reason="battery_low"))
    mgr.on_cmd(WheelCommand(stamp=now_ns(), robot="r1", v=0, omega=0, left=0, right=0, reason="battery_low"))
    mgr.on_state(RobotState(stamp=now_ns(), robot="r2", left_stalled=True, battery=11.9))
    mgr.on_state(RobotState(stamp=now_ns(), robot="r2", battery=12.1))
    feed(planner, {"r1": (-0.1, 0.05), "r2": (0.3, 0.0)})
    period(planner, mgr)
    assert mgr.handle(req("stop")).state == "holding"
    assert [e.event for e in events] == ["start", "stop"]
    s = summaries[-1]
    assert s.trial == "one" and s.Ha_start is not None and s.Ha_end is not None
    stats = {r.robot: r for r in s.robots}
    assert stats["r1"].stops == {"battery_low": 1} and stats["r2"].contacts == 1 and stats["r2"].min_battery == 11.9
    out, _ = period(planner, mgr)  # holding: where they were at the stop
    assert {r: (t.x, t.y) for r, t in out.items()} == {"r1": (-0.1, 0.05), "r2": (0.3, 0.0)}
    assert not mgr.handle(req("start", name="one")).ok  # the name is taken
    assert mgr.handle(req("home")).state == "homing"
    out, _ = period(planner, mgr)
    assert out["r1"].x == pytest.approx(-0.2) and out["r2"].x == pytest.approx(0.2)
    feed(planner, {"r1": (-0.19, 0.0), "r2": (0.21, 0.005)})  # within d_t = 0.02 m
    period(planner, mgr)
    assert mgr.handle(req("state")).state == "homed" and events[-1].event == "homed"


def test_home_without_a_trial_uses_the_lab_files_start_poses():
    _lab, planner, mgr, _events, _ = make()
    feed(planner, {"r1": (0.0, 0.5), "r2": (0.0, -0.5)})
    assert mgr.handle(req("home")).ok
    out, _ = period(planner, mgr)
    assert (out["r1"].x, out["r2"].x) == (pytest.approx(-0.5), pytest.approx(0.5))
    feed(planner, {"r1": (-0.5, 0.0, 1.0), "r2": (0.5, 0.0, 1.0)})  # at the points: turn to the lab file's headings
    arrived(mgr, "r1", "r2")
    period(planner, mgr)
    out, _ = period(planner, mgr)
    assert (out["r1"].heading, out["r2"].heading) == (0.0, 0.0)


def arrived(mgr, *robots):
    for r in robots:  # the bridge's command: stopped at its (point) target
        mgr.on_cmd(WheelCommand(stamp=now_ns(), robot=r, v=0, omega=0, left=0, right=0, reason="arrived"))


def test_home_restores_the_start_headings_with_pose_targets():
    """Home drives each robot to its start point, then, once its bridge stopped there, sends it a
    pose target (the point and the start heading) to turn in place; homed only when every robot
    is within d_t of its point and d_θ of its heading. Holding after a stop has no heading."""
    from common.coverage.planning import HEADING_ARRIVAL_TOLERANCE

    _lab, planner, mgr, events, _ = make()
    feed(planner, {"r1": (-0.2, 0.0, 0.7), "r2": (0.2, 0.0, -2.0)})
    assert mgr.handle(req("start", name="turned")).ok
    period(planner, mgr)
    feed(planner, {"r1": (-0.1, 0.05, 0.0), "r2": (0.3, 0.0, 1.5)})
    period(planner, mgr)
    assert mgr.handle(req("stop")).ok
    out, _ = period(planner, mgr)
    assert all(t.heading is None and t.heading_tolerance is None for t in out.values())  # holding: any heading
    assert mgr.handle(req("home")).state == "homing"
    assert [(p.robot, p.theta) for p in events[-1].poses] == [("r1", 0.7), ("r2", -2.0)]  # the home marker says so
    out, _ = period(planner, mgr)  # on the way: the start points, driven to as any point target
    assert {r: (t.x, t.y, t.heading) for r, t in out.items()} == {
        "r1": (pytest.approx(-0.2), pytest.approx(0.0), None), "r2": (pytest.approx(0.2), pytest.approx(0.0), None)}
    feed(planner, {"r1": (-0.2, 0.0, 0.0), "r2": (0.2, 0.0, 1.0)})  # both at their points, r1's bridge stopped
    arrived(mgr, "r1")
    out, _ = period(planner, mgr)
    assert (out["r1"].heading, out["r1"].heading_tolerance) == (pytest.approx(0.7), HEADING_ARRIVAL_TOLERANCE)
    assert out["r2"].heading is None and mgr.handle(req("state")).state == "homing"
    feed(planner, {"r1": (-0.2, 0.0, 0.7), "r2": (0.2, 0.0, 1.0)})  # r1 turned; r2 stopped at its point, not turned
    arrived(mgr, "r2")
    out, _ = period(planner, mgr)
    assert {r: (t.x, t.y, t.heading, t.heading_tolerance) for r, t in out.items()} == {
        "r1": (pytest.approx(-0.2), pytest.approx(0.0), pytest.approx(0.7), HEADING_ARRIVAL_TOLERANCE),
        "r2": (pytest.approx(0.2), pytest.approx(0.0), pytest.approx(-2.0), HEADING_ARRIVAL_TOLERANCE)}
    assert mgr.handle(req("state")).state == "homing"
    feed(planner, {"r1": (-0.2, 0.0, 0.7), "r2": (0.2, 0.0, -2.0 + 0.03)})  # within d_θ = 0.05 rad
    out, _ = period(planner, mgr)
    assert mgr.handle(req("state")).state == "homed" and events[-1].event == "homed"
    assert out["r2"].heading == pytest.approx(-2.0)  # homed: held at the start pose, heading included
    assert mgr.status()["home_headings_abandoned"] == 0


def test_a_robot_pushed_off_its_point_while_turning_is_homed_by_its_point():
    """The collision guard may find a turn in place unsafe (a neighbour closer than the bodies'
    margins) and move the robot: pushed off its point while turning, it is homed by the point only."""
    _lab, planner, mgr, events, _ = make()
    feed(planner, {"r1": (-0.2, 0.0, 0.7), "r2": (0.2, 0.0, -2.0)})
    assert mgr.handle(req("start", name="pushed")).ok
    period(planner, mgr)
    assert mgr.handle(req("stop")).ok and mgr.handle(req("home")).ok
    feed(planner, {"r1": (-0.2, 0.0, 0.0), "r2": (0.2, 0.0, 0.0)})
    arrived(mgr, "r1", "r2")
    out, _ = period(planner, mgr)
    assert out["r2"].heading == pytest.approx(-2.0)  # turning at its point
    feed(planner, {"r1": (-0.2, 0.0, 0.7), "r2": (0.2, 0.07, -1.0)})  # r2 pushed 7 cm (> 3 d_t) mid-turn
    out, _ = period(planner, mgr)
    assert out["r2"].heading is None and out["r1"].heading == pytest.approx(0.7)
    assert mgr.status()["home_headings_abandoned"] == 1
    feed(planner, {"r1": (-0.2, 0.0, 0.7), "r2": (0.2, 0.01, -1.0)})
    arrived(mgr, "r2")
    out, _ = period(planner, mgr)
    assert mgr.handle(req("state")).state == "homed" and out["r2"].heading is None


def test_autostart_opens_at_once_and_marks_when_every_robot_is_seen():
    _lab, planner, mgr, events, _ = make(autostart=True)
    assert mgr.state == "running" and not events
    feed(planner, {"r1": (-0.2, 0.0)})
    period(planner, mgr)
    assert not events
    feed(planner, {"r2": (0.2, 0.0)})
    out, _ = period(planner, mgr)
    assert events and events[0].event == "start" and events[0].trial == "trial" and len(events[0].poses) == 2
    assert set(out) == {"r1", "r2"}


def test_teleop_takes_a_robot_out_of_the_trial():
    _lab, planner, mgr, _events, _ = make()
    feed(planner, {"r1": (-0.2, 0.0), "r2": (0.2, 0.0)})
    assert mgr.handle(req("start", name="tele")).ok
    mgr.on_teleop(TeleopCommand(stamp=now_ns(), robot="r1", v=0.1))
    period(planner, mgr)
    feed(planner, {"r1": (-0.2, 0.0), "r2": (0.2, 0.0)})
    _out, snap = period(planner, mgr)
    assert {c.robot: c.held for c in snap.robots} == {"r1": True, "r2": False}
    assert {c.robot: c.held_because for c in snap.robots} == {"r1": "teleop", "r2": None}
    assert mgr.handle(req("state")).teleop == ["r1"]
    mgr.on_teleop(TeleopCommand(stamp=now_ns(), robot="r1", release=True))
    period(planner, mgr)
    _out, snap = period(planner, mgr)
    assert not any(c.held for c in snap.robots)


def test_a_robot_whose_turn_makes_no_progress_is_homed_by_its_point(monkeypatch):
    """A turn in place the collision guard filters to nothing: no progress towards the start
    heading for TURN_STALL s, and the robot is homed by its point only."""
    import services.planner.trial as trial

    clock = [1000.0]
    monkeypatch.setattr(trial.time, "monotonic", lambda: clock[0])
    _lab, planner, mgr, events, _ = make()
    feed(planner, {"r1": (-0.2, 0.0, 0.7), "r2": (0.2, 0.0, -2.0)})
    assert mgr.handle(req("start", name="stuck")).ok
    period(planner, mgr)
    assert mgr.handle(req("stop")).ok and mgr.handle(req("home")).ok
    feed(planner, {"r1": (-0.2, 0.0, 0.7), "r2": (0.2, 0.0, 0.0)})
    arrived(mgr, "r1", "r2")
    for _ in range(3):  # r2 turning, its heading stuck 2 rad off
        period(planner, mgr)
        clock[0] += trial.TURN_STALL / 2 - 0.1
        feed(planner, {"r1": (-0.2, 0.0, 0.7), "r2": (0.2, 0.0, 0.0)})
        assert mgr.handle(req("state")).state == "homing"
    clock[0] += 0.5
    out, _ = period(planner, mgr)
    assert mgr.handle(req("state")).state == "homed" and mgr.status()["home_headings_abandoned"] == 1
    assert out["r2"].heading is None and out["r1"].heading == pytest.approx(0.7)


def homing_at_the_lab_files_poses(monkeypatch, name: str):
    """A trial `name` run and stopped at the lab file's start poses, then homing, on a clock the
    test moves: (clock [monotonic s], planner, manager, events)."""
    import services.planner.trial as trial

    clock = [1000.0]
    monkeypatch.setattr(trial.time, "monotonic", lambda: clock[0])
    _lab, planner, mgr, events, _ = make()
    feed(planner, {"r1": (-0.5, 0.0, 0.0), "r2": (0.5, 0.0, 0.0)})
    assert mgr.handle(req("start", name=name)).ok
    period(planner, mgr)
    assert mgr.handle(req("stop")).ok and mgr.handle(req("home")).ok
    return clock, planner, mgr, events


def test_a_robot_held_short_of_its_point_is_homed_where_it_stands(monkeypatch):
    """The collision guard may hold a homing robot short of its start point (its body, at the
    heading it has, does not fit beside a neighbour already home). Within SHORT_RANGE and no
    POINT_PROGRESS nearer for POINT_STALL s, it is homed where it stands and the homed event
    names it; one farther away waits on (a jam it is still in is no shortfall), and one that
    keeps coming nearer is waited for."""
    clock, planner, mgr, events = homing_at_the_lab_files_poses(monkeypatch, "short")

    def wait(r2_x: float, seconds: float) -> str:
        feed(planner, {"r1": (-0.5, 0.0, 0.0), "r2": (r2_x, 0.0, 0.0)})
        arrived(mgr, "r1")
        mgr.on_cmd(WheelCommand(stamp=now_ns(), robot="r2", v=0, omega=0, left=0, right=0, reason="drive"))
        period(planner, mgr)
        clock[0] += seconds
        period(planner, mgr)
        return mgr.handle(req("state")).state

    assert wait(0.5 - 0.3, POINT_STALL + 1) == "homing"        # far off: no shortfall
    assert wait(0.5 - 0.06, POINT_STALL - 1) == "homing"       # nearer: the clock starts again
    assert wait(0.5 - 0.05, POINT_STALL - 1) == "homing"       # still coming nearer
    assert mgr.status()["home_points_short"] == 0
    assert wait(0.5 - 0.048, POINT_STALL + 0.5) == "homed"     # 2 mm in 5.5 s: held there
    homed = [e for e in events if e.event == "homed"][-1]
    assert "r2 0.048 m" in homed.reason and "r1" not in homed.reason
    assert mgr.status()["home_points_short"] == 1
    # held where it stands, so that its bridge arrives and stops (on its start point the guard
    # kept it creeping at the barrier); r1 on its start pose
    out, _ = period(planner, mgr)
    assert (out["r2"].x, out["r2"].y) == pytest.approx((0.452, 0.0)) and out["r2"].heading is None
    assert (out["r1"].x, out["r1"].y, out["r1"].heading) == pytest.approx((-0.5, 0.0, 0.0))


def test_a_robot_homed_short_stays_homed_while_the_others_still_home(monkeypatch):
    """Homed short while r1 is still on its way: r2 is done. Arrived at its new hold target and
    then pushed off it, it is neither sent a heading nor counted as a heading abandoned."""
    clock, planner, mgr, events = homing_at_the_lab_files_poses(monkeypatch, "short2")
    for seconds in (0.0, POINT_STALL + 0.5):
        feed(planner, {"r1": (-0.3, 0.0, 0.0), "r2": (0.45, 0.0, 0.0)})   # r1 0.2 m off, on its way
        mgr.on_cmd(WheelCommand(stamp=now_ns(), robot="r2", v=0, omega=0, left=0, right=0, reason="drive"))
        clock[0] += seconds
        period(planner, mgr)
    assert mgr.handle(req("state")).state == "homing" and mgr.status()["home_points_short"] == 1
    for x in (0.45, 0.35):   # at its hold target, its bridge stopped; then pushed 10 cm off
        feed(planner, {"r1": (-0.3, 0.0, 0.0), "r2": (x, 0.0, 0.0)})
        arrived(mgr, "r2")
        out, _ = period(planner, mgr)
        assert (out["r2"].x, out["r2"].heading) == (pytest.approx(0.45), None)
    assert mgr.status()["home_headings_abandoned"] == 0 and mgr.handle(req("state")).state == "homing"


def test_a_robot_within_dt_whose_bridge_never_says_arrived_still_turns_home(monkeypatch):
    """Beside a neighbour the guard may let a robot creep at its point for ever, its bridge
    saying "drive", never "arrived": within d_t for POINT_STALL s, it gets its pose target and
    turns (seen in a full test run: 9 mm off, 2.2 rad to turn, homing for 60 s)."""
    clock, planner, mgr, events = homing_at_the_lab_files_poses(monkeypatch, "creep")
    feed(planner, {"r1": (-0.5, 0.0, 0.0), "r2": (0.509, 0.0, 2.2)})
    arrived(mgr, "r1")
    mgr.on_cmd(WheelCommand(stamp=now_ns(), robot="r2", v=0.002, omega=0, left=1, right=1, reason="drive"))
    out, _ = period(planner, mgr)
    assert out["r2"].heading is None  # on its way, as far as its bridge says
    clock[0] += POINT_STALL + 0.5
    out, _ = period(planner, mgr)
    assert out["r2"].heading == pytest.approx(0.0) and mgr.handle(req("state")).state == "homing"
    feed(planner, {"r1": (-0.5, 0.0, 0.0), "r2": (0.509, 0.0, 0.01)})  # turned
    period(planner, mgr)
    assert mgr.handle(req("state")).state == "homed" and mgr.status()["home_headings_abandoned"] == 0


def test_the_homed_reason_fits_its_field_however_many_robots_are_short():
    """TrialEvent.reason holds 256 characters: forty short robots still make a valid event."""
    from common.wire.messages import TrialEvent
    from services.planner.trial import short_reason

    assert short_reason({}) == ""
    assert short_reason({"r2": 0.0481}) == "short of the start point (the collision guard): r2 0.048 m"
    many = short_reason({f"r{k}": 0.05 for k in range(40)})
    assert len(many) <= 256 and many.endswith("more") and "r0 0.050 m" in many
    TrialEvent(stamp=now_ns(), trial="t", event="homed", reason=many)  # validates


def test_commands_and_states_from_the_bus_are_folded_in_order_when_the_planner_reads_them(tmp_path):
    """attach(): the bridges' commands and states wait in Zenoh (drained delivery) until the
    period's gate() or a request takes them, in order, each in the state it arrived in: stops
    counted once per change of reason, a contact per stall, the lowest battery; what arrived
    before `trial stop` still counts in the closed trial's summary."""
    from bus_helpers import free_port, start_router, wait_until, write_lab
    from common.bus import open_bus
    from common.files.lab import load_lab
    from common.wire.keys import cmd_key, state_key
    from services.planner.trial import attach

    base = write_lab(tmp_path, "t", free_port())
    text = base.read_text()
    net = text.index("[network]")
    lab_toml = tmp_path / "lab.toml"
    lab_toml.write_text(text[:net] + "\n".join([
        "[region]", "vertices = [[-1, -1], [1, -1], [1, 1], [-1, 1]]",
        "[[robots]]", 'id = "r1"', "marker = 1", "[[robots]]", 'id = "r2"', "marker = 2", ""]) + text[net:])
    router = start_router(lab_toml)
    lab = load_lab(lab_toml)
    ours, bridges = open_bus(lab), open_bus(lab)
    try:
        planner = Planner(lab)
        mgr = attach(ours, lab, planner, lab_file="/x/lab.toml")
        feed(planner, {"r1": (-0.2, 0.0), "r2": (0.2, 0.0)})
        assert mgr.handle(req("start", name="bus")).ok
        cmds = {r: bridges.publisher(cmd_key("t", r), WheelCommand) for r in ("r1", "r2")}
        states = bridges.publisher(state_key("t", "r2"), RobotState)

        def cmd(robot, reason):
            cmds[robot].put(WheelCommand(stamp=now_ns(), robot=robot, v=0, omega=0, left=0, right=0, reason=reason))

        for reason in ("drive", "battery_low", "battery_low", "drive", "battery_low"):
            cmd("r1", reason)
        cmd("r2", "arrived")
        for stalled, volts in ((True, 11.9), (True, 11.8), (False, 12.0), (True, 12.1)):
            states.put(RobotState(stamp=now_ns(), robot="r2", left_stalled=stalled, battery=volts))
        time.sleep(0.3)  # arrived by now (a loopback hop takes ~1 ms), but not taken: they wait in Zenoh
        assert mgr.last_reason == {} and mgr.stats["r2"].min_battery is None
        assert wait_until(lambda: (mgr.take(), mgr.last_reason.get("r2") == "arrived"
                                   and mgr.stats["r2"].min_battery == 11.8)[1], timeout=5)
        assert mgr.last_reason["r1"] == "battery_low"
        assert mgr.stats["r1"].stops == {"battery_low": 2} and mgr.stats["r2"].contacts == 2
        cmd("r1", "stalled")  # arrives before the stop, taken by it: counted in the running trial
        time.sleep(0.3)
        assert mgr.handle(req("stop")).state == "holding"
        assert mgr.stats["r1"].stops == {"battery_low": 2, "stalled": 1}
        cmd("r2", "stalled")  # after the stop: not the closed trial's
        assert wait_until(lambda: (mgr.take(), mgr.last_reason.get("r2") == "stalled")[1], timeout=5)
        assert mgr.stats["r2"].stops == {}
        assert [s.received for s in mgr.inputs] == [8, 4]
    finally:
        ours.close()
        bridges.close()
        assert router.terminate() == 0
