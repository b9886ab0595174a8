"""AmigoLink (the serial driver) against emulated AmigoBots on real ptys, and the `covfleet robot`
commands against `covfleet robot emulate` in a subprocess."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import pytest

from bus_helpers import wait_until
from services.robot_bridge import arcos
from services.robot_bridge.arcos import Cmd
from services.robot_bridge.emulator import EmulatedRobot, FlashSettings
from services.robot_bridge.link import AmigoLink, LinkError

pytestmark = pytest.mark.timeout(90)

COVFLEET = str(Path(sys.executable).with_name("covfleet"))
MOTION_CMDS = (Cmd.VEL, Cmd.RVEL, Cmd.VEL2)


def travelled(robot: EmulatedRobot, start) -> float:
    x, y, _ = robot.true_pose()
    return math.hypot(x - start[0], y - start[1])


@pytest.fixture
def robot():
    r = EmulatedRobot("robot0", (0.2, -0.1, 0.3)).start()
    yield r
    r.stop()


class Events:
    def __init__(self):
        self.link: list[tuple[float, bool, str]] = []
        self.states = 0
        self.state_times: list[float] = []
        self.lock = threading.Lock()

    def on_link(self, up, reason):
        with self.lock:
            self.link.append((time.monotonic(), up, reason))

    def on_state(self, status):
        with self.lock:
            self.states += 1
            self.state_times.append(time.monotonic())

    def longest_sip_gap(self, since: float) -> tuple[float, float]:
        """(longest gap s between two SIPs after `since`, its start s after `since`)."""
        with self.lock:
            times = [t for t in self.state_times if t >= since]
        return max(((b - a, a - since) for a, b in zip(times, times[1:])), default=(0.0, 0.0))


@pytest.fixture
def events():
    return Events()


@pytest.fixture
def link(robot, events):
    lk = AmigoLink(robot.pty_path, on_link=events.on_link, on_state=events.on_state)
    yield lk
    lk.close()


def test_connect_reads_identity_config_and_state(robot, link, events):
    ident = link.connect()
    assert (ident.name, ident.robot_class, ident.subclass) == ("covfleet-robot0", "Pioneer", "amigo-sh")
    assert ident.port == robot.pty_path and ident.baud == 9600 and ident.config.watchdog_ms == 2000
    assert link.link_up and robot.is_open and robot.motors_enabled
    assert link.state is not None and link.state.battery == pytest.approx(12.6)
    assert link.limits == (pytest.approx(1.0), pytest.approx(math.radians(100)))
    assert events.link[-1][1] is True
    assert wait_until(lambda: events.states >= 5, 1.5)          # on_state at the SIP rate
    # zero velocity was commanded before anything could move
    motion = [(c, a) for _, c, a in robot.commands if c in MOTION_CMDS]
    assert motion and all(a == 0 for _, a in motion)


def test_drive_2_s_at_0_2_m_s_moves_about_0_4_m(robot, link):
    link.connect()
    start = robot.true_pose()
    odo_start = link.state
    sent = link.set_velocity(0.2, 0.0)
    assert (sent.v, sent.omega, sent.left, sent.right, sent.sent) == (0.2, 0.0, 0.2, 0.2, True)
    assert sent.packets == arcos.command(Cmd.VEL, 200) + arcos.command(Cmd.RVEL, 0)
    time.sleep(2.0)
    link.stop()
    assert wait_until(lambda: robot.velocity() == (0.0, 0.0), 2.0)
    d = travelled(robot, start)
    assert 0.34 < d < 0.46
    assert robot.true_pose()[2] == pytest.approx(0.3)             # straight, heading unchanged
    time.sleep(0.25)
    odo = link.state
    assert math.hypot(odo.x - odo_start.x, odo.y - odo_start.y) == pytest.approx(d, abs=0.005)


def test_a_repeated_command_is_encoded_once_and_a_new_limit_is_not_missed(robot, link):
    """The one-entry encoding cache (a parked robot is sent (0, 0) at every pose): the same request
    gives the same result, counted bytes and written bytes still per command; a limit or the
    request changed gives a fresh encoding, never the cached one."""
    link.connect()
    before = link.counters.bytes_out
    a, b = link.set_velocity(0.05, 0.1), link.set_velocity(0.05, 0.1)
    assert a is b and a.packets == arcos.command(Cmd.VEL, 50) + arcos.command(Cmd.RVEL, 6)
    assert link.counters.bytes_out - before == 2 * len(a.packets)
    assert link.set_velocity(0.06, 0.1).packets == arcos.command(Cmd.VEL, 60) + arcos.command(Cmd.RVEL, 6)
    full = link.set_velocity(0.9, 0.0)
    link._v_limit = 0.3   # as a CONFIGpac's lower top speed sets it at connect
    capped = link.set_velocity(0.9, 0.0)
    assert (full.v, capped.v, capped.clamped) == (0.9, 0.3, True)
    assert capped.packets == arcos.command(Cmd.VEL, 300) + arcos.command(Cmd.RVEL, 0)


def test_keepalive_keeps_the_robot_driving_past_the_watchdog(robot, link):
    link.connect()
    link.set_velocity(0.1, 0.0)
    time.sleep(3.0)                                               # > 2 s watchdog
    assert not robot.watchdog_tripped and robot.velocity()[0] == pytest.approx(0.1)
    gaps = [b[0] - a[0] for a, b in zip(robot.commands, list(robot.commands)[1:])]
    assert max(gaps) < 1.0                                        # every 0.5 s (+slack for a busy machine)


def test_keepalive_never_resends_an_older_setpoint(robot):
    """Commands racing the keep-alive thread: once the last command is out, only it is repeated."""
    with AmigoLink(robot.pty_path, keepalive=0.02) as link:
        for k in range(150):
            link.set_velocity(0.001 * (k % 50), 0.0)
            time.sleep(0.002)
        link.set_velocity(0.123, 0.0)
        time.sleep(0.3)
        vels = [a for _, c, a in robot.commands if c == Cmd.VEL]
        first_final = vels.index(123)
        assert set(vels[first_final:]) == {123} and len(vels) - first_final > 5
        link.stop()


def test_sonar_readings_arrive_in_metres():
    wall = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
    with EmulatedRobot("s", (0.0, 0.0, 0.0), wall=wall) as robot, AmigoLink(robot.pty_path) as link:
        assert link.state.sonar == {} and not link.state.sonar_on
        assert link.set_sonar(True)
        assert wait_until(lambda: len(link.state.sonar) == 8, 1.0)
        s = link.state
        assert s.sonar_on
        assert s.sonar[2] == pytest.approx((1.0 - 0.144) / math.cos(math.radians(15)), abs=0.002)
        assert s.sonar[0] == pytest.approx(1.0 - 0.100, abs=0.002)      # disc 0 looks left (+y)


def test_set_velocity_clamps_and_quantises(robot, link):
    link.connect()
    sent = link.set_velocity(3.0, -5.0)
    assert sent.clamped and sent.v == 1.0 and sent.omega == pytest.approx(-math.radians(100))
    sent = link.set_velocity(0.1234, 0.01)
    assert sent.v == pytest.approx(0.123) and sent.omega == pytest.approx(math.radians(1))
    with pytest.raises(ValueError, match="omega: nan"):
        link.set_velocity(0.0, float("nan"))
    link.stop()


def test_vel2_mode_drives_the_wheels(robot, events):
    with AmigoLink(robot.pty_path, motion="vel2") as link:
        sent = link.set_velocity(0.2, 0.5)
        assert sent.packets[3] == Cmd.VEL2
        assert (sent.left, sent.right) == (pytest.approx(0.16), pytest.approx(0.24))   # 20 mm/s units
        assert sent.omega == pytest.approx(0.08 / link.params.track_m)
        assert wait_until(lambda: robot.velocity()[1] > 0.4, 2.0)
        link.stop()
        assert wait_until(lambda: robot.velocity() == (0.0, 0.0), 2.0)


def test_amigo_subclass_conversion_factors(events):
    with EmulatedRobot("old", (0, 0, 0), subclass="amigo") as robot, AmigoLink(robot.pty_path) as link:
        assert link.identity.subclass == "amigo" and link.params.dist_conv == pytest.approx(0.5083)
        s0 = link.state
        link.set_velocity(0.25, 0.0)
        time.sleep(1.0)
        link.stop()
        assert wait_until(lambda: robot.velocity() == (0.0, 0.0), 2.0)
        time.sleep(0.25)
        assert link.state.x - s0.x == pytest.approx(robot.true_pose()[0], abs=0.003)


def test_handshake_recovers_a_robot_still_open_from_an_earlier_session(robot, events):
    # an earlier client opened the robot, drove, and died without CLOSE
    fd = os.open(robot.pty_path, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    parser = arcos.PacketParser()
    for cmd, reply in ((Cmd.SYNC0, 0), (Cmd.SYNC1, 1), (Cmd.SYNC2, 2)):
        os.write(fd, arcos.command(cmd))
        end = time.monotonic() + 1
        got = []
        while not got and time.monotonic() < end:
            got = [p for p in parser.feed(os.read(fd, 4096)) if p[0] == reply]
    os.write(fd, arcos.command(Cmd.OPEN, 1) + arcos.command(Cmd.ENABLE, 1) + arcos.command(Cmd.VEL, 300))
    assert wait_until(lambda: robot.velocity()[0] > 0.2, 2.0)
    os.close(fd)
    assert wait_until(lambda: robot.watchdog_tripped, 3.0)          # it stopped by itself...
    assert wait_until(lambda: robot.velocity()[0] == 0.0, 2.0)
    before = robot.true_pose()
    t0 = time.monotonic()
    link = AmigoLink(robot.pty_path, log=print)
    try:
        ident = link.connect()                                       # ...and still sends SIPs
        assert ident.name == "covfleet-robot0" and link.link_up
        cmds = [c for _, c, _ in robot.commands_since(t0)]
        assert Cmd.CLOSE in cmds
        # the old 0.3 m/s setpoint never came back: zero velocity went out before any SYNC0
        time.sleep(0.5)
        assert travelled(robot, before) < 0.005
    finally:
        link.close()


def test_e_stop_stops_at_once_and_keeps_it_stopped(robot, link):
    link.connect()
    link.set_velocity(0.4, 0.3)
    assert wait_until(lambda: robot.velocity()[0] > 0.39, 2.0)
    link.estop()
    assert wait_until(lambda: robot.velocity() == (0.0, 0.0), 0.3)
    time.sleep(1.2)                                                  # keep-alives go out meanwhile
    assert robot.velocity() == (0.0, 0.0)
    assert any(c == Cmd.E_STOP for _, c, _ in robot.commands)
    link.set_velocity(0.1, 0.0)                                      # a new command drives again
    assert wait_until(lambda: robot.velocity()[0] > 0.05, 1.5)


def test_reconnect_after_the_port_disappears_sends_zero_first(robot, link, events):
    link.connect()
    link.set_velocity(0.2, 0.0)
    assert wait_until(lambda: robot.velocity()[0] > 0.19, 2.0)
    t_gone = time.monotonic()
    robot.disappear()
    assert wait_until(lambda: not link.link_up, 2.0)
    assert time.monotonic() - t_gone < 1.5
    assert events.link[-1][1] is False and "port error" in events.link[-1][2]
    assert link.set_velocity(0.3, 0.0).sent is False                 # not sent, not remembered
    assert wait_until(lambda: robot.velocity()[0] == 0.0, 4.0)       # robot's own watchdog
    before = robot.true_pose()
    t_back = time.monotonic()
    robot.reappear()
    assert wait_until(lambda: link.link_up, 8.0)
    assert events.link[-1][1] is True and link.counters.reconnects == 1
    motion = [a for _, c, a in robot.commands_since(t_back) if c in MOTION_CMDS]
    assert motion and all(a == 0 for a in motion)                    # zero velocity first, nothing else
    time.sleep(0.6)
    assert travelled(robot, before) < 0.005                          # did not resume 0.2 m/s
    link.set_velocity(0.1, 0.0)
    assert wait_until(lambda: robot.velocity()[0] > 0.05, 1.5)


def test_robot_that_stops_answering_is_reported_and_reconnected(robot, link, events):
    link.connect()
    robot.silent_for(2.0)
    assert wait_until(lambda: not link.link_up, 2.0)
    assert "no SIP for 1 s" in link.down_reason
    assert wait_until(lambda: link.link_up, 8.0)
    assert link.counters.link_losses == 1 and link.counters.reconnects == 1


def test_one_percent_corrupted_bytes_do_not_stop_the_driver(robot, link, events):
    link.connect()
    link.set_velocity(0.2, 0.0)
    assert wait_until(lambda: robot.velocity()[0] == pytest.approx(0.2), 2.0)
    robot.corrupt_fraction = 0.01                                    # both directions, every byte
    start, t0 = robot.true_pose(), time.monotonic()
    time.sleep(3.0)
    robot.corrupt_fraction = 0.0
    moved, elapsed = travelled(robot, start), time.monotonic() - t0
    c = link.counters
    gap, gap_at = events.longest_sip_gap(t0)
    why = (f"link_up {link.link_up}, last down reason {link.down_reason!r}; longest SIP gap {gap:.3f} s "
           f"at +{gap_at:.2f} s; link events since t0 "
           f"{[(round(t - t0, 3), up, r) for t, up, r in events.link if t >= t0]}; {c}")
    assert link.link_up and c.link_losses == 0, why
    assert c.bad_checksums > 0 and c.sips >= 15, why     # ~30 % of 33-byte SIPs carry a bad byte
    assert moved == pytest.approx(0.2 * elapsed, abs=0.02), (  # never stopped by the watchdog
        f"moved {moved:.3f} m in {elapsed:.2f} s; robot watchdog tripped at {robot.watchdog_tripped_at} "
        f"(t0 {t0}); {why}")
    link.stop()
    assert wait_until(lambda: robot.velocity() == (0.0, 0.0), 2.5)


def test_sips_behind_a_corrupted_count_byte_keep_the_link_up():
    """The flake of the 1 % test above, made deterministic: six SIPs spoiled by a bad byte, then
    one whose COUNT reads 0xFF. The old parser waited for that candidate's 258 bytes, the next
    seven SIPs: 14 SIP periods without a SIP, 1.12 s, past the 1 s SIP timeout, link down. The
    SIPs behind the false COUNT are good and count at once: 8 periods, 0.64 s (the seven lost).
    An 80 ms SIP cycle (a FLASH setting) leaves the stream no 100 ms quiet gap, which could
    free the candidate early on the old parser by luck of timing."""
    robot = EmulatedRobot("robot0", flash=FlashSettings(sip_cycle_ms=80)).start()
    events = Events()
    link = AmigoLink(robot.pty_path, on_link=events.on_link, on_state=events.on_state)
    try:
        link.connect()
        assert wait_until(lambda: events.states >= 3, 1.0)
        t0 = time.monotonic()
        robot.corrupt_next_sips(*[{10: 0x01}] * 6, {2: 0x1E ^ 0xFF})
        time.sleep(1.8)
        c = link.counters
        gap, gap_at = events.longest_sip_gap(t0 - 0.1)
        why = (f"link_up {link.link_up}, last down reason {link.down_reason!r}; longest SIP gap {gap:.3f} s "
               f"at +{gap_at:.2f} s; {c}")
        assert link.link_up and c.link_losses == 0, why
        assert c.bad_checksums == 6, why
        assert 0.55 < gap < 1.0, why         # the seven lost (0.64 s); held back too, 1.12 s
    finally:
        link.close()
        robot.stop()


def test_switch_baud_when_the_robot_offers_autobaud(robot):
    with AmigoLink(robot.pty_path, switch_baud=True) as link:
        assert link.identity.baud == 38400 and link.baud == 38400
        assert any(c == Cmd.HOSTBAUD and a == 2 for _, c, a in robot.commands)
        assert wait_until(lambda: link.state is not None and link.state.sequence > 3, 1.0)


def test_close_disconnects_cleanly(robot, link):
    link.connect()
    link.set_velocity(0.2, 0.0)
    link.close()
    assert wait_until(lambda: not robot.is_open, 1.0)
    last = [(c, a) for _, c, a in list(robot.commands)[-4:]]
    assert last == [(Cmd.VEL, 0), (Cmd.RVEL, 0), (Cmd.ENABLE, 0), (Cmd.CLOSE, 1)]
    assert not robot.motors_enabled and not link.link_up
    link.close()                                                     # idempotent


def test_connect_to_a_port_nobody_answers_names_port_and_attempts():
    master, slave = os.openpty()                                     # nobody on the robot side
    path = os.ttyname(slave)
    try:
        t0 = time.monotonic()
        with pytest.raises(LinkError) as err:
            AmigoLink(path, connect_timeout=1.5).connect()
        assert time.monotonic() - t0 < 3.0
        msg = str(err.value)
        assert path in msg and "no robot answered within 1.5 s" in msg and "SYNC0/1/2 sent" in msg
        assert "CLOSE at 9600/38400" in msg and "received nothing" in msg
    finally:
        os.close(master)
        os.close(slave)


def test_a_talker_at_the_wrong_baud_is_diagnosed():
    """Bytes that never form a packet (what a robot at another baud looks like) are reported."""
    master, slave = os.openpty()
    tty.setraw(master)
    stop = threading.Event()

    def babble():
        while not stop.wait(0.02):
            os.write(master, bytes([0x55, 0xF3, 0x1C] * 5))
            try:
                os.read(master, 4096)            # swallow what the driver sends
            except BlockingIOError:
                pass

    os.set_blocking(master, False)
    t = threading.Thread(target=babble, daemon=True)
    t.start()
    try:
        with pytest.raises(LinkError, match="received [0-9]+ bytes but no valid packet: wrong baud"):
            AmigoLink(os.ttyname(slave), connect_timeout=1.2).connect()
    finally:
        stop.set()
        t.join()
        os.close(master)
        os.close(slave)


def test_connect_to_a_missing_port_names_it():
    with pytest.raises(LinkError, match="/dev/ttyNOPE0: cannot open the port"):
        AmigoLink("/dev/ttyNOPE0").connect()


def test_bad_link_settings_name_the_field():
    with pytest.raises(ValueError, match="motion: 'tank'"):
        AmigoLink("/dev/null", motion="tank")
    with pytest.raises(ValueError, match="baud: 1234"):
        AmigoLink("/dev/null", baud=1234)
    with pytest.raises(ValueError, match="keepalive: -1"):
        AmigoLink("/dev/null", keepalive=-1)


# ------------------------------------------------------------------ the commands, end to end

@pytest.mark.parametrize("args,says", [
    (["info", "--timeout", "0"], "--timeout: 0.0 must be a positive number"),
    (["info", "--baud", "1234"], "--baud: 1234 is not one of"),
    (["drive", "--v", "0.1", "--seconds", "1", "--v-max", "-1"], "--v-max: -1.0 must be a positive number"),
    (["drive", "--v", "nan", "--seconds", "1"], "--v: nan is not a finite number"),
    (["drive", "--v", "0.1", "--seconds", "-1"], "--seconds: -1.0 must be ≥ 0"),
])
def test_robot_commands_name_the_option_they_refuse(args, says):
    res = subprocess.run([COVFLEET, "robot", *args, "--port", "/dev/ttyNOPE0"], capture_output=True, text=True,
                         timeout=30)
    assert res.returncode == 2 and says in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_robot_info_on_a_silent_port_fails_within_about_5_s():
    master, slave = os.openpty()
    path = os.ttyname(slave)
    try:
        t0 = time.monotonic()
        res = subprocess.run([COVFLEET, "robot", "info", "--port", path], capture_output=True, text=True,
                             timeout=30)
        elapsed = time.monotonic() - t0
    finally:
        os.close(master)
        os.close(slave)
    assert res.returncode == 1 and elapsed < 8.0
    assert path in res.stderr and "tried:" in res.stderr and "SYNC0/1/2 sent" in res.stderr


@pytest.fixture
def emulate_process(tmp_path):
    proc = subprocess.Popen([COVFLEET, "robot", "emulate", "--robots", "2", "--dir", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    paths = {}
    while (line := proc.stdout.readline().strip()) != "ready":
        assert line, proc.stderr.read()
        label, path, _ = line.split()
        paths[label] = path
    yield paths
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0


def test_robot_info_and_drive_against_robot_emulate(emulate_process):
    port = emulate_process["robot1"]
    res = subprocess.run([COVFLEET, "robot", "info", "--port", port], capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    assert "name:      covfleet-robot1" in res.stdout and "class:     Pioneer" in res.stdout
    assert "subclass:  amigo-sh" in res.stdout and "battery:   12.6 V" in res.stdout and "pose:" in res.stdout
    res = subprocess.run([COVFLEET, "robot", "drive", "--port", port, "--v", "0.2", "--w", "0", "--seconds", "1"],
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    moved = float(res.stdout.split("moved ")[1].split(" m")[0])
    assert 0.17 < moved < 0.25, res.stdout                          # 0.2 m/s for 1 s plus the ramps
    # the robot was left closed (clean disconnect): a second info connects without recovery
    res = subprocess.run([COVFLEET, "robot", "info", "--port", port, "-v"], capture_output=True, text=True,
                         timeout=30)
    assert res.returncode == 0 and "still open" not in res.stderr


def test_robot_drive_stops_and_closes_on_sigterm(emulate_process):
    port = emulate_process["robot0"]
    proc = subprocess.Popen([COVFLEET, "robot", "drive", "--port", port, "--v", "0.2", "--seconds", "30"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert "driving" in proc.stdout.readline()
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 130
    res = subprocess.run([COVFLEET, "robot", "info", "--port", port, "-v"], capture_output=True, text=True,
                         timeout=30)
    assert res.returncode == 0 and "still open" not in res.stderr    # it had sent CLOSE


def test_a_bridges_cmd_records_are_in_the_order_its_robot_got_the_commands(robot, link):
    """Two threads act at once (the pose callback and the e-stop or tick): the record of the one
    that wrote first must not be put after the other's. Here the first command's record is slow
    to go out (a loaded machine) while an e-stop arrives: the last record must say `estop`, as
    the last bytes the robot got were the e-stop's."""
    import logging

    from common.files.lab import parse_lab
    from common.coverage.region import CHAPTER_REGION_VERTICES
    from common.wire.messages import EStop
    from services.robot_bridge.service import Bridge

    lab = parse_lab({"region": {"vertices": CHAPTER_REGION_VERTICES}, "bridge": {"collision_guard": False},
                     "robots": [{"id": "r1", "marker": 10}]})
    link.connect()
    records: list[str] = []
    engage = threading.Thread(target=lambda: bridge.on_estop(
        EStop(stamp=time.time_ns(), engaged=True, reason="test", source="test"), ""))

    def publish_cmd(cmd) -> None:
        if not records and not engage.is_alive() and cmd.reason != "estop":
            engage.start()       # the e-stop comes while this record is on its way
            time.sleep(0.3)
        records.append(cmd.reason)

    bridge = Bridge(lab, "r1", link=link, publish_cmd=publish_cmd, publish_state=lambda s: None,
                    log=logging.getLogger("test"))
    t0 = time.monotonic()
    bridge.act()                 # no pose yet: a zero command, "no_pose"
    engage.join(5)
    assert records == ["no_pose", "estop"], records
    # the robot got the first command's zero before the e-stop (the emulator reads the pty on its own)
    assert wait_until(lambda: Cmd.E_STOP in [cmd for _, cmd, _ in robot.commands_since(t0)], 3.0)
    got = [cmd for _, cmd, _ in robot.commands_since(t0) if cmd in MOTION_CMDS + (Cmd.E_STOP,)]
    assert got.index(Cmd.VEL) < got.index(Cmd.E_STOP), got


