"""`covfleet router` as a subprocess: it routes between sessions that only know it, answers
its status, stops cleanly on SIGTERM and refuses bad input."""
from __future__ import annotations

import signal
import sys
import time

import pytest
import zenoh

from bus_helpers import Proc, free_port, start_router, wait_until, write_lab
from common.bus import open_bus
from common.wire.keys import alive_all, alive_key, pose_key, status_key, target_key
from common.files.lab import load_lab
from common.wire.messages import MAX_PAYLOAD_BYTES, RobotPose, ServiceStatus, now_ns
from services.cli import build_parser
from tests.cli_helpers import covfleet_in_process  # refusals and console commands: no interpreter start-up each

PUBLISHER = """
import sys, time
from common.bus import open_bus
from common.wire.keys import pose_key
from common.files.lab import load_lab
from common.wire.messages import RobotPose, now_ns
lab = load_lab(sys.argv[1])
with open_bus(lab) as bus:
    pub = bus.publisher(pose_key(lab.name, "r1"), RobotPose)
    deadline = time.monotonic() + 10
    while not pub.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    for i in range(20):
        pub.put(RobotPose(stamp=now_ns(), seq=i, robot="r1", x=i, y=0, theta=0, uncertainty=0.03, marker=1))
    time.sleep(0.5)
print("sent", flush=True)
"""


def test_router_routes_between_processes_and_stops_on_sigterm(tmp_path):
    lab_file = write_lab(tmp_path, "routed", free_port())
    lab = load_lab(lab_file)
    router = start_router(lab_file)
    try:
        got: list[RobotPose] = []
        with open_bus(lab) as sub_bus:  # a client: it reaches the publisher only through the router
            sub_bus.subscribe(pose_key(lab.name, "r1"), RobotPose, lambda m, k: got.append(m))
            publisher = Proc([sys.executable, "-c", PUBLISHER, str(lab_file)])
            publisher.wait_line("sent", timeout=20)
            assert publisher.popen.wait(timeout=10) == 0
            assert wait_until(lambda: len(got) == 20)
            assert [m.seq for m in got] == list(range(20))

            # the router is a service like the others: token and status
            assert alive_key(lab.name, "router", "main") in sub_bus.alive_keys(alive_all(lab.name))
            (status,) = sub_bus.query_status(status_key(lab.name, "router", "main"))
            assert status.config["listen"] == lab.network.router_listen
            assert status.pid == router.popen.pid
    finally:
        rc = router.terminate()
    assert rc == 0


def test_a_1_mib_message_through_the_router_holds_up_no_query(tmp_path):
    """A message of 1 MiB (17 of Zenoh's 64 KiB batches; a link's queue holds 2), sent with
    CongestionControl.BLOCK as tests/test_bad_input.py sends its garbage, through the router to a
    subscriber, then a status query through the router: answered within its 2 s, and the message
    arrived whole, twice. With the router's tx runtime handed over to its one rx worker
    (common/bus.py ROUTER_RUNTIME) the routing waited on that worker for a batch only tx could
    free: 5 s (Zenoh's wait_before_close) per message, the query's reply Timeout, then Zenoh
    closed the subscriber's link."""
    lab_file = write_lab(tmp_path, "large", free_port())
    lab = load_lab(lab_file)
    router = start_router(lab_file)
    try:
        with open_bus(lab) as sub_bus, open_bus(lab) as pub_bus:  # two clients, met only through the router
            key = target_key(lab.name, "r1")
            sizes: list[int] = []
            sub_bus.subscribe_raw(key, lambda sample: sizes.append(len(sample.payload.to_bytes())))
            status = ServiceStatus(stamp=now_ns(), service="probe", instance="main", version="0",
                                   started=now_ns(), lab=lab.name)
            sub_bus.declare_status(status_key(lab.name, "probe", "main"), lambda: status)
            deadline = time.monotonic() + 5
            while not sizes and time.monotonic() < deadline:  # until the route is up
                pub_bus.session.put(key, b"{}", congestion_control=zenoh.CongestionControl.BLOCK)
                time.sleep(0.05)
            assert sizes, "no route through the router"
            large = b" " * (MAX_PAYLOAD_BYTES + 128)
            for _ in range(2):
                pub_bus.session.put(key, large, congestion_control=zenoh.CongestionControl.BLOCK)
            t0 = time.monotonic()
            replies = pub_bus.query_status(status_key(lab.name, "probe", "main"), timeout=2.0)
            asked = time.monotonic() - t0
            assert [r.service for r in replies] == ["probe"], f"no status reply in {asked:.2f} s after 1 MiB"
            assert wait_until(lambda: sizes.count(len(large)) == 2), sizes
            (own,) = pub_bus.query_status(status_key(lab.name, "router", "main"))
            assert own.pid == router.popen.pid
    finally:
        rc = router.terminate()
    assert rc == 0
    logged = "".join(router.stdout + router.stderr)
    assert "Unable to push" not in logged and "Closing transport" not in logged, logged[-2000:]


