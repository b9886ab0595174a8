"""Running real lab sessions (issue 14) against real processes on loopback: trials, teleop,
robot health and bus introspection.

One loopback lab (2 emulated robots; router, recorder, sim, tracker, bridges and planner as
separate processes on 127.0.0.1) whose lab file is made a real lab's: trial.autostart off, so
the planner starts idle. The tests run in file order on it: idle planner, bus introspection,
arming refused under the e-stop, a trial (markers), stop, home, teleop's dead-man, a second
trial with a battery below the stop threshold, and at the end the recording is read back
(markers, metadata, summaries, `analyze --trial`). Each step waits for what it needs, so a
failure names the step.

"The robot stops" is judged from the simulator's TRUE poses (sim/truth), as in test_faults.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import threading
import time
import tomllib
from pathlib import Path

import pytest

from bus_helpers import covfleet, free_port, write_lab
from common.angles import wrap_angle
from common.wire.keys import estop_key, trial_event_key, trial_summary_key
from common.wire.messages import EStop, RobotState, TrialEvent, TrialSummary, now_ns
from lab_helpers import close_lab
from services.planner.trial import SHORT_RANGE
from test_faults import STOP_V, FaultWatch, fault, service_status, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

REPO = Path(__file__).resolve().parents[1]
MOVING_V = 0.02


# commands that ask and print from their own thread run in this process (tests/cli_helpers: the
# same main(), exit status and output, without an interpreter's start-up and imports each); the
# ones that print from subscriber callbacks (topics, echo, hz) or own a terminal stay processes
IN_PROCESS = {"trial", "status", "replay", "analyze"}


def run_cli(*args: str, timeout: float = 60.0, stdin: str | None = None) -> subprocess.CompletedProcess:
    if args and args[0] in IN_PROCESS and stdin is None:
        from tests.cli_helpers import covfleet_in_process

        return covfleet_in_process(*args, timeout=timeout)
    return subprocess.run(covfleet(*args), cwd=REPO, capture_output=True, text=True, timeout=timeout, input=stdin,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})


@contextlib.contextmanager
def teleop(lab, *args: str, stdin=subprocess.PIPE):
    """`covfleet teleop --robot r1 ARGS` as a process (its keys on `stdin`), killed on the way out
    if a check failed before it quit."""
    proc = subprocess.Popen(covfleet("teleop", "--robot", "r1", *args, "--config", cfg(lab)), cwd=REPO,
                            stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def quit_teleop(proc: subprocess.Popen) -> None:
    proc.stdin.write("q")
    proc.stdin.flush()
    assert proc.wait(10) == 0


class Trials:
    """TrialEvents and TrialSummaries seen on the bus."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.events: list[TrialEvent] = []
        self.summaries: list[TrialSummary] = []

    def on_event(self, e, _k) -> None:
        with self.lock:
            self.events.append(e)

    def on_summary(self, s, _k) -> None:
        with self.lock:
            self.summaries.append(s)

    def event(self, trial: str, kind: str) -> TrialEvent | None:
        with self.lock:
            return next((e for e in self.events if e.trial == trial and e.event == kind), None)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    from common.files.lab import load_lab
    from services.lab.labfile import dumps_toml
    from services.lab.up import LoopbackLab

    out = tmp_path_factory.mktemp("session")
    lab = LoopbackLab(out, robots=2, lab_name="session")
    doc = tomllib.loads(lab.lab_path.read_text())
    doc["trial"] = {"autostart": False}  # a real lab's planner: idle until `covfleet trial start`
    lab.lab_path.write_text("# covfleet session tests: the loopback lab as a real lab (no autostart)\n" + dumps_toml(doc))
    lab.lab = load_lab(lab.lab_path)
    lab.watch = FaultWatch()
    lab.trials = Trials()
    try:
        lab.start()
        bus = lab.monitor.bus
        lab.watch.attach(bus, lab.lab.name)
        bus.subscribe(trial_event_key(lab.lab.name), TrialEvent, lab.trials.on_event)
        bus.subscribe(trial_summary_key(lab.lab.name), TrialSummary, lab.trials.on_summary)
        yield lab
    finally:
        close_lab(lab)


