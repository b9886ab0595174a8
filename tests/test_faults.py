"""Faults in the loopback lab (issue 7, "Faults"): every fault ends with the robots stopped or
still covering safely, each with a measured bound.

One lab (3 emulated robots, real router, recorder, sim, tracker, bridges and planner as separate
processes on 127.0.0.1) is shared by the tests of this module, in file order: the faults that
need robots in motion (e-stop, killed bridge) come first, while the robots still travel to their
first targets (the bridge's v_max is lowered so that lasts; the killed bridge first, so its
robot is left far from where the others' coverage wants it and has to move when it rejoins), the destructive one (kill -9 of the
recorder) last. Each test first waits until the lab is healthy again, so one failure does not
hide the others' results.

How "the robot stops" is measured: from the simulator's TRUE poses (sim/truth, 50 Hz, what the
robot really does, independent of what the bridge believes), speeds over >= 0.1 s windows; a
robot whose marker is hidden is absent from sim/truth (that is how the synthetic camera is told
not to see it), so there its own wheel speeds (RobotState, from the SIPs) are used. Every time is
the test's receive time (monotonic s): a bound measured here includes the bus delay to the test,
so it is conservative.
"""
from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections import defaultdict
from pathlib import Path

import pytest

from lab_helpers import close_lab
from common.wire.keys import all_robots_key, alive_all, cells_key, estop_key, status_key, truth_key
from common.wire.messages import CoverageSnapshot, EStop, RobotState, TruePoses, WheelCommand, now_ns

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

NORMAL = {"drive", "arrived", "region"}   # reasons of a robot under normal control
STOP_V = 0.005                            # m/s: below this a robot counts as stopped
STOP_W = 0.03                             # rad/s
MOVING_V = 0.02                           # m/s: above this a robot counts as moving
SLOW_V_MAX = 0.1                          # m/s: bridge speed limit of this module's lab
# m: with the experiment's R = 0.3 three disks fit in Ω without overlap, H_a reaches 100 % within
# seconds and a robot left out or put back changes nobody's optimum; with R = 0.45 the disks must
# overlap, so the others really spread into a held robot's area and it must move when it rejoins.
SENSING_RADIUS = 0.45


