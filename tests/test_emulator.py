"""The AmigoBot emulator on real ptys, driven byte by byte by a raw client (not AmigoLink), so the
robot side is checked independently of the driver."""
from __future__ import annotations

import math
import os
import re
import select
import subprocess
import sys
import time
import tty
from pathlib import Path

import pytest

from bus_helpers import wait_until
from services.robot_bridge import arcos
from services.robot_bridge.arcos import Cmd, PacketParser
from services.robot_bridge.emulator import EmulatedRobot, EmulatorFleet, FlashSettings

pytestmark = pytest.mark.timeout(60)

COVFLEET = str(Path(sys.executable).with_name("covfleet"))   # the installed entry point


class RawClient:
    """Opens the pty path like a serial port and speaks raw ARCOS bytes."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.fd)
        self.parser = PacketParser()

    def send(self, packet: bytes) -> None:
        os.write(self.fd, packet)

    def packets(self, seconds: float) -> list[tuple[float, bytes]]:
        """All packets received during `seconds` (with arrival times)."""
        out = []
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            r, _, _ = select.select([self.fd], [], [], left)
            if r:
                now = time.monotonic()
                out += [(now, p) for p in self.parser.feed(os.read(self.fd, 4096), now)]
        return out

    def expect(self, wanted_id: int, timeout: float = 1.0) -> bytes:
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            r, _, _ = select.select([self.fd], [], [], left)
            if r:
                for p in self.parser.feed(os.read(self.fd, 4096)):
                    if p[0] == wanted_id:
                        return p
        raise AssertionError(f"no packet with id {wanted_id:#x} within {timeout} s")

    def handshake(self) -> arcos.SyncIdentity:
        self.send(arcos.command(Cmd.SYNC0))
        self.expect(0)
        self.send(arcos.command(Cmd.SYNC1))
        self.expect(1)
        self.send(arcos.command(Cmd.SYNC2))
        identity = arcos.decode_sync2(self.expect(2))
        self.send(arcos.command(Cmd.OPEN, 1))
        return identity

    def open_and_enable(self) -> None:
        self.handshake()
        self.send(arcos.command(Cmd.ENABLE, 1))
        self.expect(0x32)

    def close(self) -> None:
        os.close(self.fd)


@pytest.fixture
def robot():
    r = EmulatedRobot("robot0", (1.0, 2.0, math.pi / 2)).start()
    yield r
    r.stop()


@pytest.fixture
def client(robot):
    c = RawClient(robot.pty_path)
    yield c
    c.close()


def test_pty_path_is_a_raw_tty(robot):
    assert os.path.islink(robot.pty_path) and os.path.realpath(robot.pty_path) == robot.device_path
    fd = os.open(robot.pty_path, os.O_RDWR | os.O_NOCTTY)
    try:
        assert os.isatty(fd)
    finally:
        os.close(fd)


def test_sync_echoes_are_byte_exact_and_sync2_names_the_robot(robot, client):
    client.send(bytes.fromhex("FA FB 03 00 00 00"))
    assert client.packets(0.3)[0][1] == b"\x00"
    client.send(bytes.fromhex("FA FB 03 01 00 01"))
    assert client.packets(0.3)[0][1] == b"\x01"
    client.send(bytes.fromhex("FA FB 03 02 00 02"))
    identity = arcos.decode_sync2(client.packets(0.3)[0][1])
    assert identity == arcos.SyncIdentity("covfleet-robot0", "Pioneer", "amigo-sh")
    assert not robot.is_open
    client.send(arcos.command(Cmd.OPEN, 1))
    assert wait_until(lambda: robot.is_open, 1.0)


def test_amigo_subclass_is_announced():
    with EmulatedRobot("old", subclass="amigo") as r:
        c = RawClient(r.pty_path)
        try:
            assert c.handshake().subclass == "amigo"
        finally:
            c.close()


def test_sip_every_100_ms_while_open_and_none_before(robot, client):
    assert client.packets(0.35) == []                    # closed: silent
    client.handshake()
    sips = [(t, p) for t, p in client.packets(1.5) if p[0] in arcos.SIP_TYPES]
    assert 10 <= len(sips) <= 17
    gaps = [b[0] - a[0] for a, b in zip(sips, sips[1:])]
    assert 0.08 <= sum(gaps) / len(gaps) <= 0.14          # monotonic schedule: no drift
    sip = arcos.decode_sip(sips[-1][1])
    assert sip.battery == 126 and sip.flags & 1 == 0       # motors not enabled yet


def test_unknown_commands_are_ignored(robot, client):
    client.open_and_enable()
    for cmd in (99, 200, 255, 14):
        client.send(arcos.command(cmd, 5))
    client.send(arcos.command_str(Cmd.SAY, b"\x05\x10"))
    assert any(p[0] in arcos.SIP_TYPES for _, p in client.packets(0.4))
    assert robot.is_open and robot.velocity() == (0.0, 0.0)


def test_config_request_returns_a_configpac(robot, client):
    client.open_and_enable()
    client.send(arcos.command(Cmd.CONFIG, 1))
    cfg = arcos.decode_config(client.expect(0x20))
    assert (cfg.robot_class, cfg.subclass, cfg.watchdog_ms, cfg.autobaud) == ("Pioneer", "amigo-sh", 2000, 2)
    assert cfg.transveltop == 1000 and cfg.rotveltop == 300 and cfg.sip_cycle_ms == 100


def test_motion_integrates_in_the_floor_frame_and_odometry_in_its_own(robot, client):
    client.open_and_enable()
    client.send(arcos.command(Cmd.VEL, 250))
    time.sleep(1.5)
    client.send(arcos.command(Cmd.VEL, 0))
    assert wait_until(lambda: robot.velocity()[0] == 0.0, 2.0)
    x, y, th = robot.true_pose()
    ox, oy, oth = robot.odometry_pose()
    assert x == pytest.approx(1.0, abs=1e-6) and th == pytest.approx(math.pi / 2)   # heading +y
    dist = y - 2.0
    assert 0.3 < dist < 0.4                               # 0.25 m/s for 1.5 s with ramps
    assert ox == pytest.approx(dist, abs=1e-6) and abs(oy) < 1e-6 and oth == pytest.approx(0.0)
    sips = [arcos.decode_sip(p) for _, p in client.packets(0.3) if p[0] in arcos.SIP_TYPES]
    assert sips[-1].x == round(dist * 1000) and sips[-1].y == 0 and not sips[-1].moving


def test_acceleration_is_trapezoidal_and_velocity_capped(robot, client):
    client.open_and_enable()
    client.send(arcos.command(Cmd.VEL, 2000))             # above TRANSVELTOP (1000 mm/s)
    time.sleep(0.2)
    v_early = robot.velocity()[0]
    assert 0.03 < v_early < 0.2                           # 500 mm/s² for ~0.2 s ≈ 0.1 m/s
    assert robot.setpoint[0] == pytest.approx(1.0)
    time.sleep(1.2)
    client.send(arcos.command(Cmd.PULSE))                # keep the watchdog fed
    time.sleep(1.1)
    assert robot.velocity()[0] == pytest.approx(1.0)
    client.send(arcos.command(Cmd.SETA, -2000))           # faster deceleration
    client.send(arcos.command(Cmd.VEL, 0))
    time.sleep(0.3)
    assert robot.velocity()[0] < 0.6


def test_setv_setrv_cap_later_commands_and_close_restores_flash(robot, client):
    client.open_and_enable()
    client.send(arcos.command(Cmd.SETV, 300) + arcos.command(Cmd.SETRV, 45))
    client.send(arcos.command(Cmd.VEL, 800) + arcos.command(Cmd.RVEL, -90))
    assert wait_until(lambda: robot.setpoint == (pytest.approx(0.3), pytest.approx(-math.radians(45))), 1.0)
    client.send(arcos.command(Cmd.SETV, 5000))                # capped at TRANSVELTOP
    client.send(arcos.command(Cmd.VEL, 5000))
    assert wait_until(lambda: robot.setpoint[0] == pytest.approx(1.0), 1.0)
    client.send(arcos.command(Cmd.SETV, 200))
    client.send(arcos.command(Cmd.CLOSE, 1))                  # back to FLASH values on CLOSE
    assert wait_until(lambda: not robot.is_open, 1.0)
    client.handshake()
    client.send(arcos.command(Cmd.VEL, 800))
    assert wait_until(lambda: robot.setpoint[0] == pytest.approx(0.8), 1.0)


def test_rotation_and_vel2(robot, client):
    client.open_and_enable()
    client.send(arcos.command(Cmd.RVEL, 90))
    time.sleep(1.0)
    assert robot.velocity()[1] == pytest.approx(math.radians(90))
    client.send(arcos.command(Cmd.VEL2, arcos.vel2_arg(200, 200)))   # VEL2 replaces VEL/RVEL
    assert wait_until(lambda: robot.velocity() == (pytest.approx(0.2), pytest.approx(0.0)), 2.0)
    sips = [arcos.decode_sip(p) for _, p in client.packets(0.25) if p[0] in arcos.SIP_TYPES]
    assert sips[-1].left_vel == 200 and sips[-1].right_vel == 200 and sips[-1].moving


def test_watchdog_stops_the_drives_about_2_s_after_the_last_command(robot, client):
    client.open_and_enable()
    client.send(arcos.command(Cmd.VEL, 300))
    last_command = time.monotonic()
    assert wait_until(lambda: robot.velocity()[0] > 0.29, 1.5)
    assert wait_until(lambda: robot.watchdog_tripped, 3.5)
    received = robot.commands[-1][0]                      # when the robot got the VEL
    assert last_command <= received < last_command + 0.5
    assert robot.watchdog_tripped_at - received == pytest.approx(2.0, abs=0.02)
    assert wait_until(lambda: robot.velocity()[0] == 0.0, 1.5)
    # any command revives it and it accelerates back to the old setpoint (the hazard)
    client.send(arcos.command(Cmd.PULSE))
    assert wait_until(lambda: robot.velocity()[0] > 0.2, 1.5)


def test_e_stop_stops_at_once_and_stays_stopped_until_a_new_velocity(robot, client):
    client.open_and_enable()
    client.send(arcos.command(Cmd.VEL, 400))
    client.send(arcos.command(Cmd.RVEL, 20))
    assert wait_until(lambda: robot.velocity()[0] > 0.39, 2.0)
    client.send(arcos.command(Cmd.E_STOP))
    assert wait_until(lambda: robot.velocity() == (0.0, 0.0), 0.2)
    for _ in range(3):
        client.send(arcos.command(Cmd.PULSE))
        time.sleep(0.15)
    assert robot.velocity() == (0.0, 0.0)
    client.send(arcos.command(Cmd.VEL, 100))
    assert wait_until(lambda: robot.velocity()[0] > 0.05, 1.0)


def test_stop_decelerates_normally(robot, client):
    client.open_and_enable()
    client.send(arcos.command(Cmd.VEL, 500))
    assert wait_until(lambda: robot.velocity()[0] > 0.49, 2.0)
    client.send(arcos.command(Cmd.STOP))
    time.sleep(0.3)
    assert 0.2 < robot.velocity()[0] < 0.45                 # 500 mm/s² from 0.5 m/s
    assert wait_until(lambda: robot.velocity()[0] == 0.0, 1.5)
    assert robot.motors_enabled and robot.is_open


def test_seto_resets_odometry(robot, client):
    client.open_and_enable()
    client.send(arcos.command(Cmd.VEL, 300))
    time.sleep(0.6)
    client.send(arcos.command(Cmd.VEL, 0))
    assert wait_until(lambda: robot.velocity()[0] == 0.0, 2.0)
    assert robot.odometry_pose()[0] > 0.05
    client.send(arcos.command(Cmd.SETO))
    assert wait_until(lambda: robot.odometry_pose() == pytest.approx((0, 0, 0), abs=1e-9), 1.0)


def test_close_disables_motors_and_stops_sips(robot, client):
    client.open_and_enable()
    client.send(arcos.command(Cmd.CLOSE, 1))
    assert wait_until(lambda: not robot.is_open, 1.0)
    client.packets(0.15)                                    # drain the SIP that may be in flight
    assert client.packets(0.3) == [] and not robot.motors_enabled


def test_stall_against_the_wall():
    wall = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
    with EmulatedRobot("r", (0.5, 0.0, 0.0), wall=wall, body_radius=0.15) as robot:
        c = RawClient(robot.pty_path)
        try:
            c.open_and_enable()
            c.send(arcos.command(Cmd.VEL, 500))
            c.send(arcos.command(Cmd.SONAR, 1))
            assert wait_until(lambda: robot.stalled, 3.0)
            x, _, _ = robot.true_pose()
            assert 0.8 < x <= 0.85 + 1e-9                  # stopped at the wall minus the body radius
            sips = [arcos.decode_sip(p) for _, p in c.packets(0.35) if p[0] in arcos.SIP_TYPES]
            assert sips[-1].stall_bumpers == 0x0101 and sips[-1].left_vel == 0
            assert sips[-1].flags & 2 and dict(sips[-1].sonar)[2] < 250   # front sonar sees the wall
            c.send(arcos.command(Cmd.VEL, -200))           # backing away is allowed
            assert wait_until(lambda: robot.true_pose()[0] < 0.75, 2.0)
            assert not robot.stalled
        finally:
            c.close()


def test_corrupted_bytes_are_dropped_by_the_robot(robot, client):
    client.open_and_enable()
    robot.corrupt_fraction = 0.3
    pulses = arcos.command(Cmd.PULSE) * 60  # 20 left no bad checksum in ~0.3 % of runs
    received_before = robot.bytes_in
    client.send(pulses)
    # corruption stays on until the robot has read every byte (a busy machine may take a while)
    assert wait_until(lambda: robot.bytes_in >= received_before + len(pulses), 5.0)
    robot.corrupt_fraction = 0.0
    # a corrupted COUNT makes the parser wait for bytes that never come; the next clean bytes,
    # more than its 0.1 s stale time later, make it give that candidate up and check the rest
    client.packets(0.3)
    client.send(arcos.command(Cmd.PULSE))
    assert wait_until(lambda: robot.bad_checksums > 0, 1.0) and robot.is_open


def test_dropped_bytes_lose_packets_but_not_the_robot(robot, client):
    client.open_and_enable()
    robot.drop_fraction = 0.02
    got = client.packets(2.0)
    robot.drop_fraction = 0.0
    sips = [p for _, p in got if p[0] in arcos.SIP_TYPES]
    assert 3 <= len(sips) <= 17                 # ~47 % of 20 37-byte SIPs survive 2 % byte loss
    assert client.parser.bad_checksums + client.parser.garbage_bytes > 0
    assert len([p for _, p in client.packets(0.5) if p[0] in arcos.SIP_TYPES]) >= 4


def test_silent_for_sends_nothing_then_resumes(robot, client):
    client.open_and_enable()
    robot.silent_for(0.6)
    client.packets(0.12)
    assert client.packets(0.4) == []
    assert any(p[0] in arcos.SIP_TYPES for _, p in client.packets(0.5))


def test_disappear_and_reappear_at_the_same_path(robot, client):
    client.open_and_enable()
    robot.disappear()
    assert not os.path.exists(robot.pty_path) and not robot.present
    with pytest.raises(OSError):                           # the open client is hung up
        for _ in range(20):
            r, _, _ = select.select([client.fd], [], [], 0.2)
            if r and os.read(client.fd, 4096) == b"":
                raise OSError("EOF")
    robot.reappear()
    assert os.path.islink(robot.pty_path) and robot.is_open      # robot kept its session
    c2 = RawClient(robot.pty_path)
    try:
        assert any(p[0] in arcos.SIP_TYPES for _, p in c2.packets(0.4))
    finally:
        c2.close()
    assert robot.device_path is not None and os.path.exists(robot.device_path)


def test_fleet_runs_robots_on_separate_ptys():
    poses = [(0.0, 0.0, 0.0), (0.5, 0.0, 1.0), (-0.5, 0.2, -1.0)]
    with EmulatorFleet(poses, subclass="amigo", flash=FlashSettings(watchdog_ms=1500)) as fleet:
        paths = [r.pty_path for r in fleet.robots]
        assert len(set(paths)) == 3 and all(os.path.exists(p) for p in paths)
        assert [r.true_pose() for r in fleet.robots] == [pytest.approx(p) for p in poses]
        assert fleet["robot1"].subclass == "amigo" and fleet["robot1"].flash.watchdog_ms == 1500
        c = RawClient(fleet["robot2"].pty_path)
        try:
            c.open_and_enable()
            c.send(arcos.command(Cmd.VEL, 200))
            time.sleep(0.5)
            assert fleet["robot2"].true_pose() != pytest.approx(poses[2])
            assert fleet["robot0"].true_pose() == pytest.approx(poses[0])
        finally:
            c.close()
        directory = fleet.directory
    assert not os.path.exists(directory)


def test_fleet_rejects_bad_arguments():
    with pytest.raises(ValueError, match="initial_poses: empty"):
        EmulatorFleet([])
    with pytest.raises(ValueError, match="labels: 1 labels for 2"):
        EmulatorFleet([(0, 0, 0), (1, 0, 0)], labels=["a"])


def test_emulate_command_announces_ptys_and_stops_on_sigterm(tmp_path):
    proc = subprocess.Popen([COVFLEET, "robot", "emulate", "--robots", "2",
                             "--dir", str(tmp_path), "--pose", "0,0,0", "--pose", "1,0,3.1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=os.getcwd())
    try:
        lines = []
        while (line := proc.stdout.readline().strip()) != "ready":
            assert line, proc.stderr.read()
            lines.append(line)
        assert [ln.split()[0] for ln in lines] == ["robot0", "robot1"]
        path = lines[1].split()[1]
        assert path == str(tmp_path / "robot1") and os.path.exists(path)
        c = RawClient(path)
        try:
            assert c.handshake().subclass == "amigo-sh"
        finally:
            c.close()
    finally:
        proc.terminate()
        assert proc.wait(timeout=10) == 0
    assert not os.path.exists(tmp_path / "robot1")


def test_emulate_command_rejects_a_bad_pose():
    res = subprocess.run([COVFLEET, "robot", "emulate", "--pose", "1,2"],
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 2 and "--pose: '1,2'" in res.stderr


def test_sim_fault_requests_name_a_bad_parameter(tmp_path):
    from common.files.lab import parse_lab
    from services.sim.service import World

    lab = parse_lab({"region": {"vertices": [[-1, -1], [1, -1], [1, 1], [-1, 1]]},
                     "robots": [{"id": "r1", "marker": 10, "port": str(tmp_path / "tty" / "r1")}]})
    world = World(lab).start()
    try:
        assert os.path.islink(tmp_path / "tty" / "r1")  # the robot's port, as the bridge would open it
        for params, says in (({"robot": "r1", "silent": "abc"}, "silent='abc': not a number"),
                             ({"robot": "r1", "corrupt": "2"}, "corrupt='2': must be between 0 and 1"),
                             ({"robot": "r1", "hide": "nan"}, "hide='nan': must be between 0 and inf"),
                             ({"robot": "r9", "hide": "1"}, "robot='r9': no such robot"),
                             ({"robot": "r1"}, "give one of"),
                             ({"robot": "r1", "silent": "3", "corrupt": "-1"}, "corrupt='-1'")):
            with pytest.raises(ValueError, match=re.escape(says)):
                world.apply_fault(params)
        # nothing of a refused request was applied (not even its valid silent=3)
        assert world.by_id["r1"].corrupt_fraction == 0.0 and world.by_id["r1"]._silent_until == 0.0
        assert world.apply_fault({"robot": "r1", "corrupt": "0.01"}) == "r1: corrupt 0.01"
        assert world.by_id["r1"].corrupt_fraction == 0.01
    finally:
        world.stop()
    assert not (tmp_path / "tty").exists()  # the folder it made for the ports went with them