def ids(lab) -> list[str]:
    return [r.id for r in lab.lab.robots]


def cfg(lab) -> str:
    return str(lab.lab_path)


def all_stopped(lab, since: float, hold: float = 0.8) -> bool:
    now = time.monotonic()
    return all(max((v for t, v, _ in lab.watch.true_speeds(r, now - hold)), default=1.0) < STOP_V for r in ids(lab)) \
        and now - since >= hold


# ------------------------------------------------------------------------------------ idle
def test_planner_starts_idle_no_robot_moves(lab):
    """A real lab's planner computes and publishes cells, but sends no target: every bridge
    commands zero ("no_target") and no robot moves."""
    t0 = time.monotonic()
    wait_until(lambda: len(lab.watch.snaps_since(t0)) >= 10, 20, "10 coverage snapshots")
    time.sleep(1.5)
    for r in ids(lab):
        cmds = lab.watch.cmds_since(r, t0)
        assert cmds, f"{r}: no command from its bridge"
        # no target ever: only the stops before the target rules (a pose gone stale for a moment
        # on a loaded machine is one of them), and every command zero
        assert {c.reason for _, c in cmds} <= {"no_target", "no_pose", "stale_pose", "clock_offset", "keepalive",
                                               "connect"}, f"{r}: reasons while idle {sorted({c.reason for _, c in cmds})}"
        assert all(c.v == 0 and c.omega == 0 for _, c in cmds), f"{r}: a non-zero command while idle"
        speeds = lab.watch.true_speeds(r, t0)
        assert speeds and max(v for _, v, _ in speeds) < STOP_V, f"{r} moved while the planner was idle"
    reply = run_cli("trial", "state", "--config", cfg(lab))
    assert reply.returncode == 0, reply.stderr
    assert "idle" in reply.stdout


# ------------------------------------------------------------------------------ introspection
def test_topics_lists_keys_types_rates_and_ages(lab):
    res = run_cli("topics", "--config", cfg(lab), "--seconds", "2", "--json")
    assert res.returncode == 0, res.stderr
    rows = {r["key"]: r for r in json.loads(res.stdout)}
    p = f"covfleet/{lab.lab.name}"
    pose = rows[f"{p}/robot/r1/pose"]
    assert pose["type"] == "RobotPose" and 5.0 < pose["rate_hz"] < 40.0, pose
    assert 0 <= pose["stamp_age_s"] < 1.0, pose
    cells = rows[f"{p}/planner/cells"]
    assert cells["type"] == "CoverageSnapshot" and 6.0 < cells["rate_hz"] < 12.0, cells
    assert rows[f"{p}/robot/r2/state"]["type"] == "RobotState"
    assert rows[f"{p}/alive/planner/main"]["type"] == "liveliness"
    assert f"{p}/robot/r1/target" not in rows  # idle: no target on the bus
    text = run_cli("topics", "--config", cfg(lab), "--seconds", "1")
    assert text.returncode == 0 and "KEY" in text.stdout and "RobotPose" in text.stdout, text


def test_echo_once_relative_and_glob(lab):
    res = run_cli("echo", "robot/r1/pose", "--once", "--config", cfg(lab))
    assert res.returncode == 0, res.stderr
    item = json.loads(res.stdout)
    assert item["key"] == f"covfleet/{lab.lab.name}/robot/r1/pose" and item["type"] == "RobotPose"
    assert item["message"]["robot"] == "r1" and math.isfinite(item["message"]["x"])
    res = run_cli("echo", f"covfleet/{lab.lab.name}/robot/*/state", "--json", "--count", "6", "--config", cfg(lab))
    assert res.returncode == 0, res.stderr
    items = [json.loads(line) for line in res.stdout.splitlines()]
    assert len(items) == 6 and {i["message"]["robot"] for i in items} == set(ids(lab))
    pretty = run_cli("echo", "planner/cells", "--count", "1", "--config", cfg(lab))
    assert pretty.returncode == 0 and "CoverageSnapshot" in pretty.stdout and '"Ha"' in pretty.stdout
    # a bad key expression is refused naming it
    bad = run_cli("echo", "robot//pose", "--once", "--config", cfg(lab))
    assert bad.returncode == 2 and "robot//pose" in bad.stderr