# ----------------------------------------------------------------------------- observation
class FaultWatch:
    """What the lab does, as time series fed from the bus (or from an observer's JSON lines).

    All times are time.monotonic() at reception (s)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.cmds: dict[str, list[tuple[float, WheelCommand]]] = defaultdict(list)
        self.states: dict[str, list[tuple[float, RobotState]]] = defaultdict(list)
        self.truth: dict[str, list[tuple[float, float, float, float, float]]] = defaultdict(list)  # t, stamp, x, y, th
        self.snaps: list[tuple[float, CoverageSnapshot]] = []
        self.alive: list[tuple[float, str, bool]] = []

    # -- feeding -----------------------------------------------------------------
    def on_cmd(self, cmd: WheelCommand, _key: str = "", t: float | None = None) -> None:
        with self.lock:
            self.cmds[cmd.robot].append((time.monotonic() if t is None else t, cmd))

    def on_state(self, st: RobotState, _key: str = "", t: float | None = None) -> None:
        with self.lock:
            self.states[st.robot].append((time.monotonic() if t is None else t, st))

    def on_truth(self, msg: TruePoses, _key: str = "", t: float | None = None) -> None:
        t = time.monotonic() if t is None else t
        with self.lock:
            for p in msg.poses:
                self.truth[p.robot].append((t, msg.stamp / 1e9, p.x, p.y, p.theta))

    def on_snapshot(self, snap: CoverageSnapshot, _key: str = "", t: float | None = None) -> None:
        with self.lock:
            self.snaps.append((time.monotonic() if t is None else t, snap))

    def on_alive(self, key: str, alive: bool, t: float | None = None) -> None:
        with self.lock:
            self.alive.append((time.monotonic() if t is None else t, key, alive))

    def attach(self, bus, lab_name: str) -> None:
        """Subscribe to the lab's cmd, state, truth, snapshots and liveliness on `bus`."""
        bus.subscribe(all_robots_key(lab_name, "cmd"), WheelCommand, self.on_cmd)
        bus.subscribe(all_robots_key(lab_name, "state"), RobotState, self.on_state)
        bus.subscribe(truth_key(lab_name), TruePoses, self.on_truth)
        bus.subscribe(cells_key(lab_name), CoverageSnapshot, self.on_snapshot)
        bus.subscribe_alive(alive_all(lab_name), self.on_alive)

    # -- queries -----------------------------------------------------------------
    def cmds_since(self, robot: str, t0: float, t1: float = math.inf) -> list[tuple[float, WheelCommand]]:
        with self.lock:
            return [(t, c) for t, c in self.cmds[robot] if t0 <= t < t1]

    def last_cmd(self, robot: str) -> WheelCommand | None:
        with self.lock:
            return self.cmds[robot][-1][1] if self.cmds[robot] else None

    def first_cmd(self, robot: str, t0: float, reasons: set[str]) -> float | None:
        """Receive time of the first cmd of `robot` at or after t0 whose reason is in `reasons`."""
        for t, c in self.cmds_since(robot, t0):
            if c.reason in reasons:
                return t
        return None

    def states_since(self, robot: str, t0: float, t1: float = math.inf) -> list[tuple[float, RobotState]]:
        with self.lock:
            return [(t, s) for t, s in self.states[robot] if t0 <= t < t1]

    def snaps_since(self, t0: float, t1: float = math.inf) -> list[tuple[float, CoverageSnapshot]]:
        with self.lock:
            return [(t, s) for t, s in self.snaps if t0 <= t < t1]

    def true_speeds(self, robot: str, t0: float, t1: float = math.inf,
                    window: float = 0.1) -> list[tuple[float, float, float]]:
        """(t, v m/s, |ω| rad/s) of the robot's true motion, each over >= `window` s of sim time."""
        with self.lock:
            samples = [s for s in self.truth[robot] if t0 <= s[0] < t1]
        out = []
        j = 0
        for i in range(1, len(samples)):
            while j < i and samples[i][1] - samples[j + 1][1] >= window:
                j += 1
            a, b = samples[j], samples[i]
            dt = b[1] - a[1]
            if dt < window * 0.99:
                continue
            dth = math.atan2(math.sin(b[4] - a[4]), math.cos(b[4] - a[4]))
            out.append((b[0], math.hypot(b[2] - a[2], b[3] - a[3]) / dt, abs(dth) / dt))
        return out

    def true_speed_now(self, robot: str, span: float = 0.4) -> float:
        sp = self.true_speeds(robot, time.monotonic() - span)
        return max((v for _, v, _ in sp), default=0.0)

    def true_position(self, robot: str, at: float | None = None) -> tuple[float, float] | None:
        with self.lock:
            samples = self.truth[robot] if at is None else [s for s in self.truth[robot] if s[0] <= at]
            return (samples[-1][2], samples[-1][3]) if samples else None

    def stopped_since(self, robot: str, t0: float, t1: float, hold: float = 0.8) -> float | None:
        """First time >= t0 from which the robot's TRUE speed stays below the stop thresholds
        until t1 (which must be at least `hold` s later); None if it never does."""
        sp = self.true_speeds(robot, t0, t1)
        if not sp or sp[-1][0] - sp[0][0] < hold:
            return None
        start = None
        for t, v, w in sp:
            if v < STOP_V and w < STOP_W:
                start = t if start is None else start
            else:
                start = None
        return start if start is not None and sp[-1][0] - start >= hold * 0.5 else None

    def wheels_stopped(self, robot: str, t0: float, t1: float) -> bool:
        """The robot's own SIP wheel speeds were zero in every state received in [t0, t1)."""
        states = self.states_since(robot, t0, t1)
        return bool(states) and all(abs(s.left_speed) < 1e-3 and abs(s.right_speed) < 1e-3 for _, s in states)


def wait_until(predicate, timeout: float, what: str, poll: float = 0.02):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


# ----------------------------------------------------------------------------- the lab
def slow_lab_file(path: Path, *, bridge: dict | None = None, network: dict | None = None,
                  recorder: dict | None = None) -> None:
    """Rewrite a generated lab file with some sections' values changed (the file stays the lab's)."""
    from services.lab.labfile import dumps_toml

    doc = tomllib.loads(path.read_text())
    for name, extra in (("bridge", bridge), ("network", network), ("recorder", recorder)):
        if extra:
            doc[name] = {**doc.get(name, {}), **extra}
    path.write_text("# covfleet fault tests: the loopback lab with changed sections\n" + dumps_toml(doc))


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    from common.files.lab import load_lab
    from services.lab.up import LoopbackLab

    out = tmp_path_factory.mktemp("faults")
    lab = LoopbackLab(out, robots=3, lab_name="faults", sensing_radius=SENSING_RADIUS)
    slow_lab_file(lab.lab_path, bridge={"v_max": SLOW_V_MAX})
    lab.lab = load_lab(lab.lab_path)
    lab.watch = FaultWatch()
    try:
        lab.start()
        lab.watch.attach(lab.monitor.bus, lab.lab.name)
        yield lab
    finally:
        close_lab(lab)