SUBSCRIBER = """
import sys, time
from common.bus import open_bus
from common.files.lab import load_lab
lab = load_lab(sys.argv[1])
with open_bus(lab) as bus:
    got = []
    # the tests' filler chunks are spaces: the first other payload is the one a test waits for
    bus.subscribe_raw(sys.argv[2], lambda sample: got.append(time.time()) if sample.payload.to_bytes().strip() else None)
    print("ready", flush=True)
    while not got:
        time.sleep(0.005)
    print("got it", got[0], flush=True)
"""


def test_a_block_message_to_a_paused_subscriber_holds_up_only_its_own_link(tmp_path):
    """A subscriber that stops reading (SIGSTOP: a process descheduled, paused) fills its socket
    and then its link's queue in the router; a CongestionControl.BLOCK message to it (as an
    e-stop is) then waits in the router's routing for a free batch, on the receive task of the
    sender's link. Meanwhile a status query from another client (another link) is answered
    within 0.6 s: with rx on one worker the whole router waited (no answer). Once the subscriber
    reads again (SIGCONT, well inside the lab's 2 s lease) the router goes on at once: a query on
    the sender's link is answered within 2 s and the subscriber gets the message. With the
    sockets' readiness told by a thread that waits (Zenoh's acc runtime handed over to rx: a
    socket belongs to the reactor of the runtime that accepted it) nothing woke the tx task when
    the socket drained: the router stalled for Zenoh's wait_before_close (5 s), the query got no
    reply, and Zenoh closed the subscriber's link. Zenoh's default runtimes pass."""
    lab_file = write_lab(tmp_path, "paused", free_port())
    lab = load_lab(lab_file)
    router = start_router(lab_file)
    key = target_key(lab.name, "r1")
    slow = Proc([sys.executable, "-c", SUBSCRIBER, str(lab_file), key])
    try:
        slow.wait_line("ready")
        with open_bus(lab) as pub_bus, open_bus(lab) as status_bus, open_bus(lab) as other_bus:
            status = ServiceStatus(stamp=now_ns(), service="probe", instance="main", version="0",
                                   started=now_ns(), lab=lab.name)
            status_bus.declare_status(status_key(lab.name, "probe", "main"), lambda: status)
            time.sleep(0.3)  # the subscriber's and the queryable's declarations reach the router
            slow.popen.send_signal(signal.SIGSTOP)
            chunk = b" " * 60_000
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:  # DROP: fills the socket, then the router's queue drops
                pub_bus.session.put(key, chunk, congestion_control=zenoh.CongestionControl.DROP)
            pub_bus.session.put(key, b"blocked", congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.05)
            t0 = time.monotonic()
            during = other_bus.query_status(status_key(lab.name, "probe", "main"), timeout=0.6)
            asked = time.monotonic() - t0
            slow.popen.send_signal(signal.SIGCONT)
            assert [r.service for r in during] == ["probe"], f"no status reply in {asked:.2f} s during the pause"
            t0 = time.monotonic()
            replies = pub_bus.query_status(status_key(lab.name, "probe", "main"), timeout=2.0)
            asked = time.monotonic() - t0
            assert [r.service for r in replies] == ["probe"], f"no status reply in {asked:.2f} s"
            slow.wait_line("got it", timeout=10)
    finally:
        slow.popen.send_signal(signal.SIGCONT)
        slow.kill()
        rc = router.terminate()
    assert rc == 0
    logged = "".join(router.stdout + router.stderr)
    assert "Unable to push" not in logged and "Closing transport" not in logged, logged[-2000:]




def test_an_estop_reaches_the_others_while_one_of_its_receivers_is_paused(tmp_path):
    """The e-stop's REAL_TIME lane is its own queue on every link: a receiver of the e-stop key
    that stopped reading (its socket and its DATA lane full behind a paused process) holds no
    other receiver's e-stop, whichever the router routes to first. (A BLOCK message in the lane
    the paused receiver filled would wait there, for up to Zenoh's 5 s, before the receivers
    routed after it: docs/status.md, known limits.)"""
    from common.wire.keys import estop_key
    from common.wire.messages import EStop

    lab_file = write_lab(tmp_path, "paused", free_port())
    lab = load_lab(lab_file)
    router = start_router(lab_file)
    key = estop_key(lab.name)
    procs = []
    try:
        # paused first and last: the router's order of routing is not ours to choose
        for _ in range(3):
            procs.append(Proc([sys.executable, "-c", SUBSCRIBER, str(lab_file), key]))
            procs[-1].wait_line("ready")
        paused, bridge, paused2 = procs
        with open_bus(lab) as bus:
            time.sleep(0.3)  # the subscribers' declarations reach the router
            for p in (paused, paused2):
                p.popen.send_signal(signal.SIGSTOP)
            chunk = b" " * 60_000
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:  # the DATA lane: fills the paused ones' sockets and queues
                bus.session.put(key, chunk, congestion_control=zenoh.CongestionControl.DROP)
            time.sleep(0.3)  # the running one has taken the chunks
            sent = time.time()
            bus.publisher(key, EStop).put(EStop(stamp=now_ns(), engaged=True, reason="test", source="test"))
            line = bridge.wait_line("got it", timeout=5)
            assert float(line.split()[2]) - sent < 0.5, line
    finally:
        for p in procs:
            p.popen.send_signal(signal.SIGCONT)
            p.kill()
        rc = router.terminate()
    assert rc == 0