def test_hz_measures_the_planner_rate(lab):
    res = run_cli("hz", "planner/cells", "--seconds", "3", "--json", "--config", cfg(lab))
    assert res.returncode == 0, res.stderr
    rows = json.loads(res.stdout[res.stdout.index("["):])
    assert len(rows) == 1
    r = rows[0]
    assert 8.0 < r["rate_hz"] < 11.0, r  # planner.period 0.1 s
    assert r["window"] >= 20 and 0.0 < r["min_s"] <= 0.1 <= r["max_s"] and r["std_s"] < 0.05, r


# ----------------------------------------------------------------------------------- trials
def start_trial(lab, name: str, *extra: str) -> subprocess.CompletedProcess:
    """`covfleet trial start --name NAME`, asked again while the only refusal is a stale pose:
    on a loaded machine the tracker's poses can be late, and arming rightly waits for them."""
    deadline = time.monotonic() + 30.0
    while True:
        res = run_cli("trial", "start", "--name", name, *extra, "--config", cfg(lab))
        stale_only = res.returncode == 1 and all("pose is stale" in part for part in
                                                  res.stderr.split("refused: ", 1)[-1].split(" (--allow")[0].split("; "))
        if not stale_only or time.monotonic() > deadline:
            return res
        time.sleep(1.0)


def set_estop(lab, engaged: bool) -> None:
    lab.monitor.bus.put(estop_key(lab.lab.name), EStop(stamp=now_ns(), engaged=engaged, reason="session test",
                                                        source="test_lab_session"))


def test_arming_refused_while_estop_engaged(lab):
    set_estop(lab, True)
    wait_until(lambda: all((c := lab.watch.last_cmd(r)) is not None and c.reason == "estop" for r in ids(lab)),
               5, "every bridge commanding estop")
    res = run_cli("trial", "start", "--name", "refused", "--config", cfg(lab))
    assert res.returncode == 1, res
    assert "e-stop is engaged" in res.stderr and "release it first" in res.stderr, res.stderr
    set_estop(lab, False)
    wait_until(lambda: all((c := lab.watch.last_cmd(r)) is not None and c.reason != "estop" for r in ids(lab)),
               5, "the bridges leaving estop")
    time.sleep(0.3)
    assert lab.trials.event("refused", "start") is None


def test_unknown_robot_bridge_missing_refuses_unless_allowed(lab):
    """A bridge that is not alive refuses arming (here: r2's bridge stopped), --allow-missing leaves it out."""
    lab.fleet.stop(["bridge-r2"])
    try:
        res = run_cli("trial", "start", "--name", "missing", "--config", cfg(lab))
        assert res.returncode == 1 and "r2: no bridge is alive" in res.stderr, res
    finally:
        lab.start_service("bridge-r2")