def test_an_e_stop_reaches_the_robot_while_the_record_before_it_is_still_being_put(robot, link):
    """A command's record is put after its write, and the e-stop that comes meanwhile must not
    wait for that put to reach the robot: the bridge's lock is handed over to the record's lock
    before the put, so the e-stop's act writes E_STOP at once, and only its own record waits
    (the records stay in the robot's order). The put is slow here (a loaded machine): held
    until the robot has the E_STOP, at most 3 s; with the put under the bridge's lock the
    e-stop waited for it."""
    import logging

    from common.files.lab import parse_lab
    from common.coverage.region import CHAPTER_REGION_VERTICES
    from common.wire.messages import EStop
    from services.robot_bridge.service import Bridge

    lab = parse_lab({"region": {"vertices": CHAPTER_REGION_VERTICES}, "bridge": {"collision_guard": False},
                     "robots": [{"id": "r1", "marker": 10}]})
    link.connect()
    records: list[str] = []
    stamps: list[int] = []
    during_put: list[bool] = []
    put_ended: list[int] = []
    t0 = time.monotonic()
    engage = threading.Thread(target=lambda: bridge.on_estop(
        EStop(stamp=time.time_ns(), engaged=True, reason="test", source="test"), ""))

    def publish_cmd(cmd) -> None:
        if not records and cmd.reason != "estop":
            engage.start()       # the e-stop comes while this record is on its way
            during_put.append(wait_until(lambda: Cmd.E_STOP in [c for _, c, _ in robot.commands_since(t0)], 3.0))
            time.sleep(0.05)
            put_ended.append(time.time_ns())
        records.append(cmd.reason)
        stamps.append(cmd.stamp)

    bridge = Bridge(lab, "r1", link=link, publish_cmd=publish_cmd, publish_state=lambda s: None,
                    log=logging.getLogger("test"))
    bridge.act()                 # no pose yet: a zero command, "no_pose"
    engage.join(5)
    assert during_put == [True], "the e-stop's bytes waited for the record before it"
    assert records == ["no_pose", "estop"], records
    # each record stamped when its bytes were written, not when its put had its turn
    assert stamps[0] < stamps[1] < put_ended[0], (stamps, put_ended)