def robot_ids(lab) -> list[str]:
    return [r.id for r in lab.lab.robots]


def fault(lab, **params) -> str:
    """Ask the sim's fault queryable (robot=..;hide=.. etc.); returns its answer, raises on error."""
    key = status_key(lab.lab.name, "sim", "main").rsplit("/", 1)[0] + "/fault"
    selector = key + "?" + ";".join(f"{k}={v}" for k, v in params.items())
    replies = list(lab.monitor.bus.session.get(selector, timeout=3.0))
    assert replies, f"no reply from {key}"
    r = replies[0]
    if r.ok is None:
        raise AssertionError(f"fault {params}: {r.err.payload.to_string()}")
    return r.ok.payload.to_string()


def service_status(lab, service: str, instance: str = "main"):
    got = lab.monitor.bus.query_status(status_key(lab.lab.name, service, instance), timeout=3.0)
    assert got, f"no status from {service}/{instance}"
    return got[0]


def healthy(lab, robots=None, timeout: float = 20.0) -> None:
    """Wait until every service runs and each robot's latest cmd is a normal one."""
    robots = robots or robot_ids(lab)

    def ok() -> bool:
        lab.fleet.check()
        return all((c := lab.watch.last_cmd(r)) is not None and c.reason in NORMAL for r in robots)
    wait_until(ok, timeout, "every robot under normal control")


def kill9(lab, name: str) -> float:
    """SIGKILL one service; returns the monotonic time of the kill."""
    p = lab.fleet.get(name)
    t = time.monotonic()
    p.popen.send_signal(signal.SIGKILL)
    p.popen.wait(10)
    return t


# ----------------------------------------------------------------------------- faults with motion
def test_killed_bridge_robot_stops_planner_holds_it_and_it_rejoins(lab):
    watch, ids = lab.watch, robot_ids(lab)
    healthy(lab)
    victim = wait_until(lambda: max(ids, key=watch.true_speed_now) if max(map(watch.true_speed_now, ids)) > MOVING_V
                        else None, 15, "a robot in motion")
    others = [r for r in ids if r != victim]
    v_before = watch.true_speed_now(victim)

    t_kill = kill9(lab, f"bridge-{victim}")
    time.sleep(4.0)
    t_end = time.monotonic()
    stop = watch.stopped_since(victim, t_kill, t_end)
    assert stop is not None, f"{victim} still moving 4 s after its bridge was killed"
    print(f"\nkill -9 bridge-{victim} (at {v_before:.3f} m/s): robot truly stopped after {stop - t_kill:.2f} s")
    assert stop - t_kill <= 2.5

    gone = next((t for t, key, up in watch.alive if t >= t_kill and not up and key.endswith(f"bridge/{victim}")),
                None)
    assert gone is not None, f"bridge/{victim}'s liveliness token outlived the process"
    print(f"  its liveliness token went {gone - t_kill:.2f} s after the kill")
    snaps = watch.snaps_since(t_kill, t_end)
    held_at = next((t for t, s in snaps if any(c.robot == victim and c.held for c in s.robots)), None)
    assert held_at is not None, f"the planner never held {victim}"
    print(f"  planner held {victim} {held_at - t_kill:.2f} s after the kill")
    assert held_at - t_kill <= 2.0
    later = [s for t, s in snaps if t > held_at]
    assert len(later) >= 15, f"the planner published only {len(later)} snapshots in the last {t_end - held_at:.1f} s"
    for s in later:
        state = {c.robot: c.held for c in s.robots}
        assert state.get(victim) is True and all(state.get(o) is False for o in others), state
        assert s.Ha > 0
    for o in others:  # the others keep being driven normally, none stopped by the fault
        reasons = {c.reason for _, c in watch.cmds_since(o, t_kill, t_end)}
        assert reasons <= NORMAL, f"{o}: {reasons}"
    spread = {o: math.dist(watch.true_position(o, held_at), watch.true_position(o, t_end)) for o in others}
    print("  the others kept covering, moved " + ", ".join(f"{o} {d * 100:.1f} cm" for o, d in spread.items()))
    assert max(spread.values()) >= 0.02, f"the others did not move into the held robot's area: {spread}"

    t_restart = time.monotonic()
    lab.start_service(f"bridge-{victim}")
    wait_until(lambda: any(t > t_restart and not any(c.robot == victim and c.held for c in s.robots)
                           and len(s.robots) == len(ids) for t, s in watch.snaps_since(t_restart)),
               10, f"the planner taking {victim} back")
    healthy(lab, timeout=10)
    p0 = watch.true_position(victim)
    wait_until(lambda: math.dist(p0, watch.true_position(victim)) > 0.02, 15, f"{victim} moving 2 cm again")
    print(f"  {victim} rejoined; cmd reasons since: "
          f"{sorted({c.reason for _, c in watch.cmds_since(victim, t_restart)})}, from {p0} to "
          f"{watch.true_position(victim)}")