def test_trial_start_moves_the_fleet_and_stop_holds_it(lab):
    wait_until(lambda: all(lab.watch.last_cmd(r) is not None and lab.watch.last_cmd(r).reason == "no_target"
                           for r in ids(lab)), 15, "both bridges back and idle")
    res = start_trial(lab, "t1")
    assert res.returncode == 0, res
    assert "running" in res.stdout and "t1" in res.stdout
    start = wait_until(lambda: lab.trials.event("t1", "start"), 3, "the t1 start marker")
    assert sorted(p.robot for p in start.poses) == ids(lab) and start.lab_file.endswith("lab.toml")
    assert "@" in start.who
    t0 = time.monotonic()
    wait_until(lambda: any(lab.watch.true_speed_now(r) > MOVING_V for r in ids(lab)), 10, "a robot moving in t1")
    again = run_cli("trial", "start", "--name", "t1b", "--config", cfg(lab))
    assert again.returncode == 1 and "t1" in again.stderr and "running" in again.stderr
    time.sleep(max(0.0, 6.0 - (time.monotonic() - t0)))
    t_stop = time.monotonic()
    res = run_cli("trial", "stop", "--config", cfg(lab))
    assert res.returncode == 0, res
    assert "holding" in res.stdout
    wait_until(lambda: all_stopped(lab, t_stop), 10, "every robot stopped after trial stop")
    summary = wait_until(lambda: next((s for s in lab.trials.summaries if s.trial == "t1"), None), 3, "t1's summary")
    assert summary.duration > 5.0 and summary.Ha_start is not None and summary.Ha_end is not None
    assert summary.Ha_end > summary.Ha_start, summary
    assert sorted(r.robot for r in summary.robots) == ids(lab)
    counters = service_status(lab, "planner", "main").counters  # the trial's inputs, drained at each period
    assert counters["cmd_received"] > 0 and counters["state_received"] > 0, counters
    assert counters["cmd_channel_full"] == 0 and counters["state_channel_full"] == 0, counters


def homing_report(lab, start) -> str:
    """Each robot's true distance (m) and heading error (rad) from its start pose, its bridge's
    last command reasons, and the planner's trial counters."""
    out = []
    for p in start.poses:
        with lab.watch.lock:
            _, _, x, y, th = lab.watch.truth[p.robot][-1]
        reasons = [c.reason for _, c in lab.watch.cmds_since(p.robot, time.monotonic() - 2.0)]
        out.append(f"{p.robot}: {math.hypot(x - p.x, y - p.y):.3f} m and {wrap_angle(th - p.theta):+.2f} rad off, "
                   f"last reasons {sorted(set(reasons))}")
    counters = service_status(lab, "planner", "main").counters
    return "; ".join(out) + f"; planner {({k: v for k, v in counters.items() if 'home' in k or 'trial' in k})}"


def test_home_brings_robots_back_within_dt(lab):
    start = lab.trials.event("t1", "start")
    assert start is not None
    res = run_cli("trial", "home", "--config", cfg(lab))
    assert res.returncode == 0, res
    try:
        homed = wait_until(lambda: lab.trials.event("t1", "homed"), 60, "every robot homed")
    except AssertionError as exc:  # say where each robot is and what its bridge does
        raise AssertionError(f"{exc}: {homing_report(lab, start)}") from None
    d_t = lab.lab.planner.target_tolerance
    r_max = max(r.uncertainty for r in lab.lab.robots)
    d_theta = 0.05  # rad: the planner's heading_tolerance (PlanSettings)
    home = [e for e in lab.trials.events if e.trial == "t1" and e.event == "home"][-1]
    assert [(q.robot, q.theta) for q in home.poses] == [(p.robot, p.theta) for p in start.poses]  # pose targets
    counters = service_status(lab, "planner", "main").counters
    short = 0
    for p in start.poses:
        seen = next(q for q in homed.poses if q.robot == p.robot)
        # as tracked; a robot the guard held short beside a neighbour is homed where it stands,
        # near its point, and the planner counts and names it
        off = math.hypot(seen.x - p.x, seen.y - p.y)
        assert off <= d_t or (off <= SHORT_RANGE + d_t and p.robot in homed.reason), (p, seen, homed.reason)
        short += off > d_t
        true = lab.watch.true_position(p.robot)
        assert math.hypot(true[0] - p.x, true[1] - p.y) <= max(off, d_t) + r_max, (p, true)  # as it really is
        with lab.watch.lock:
            true_theta = lab.watch.truth[p.robot][-1][4]
        turned = abs(wrap_angle(seen.theta - p.theta)) <= d_theta  # the start heading restored
        print(f"\nhome {p.robot}: heading {seen.theta:+.3f} rad (true {true_theta:+.3f}) for {p.theta:+.3f}")
        if turned:
            assert abs(wrap_angle(true_theta - p.theta)) <= d_theta + 0.1, (p, true_theta)
    # a robot whose turn in place the collision guard stopped (neighbours closer than the bodies'
    # margins) is homed by its point only, and the planner counts it
    assert short <= counters.get("home_points_short", 0), counters
    abandoned = counters.get("home_headings_abandoned", 0) + counters.get("home_points_short", 0)
    assert sum(abs(wrap_angle(next(q for q in homed.poses if q.robot == p.robot).theta - p.theta)) > d_theta
               for p in start.poses) <= abandoned, abandoned
    t = time.monotonic()
    wait_until(lambda: all_stopped(lab, t), 10, "the robots stopped at home")