def test_sessions_of_two_routers_do_not_meet(tmp_path):
    """Scouting is off: a session connected to one router never hears another router's traffic."""
    lab_a = write_lab(tmp_path, "iso", free_port(), filename="a.toml")
    lab_b = write_lab(tmp_path, "iso", free_port(), filename="b.toml")
    ra, rb = start_router(lab_a), start_router(lab_b)
    try:
        got: list[RobotPose] = []
        with open_bus(load_lab(lab_a)) as a, open_bus(load_lab(lab_b)) as b:
            b.subscribe(pose_key("iso", "r1"), RobotPose, lambda m, k: got.append(m))
            pub = a.publisher(pose_key("iso", "r1"), RobotPose)
            for i in range(10):
                pub.put(RobotPose(stamp=now_ns(), seq=i, robot="r1", x=0, y=0, theta=0, uncertainty=0, marker=1))
            assert not wait_until(lambda: bool(got), timeout=1.0)
            assert not pub.matching
    finally:
        assert ra.terminate() == 0 and rb.terminate() == 0


def test_router_refuses_a_bad_endpoint_with_status_2():
    out = covfleet_in_process("router", "--listen", "127.0.0.1:7447")
    assert out.returncode == 2
    assert "endpoint '127.0.0.1:7447'" in out.stderr and "proto/host:port" in out.stderr


def test_a_misspelt_log_level_is_refused_with_status_2(capsys):
    from services.cli import main

    for command in (["router"], ["status"], ["estop"], ["recorder"], ["replay", "run.mcap"]):
        with pytest.raises(SystemExit) as exit_:
            main([*command, "--log-level", "verbose"])
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and "--log-level: 'verbose' is not one of DEBUG, INFO, WARNING, ERROR" in err, err
        args = build_parser().parse_args([*command, "--log-level", "debug"])
        assert args.log_level == "DEBUG"


def test_router_refuses_a_bad_lab_file_with_the_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[network]\nmode = "mesh"\n')
    out = covfleet_in_process("router", "--config", str(bad))
    assert out.returncode == 2
    assert "network.mode" in out.stderr and "'mesh'" in out.stderr


def test_router_refuses_a_port_in_use(tmp_path):
    lab_file = write_lab(tmp_path, "busy", free_port())
    first = start_router(lab_file)
    try:
        out = covfleet_in_process("router", "--config", str(lab_file))
        assert out.returncode == 2
        assert "cannot open the Zenoh session" in out.stderr
    finally:
        assert first.terminate() == 0


def test_status_lists_the_running_services_and_estop_reaches_subscribers(tmp_path):
    from common.wire.keys import estop_key
    from common.wire.messages import EStop

    lab_file = write_lab(tmp_path, "console", free_port())
    lab = load_lab(lab_file)
    router = start_router(lab_file)
    try:
        out = covfleet_in_process("status", "--config", str(lab_file))
        assert out.returncode == 0, out.stderr
        assert "lab console: 1 service(s) alive" in out.stdout
        assert f"router/main: pid {router.popen.pid}" in out.stdout

        got: list[EStop] = []
        with open_bus(lab) as bus:
            bus.subscribe(estop_key(lab.name), EStop, lambda m, k: got.append(m))
            out = covfleet_in_process("estop", "--config", str(lab_file), "--reason", "hands up")
            assert out.returncode == 0, out.stderr
            assert "e-stop ENGAGED" in out.stdout
            out = covfleet_in_process("estop", "--config", str(lab_file), "--release")
            assert out.returncode == 0, out.stderr
            assert wait_until(lambda: len(got) == 2)
        assert [(m.engaged, m.reason) for m in got] == [(True, "hands up"), (False, "operator")]
        assert got[0].source.startswith("cli@")
        # nobody listening: the operator is told
        out = covfleet_in_process("estop", "--config", str(lab_file))
        assert out.returncode == 1 and "no subscriber matched" in out.stderr
    finally:
        assert router.terminate() == 0
    out = covfleet_in_process("status", "--config", str(lab_file))
    assert out.returncode == 2 and "cannot open the Zenoh session" in out.stderr