def test_a_link_lost_record_follows_the_record_of_a_command_the_robot_got_before(robot):
    """The link's reader thread reports the loss (Bridge.on_link) while act's record of the
    command the robot got just before is still on its way (a loaded machine): link_lost must be
    recorded after it, as it came after it. The port really disappears; on_link is called by
    the link's own reader thread."""
    import logging

    from common.files.lab import parse_lab
    from common.coverage.region import CHAPTER_REGION_VERTICES
    from services.robot_bridge.service import Bridge

    lab = parse_lab({"region": {"vertices": CHAPTER_REGION_VERTICES}, "bridge": {"collision_guard": False},
                     "robots": [{"id": "r1", "marker": 10}]})
    holder: dict[str, Bridge] = {}
    link = AmigoLink(robot.pty_path, on_link=lambda up, why: holder["b"].on_link(up, why) if "b" in holder else None)
    records: list[str] = []
    slowed = []

    def publish_cmd(cmd) -> None:
        if cmd.reason == "no_pose" and not slowed:
            slowed.append(True)
            robot.disappear()                          # the link is lost while this record is on its way
            wait_until(lambda: not link.link_up, 3.0)
            time.sleep(0.3)
        records.append(cmd.reason)

    try:
        link.connect()
        bridge = holder["b"] = Bridge(lab, "r1", link=link, publish_cmd=publish_cmd, publish_state=lambda s: None,
                                      log=logging.getLogger("test"))
        bridge.link_status = "up"                      # as run() has it after connect
        bridge.act()                                   # no pose yet: a zero command, "no_pose", sent
        assert slowed and not link.link_up
        assert wait_until(lambda: len(records) >= 2, 3.0), records
        assert records[:2] == ["no_pose", "link_lost"], records
    finally:
        robot.reappear()
        link.close()