# ----------------------------------------------------------------------------------- teleop
def facing(lab, robot: str, other: str) -> bool:
    """True when `other` lies ahead of `robot` (in front of its axle), by the simulator's truth."""
    with lab.watch.lock:
        _, _, x, y, th = lab.watch.truth[robot][-1]
        _, _, ox, oy, _ = lab.watch.truth[other][-1]
    return (ox - x) * math.cos(th) + (oy - y) * math.sin(th) > 0


def test_teleop_deadman_stops_the_robot(lab):
    """`covfleet teleop` on a terminal (a pseudo-terminal), arrow-up pressed every 0.1 s: the
    robot drives; then no key for 0.3 s -> the bridge commands zero ("teleop_deadman") and the
    robot's true speed falls below STOP_V within 0.5 s of the dead-man time."""
    import pty

    master, slave = pty.openpty()
    try:
        with teleop(lab, stdin=slave) as proc:
            os.close(slave)
            banner = proc.stderr.readline()
            assert "driving r1" in banner, banner
            time.sleep(0.5)  # the bridge's subscriber matching the client's publisher
            # drive away from r2: homed at its start heading, r1 may face r2 at less than the
            # bodies' margins, and the collision guard rightly holds a drive towards it
            sign = -1.0 if facing(lab, "r1", "r2") else 1.0
            key = b"\x1b[B" if sign < 0 else b"\x1b[A"  # arrow down (reverse) or up
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.5:
                os.write(master, key)
                t_last = time.monotonic()
                time.sleep(0.1)
            moving = [c for t, c in lab.watch.cmds_since("r1", t0) if c.reason == "teleop" and sign * c.v > 0]
            assert moving, f"no teleop command from the bridge: {[c.reason for _, c in lab.watch.cmds_since('r1', t0)][-10:]}"
            assert max(v for _, v, _ in lab.watch.true_speeds("r1", t0)) > MOVING_V, "r1 did not move under teleop"
            time.sleep(1.5)
            t_zero = lab.watch.first_cmd("r1", t_last, {"teleop_deadman"})
            assert t_zero is not None, "no teleop_deadman command"
            assert t_zero - t_last <= 0.3 + 0.2, f"dead-man zero {t_zero - t_last:.3f} s after the last key"
            speeds = lab.watch.true_speeds("r1", t_last + 0.3 + 0.5)
            assert speeds and max(v for _, v, _ in speeds) < STOP_V, \
                f"r1 still moving 0.5 s after the dead-man: {max(v for _, v, _ in speeds):.3f} m/s"
            after = lab.watch.true_speeds("r1", t_last)
            t_still = next((t for t, v, _ in after if v < STOP_V), None)
            print(f"\ndead-man: zero command {t_zero - t_last:.3f} s after the last key, true speed below "
                  f"{STOP_V} m/s {t_still - t_last:.3f} s after it (peak {max(v for _, v, _ in after):.3f} m/s)")
            os.write(master, b"q")
            assert proc.wait(10) == 0, proc.stderr.read()
    finally:
        os.close(master)
    # released: r1 is back on its targets (the hold targets after home; none when run alone)
    wait_until(lambda: (c := lab.watch.last_cmd("r1")) is not None and not c.reason.startswith("teleop"), 5,
               "r1 back on its targets after teleop")