def test_estop_stops_every_robot_within_0_2_s_until_released(lab):
    watch, ids = lab.watch, robot_ids(lab)
    healthy(lab)
    wait_until(lambda: any(watch.true_speed_now(r) > MOVING_V for r in ids), 15, "a robot in motion")
    moving = [r for r in ids if watch.true_speed_now(r) > MOVING_V]

    t0 = time.monotonic()
    lab.monitor.bus.put(estop_key(lab.lab.name), EStop(stamp=now_ns(), engaged=True, reason="fault test",
                                                      source="test_faults"))
    first = {r: wait_until(lambda r=r: watch.first_cmd(r, t0, {"estop"}), 2.0, f"{r} estop cmd") for r in ids}
    delays = {r: first[r] - t0 for r in ids}
    print("\ne-stop -> estop cmd: " + ", ".join(f"{r} {d * 1e3:.0f} ms" for r, d in delays.items()))
    assert max(delays.values()) <= 0.2, delays

    time.sleep(2.5)
    t_hold = time.monotonic()
    for r in ids:
        after = watch.cmds_since(r, first[r], t_hold)
        assert len(after) >= 10, f"{r}: only {len(after)} commands while e-stopped (keep-alives expected)"
        bad = [c for _, c in after if c.reason != "estop" or c.v != 0.0 or c.omega != 0.0]
        assert not bad, f"{r} commanded motion while e-stopped: {bad[:3]}"
    for r in moving:
        stop = watch.stopped_since(r, t0, t_hold)
        assert stop is not None, f"{r} still moving 2.5 s after the e-stop"
        print(f"  {r} truly stopped {stop - t0:.2f} s after the e-stop")
        assert stop - t0 <= 1.0

    # released the way an operator does it: `covfleet estop --release` (a process of its own)
    t_rel = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "services.cli", "estop", "--release", "--config", str(lab.lab_path)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    for r in ids:
        wait_until(lambda r=r: watch.first_cmd(r, t_rel, NORMAL), 2.0, f"{r} back under normal control")
    wait_until(lambda: any(watch.true_speed_now(r) > MOVING_V for r in moving), 5.0,
               "a stopped robot moving again after the release")


# ----------------------------------------------------------------------------- faults at any time
def test_hidden_marker_stops_that_robot_only_and_it_resumes(lab):
    watch, ids = lab.watch, robot_ids(lab)
    healthy(lab)
    victim, others = ids[1], [r for r in ids if r != ids[1]]
    t0 = time.monotonic()
    fault(lab, robot=victim, hide=2)
    t_stale = wait_until(lambda: watch.first_cmd(victim, t0, {"stale_pose"}), 2.0, f"{victim} stale_pose")
    print(f"\nmarker of {victim} hidden: stale_pose cmd after {t_stale - t0:.2f} s")
    # tracker coasts 0.3 s, then the pose ages past the bridge's 0.5 s timeout
    assert t_stale - t0 <= 1.2
    time.sleep(max(0.0, t0 + 2.0 - time.monotonic()))
    t_seen = time.monotonic()
    during = watch.cmds_since(victim, t_stale, t0 + 2.0)
    assert during and all(c.reason == "stale_pose" and c.v == 0 and c.omega == 0 for _, c in during)
    assert watch.wheels_stopped(victim, t_stale + 0.5, t0 + 2.0), "its wheels kept turning while it was unseen"
    for o in others:
        reasons = {c.reason for _, c in watch.cmds_since(o, t0, t_seen)}
        assert reasons <= NORMAL, f"{o} was disturbed by {victim}'s hidden marker: {reasons}"
    held = [s for t, s in watch.snaps_since(t_stale + 0.3, t0 + 2.0)]
    assert held and all(any(c.robot == victim and c.held for c in s.robots) for s in held)
    t_back = wait_until(lambda: watch.first_cmd(victim, t_seen, NORMAL), 3.0, f"{victim} resuming")
    print(f"  seen again: normal control after {t_back - t_seen:.2f} s")
    wait_until(lambda: any(not c.held for _, s in watch.snaps_since(t_seen) for c in s.robots if c.robot == victim),
               3.0, f"the planner taking {victim} back")