def _bridge_on(link, publish_cmd):
    import logging

    from common.files.lab import parse_lab
    from common.coverage.region import CHAPTER_REGION_VERTICES
    from services.robot_bridge.service import Bridge

    lab = parse_lab({"region": {"vertices": CHAPTER_REGION_VERTICES}, "bridge": {"collision_guard": False},
                     "robots": [{"id": "r1", "marker": 10}]})
    return Bridge(lab, "r1", link=link, publish_cmd=publish_cmd, publish_state=lambda s: None,
                  log=logging.getLogger("test.bridge"))


def test_the_shutdown_record_follows_the_record_of_the_command_being_written_and_is_the_last(robot, link):
    """run() put its shutdown record outside the bridge's lock, where every other record is put
    in the order the robot got the commands: a command being written to the port as the bridge
    stopped had its record put after `shutdown` (and a pose or tick after it was still
    commanded and recorded). Bridge.shutdown waits for it, and nothing is commanded or recorded
    after. The write is slow here because the link's write lock is held for 0.4 s, as a
    keep-alive write ahead of it holds it."""
    link.connect()
    records: list[str] = []
    answers: list[bool] = []
    bridge = _bridge_on(link, lambda cmd: records.append(cmd.reason))
    act = threading.Thread(target=bridge.act)            # no pose yet: a zero command, "no_pose"
    stop = threading.Thread(target=lambda: answers.append(bridge.shutdown()))
    with link._write_lock:
        act.start()
        time.sleep(0.2)          # act holds the bridge's lock, writing
        stop.start()             # the service stops meanwhile
        time.sleep(0.2)
    act.join(5)
    stop.join(5)
    assert records == ["no_pose", "shutdown"] and answers == [True], (records, answers)
    bridge.act()                 # a pose or tick after it: nothing sent, nothing recorded
    assert records == ["no_pose", "shutdown"] and bridge.counters["commands"] == 1