# ----------------------------------------------------------------------------------- health
def test_battery_below_stop_stops_that_robot(lab):
    res = start_trial(lab, "t2")
    assert res.returncode == 0, res
    wait_until(lambda: lab.watch.true_speed_now("r2") > MOVING_V or lab.watch.true_speed_now("r1") > MOVING_V, 10,
               "a robot moving in t2")
    assert "battery 9.5 V" in fault(lab, robot="r2", battery=9.5)
    t_low = time.monotonic()
    t_cmd = wait_until(lambda: lab.watch.first_cmd("r2", t_low, {"battery_low"}), 3, "r2 commanding battery_low")
    assert t_cmd - t_low < 0.5
    wait_until(lambda: any(s.health == "battery_low" for _, s in lab.watch.states_since("r2", t_low)), 3,
               "r2's state saying battery_low")
    time.sleep(1.5)
    speeds = lab.watch.true_speeds("r2", t_low + 1.0)
    assert speeds and max(v for _, v, _ in speeds) < STOP_V, "r2 still moving with a flat battery"
    assert {c.reason for _, c in lab.watch.cmds_since("r2", t_low + 0.5)} <= {"battery_low"}
    st = service_status(lab, "bridge", "r2")
    from services.version import package_version
    assert st.version == package_version()  # every service's status carries the version
    assert st.counters["health_battery_low"] == 1 and st.counters["battery_mv"] == 9500
    assert st.counters["battery_stop_mv"] == 10000  # the emulator's CONFIGpac SHUTDOWNVOLTS
    status = run_cli("status", "--config", cfg(lab))
    assert "battery 9.5 V (LOW: stopped" in status.stdout, status.stdout
    assert "planner/main" in status.stdout and "trial running" in status.stdout, status.stdout
    assert any(c.reason != "battery_low" for _, c in lab.watch.cmds_since("r1", t_low + 0.5))
    # a charged battery lets it go on
    fault(lab, robot="r2", battery=12.6)
    wait_until(lambda: (c := lab.watch.last_cmd("r2")) is not None and c.reason != "battery_low", 3,
               "r2 leaving battery_low")
    res = run_cli("trial", "stop", "--config", cfg(lab))
    assert res.returncode == 0, res
    summary = wait_until(lambda: next((s for s in lab.trials.summaries if s.trial == "t2"), None), 3, "t2's summary")
    r2 = next(r for r in summary.robots if r.robot == "r2")
    assert r2.stops.get("battery_low", 0) >= 1 and r2.min_battery == pytest.approx(9.5), r2



def test_teleop_refused_during_a_trial_unless_take(lab):
    """Teleop during a trial: refused (exit 2, the reason) unless --take, which takes the robot
    out of the trial: the planner holds it (cells say held) while the other goes on."""
    res = start_trial(lab, "t3")
    assert res.returncode == 0, res
    try:
        refused = run_cli("teleop", "--robot", "r1", "--config", cfg(lab), stdin="")
        assert refused.returncode == 2 and "t3" in refused.stderr and "--take" in refused.stderr, refused
        with teleop(lab, "--take") as proc:
            assert "driving r1" in proc.stderr.readline()
            time.sleep(0.5)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.0:
                proc.stdin.write(" ")  # space: zero speed, but the robot is the operator's
                proc.stdin.flush()
                time.sleep(0.1)

            def r1_held() -> bool:
                snaps = lab.watch.snaps_since(t0)
                return bool(snaps) and any(c.robot == "r1" and c.held_because == "teleop" for c in snaps[-1][1].robots)
            wait_until(r1_held, 2, "the planner holding r1 (because of teleop) while it is teleoperated")
            assert any(c.reason == "teleop" for _, c in lab.watch.cmds_since("r1", t0))
            snaps = lab.watch.snaps_since(t0 + 0.5)
            # r2 stays in the trial: never held for teleop (a moment's stale pose on a loaded machine
            # holds it too, for that reason, which the snapshot says)
            r2 = [c for _, s in snaps for c in s.robots if c.robot == "r2"]
            assert len(r2) == len(snaps) and not any(c.held_because == "teleop" for c in r2), "r2 left the trial too"
            assert sum(not c.held for c in r2) >= len(r2) / 2, f"r2 held in {sum(c.held for c in r2)} of {len(r2)} rounds"
            quit_teleop(proc)
        t_q = time.monotonic()
        wait_until(lambda: (s := lab.watch.snaps_since(t_q)) and not any(c.held for c in s[-1][1].robots), 3,
                   "r1 back in the trial after teleop quit")
    finally:  # a failed check must not leave t3 running for the next test
        res = run_cli("trial", "stop", "--config", cfg(lab))
    assert res.returncode == 0, res