def test_corrupted_serial_bytes_are_counted_and_driving_goes_on(lab):
    watch, ids = lab.watch, robot_ids(lab)
    healthy(lab)
    victim = ids[0]
    before = service_status(lab, "bridge", victim).counters
    t0 = time.monotonic()
    fault(lab, robot=victim, corrupt=0.01)
    try:
        time.sleep(6.0)
    finally:
        fault(lab, robot=victim, corrupt=0)
    t1 = time.monotonic()
    after = service_status(lab, "bridge", victim).counters
    errors = {k: after[k] - before.get(k, 0) for k in ("link_bad_checksums", "link_garbage_bytes")}
    states = watch.states_since(victim, t0, t1 + 0.5)
    print(f"\n1 % corrupted bytes for 6 s on {victim}: {errors}, "
          f"commands {after['commands'] - before['commands']}, state.bad_packets "
          f"{states[0][1].bad_packets} -> {states[-1][1].bad_packets}")
    assert sum(errors.values()) > 0, "no serial error was counted"
    assert states[-1][1].bad_packets > states[0][1].bad_packets or errors["link_garbage_bytes"] > 0
    assert after["link_link_losses"] == before["link_link_losses"], "the link was dropped by 1 % noise"
    assert all(s.link == "up" for _, s in states)
    assert after["commands"] - before["commands"] >= 40, "the bridge stopped commanding"
    reasons = {c.reason for _, c in watch.cmds_since(victim, t0, t1)}
    assert reasons <= NORMAL, reasons


def test_silent_robot_link_lost_then_reconnect_with_zero_first(lab):
    watch, ids = lab.watch, robot_ids(lab)
    healthy(lab)
    victim = ids[2]
    t0 = time.monotonic()
    fault(lab, robot=victim, silent=3)
    t_lost = wait_until(lambda: watch.first_cmd(victim, t0, {"link_lost"}), 3.0, f"{victim} link_lost")
    print(f"\n{victim} silent: link_lost after {t_lost - t0:.2f} s")
    assert t_lost - t0 <= 1.6  # no SIP for sip_timeout (1 s) + one read/keep-alive cycle
    wait_until(lambda: any(s.link == "lost" for _, s in watch.states_since(victim, t_lost)), 2.0,
               "state link 'lost'")
    t_conn = wait_until(lambda: watch.first_cmd(victim, t_lost, {"connect"}), 6.0, f"{victim} reconnect")
    # nothing reaches the silent robot: its own watchdog (2 s) must have stopped it
    stop = watch.stopped_since(victim, t0, t0 + 3.0)
    assert stop is not None and stop - t0 <= 2.5, f"{victim} moved on while silent (stopped at {stop})"
    print(f"  reconnected {t_conn - t0:.2f} s after the silence began")
    assert t_conn - t0 >= 2.5, "reconnected while the robot was still silent"
    timed = watch.cmds_since(victim, t_lost)
    seq = [c for _, c in timed]
    first_connect = next(i for i, c in enumerate(seq) if c.reason == "connect")
    assert seq[first_connect].v == 0 and seq[first_connect].omega == 0
    # one command may race the detection (computed and written while the reader thread declared
    # the loss); after one bridge period every command must be zero until the reconnect
    lost_stamp = next(c.stamp for c in seq if c.reason == "link_lost")
    moving = [(round(t - t_lost, 3), c.reason, c.v, c.omega) for t, c in timed[:first_connect]
              if (c.v or c.omega) and c.stamp > lost_stamp + 0.1e9]
    assert not moving, f"motion commanded while the link was lost: {moving}"
    wait_until(lambda: any(s.link == "up" for _, s in watch.states_since(victim, t_conn)), 2.0, "state link 'up'")
    healthy(lab, timeout=5)
    st = watch.states_since(victim, t_conn)[-1][1]
    assert st.reconnects >= 1


