"""Time and trust (issue 10, points 1, 3, 4, 5) against the real loopback lab.

One lab (3 emulated robots; router, recorder, sim, tracker, bridges and planner as separate
processes on 127.0.0.1, scouting off) in continuous mode is shared by the module. A rogue Zenoh
client (its own session on the lab's router, like any other computer of the lab) sends what the
issue's outside test sent. Everything is judged from the simulator's TRUE poses (sim/truth), the
bridges' commands and status, and at the end from the recording read back with the mcap library.
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time

import pytest

from common.bus import open_bus
from common.wire.keys import estop_key, pose_key, status_key, target_key
from common.wire.messages import STAMP_MIN, EStop, RobotPose, Target, encode, encoding_of, now_ns
from lab_helpers import close_lab
from test_faults import MOVING_V, NORMAL, SENSING_RADIUS, FaultWatch, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

FAR = 10**15          # ns ahead: the rogue stamp (11.6 days)
SHIFT = 2.0           # s: the tracker's clock runs this much ahead, the planner's this much behind
FLOOD_RATE = 10_000   # messages/s


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    from services.lab.up import LoopbackLab

    out = tmp_path_factory.mktemp("trust")
    lab = LoopbackLab(out, robots=3, lab_name="trust", mode="continuous", sensing_radius=SENSING_RADIUS)
    lab.watch = FaultWatch()
    # the lab starts with the tracker's clock SHIFT s ahead and the planner's SHIFT s behind
    lab.shifts = {"tracker": +SHIFT, "planner": -SHIFT}
    start = lab.fleet.start

    def start_shifted(name, *args):
        saved = lab.fleet.env
        if lab.shifts.get(name):
            lab.fleet.env = {**saved, "COVFLEET_TEST_CLOCK_OFFSET": str(lab.shifts[name])}
        try:
            return start(name, *args)
        finally:
            lab.fleet.env = saved
    lab.fleet.start = start_shifted
    try:
        lab.start()
        lab.watch.attach(lab.monitor.bus, lab.lab.name)
        lab.rogue = open_bus(lab.lab, retry_for=10.0)  # an independent client on the lab's router
        yield lab
    finally:
        if getattr(lab, "rogue", None) is not None:
            lab.rogue.close()
        close_lab(lab, all_ended=False)


def ids(lab) -> list[str]:
    return [r.id for r in lab.lab.robots]


def status(lab, service: str, instance: str = "main") -> dict[str, int]:
    got = lab.monitor.bus.query_status(status_key(lab.lab.name, service, instance), timeout=3.0)
    assert got, f"no status from {service}/{instance}"
    return dict(got[0].counters)


def healthy(lab, timeout: float = 30.0) -> None:
    def ok() -> bool:
        lab.fleet.check()
        return all((c := lab.watch.last_cmd(r)) is not None and c.reason in NORMAL for r in ids(lab))
    try:
        wait_until(ok, timeout, "every robot under normal control")
    except AssertionError as exc:   # say which robot was not, and why
        last = {r: getattr(lab.watch.last_cmd(r), "reason", None) for r in ids(lab)}
        raise AssertionError(f"{exc}; their last command reasons: {last}") from None


def restart(lab, name: str, shift: float = 0.0) -> None:
    """(Re)start one service, its wall clock shifted by `shift` s (the test-only setting)."""
    p = next((p for p in lab.fleet.procs if p.name == name), None)
    if p is not None and p.popen.poll() is None:
        lab.fleet.stop([name])
    lab.shifts[name] = shift
    lab.start_service(name)


def stir(lab) -> None:
    """Make the robots move again: the planner restarted with another sensing radius has
    another optimum (the lab file is only read at start, so nothing else changes)."""
    import tomllib

    from services.lab.labfile import dumps_toml

    doc = tomllib.loads(lab.lab_path.read_text())
    radius = 0.6 if doc["robots"][0].get("sensing_radius", SENSING_RADIUS) != 0.6 else SENSING_RADIUS
    for r in doc["robots"]:
        r["sensing_radius"] = radius
    lab.lab_path.write_text(dumps_toml(doc))
    restart(lab, "planner")
    wait_until(lambda: any(lab.watch.true_speed_now(r) > MOVING_V for r in ids(lab)), 20, "a robot in motion")


def kill9(lab, name: str) -> float:
    p = lab.fleet.get(name)
    t = time.monotonic()
    p.popen.kill()
    p.popen.wait(10)
    return t


def put(lab, key: str, msg) -> None:
    lab.rogue.session.put(key, encode(msg), encoding=encoding_of(msg))


def cli_engage_stamp(lab, robot: str, t0: float) -> int | None:
    """The stamp (its sender's clock, ns) of the engage that latched `robot`'s e-stop, from its
    bridge's state since t0 (monotonic s); None until the bridge has reported one."""
    for _, st in reversed(lab.watch.states_since(robot, t0)):
        for v in st.estops:
            if v.engaged and v.refused is None and v.source.startswith("cli"):
                return v.estop_stamp
    return None


def true_pose(lab, robot: str) -> tuple[float, float, float]:
    with lab.watch.lock:
        _, _, x, y, th = lab.watch.truth[robot][-1]
    return x, y, th


def rogue_pose(lab, robot: str, stamp: int, x: float, y: float) -> RobotPose:
    return RobotPose(stamp=stamp, seq=1, robot=robot, x=x, y=y, theta=0.0, uncertainty=0.032,
                     marker=lab.lab.robot(robot).marker)


# ----------------------------------------------------------------------------- 1. clocks ±2 s
def test_shifted_clocks_no_false_stop_and_no_driving_on_a_pose_truly_older_than_0_5_s(lab):
    """Tracker +2 s, planner -2 s from the start (bridges on true time): the robots drive to
    their first positions with no false stop, when the camera freezes no drive command uses a
    pose truly older than 0.5 s, and the bridges and `covfleet status` see both offsets."""
    watch = lab.watch
    t0 = time.monotonic()
    healthy(lab)
    t_healthy = next(t for t, c in watch.cmds_since("r1", t0) if c.reason in NORMAL)
    time.sleep(1.5)
    t_kill = kill9(lab, "tracker")  # the camera freezes while the robots travel
    try:
        shift_ns = int(SHIFT * 1e9)
        print()
        for r in ids(lab):
            cmds = watch.cmds_since(r, t_healthy + 0.5, t_kill)
            reasons = {c.reason for _, c in cmds}
            # a stop is false unless its pose was truly older than the pose rule allows (a loaded
            # machine's tracker does fall behind now and then): judged by the true clock
            stops = [(c.stamp - (c.pose_stamp - shift_ns)) / 1e9 for _, c in cmds
                     if c.reason == "stale_pose" and c.pose_stamp is not None]
            false = [c.reason for _, c in cmds if c.reason not in NORMAL and c.reason != "stale_pose"]
            print(f"  {r}: {len(cmds)} cmds under shifted clocks, reasons {sorted(reasons)}"
                  + (f"; stale_pose with true pose ages {min(stops):.3f}..{max(stops):.3f} s" if stops else ""))
            assert not false, f"{r}: false stops with shifted clocks: {false}"
            assert all(a >= 0.45 - 0.01 for a in stops), f"{r}: stale_pose on a pose truly only {min(stops):.3f} s old"
        drives = [c for r in ids(lab) for _, c in watch.cmds_since(r, t_kill - 1.0) if c.reason == "drive"]
        assert drives, "no robot was driving when the camera froze (nothing to judge)"
        wait_until(lambda: all(watch.first_cmd(r, t_kill, {"stale_pose"}) for r in ids(lab)), 3.0, "stale_pose everywhere")
        time.sleep(0.5)
        worst = 0.0
        for r in ids(lab):
            for _, c in watch.cmds_since(r, t_healthy):
                if c.reason == "drive" and c.pose_stamp is not None:
                    true_age = (c.stamp - (c.pose_stamp - shift_ns)) / 1e9  # bridges run on true time
                    worst = max(worst, true_age)
                    assert true_age <= 0.5, f"{r} drove on a pose truly {true_age:.3f} s old"
            first = watch.first_cmd(r, t_kill, {"stale_pose"})
            print(f"  {r}: stale_pose {first - t_kill:.2f} s after the camera froze")
        print(f"  oldest pose (true age) of any drive command: {worst:.3f} s ({len(drives)} drive commands in the "
              f"last second before the freeze)")

        restart(lab, "tracker", +SHIFT)
        healthy(lab)
        # each service's offset, as `covfleet status` sees it, and its warning
        res = subprocess.run([sys.executable, "-m", "services.cli", "status", "--config", str(lab.lab_path), "--json",
                              "--timeout", "2"], capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stderr
        doc = json.loads(res.stdout)
        offs = {(s["service"], s["instance"]): (s.get("clock_offset_s"), s.get("clock_offset_bound_s"))
                for s in doc["status"]}
        print("  covfleet status offsets: " + ", ".join(f"{k[0]}/{k[1]} {v[0]:+.3f} ± {v[1]:.3f} s"
                                                        for k, v in sorted(offs.items())))
        # `covfleet status` states each offset with its bound (half the query's round trip: the
        # service stamped its reply between the query and the answer), and that is its promise:
        # the true offset (exactly the shift here) lies within it. A fixed ±0.2 s is not: under
        # load the round trip grows (2.205 s and -2.215 s, each ± 0.22-0.24 s, in three runs here)
        for key, shift in ((("tracker", "main"), SHIFT), (("planner", "main"), -SHIFT), (("bridge", "r1"), 0.0)):
            off, bound = offs[key]
            assert abs(off - shift) <= bound + 2e-6, f"{key}: {off:+.6f} s ± {bound:.6f} s, truly {shift:+.1f} s"
        # and it tells the shifted clocks from this one: each surely more than 50 ms off, warned
        assert any(w.startswith("tracker/main") for w in doc["warnings"]) and \
            any(w.startswith("planner/main") for w in doc["warnings"])
        human = subprocess.run([sys.executable, "-m", "services.cli", "status", "--config", str(lab.lab_path),
                                "--timeout", "2"], capture_output=True, text=True, timeout=60).stdout
        # the text says the same: offset (ms digits) and its bound (whole ms), within each other
        said = re.search(r"WARNING tracker/main: clock ([+-]\d+\.\d{3}) s \(±(\d+) ms\)", human)
        assert said, human
        assert abs(float(said[1]) - SHIFT) <= int(said[2]) / 1e3 + 0.001, human
        # each bridge's own estimate of its senders' clocks (bridge - sender, µs)
        b = status(lab, "bridge", "r1")
        print(f"  bridge r1 sees: pose sender {b['clock_offset_pose_us'] / 1e6:+.4f} s "
              f"(spread {b['clock_spread_pose_us'] / 1e3:.1f} ms), target sender {b['clock_offset_target_us'] / 1e6:+.4f} s")
        assert b["clock_offset_pose_us"] == pytest.approx(-SHIFT * 1e6, abs=0.05e6)
        assert b["clock_offset_target_us"] == pytest.approx(SHIFT * 1e6, abs=0.2e6)
    except BaseException:
        # the module's later tests need the camera this test killed: a failure here stays one
        restart(lab, "tracker")
        restart(lab, "planner")
        raise
    restart(lab, "tracker")
    restart(lab, "planner")
    healthy(lab)


# ----------------------------------------------------------------------------- 1. future stamps
def test_future_stamps_are_refused_counted_and_estop_still_works(lab):
    watch = lab.watch
    healthy(lab)
    before = status(lab, "bridge", "r1")
    x, y, _ = true_pose(lab, "r1")
    now = now_ns()
    put(lab, target_key(lab.lab.name, "r1"), Target(stamp=now + FAR, seq=10**9, robot="r1", x=x, y=y + 0.3,
                                                    valid_until=now + 2 * FAR))
    put(lab, pose_key(lab.lab.name, "r1"), rogue_pose(lab, "r1", now + FAR, x + 0.3, y))
    put(lab, estop_key(lab.lab.name), EStop(stamp=now + FAR, engaged=False, source="rogue"))
    put(lab, estop_key(lab.lab.name), EStop(stamp=now + 2 * 10**9, engaged=False, source="rogue"))  # inside tolerance
    put(lab, estop_key(lab.lab.name), EStop(stamp=now_ns(), engaged=False, source="late"))  # an honest clock
    time.sleep(1.0)
    after = status(lab, "bridge", "r1")
    diff = {k: after.get(k, 0) - before.get(k, 0) for k in ("rejected_target_stamp_future", "rejected_pose_stamp_future",
                                                            "rejected_estop_stamp_future",
                                                            "rejected_estop_release_not_engaged")}
    print(f"\nrefused by bridge r1: {diff}")
    assert diff == {"rejected_target_stamp_future": 1, "rejected_pose_stamp_future": 1, "rejected_estop_stamp_future": 1,
                    "rejected_estop_release_not_engaged": 2}, diff
    assert status(lab, "planner").get("poses_stamp_future", 0) >= 1
    # the planner's honest targets still drive r1
    t0 = time.monotonic()
    wait_until(lambda: watch.first_cmd("r1", t0, {"drive", "arrived"}), 3.0, "r1 still under the planner")
    # an engage by the operator's CLI wins over the rogue's release
    try:  # the module's later tests need a released lab, also when a check here failed
        t_e = time.monotonic()
        done = subprocess.run([sys.executable, "-m", "services.cli", "estop", "--config", str(lab.lab_path)],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stdout + done.stderr
        for r in ids(lab):
            wait_until(lambda r=r: watch.first_cmd(r, t_e, {"estop"}), 3.0, f"{r} estop")
        # a release made before the engage (by a clock the bridges know), delivered after it: not
        # newer by the receiver's clock, refused. Stamped 0.5 s before the engage's own stamp (as
        # r1's bridge reports it), and sent at once: a stamp taken before the CLI started was 6.4 s
        # old on delivery at load 18 (the CLI's start-up), refused as too old (> future_tolerance)
        engage = wait_until(lambda: cli_engage_stamp(lab, "r1", t_e), 3.0, "r1 reporting the CLI's engage")
        t_r = time.monotonic()
        n_before = status(lab, "bridge", "r1").get("rejected_estop_release_not_newer", 0)
        # (the source's clock is known from its engage just now: engaged already, it changes nothing)
        put(lab, estop_key(lab.lab.name), EStop(stamp=now_ns(), engaged=True, source="late"))
        time.sleep(0.1)
        put(lab, estop_key(lab.lab.name), EStop(stamp=engage - 10**9 // 2, engaged=False, source="late"))
        time.sleep(0.5)
        for r in ids(lab):
            assert all(c.reason == "estop" for _, c in watch.cmds_since(r, t_r)), f"{r} released by an older release"
        assert status(lab, "bridge", "r1").get("rejected_estop_release_not_newer", 0) == n_before + 1, \
            [v for _, st in watch.states_since("r1", t_r) for v in st.estops if v.source == "late"][-1:]
        time.sleep(0.5)
        for r in ids(lab):
            stop = watch.stopped_since(r, t_e, time.monotonic(), hold=0.5)
            assert stop is not None, f"{r} still moving after the CLI's e-stop"
        t_rel = time.monotonic()
        done = subprocess.run([sys.executable, "-m", "services.cli", "estop", "--release", "--config", str(lab.lab_path)],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stdout + done.stderr
        for r in ids(lab):
            # released = no longer held by the e-stop (the collision guard may hold it next, rightly:
            # run alone, this test finds the lab's start poses, robots closer than their margins)
            wait_until(lambda r=r: any(c.reason != "estop" for _, c in watch.cmds_since(r, t_rel)), 3.0,
                       f"{r} released (its reasons since: {sorted({c.reason for _, c in watch.cmds_since(r, t_rel)})})")
        print(f"  estop engage/release by the CLI worked; counters: "
              f"{ {k: v for k, v in status(lab, 'bridge', 'r1').items() if k.startswith('rejected_estop')} }")
    except BaseException:
        release_estop(lab, "future stamps test failed")
        raise


def test_covfleet_estop_says_per_robot_which_bridge_refused_the_release_and_which_gave_no_answer(lab):
    """`covfleet estop --release` from an operator machine whose clock runs 7.2 s behind: every
    bridge refuses it as too old (rejected_estop_release_too_old) and the CLI says so per robot,
    with the bridge's numbers, and exits 2; a hung bridge (SIGSTOP) is "no answer", for an
    engage as for a release. The robots stay stopped; an honest release then releases every
    one, each confirmed."""
    import os
    import re
    import signal

    watch = lab.watch
    healthy(lab)

    def cli(*args: str, shift: float = 0.0) -> subprocess.CompletedProcess:
        env = {**os.environ, "COVFLEET_TEST_CLOCK_OFFSET": str(shift)} if shift else None
        return subprocess.run([sys.executable, "-m", "services.cli", "estop", *args, "--config", str(lab.lab_path),
                               "--timeout", "3"], capture_output=True, text=True, timeout=60, env=env)

    hung = lab.fleet.get("bridge-r3").popen
    # an engage a hung bridge never answers: said, exit 2 (r3's robot may still drive)
    hung.send_signal(signal.SIGSTOP)
    try:
        done = cli("--reason", "r3 hung")
    finally:
        hung.send_signal(signal.SIGCONT)
    print(f"\n`covfleet estop`, bridge r3 stopped: exit {done.returncode}\n{done.stdout}{done.stderr}")
    assert done.returncode == 2, done.stdout + done.stderr
    assert "e-stop engage sent" in done.stdout and "confirmed by r1, r2" in done.stdout, done.stdout
    assert "  r1: engaged" in done.stdout and "  r3: no answer within 3 s" in done.stdout, done.stdout
    assert ("covfleet estop: the engage did not take on r3 (they may still drive: stop them by hand):\n"
            in done.stderr), done.stderr
    # r3 back (its link too), then every robot engaged by one e-stop, each confirmed
    wait_until(lambda: (c := watch.last_cmd("r3")) is not None and c.reason in {"estop", *NORMAL}, 20.0,
               "r3 commanding again after SIGCONT")
    t_e = time.monotonic()
    done = cli("--reason", "clock check")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "e-stop ENGAGED" in done.stdout and "confirmed by r1, r2, r3" in done.stdout, done.stdout
    assert all(f"  {r}: engaged" in done.stdout for r in ids(lab)), done.stdout
    for r in ids(lab):
        wait_until(lambda r=r: watch.first_cmd(r, t_e, {"estop"}), 3.0, f"{r} estop")
    before = {r: status(lab, "bridge", r).get("rejected_estop_release_too_old", 0) for r in ids(lab)}
    t_r = time.monotonic()
    hung.send_signal(signal.SIGSTOP)
    try:
        done = cli("--release", shift=-7.2)
    finally:
        hung.send_signal(signal.SIGCONT)
    print(f"\n`covfleet estop --release` 7.2 s behind, bridge r3 stopped: exit {done.returncode}\n{done.stdout}{done.stderr}")
    assert done.returncode == 2, done.stdout + done.stderr
    assert "e-stop release sent" in done.stdout and "confirmed by" not in done.stdout, done.stdout
    for r in ("r1", "r2"):
        line = (rf"  {r}: release refused: stamped 7\.[2-9] s before {r}'s clock \(future_tolerance 5 s\); "
                r"check the operator machine's clock")
        assert re.search(line, done.stdout) and re.search(line, done.stderr), done.stdout + done.stderr
    assert "  r3: no answer within 3 s" in done.stderr, done.stderr
    assert "covfleet estop: the release did not take on r1, r2, r3 (they stay stopped):\n" in done.stderr, done.stderr
    time.sleep(0.5)
    for r in ("r1", "r2"):
        assert all(c.reason == "estop" for _, c in watch.cmds_since(r, t_r)), f"{r} released by a too old release"
        assert status(lab, "bridge", r).get("rejected_estop_release_too_old", 0) == before[r] + 1
    # r3, running again, lost its serial link while stopped (the robot's watchdog) and holds its
    # robot still: zero and no release, until its link is back and it commands "estop" again
    wait_until(lambda: (c := watch.last_cmd("r3")) is not None and c.reason == "estop"
               and watch.cmds_since("r3", t_r), 20.0, "r3 holding the e-stop again after SIGCONT")
    assert all(c.v == 0 and c.omega == 0 and c.reason not in NORMAL for _, c in watch.cmds_since("r3", t_r)), \
        [c.reason for _, c in watch.cmds_since("r3", t_r)]
    print(f"  r3 after SIGCONT: rejected_estop_release_too_old "
          f"{status(lab, 'bridge', 'r3').get('rejected_estop_release_too_old', 0) - before['r3']:+d}")
    t_rel = time.monotonic()
    done = cli("--release")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "e-stop released" in done.stdout and "confirmed by r1, r2, r3" in done.stdout, done.stdout
    assert all(f"  {r}: released" in done.stdout for r in ids(lab)), done.stdout
    for r in ids(lab):
        wait_until(lambda r=r: watch.first_cmd(r, t_rel, NORMAL), 3.0, f"{r} released")


# ----------------------------------------------------------------------------- 4. flood + e-stop
def flood_and_engage(lab, key: str, encoding: str, payload_of, rate: float, reason: str) -> dict:
    """From the rogue client, put payload_of(n, now_ns) (n = 0, 1, ...) on `key` at `rate` msg/s;
    after 2 s engage the e-stop from the operator's side (the `up` monitor's bus), wait for every
    bridge's estop command, go on 1.5 s, stop. Returns sent, t_flood, t0 (the engage), t_end
    (monotonic s), first (robot -> its first estop command) and moving (robots moving at t0)."""
    watch = lab.watch
    pub = lab.rogue.session.declare_publisher(key, encoding=encoding)
    stop_flood = threading.Event()
    sent = [0]

    def flood() -> None:
        t_start = time.monotonic()
        while not stop_flood.is_set():
            due = int((time.monotonic() - t_start) * rate)
            now = now_ns()
            while sent[0] < due:
                pub.put(payload_of(sent[0], now))
                sent[0] += 1
            time.sleep(0.0005)

    thread = threading.Thread(target=flood, daemon=True)
    t_flood = time.monotonic()
    thread.start()
    try:
        time.sleep(2.0)
        moving = [r for r in ids(lab) if watch.true_speed_now(r) > MOVING_V]
        t0 = time.monotonic()
        lab.monitor.bus.put(estop_key(lab.lab.name), EStop(stamp=now_ns(), engaged=True, reason=reason,
                                                          source="test_time_trust"))
        first = {r: wait_until(lambda r=r: watch.first_cmd(r, t0, {"estop"}), 3.0, f"{r} estop cmd") for r in ids(lab)}
        time.sleep(1.5)
    finally:
        stop_flood.set()
        thread.join(5)
        t_end = time.monotonic()
        pub.undeclare()
    return {"sent": sent[0], "t_flood": t_flood, "t0": t0, "t_end": t_end, "first": first, "moving": moving}


def release_estop(lab, reason: str, attempts: int = 10) -> None:
    """Release the e-stop as an operator does under a flood: again until no bridge holds it (a
    bridge behind on the flood may cut one release with it: common.trust.clock.EStopGate)."""
    for _ in range(attempts):
        t = time.monotonic()
        lab.monitor.bus.put(estop_key(lab.lab.name), EStop(stamp=now_ns(), engaged=False, reason=reason,
                                                          source="test_time_trust"))
        deadline = t + 1.0
        while time.monotonic() < deadline:
            if all((c := lab.watch.last_cmd(r)) is not None and c.reason != "estop" and lab.watch.cmds_since(r, t)
                   for r in ids(lab)):
                return
            time.sleep(0.05)


def test_estop_under_a_10k_per_s_pose_flood_and_the_serial_budget(lab):
    healthy(lab)
    stir(lab)
    x, y, th = true_pose(lab, "r1")
    key = pose_key(lab.lab.name, "r1")
    # valid poses of r1 where it truly is, stamped now (the JSON a RobotPose encodes to, built
    # cheaply so that this process keeps up 10 000/s on a loaded machine)
    template = encode(RobotPose(stamp=STAMP_MIN, seq=2, robot="r1", x=x, y=y, theta=th, uncertainty=0.032,
                                marker=lab.lab.robot("r1").marker)).replace(b'"stamp":%d,"seq":2,' % STAMP_MIN,
                                                                            b'"stamp":%d,"seq":%d,')
    assert b"%d" in template
    t_before = time.monotonic()  # the counters' window opens here (the query answers within it)
    before = status(lab, "bridge", "r1")
    before_r2 = status(lab, "bridge", "r2")
    try:  # the next tests start from a released lab, also when a check failed
        run = flood_and_engage(lab, key, encoding_of(RobotPose), lambda n, now: template % (now, n), FLOOD_RATE,
                               "flood test")
        check_flood(lab, run["sent"], run["t_flood"], run["t_end"], run["t0"], run["first"], run["moving"],
                    before, before_r2, t_before)
    finally:
        release_estop(lab, "flood test over")
    healthy(lab)


def check_flood(lab, sent: int, t_flood: float, t_end: float, t0: float, first: dict, moving: list,
                before: dict, before_r2: dict, t_before: float) -> None:
    watch = lab.watch
    key = pose_key(lab.lab.name, "r1")
    after = status(lab, "bridge", "r1")
    window = time.monotonic() - t_before  # s between the two counter readings (the tracker's poses count all of it)
    rate = sent / (t_end - t_flood)
    delays = {r: first[r] - t0 for r in ids(lab)}
    print(f"\nflood of {sent} poses on {key} in {t_end - t_flood:.1f} s ({rate:.0f}/s): e-stop -> estop cmd "
          + ", ".join(f"{r} {d * 1e3:.0f} ms" for r, d in delays.items()))
    assert rate >= 0.8 * FLOOD_RATE, f"the flood reached only {rate:.0f} msg/s"
    assert max(delays.values()) <= 0.3, delays
    for r in moving:
        stop = watch.stopped_since(r, t0, t_end, hold=0.5)
        assert stop is not None, f"{r} still moving after the e-stop under the flood"
        print(f"  {r} truly still {stop - t0:.2f} s after the e-stop")
        assert stop - t0 <= 0.3
    received = after["pose_received"] - before["pose_received"]
    cut = after.get("pose_dropped_rate", 0) - before.get("pose_dropped_rate", 0)  # before decoding
    rated = after["rejected_pose_rate"] - before["rejected_pose_rate"]
    taken = after["poses"] - before["poses"]
    out_bytes = after["link_bytes_out"] - before["link_bytes_out"]
    span = t_end - t_flood
    capacity = lab.lab.robot("r1").baud / 10 * span
    print(f"  bridge r1: {cut} poses cut before decoding, {received} decoded, {taken} taken ({taken / span:.1f}/s), "
          f"{rated} dropped by the frame-rate gate; {out_bytes} bytes to the serial port in {span:.1f} s "
          f"(the link carries {capacity:.0f})")
    assert taken <= window * lab.lab.tracker.fps + 2, (taken, window)
    assert cut + received >= 0.8 * sent * (t_end - t_flood - 0.5) / (t_end - t_flood), "the flood did not arrive"
    assert rated >= received - taken - 64
    assert out_bytes <= capacity
    # r2's collision guard listens to r1's poses too: it cuts the flood before decoding as well
    after_r2 = status(lab, "bridge", "r2")
    cut_r2 = after_r2.get("neighbour_pose_dropped_rate", 0) - before_r2.get("neighbour_pose_dropped_rate", 0)
    print(f"  bridge r2 (a neighbour): {cut_r2} of r1's poses cut before decoding")
    assert cut_r2 >= 0.5 * sent, "a neighbour's bridge decoded the flood"


# ----------------------------------------------------------------------------- 4. e-stop key flood
ESTOP_FLOOD_RATE = 5_000  # messages/s on the e-stop key itself
ESTOP_GARBAGE_EVERY = 10  # one in ten of the flood is truncated JSON


def test_estop_engage_under_a_flood_of_releases_on_the_estop_key(lab):
    """No e-stop that may be an engage is cut: a rogue replaying one valid-looking release at
    5 000/s (its stamp fixed, as a replayed recording or a stuck publisher sends it), with garbage
    among it, delays no bridge's engage beyond 0.3 s, releases nothing, and every message of it
    is counted (cut before decoding as surely no engage, or decoded and refused)."""
    watch = lab.watch
    healthy(lab)
    stir(lab)
    key = estop_key(lab.lab.name)
    release = encode(EStop(stamp=now_ns(), engaged=False, reason="all clear", source="rogue"))
    garbage = release[:-7]
    before = {r: status(lab, "bridge", r) for r in ids(lab)}
    try:  # the next tests start from a released lab, also when a check failed
        run = flood_and_engage(lab, key, encoding_of(EStop),
                               lambda n, _now: garbage if n % ESTOP_GARBAGE_EVERY == ESTOP_GARBAGE_EVERY - 1 else release,
                               ESTOP_FLOOD_RATE, "estop flood test")
        t0, t_end, first, total = run["t0"], run["t_end"], run["first"], run["sent"]
        sent = {"garbage": total // ESTOP_GARBAGE_EVERY}
        sent["release"] = total - sent["garbage"]
        rate = total / (t_end - run["t_flood"])
        delays = {r: first[r] - t0 for r in ids(lab)}
        print(f"\nflood of {total} e-stop messages on {key} ({sent['release']} replayed releases, {sent['garbage']} "
              f"garbage) in {t_end - run['t_flood']:.1f} s ({rate:.0f}/s): engage -> estop cmd "
              + ", ".join(f"{r} {d * 1e3:.0f} ms" for r, d in delays.items()))
        assert rate >= 0.8 * ESTOP_FLOOD_RATE, f"the flood reached only {rate:.0f} msg/s"
        assert max(delays.values()) <= 0.3, delays
        time.sleep(0.3)  # the last of the flood delivered and counted
        for r in ids(lab):
            # a release is a command decided without the e-stop winning; a zero record of the
            # serial link's loss or reconnect (the flood starves the machine) is none
            released = [(c.reason, c.v, c.omega) for _, c in watch.cmds_since(r, first[r], t_end)
                        if c.reason not in ("estop", "link_lost", "connect") or c.v or c.omega]
            assert not released, f"{r} released by the replayed flood: {released[:5]}"
            after = status(lab, "bridge", r)
            d = {k: after.get(k, 0) - before[r].get(k, 0)
                 for k in ("estop_received", "estop_dropped_rate", "estop_dropped_not_json",
                           "rejected_estop_release_not_engaged", "rejected_estop_release_not_newer", "estops")}
            print(f"  bridge {r}: {d}")
            # every message of the flood that arrived is counted: most cut before decoding (surely
            # no engage, beyond the releases' rate), the rest decoded: garbage as not_json, each
            # replayed release refused (before the engage: nothing to release; after it: not newer)
            refused = d["rejected_estop_release_not_engaged"] + d["rejected_estop_release_not_newer"]
            assert refused == d["estop_received"] - 1, d  # - 1: the engage
            assert d["estop_dropped_rate"] + d["estop_dropped_not_json"] + refused >= 0.8 * total, d
            assert d["estop_dropped_rate"] >= 0.5 * total, d
            assert d["rejected_estop_release_not_engaged"] > 0 and d["rejected_estop_release_not_newer"] > 0, d
            assert d["estops"] == 1, d
        for r in run["moving"]:
            stop = watch.stopped_since(r, t0, t_end, hold=0.5)
            assert stop is not None, f"{r} still moving after the e-stop under the flood"
            print(f"  {r} truly still {stop - t0:.2f} s after the e-stop")
    finally:
        release_estop(lab, "estop flood test over")
    healthy(lab)


# ----------------------------------------------------------------------------- 3. dead planner
def test_dead_planner_every_robot_truly_still_within_1_s_even_after_a_future_target(lab):
    watch = lab.watch
    healthy(lab)
    stir(lab)
    x, y, _ = true_pose(lab, "r1")
    now = now_ns()
    put(lab, target_key(lab.lab.name, "r1"), Target(stamp=now + FAR, seq=10**9, robot="r1", x=x + 0.3, y=y,
                                                    valid_until=now + 2 * FAR))
    put(lab, pose_key(lab.lab.name, "r1"), rogue_pose(lab, "r1", now + FAR, x, y))
    time.sleep(0.3)
    speeds = {r: watch.true_speed_now(r) for r in ids(lab)}
    t_kill = kill9(lab, "planner")
    time.sleep(2.5)
    t_end = time.monotonic()
    stops = {}
    for r in ids(lab):
        stop = watch.stopped_since(r, t_kill, t_end)
        assert stop is not None, f"{r} still moving 2.5 s after the planner died"
        stops[r] = stop - t_kill
    print("\nkill -9 planner -> truly still (sim/truth): "
          + ", ".join(f"{r} {stops[r]:.2f} s (was at {speeds[r]:.3f} m/s)" for r in ids(lab)))
    assert max(stops.values()) <= 1.0, stops
    restart(lab, "planner")
    healthy(lab)


# ----------------------------------------------------------------------------- 5. analysis
def test_analyze_uses_only_what_the_services_accepted(lab):
    from services.recorder.analyze import analyze_run

    healthy(lab)
    # the rogue's poses here are r3's: the flood test above sent r1 valid poses (stamped now,
    # where r1 stood), which the bridges took and so does the analysis; their tracked path is
    # not r1's true one (below). r2's and r3's poses only ever came from the tracker
    rogue_robot = "r3"
    corners = [(-0.4, -0.4), (0.4, 0.4)]
    n_future = 100
    for k in range(n_future):  # refused by every service: far in the future, and far apart
        cx, cy = corners[k % 2]
        put(lab, pose_key(lab.lab.name, rogue_robot), rogue_pose(lab, rogue_robot, now_ns() + FAR, cx, cy))
        time.sleep(0.002)
    for k in range(20):  # outside Ω
        put(lab, pose_key(lab.lab.name, rogue_robot), rogue_pose(lab, rogue_robot, now_ns(), 50.0, -3.0))
    time.sleep(1.0)
    codes = lab.fleet.stop(["recorder"])
    assert codes == {"recorder": 0}, codes
    report, *_ = analyze_run(lab.out_dir / "run.mcap", config=str(lab.lab_path))
    robots = report["robots"]
    print(f"\nanalyze: dropped {report['poses_dropped']} of {report['poses_recorded']} recorded poses; "
          + "; ".join(f"{r} travelled {v['distance_m']:.3f} m by the accepted poses, {v['true_distance_m']:.3f} m truly"
                      for r, v in sorted(robots.items()))
          + f"; warnings {report['warnings']}")
    assert report["poses_dropped"].get("stamp_future", 0) >= n_future
    assert report["poses_dropped"].get("outside_region", 0) >= 20
    # the rogue poses alternate between corners 1.13 m apart: counting them would add about
    # 100 x 1.13 m to r3's path (the issue saw 23.3 m against 0.33 m). The tracked path is longer
    # than the true one by the tracker's jitter while a robot stands (up to 0.075 m over 0.90 m
    # for r2 and r3 in five full runs' recordings), so the bound leaves room for that, not more.
    # r1 is not held to it: a pose of r1 from the tracker taken in the middle of the flood test's
    # (it passes the frame-rate gate now and then: 2 of about 50 in one full run) makes r1's path
    # jump to where r1 truly was and back to the flood's point (the 18:22 UTC full run: two such, 0.563 m tracked in the 3.3 s flood
    # against 0.112 m truly; outside it 0.777 m against 0.756 m): the analysis rightly counts what
    # the bridges took, and nothing tells those valid poses from the tracker's
    for r in ("r2", rogue_robot):
        v = robots[r]
        assert abs(v["distance_m"] - v["true_distance_m"]) <= 0.25 * v["true_distance_m"] + 0.25, (r, v)
    assert report["warnings"] == [], report["warnings"]