def test_stall_and_motors_disabled_stop_the_robot(lab):
    """An obstacle (sim fault: the wheels stall while the robot pushes) under teleop: the SIP's
    stall bits make the bridge command zero ("stalled"); the Motors button off (sim fault):
    zero with "motors_disabled" until it is on again."""
    with teleop(lab) as proc:
        assert "driving r1" in proc.stderr.readline()
        time.sleep(0.5)
        assert "blocked" in fault(lab, robot="r1", stall=3)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            proc.stdin.write("w")
            proc.stdin.flush()
            time.sleep(0.1)
        t_stall = lab.watch.first_cmd("r1", t0, {"stalled"})
        assert t_stall is not None, f"no stalled command: {sorted({c.reason for _, c in lab.watch.cmds_since('r1', t0)})}"
        assert any(s.left_stalled or s.right_stalled for _, s in lab.watch.states_since("r1", t0))
        speeds = lab.watch.true_speeds("r1", t0)
        assert speeds and max(v for _, v, _ in speeds) < MOVING_V, "r1 moved through the obstacle"
        quit_teleop(proc)
    assert "motors off" in fault(lab, robot="r2", motors=0)
    t_off = time.monotonic()
    t_cmd = wait_until(lambda: lab.watch.first_cmd("r2", t_off, {"motors_disabled"}), 3, "r2 motors_disabled")
    assert t_cmd - t_off < 0.25 + 0.5  # the debounce plus a SIP and a command period
    wait_until(lambda: any(s.health == "motors_disabled" for _, s in lab.watch.states_since("r2", t_off)), 3,
               "r2's state saying motors_disabled")
    fault(lab, robot="r2", motors=1)
    t_on = time.monotonic()
    wait_until(lambda: (c := lab.watch.last_cmd("r2")) is not None and c.reason != "motors_disabled"
               and c.stamp > 0 and lab.watch.cmds_since("r2", t_on + 0.3), 3, "r2 leaving motors_disabled")