def test_a_stuck_write_does_not_hang_the_bridges_shutdown(robot, link, caplog):
    """The shutdown record waits for the command being written at most `wait` s. A command whose
    record's put hangs (a congested session) holds both of the bridge's locks: the shutdown
    gives up on its record and says so. One stuck on the port (the link's write lock held, as
    a keep-alive write waiting out pyserial's write_timeout holds it) holds the bridge's lock:
    the record then goes out without it, and that is said too. Neither hangs the shutdown."""
    import logging

    link.connect()
    records: list[str] = []
    in_put, release = threading.Event(), threading.Event()

    def publish_cmd(cmd) -> None:
        if cmd.reason == "no_pose" and not in_put.is_set():
            in_put.set()
            release.wait(10)     # the put hangs
        records.append(cmd.reason)

    bridge = _bridge_on(link, publish_cmd)
    act = threading.Thread(target=bridge.act)
    with caplog.at_level(logging.WARNING, logger="test.bridge"):
        act.start()
        assert in_put.wait(5)
        t0 = time.monotonic()
        assert bridge.shutdown(wait=0.5) is False
        took = time.monotonic() - t0
        release.set()
        act.join(5)
    assert 0.45 < took < 1.5, took
    assert records == ["no_pose"], records              # never put: the session's put was what hung
    assert any("shutdown record not put" in r.getMessage() for r in caplog.records)

    caplog.clear()
    records.clear()
    bridge = _bridge_on(link, publish_cmd)
    act = threading.Thread(target=bridge.act)
    with caplog.at_level(logging.WARNING, logger="test.bridge"):
        with link._write_lock:   # the port's write is stuck (as the keep-alive's would hold it)
            act.start()
            time.sleep(0.2)      # act holds the bridge's lock, waiting for the port
            t0 = time.monotonic()
            assert bridge.shutdown(wait=0.5) is False
            took = time.monotonic() - t0
        act.join(5)
    assert 0.45 < took < 1.5, took
    assert records == ["shutdown", "no_pose"], records  # put, out of order, and said so
    assert any("shutdown record put out of order" in r.getMessage() for r in caplog.records)