# ----------------------------------------------------------------------------- killed services
def _all_zero_within(lab, t_kill: float, reason: str, bound: float,
                     still: dict[str, float] | None = None) -> dict[str, float]:
    watch, ids = lab.watch, robot_ids(lab)
    first = {r: wait_until(lambda r=r: watch.first_cmd(r, t_kill, {reason}), bound + 2.0, f"{r} {reason}")
             for r in ids}
    delays = {r: t - t_kill for r, t in first.items()}
    time.sleep(1.0)
    for r in ids:  # and the robots really stand still (true poses) soon after the zero command
        stop = watch.stopped_since(r, t_kill, time.monotonic())
        assert stop is not None and stop - first[r] <= 0.5, f"{r} still moving after {reason} (stopped at {stop})"
        if still is not None:
            still[r] = stop - t_kill
    for r in ids:
        after = watch.cmds_since(r, first[r])
        assert after and all(c.reason == reason and c.v == 0 and c.omega == 0 for _, c in after), \
            f"{r} commanded motion after {reason}: {[c for _, c in after if c.reason != reason][:3]}"
    return delays


def test_killed_planner_every_bridge_zero_within_1_s_and_restart_resumes(lab):
    healthy(lab)
    t_kill = kill9(lab, "planner")
    still: dict[str, float] = {}
    delays = _all_zero_within(lab, t_kill, "stale_target", 1.0, still)
    print("\nkill -9 planner -> stale_target: " + ", ".join(f"{r} {d:.2f} s" for r, d in delays.items())
          + "; truly still (sim/truth): " + ", ".join(f"{r} {d:.2f} s" for r, d in still.items()))
    # target_timeout 0.5 s + the newest target's age at the kill (<= one 0.1 s period) + one
    # bridge tick to notice, then braking from at most decel * stop_margin: truly still within
    # bridge.stop_bound (1 s, issue 10)
    assert max(delays.values()) <= 0.8, delays
    assert max(still.values()) <= 1.0, still
    t_restart = time.monotonic()
    lab.start_service("planner")
    wait_until(lambda: len(lab.watch.snaps_since(t_restart)) >= 5, 10, "snapshots from the new planner")
    healthy(lab, timeout=10)


def test_killed_tracker_every_bridge_zero_within_1_s_and_restart_resumes(lab):
    healthy(lab)
    t_kill = kill9(lab, "tracker")
    delays = _all_zero_within(lab, t_kill, "stale_pose", 1.0)
    print("\nkill -9 tracker -> stale_pose: " + ", ".join(f"{r} {d:.2f} s" for r, d in delays.items()))
    assert max(delays.values()) <= 1.0, delays
    snaps = lab.watch.snaps_since(t_kill + 1.0)
    assert snaps and all(all(c.held for c in s.robots) for _, s in snaps), "planner kept planning on stale poses"
    lab.start_service("tracker")
    healthy(lab, timeout=15)


# ----------------------------------------------------------------------------- the recorder (last)
def test_killed_recorder_file_recoverable_up_to_last_flush(lab):
    from common.runs import load_run

    healthy(lab)
    time.sleep(3.0)  # let it record a few flush periods of normal traffic
    part = lab.out_dir / "run.mcap.part"
    assert part.exists()
    t_kill_wall = time.time_ns()
    t_kill = kill9(lab, "recorder")
    size = part.stat().st_size
    run_mcap = lab.out_dir / "run.mcap"
    done = subprocess.run([sys.executable, "-m", "services.cli", "recover", str(part), str(run_mcap)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert part.exists() and part.stat().st_size == size, "recover changed or removed its source"
    from mcap.reader import make_reader
    with open(run_mcap, "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages()]
    lost = (t_kill_wall - max(times)) / 1e9
    print(f"\nkill -9 recorder: {done.stdout.strip()}\n  newest message {lost:.2f} s before the kill")
    assert lost <= 2.0
    run = load_run(run_mcap)  # the salvaged file opens with the seeking reader
    recorded = {s.stamp for s in run.snapshots}
    seen_before = {s.stamp for t, s in lab.watch.snaps_since(0, t_kill - 2.0)}
    missing = seen_before - recorded
    assert not missing, f"{len(missing)} snapshots published > 2 s before the kill are not in the file"