# --------------------------------------------------------------------------------- recording
def test_recording_has_markers_metadata_and_summaries(lab):
    from common.runs import load_run
    from services.recorder.trial_window import trials_in

    lab.fleet.stop(["planner"])
    lab.fleet.stop(["recorder"])
    run = load_run(lab.out_dir / "run.mcap")
    found = trials_in(run)
    assert set(found) >= {"t1", "t2", "t3"} and "refused" not in found and "missing" not in found
    kinds = [e.event for e in found["t1"]["events"]]
    assert kinds[:2] == ["start", "stop"] and "home" in kinds and "homed" in kinds, kinds
    start = found["t1"]["events"][0]
    assert start.lab_file.endswith("lab.toml") and "@" in start.who and len(start.poses) == 2
    s1 = found["t1"]["summary"]
    assert s1 is not None and s1.Ha_end > s1.Ha_start
    # one covfleet.trial metadata record per trial beside its markers, read with the mcap library
    from mcap.reader import make_reader
    with open(lab.out_dir / "run.mcap", "rb") as f:
        meta = {m.metadata["trial"]: dict(m.metadata) for m in make_reader(f).iter_metadata()
                if m.name == "covfleet.trial"}
    assert set(meta) >= {"t1", "t2", "t3"} and "refused" not in meta, sorted(meta)
    m1, stop1 = meta["t1"], next(e for e in found["t1"]["events"] if e.event == "stop")
    assert (m1["outcome"], int(m1["start_ns"]), int(m1["stop_ns"])) == ("closed", start.stamp, stop1.stamp), m1
    assert m1["scenario"].endswith("lab.toml") and m1["who"] == start.who and m1["robots"] == ",".join(ids(lab)), m1
    assert (float(m1["Ha_start"]), float(m1["Ha_end"])) == (s1.Ha_start, s1.Ha_end), m1
    assert all(m["outcome"] in ("closed", "open") for m in meta.values()), meta
    listed = run_cli("replay", str(lab.out_dir / "run.mcap"), "--list-trials")
    assert listed.returncode == 0 and "trial t1: closed" in listed.stdout and "trial t3:" in listed.stdout, listed

    res = run_cli("analyze", str(lab.out_dir / "run.mcap"), "--trial", "t1", "--json", "--every", "5", timeout=300)
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    assert report["trial"]["name"] == "t1" and report["trial"]["summary"]["trial"] == "t1"
    assert abs(report["duration_s"] - s1.duration) < 1.0, (report["duration_s"], s1.duration)
    assert report["trial"]["metadata"]["outcome"] == "closed"
    whole = run_cli("analyze", str(lab.out_dir / "run.mcap"), "--json", "--every", "5", timeout=300)
    assert whole.returncode == 0 and json.loads(whole.stdout)["duration_s"] > report["duration_s"] + 5
    assert [t["trial"] for t in json.loads(whole.stdout)["trials"]][:3] == ["t1", "t2", "t3"]
    missing = run_cli("analyze", str(lab.out_dir / "run.mcap"), "--trial", "nope")
    assert missing.returncode == 2 and "'nope'" in missing.stderr and "t1" in missing.stderr


# --------------------------------------------------------------------------------- no router
@pytest.mark.parametrize("args", [["topics", "--seconds", "1"], ["echo", "robot/r1/pose", "--once"],
                                  ["hz", "planner/cells", "--seconds", "1"], ["trial", "start"],
                                  ["teleop", "--robot", "r1"]])
def test_no_router_is_a_clear_error_exit_2(tmp_path, args):
    from tests.cli_helpers import covfleet_in_process

    port = free_port()
    lab_file = write_lab(tmp_path, "norouter", port, extra='[[robots]]\nid = "r1"\nmarker = 1\n')
    # in this process (no interpreter start-up per case), but teleop as a process: it owns the terminal
    run = run_cli if args[0] == "teleop" else covfleet_in_process
    res = run(*args, "--config", str(lab_file), timeout=30)
    assert res.returncode == 2, res
    assert f"127.0.0.1:{port}" in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_version():
    res = run_cli("--version")
    from services.version import package_version
    assert res.returncode == 0 and res.stdout.strip() == f"covfleet {package_version()}"


def test_up_monitor_shows_a_robot_that_is_not_healthy():
    """`covfleet up`'s progress line adds the health of a robot that is not ok (fed as the
    monitor's subscriber would be)."""
    import threading as _threading

    from services.lab.monitor import Monitor

    m = Monitor.__new__(Monitor)  # its state without a bus: the line is what is tested
    m.lock, m._snapshot, m.converged_since, m.alive, m._contacts = _threading.Lock(), None, None, set(), 0
    m._reasons, m._health, m._drained = {"r1": "battery_low", "r2": "drive"}, {}, []
    m._on_state(RobotState(stamp=now_ns(), robot="r1", battery=9.5, health="battery_low"), "")
    m._on_state(RobotState(stamp=now_ns(), robot="r2", battery=12.5, health="ok"), "")
    line = m.line(3.0)
    assert "r1 battery_low" in line and "[battery_low 9.5 V]" in line and "12.5" not in line, line
    m._on_state(RobotState(stamp=now_ns(), robot="r1", battery=11.5, health="ok"), "")
    assert "[" not in m.line(3.0)
