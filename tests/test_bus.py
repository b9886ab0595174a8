"""The bus layer on real Zenoh sessions through a real `covfleet router` on 127.0.0.1:
session config, typed pub/sub with malformed payloads dropped and counted, liveliness,
the status queryable, the service base's signals and its periodic loop."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from bus_helpers import REPO, Proc, free_port, start_router, wait_until, write_lab
from common.bus import BusError, TypedSubscriber, endpoints, open_bus, zenoh_config
from common.wire.keys import (alive_all, alive_key, all_robots_key, estop_key, pose_key, state_key, status_key,
                              target_key)
from common.files.lab import LabConfigError, load_lab, parse_lab
from common.wire.messages import EStop, RobotPose, Target, encode, encoding_of, now_ns
from services.service import PeriodicLoop, Service

PROBE = """
import sys
from common.files.lab import load_lab
from services.service import Service
lab = load_lab(sys.argv[1])
with Service("probe", sys.argv[2], lab, config={"answer": 42, "name": "probe"}) as svc:
    svc.counters["ticks"] = 3
    print("ready", flush=True)
    svc.wait()
print("closed cleanly", flush=True)
"""


@pytest.fixture(scope="module")
def lab_file(tmp_path_factory):
    directory = tmp_path_factory.mktemp("bus")
    path = write_lab(directory, "bustest", free_port())
    router = start_router(path)
    yield path
    assert router.terminate() == 0


@pytest.fixture
def lab(lab_file):
    return load_lab(lab_file)


@pytest.fixture
def two_buses(lab):
    a, b = open_bus(lab), open_bus(lab)
    yield a, b
    a.close()
    b.close()


def pose(seq: int, robot: str = "r1") -> RobotPose:
    return RobotPose(stamp=now_ns(), seq=seq, robot=robot, x=1.0, y=2.0, theta=0.0, uncertainty=0.03, marker=1)


# -- config -----------------------------------------------------------------------

def _get(conf: zenoh.Config, path: str):
    return json.loads(conf.get_json(path))


def test_client_config_has_explicit_endpoints_and_no_scouting():
    net = parse_lab({"network": {"connect": ["tcp/127.0.0.1:7999"], "lease_ms": 1500}}).network
    conf = zenoh_config(net)
    assert _get(conf, "mode") == "client"
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7999"]
    assert _get(conf, "listen/endpoints") == []
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "scouting/gossip/enabled") is False
    assert _get(conf, "transport/link/tx/lease") == 1500


def test_router_and_peer_listen_only_where_told():
    net = parse_lab({"network": {"router_listen": ["tcp/127.0.0.1:7998"]}}).network
    router = zenoh_config(net, mode="router")
    assert _get(router, "listen/endpoints") == ["tcp/127.0.0.1:7998"]
    assert _get(router, "connect/endpoints") == []
    peer = zenoh_config(net, mode="peer")
    assert _get(peer, "listen/endpoints") == []  # never zenoh's default of every interface


def test_tls_and_user_password_are_configured(tmp_path):
    net = parse_lab({"network": {"tls": {"root_ca_certificate": "ca.pem", "certificate": "me.pem",
                                         "private_key": "me.key"},
                                 "user": "planner", "password": "secret"}}).network
    conf = zenoh_config(net, mode="router", base_dir=tmp_path)
    assert _get(conf, "transport/link/tls/root_ca_certificate") == str(tmp_path / "ca.pem")
    assert _get(conf, "transport/link/tls/connect_certificate") == str(tmp_path / "me.pem")
    assert _get(conf, "transport/link/tls/listen_private_key") == str(tmp_path / "me.key")
    assert _get(conf, "transport/link/tls/enable_mtls") is True
    assert _get(conf, "transport/auth/usrpwd/user") == "planner"
    assert _get(conf, "transport/auth/usrpwd/password") == "secret"


def test_user_without_password_is_refused():
    # refused when the lab file is loaded (naming the section), before any service opens a bus
    for network in ({"user": "planner"}, {"password": "secret"}):
        with pytest.raises(LabConfigError, match="lab file: network: user and password must be given together"):
            parse_lab({"network": network})


@pytest.mark.parametrize("field,value", [("connect", "127.0.0.1:7447"), ("connect", "tcp/127.0.0.1"),
                                         ("listen", "tcp/127.0.0.1:port"), ("router_listen", "tcp/:7447"),
                                         ("connect", "tcp/127.0.0.1:70000"), ("connect", "7447")])
def test_a_malformed_endpoint_in_the_lab_file_is_refused_with_the_field(field, value):
    with pytest.raises(LabConfigError) as err:
        parse_lab({"network": {field: [value]}})
    assert f"network.{field}" in str(err.value) and f"endpoint {value!r}" in str(err.value)
    assert "proto/host:port" in str(err.value)
    with pytest.raises(BusError, match="proto/host:port"):  # the command line's --connect/--listen too
        endpoints([value])


def test_well_formed_endpoints_are_accepted():
    good = ["tcp/127.0.0.1:7447", "tls/router.lab:7448", "udp/[::1]:7447", "tcp/10.0.0.2:7447#iface=eth0",
            "unixsock-stream/tmp/zenoh.sock"]
    assert parse_lab({"network": {"connect": good}}).network.connect == good
    assert endpoints(good) == good


def test_bad_base_config_file_is_refused_with_its_name(tmp_path):
    (tmp_path / "z.json5").write_text("{ mode: 'client', no_such_key: 1 }")
    net = parse_lab({"network": {"config_file": "z.json5"}}).network
    with pytest.raises(BusError, match="config_file 'z.json5'"):
        zenoh_config(net, base_dir=tmp_path)


def test_client_without_router_fails_with_the_endpoint_named():
    lab = parse_lab({"network": {"connect": [f"tcp/127.0.0.1:{free_port()}"]}})
    t0 = time.monotonic()
    with pytest.raises(BusError, match="cannot open the Zenoh session .*127.0.0.1") as err:
        open_bus(lab, retry_for=0.3)
    assert ".rs:" not in str(err.value), err.value  # Zenoh's Rust source locations are not the user's business
    assert time.monotonic() - t0 < 10


# -- typed publish / subscribe ------------------------------------------------------

def test_typed_messages_arrive_as_models(two_buses):
    a, b = two_buses
    got: list[tuple[RobotPose, str]] = []
    b.subscribe(all_robots_key(a.lab, "pose"), RobotPose, lambda m, k: got.append((m, k)))
    pub = a.publisher(pose_key(a.lab, "r1"), RobotPose)
    assert wait_until(lambda: pub.matching)
    sent = [pose(i) for i in range(50)]
    for m in sent:
        pub.put(m)
    assert wait_until(lambda: len(got) == 50)
    assert [m for m, _ in got] == sent
    assert {k for _, k in got} == {pose_key(a.lab, "r1")}
    with pytest.raises(TypeError, match="sends RobotPose, got Target"):
        pub.put(Target(stamp=now_ns(), seq=1, robot="r1", x=0, y=0, valid_until=now_ns()))


def test_malformed_payloads_are_counted_and_dropped_while_good_ones_arrive(two_buses, caplog):
    a, b = two_buses
    got: list[RobotPose] = []
    sub: TypedSubscriber = b.subscribe(all_robots_key(a.lab, "pose"), RobotPose,
                                       lambda m, k: got.append(m), max_bytes=4096)
    pub = a.publisher(pose_key(a.lab, "r1"), RobotPose)
    assert wait_until(lambda: pub.matching)
    good = encode(pose(0))
    bad = [
        (b"{not json", None, "not_json"),
        (good.replace(b'"x":1.0', b'"x":NaN'), None, "schema"),
        (good.replace(b'"x":1.0', b'"x":Infinity'), None, "schema"),
        (good[:-1] + b',"extra":1}', None, "schema"),
        (b'{"stamp":1}', None, "schema"),
        (b"[" + b"1," * 3000 + b"1]", None, "too_large"),
        (encode(Target(stamp=now_ns(), seq=1, robot="r1", x=0, y=0, valid_until=now_ns())), encoding_of(Target), "unknown_type"),
        (good, "application/json;Teleport", "unknown_type"),
        (encode(pose(0, robot="r2")), None, "schema"),  # robot r2 on r1's key
    ]
    for i in range(3):
        for payload, enc, _ in bad:
            pub.put_raw(payload, enc)
        pub.put(pose(i))
    assert wait_until(lambda: len(got) == 3 and sub.drops.total == 3 * len(bad))
    assert [m.seq for m in got] == [0, 1, 2]
    expected: dict[str, int] = {}
    for _, _, kind in bad:
        expected[kind] = expected.get(kind, 0) + 3
    assert dict(sub.drops.counts) == expected
    assert sub.counters()["received"] == 3 and sub.counters()["dropped_schema"] == expected["schema"]
    # logged once per kind, not once per message
    drop_lines = [r for r in caplog.records if "dropped" in r.getMessage()]
    assert len(drop_lines) == len(expected)


def test_skipped_keys_go_to_the_other_subscriber_only_and_are_never_decoded(two_buses):
    # a bridge's guard listens to robot/*/pose but leaves its own robot's pose to on_pose
    a, b = two_buses
    own: list[int] = []
    others: list[tuple[str, int]] = []
    b.subscribe(pose_key(a.lab, "r1"), RobotPose, lambda m, k: own.append(m.seq))
    guard = b.subscribe(all_robots_key(a.lab, "pose"), RobotPose, lambda m, k: others.append((m.robot, m.seq)),
                        skip_keys=[pose_key(a.lab, "r1")])
    p1, p2 = a.publisher(pose_key(a.lab, "r1"), RobotPose), a.publisher(pose_key(a.lab, "r2"), RobotPose)
    assert wait_until(lambda: p1.matching and p2.matching)
    for i in range(5):
        p1.put(pose(i))
        p1.put_raw(b"{not json")  # not even decoded on the skipped key: not counted there
        p2.put(pose(i, robot="r2"))
    assert wait_until(lambda: len(own) == 5 and len(others) == 5)
    time.sleep(0.1)
    assert own == list(range(5)) and others == [("r2", i) for i in range(5)]
    assert guard.received == 5 and guard.drops.total == 0


@pytest.mark.parametrize("drained", [False, True])
def test_a_remote_only_subscriber_never_sees_its_own_sessions_puts(two_buses, drained):
    # a bridge puts its command records on the session its robot/*/cmd subscriber is on: Zenoh
    # delivers them to it locally unless the subscriber takes remote samples only
    a, b = two_buses
    mine: list[tuple[str, int]] = []
    everything: list[tuple[str, int]] = []
    kw = {"channel": 64} if drained else {}
    remote = b.subscribe(all_robots_key(a.lab, "pose"), RobotPose, lambda m, k: mine.append((m.robot, m.seq)),
                         remote_only=True, **kw)
    b.subscribe(all_robots_key(a.lab, "pose"), RobotPose, lambda m, k: everything.append((m.robot, m.seq)))
    theirs, own = a.publisher(pose_key(a.lab, "r2"), RobotPose), b.publisher(pose_key(a.lab, "r1"), RobotPose)
    assert wait_until(lambda: theirs.matching)
    for i in range(5):
        own.put(pose(i, robot="r1"))
        theirs.put(pose(i, robot="r2"))
    assert wait_until(lambda: len(everything) == 10)
    time.sleep(0.1)
    if drained:
        remote.drain()
    assert sorted(everything) == sorted([("r1", i) for i in range(5)] + [("r2", i) for i in range(5)])
    assert mine == [("r2", i) for i in range(5)] and remote.received == 5


def test_the_control_path_travels_in_its_own_priority_lanes_through_the_router(two_buses):
    # e-stop alone on top and never dropped; poses and targets above the data; the rest DATA; none express
    from common.wire.messages import RobotState

    a, b = two_buses
    seen: dict[str, zenoh.Sample] = {}
    b.subscribe_raw(f"covfleet/{a.lab}/**", lambda sample: seen.setdefault(str(sample.key_expr).rsplit("/", 1)[-1], sample))
    time.sleep(0.1)
    t = now_ns()
    sends = {"pose": (pose_key(a.lab, "r1"), pose(0)),
             "target": (target_key(a.lab, "r1"), Target(stamp=t, seq=1, robot="r1", x=0, y=0, valid_until=t)),
             "state": (state_key(a.lab, "r1"), RobotState(stamp=t, robot="r1", link="up")),
             "estop": (estop_key(a.lab), EStop(stamp=t, engaged=False, reason="test", source="pytest"))}
    pubs = {name: a.publisher(key, type(msg)) for name, (key, msg) in sends.items()}
    assert wait_until(lambda: all(p.matching for p in pubs.values()))
    for name, (key, msg) in sends.items():
        pubs[name].put(msg)
    assert wait_until(lambda: set(sends) <= set(seen))
    qos = {name: (seen[name].priority, seen[name].congestion_control, seen[name].express) for name in sends}
    P, C = zenoh.Priority, zenoh.CongestionControl
    assert qos == {"estop": (P.REAL_TIME, C.BLOCK, False), "pose": (P.INTERACTIVE_HIGH, C.DROP, False),
                   "target": (P.INTERACTIVE_HIGH, C.DROP, False), "state": (P.DATA, C.DROP, False)}, qos
    later: list[zenoh.Sample] = []  # Bus.put's one-off e-stop too
    b.subscribe_raw(estop_key(a.lab), later.append)
    time.sleep(0.1)
    a.put(estop_key(a.lab), EStop(stamp=now_ns(), engaged=False, reason="one-off", source="pytest"))
    assert wait_until(lambda: later)
    assert (later[0].priority, later[0].congestion_control) == (P.REAL_TIME, C.BLOCK)


def test_a_failing_handler_never_stops_the_subscriber(two_buses):
    a, b = two_buses
    seen: list[int] = []

    def handler(m: RobotPose, key: str) -> None:
        seen.append(m.seq)
        if m.seq % 2 == 0:
            raise RuntimeError("handler bug")

    sub = b.subscribe(pose_key(a.lab, "r9"), RobotPose, handler)
    pub = a.publisher(pose_key(a.lab, "r9"), RobotPose)
    assert wait_until(lambda: pub.matching)
    for i in range(6):
        pub.put(pose(i, robot="r9"))
    assert wait_until(lambda: len(seen) == 6)
    assert sub.handler_errors == 3 and sub.received == 6


def test_a_direct_subscriber_runs_on_zenohs_receiving_thread(two_buses):
    """direct=True (a bridge's own pose): the callback runs on Zenoh's own receiving thread
    (named rx-N by Zenoh's runtime), not on a Python thread of zenoh-python's woken per sample;
    the gate, decoding and counters are the same either way."""
    a, b = two_buses
    threads: dict[str, set[str]] = {"direct": set(), "default": set()}

    def on(kind: str):
        def handler(m: RobotPose, key: str) -> None:
            with open(f"/proc/self/task/{threading.get_native_id()}/comm") as f:
                threads[kind].add(f.read().strip())
        return handler

    direct = b.subscribe(pose_key(a.lab, "r6"), RobotPose, on("direct"), direct=True)
    default = b.subscribe(pose_key(a.lab, "r6"), RobotPose, on("default"))
    pub = a.publisher(pose_key(a.lab, "r6"), RobotPose)
    assert wait_until(lambda: pub.matching)
    for i in range(5):
        pub.put(pose(i, robot="r6"))
    pub.put_raw(b"{not json")
    assert wait_until(lambda: direct.received == 5 and default.received == 5)
    assert wait_until(lambda: direct.counters().get("dropped_not_json") == 1)
    assert threads["direct"] and all(name.startswith("rx-") for name in threads["direct"]), threads
    assert threads["default"] and not any(name.startswith("rx-") for name in threads["default"]), threads


RUNTIME_PROBE = """
import os, sys, time
from common.bus import open_bus
from common.files.lab import load_lab
lab = load_lab(sys.argv[1])
def threads():
    return " ".join(open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task"))
with open_bus(lab, mode=sys.argv[2]) as first:
    print(threads())
    # a client of this same process on the router: its link starts the router's tx task
    peer = open_bus(lab, mode="client") if sys.argv[2] == "router" else None
    time.sleep(0.3)
    print(threads())
    print(os.environ.get("ZENOH_RUNTIME", "-"))
    if peer is not None:
        peer.close()
"""


def runtime_probe(lab_file, mode: str, env: dict[str, str]) -> tuple[list[str], list[str], str]:
    """(Zenoh's threads by name once the process's first session, a `mode` bus, is open; the same
    once a client of it has connected; ZENOH_RUNTIME after the opens)."""
    out = subprocess.run([sys.executable, "-c", RUNTIME_PROBE, str(lab_file), mode], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    opened, connected, runtime = out.stdout.splitlines()
    return ([t for t in sorted(names.split()) if t.split("-")[0] in ("rx", "tx", "app", "acc", "net")]
            for names in (opened, connected)), runtime


def kinds(threads: list[str]) -> set[str]:
    return {t.split("-")[0] for t in threads}


def test_a_routers_acc_runtime_is_handed_over_to_tx_and_a_clients_app_to_rx(tmp_path):
    """A router's first session hands acc (the reactor of the sockets it accepts) over to tx;
    rx keeps its two workers, app and net their threads (common/bus.py ROUTER_RUNTIME: the
    routing on rx waits for batches that only tx frees and only the reactor says it can write);
    a client hands app (its link socket's reactor) over to rx (CLIENT_RUNTIME: one wake-up per
    message, not three). ZENOH_RUNTIME is not left in the environment of what the process
    starts, and an operator's own wins."""
    path = write_lab(tmp_path, "runtimes", free_port())
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    (opened, connected), runtime = runtime_probe(path, "router", env)
    assert kinds(opened) == {"tx", "app", "net"}, opened  # the listener's acc task on tx; rx starts with a link
    # (a tx-<n> beside tx-0 is a stand-in while an acc task blocks in place on tx's worker)
    assert kinds(connected) == {"rx", "tx", "app", "net"} and {"rx-0", "rx-1"} <= set(connected), connected
    assert runtime == "-"
    router = start_router(path)
    try:
        (opened, connected), runtime = runtime_probe(path, "client", env)
        (_, default), _ = runtime_probe(path, "client", {**env, "ZENOH_RUNTIME": "()"})  # Zenoh's default
    finally:
        router.terminate()
    assert kinds(connected) == {"rx", "tx", "net"} and {"rx-0", "rx-1"} <= set(connected), connected
    assert kinds(default) == {"rx", "tx", "app", "net"}, default
    assert runtime == "-"
    operator = "(rx: (worker_threads: 3))"
    (opened, connected), runtime = runtime_probe(path, "router", {**env, "ZENOH_RUNTIME": operator})
    assert {"acc-0", "app-0", "net-0"} <= set(opened), opened  # not handed over
    assert {"rx-0", "rx-1", "rx-2", "tx-0"} <= set(connected), connected  # rx starts with a link
    assert runtime == operator


HELD_ESTOP = """
import sys, threading, time
import zenoh
from common.bus import open_bus
from common.files.lab import load_lab
lab = load_lab(sys.argv[1])
data, safety, sender = open_bus(lab), open_bus(lab), open_bus(lab)
bridge_lock = threading.Lock()   # a bridge's lock: its pose callback and its e-stop's engage take it
t = {}
def on_pose(sample):             # on Zenoh's thread (direct), waiting for the lock a command holds
    t["pose"] = time.monotonic()
    with bridge_lock:
        pass
def on_estop(sample):            # on the e-stop's own session and callback thread, as a bridge's
    t["estop_read"] = time.monotonic()
    with bridge_lock:
        t["engaged"] = time.monotonic()
data.session.declare_subscriber("held/pose", zenoh.handlers.Callback(on_pose, indirect=False))
safety.session.declare_subscriber("held/estop", on_estop)
time.sleep(0.5)
bridge_lock.acquire()            # a command being written, its serial port slow
sender.session.put("held/pose", b"p")
time.sleep(0.05)
sender.session.put("held/estop", b"e")
time.sleep(0.4)
t["released"] = time.monotonic()
bridge_lock.release()
time.sleep(0.5)
print(" ".join(f"{k}={v - t['released']:.4f}" for k, v in sorted(t.items())))
for b in (data, safety, sender):
    b.close()
"""


def test_an_estop_held_behind_a_waiting_direct_callback_engages_when_it_could_anyway(tmp_path):
    """CLIENT_RUNTIME's cost and why a bridge can take it: while a callback on Zenoh's thread
    waits, no session of the process reads (the e-stop's sample is read only when the pose
    callback's wait is over); but that callback waits only for what the e-stop's engage waits for
    as well (here the lock a command holds), so the engage comes right when the lock is free,
    as it would with the e-stop read at once. Fails if the client's reactor leaves rx (the
    sample then read during the wait) or if the e-stop is held past the lock."""
    path = write_lab(tmp_path, "held", free_port())
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    router = start_router(path)
    try:
        out = subprocess.run([sys.executable, "-c", HELD_ESTOP, str(path)], cwd=REPO, env=env,
                             capture_output=True, text=True, timeout=30)
    finally:
        router.terminate()
    assert out.returncode == 0, out.stderr
    t = {k: float(v) for k, v in (item.split("=") for item in out.stdout.split())}  # s after the release
    assert t["pose"] < -0.3, t                 # the pose callback waited for the whole hold
    assert t["estop_read"] >= 0.0, t           # the e-stop was read only when it stopped waiting
    assert 0.0 <= t["engaged"] <= 0.1, t       # and engaged at once, when the lock was free (0.1-0.2 ms here)


def test_estop_one_off_put_arrives(two_buses):
    a, b = two_buses
    got: list[EStop] = []
    b.subscribe(estop_key(a.lab), EStop, lambda m, k: got.append(m))
    time.sleep(0.1)  # let the subscription reach the router
    a.put(estop_key(a.lab), EStop(stamp=now_ns(), engaged=True, reason="test", source="pytest"))
    assert wait_until(lambda: len(got) == 1)
    assert got[0].engaged and got[0].source == "pytest"


def test_one_gate_hook_judges_key_and_bytes_before_decoding(two_buses):
    """A subscription has one admission hook (a SampleGate: key, raw payload, monotonic time),
    called before decoding: a per-key rate gate on a wildcard subscription cuts a flood on one
    robot's key and not the other's, and the e-stop gate cuts releases (judged from their bytes)
    but never an engage; what is cut is counted as dropped_rate and never decoded."""
    from common.trust.clock import EStopGate, KeyedRateGate

    a, b = two_buses
    seen: list[tuple[str, int]] = []
    calls: list[tuple[str, bytes]] = []

    class Recording(KeyedRateGate):  # the gate as the bridges use it, plus what it was given
        def admit_sample(self, key: str, payload: bytes, now: float) -> bool:
            calls.append((key, payload))
            return super().admit_sample(key, payload, now)

    gate = Recording(1000.0, burst=3, keys=[pose_key(a.lab, "r7"), pose_key(a.lab, "r8")])
    sub = b.subscribe(all_robots_key(a.lab, "pose"), RobotPose, lambda m, k: seen.append((m.robot, m.seq)), gate=gate)
    pubs = {r: a.publisher(pose_key(a.lab, r), RobotPose) for r in ("r7", "r8")}
    assert wait_until(lambda: all(p.matching for p in pubs.values()))
    flood = [pose(i, robot="r7") for i in range(20)]
    for msg in flood:
        pubs["r7"].put(msg)
    pubs["r8"].put(pose(100, robot="r8"))
    assert wait_until(lambda: len(calls) == 21)
    assert wait_until(lambda: ("r8", 100) in seen)
    assert sorted(seen) == [("r7", 0), ("r7", 1), ("r7", 2), ("r8", 100)]
    assert sub.counters()["dropped_rate"] == 17 and sub.received == 4
    assert calls[0] == (pose_key(a.lab, "r7"), encode(flood[0]))  # the raw bytes, not a model

    got: list[EStop] = []
    sub = b.subscribe(estop_key(a.lab), EStop, lambda m, k: got.append(m), gate=EStopGate(period=1000.0, burst=2))
    time.sleep(0.1)  # let the subscription reach the router
    for i in range(5):
        a.put(estop_key(a.lab), EStop(stamp=now_ns(), engaged=False, reason=f"r{i}", source="pytest"))
    a.put(estop_key(a.lab), EStop(stamp=now_ns(), engaged=True, reason="engage", source="pytest"))
    assert wait_until(lambda: any(m.engaged for m in got))
    assert [m.reason for m in got] == ["r0", "r1", "engage"]
    assert sub.counters()["dropped_rate"] == 3


def test_drained_delivery_runs_nothing_until_drain_then_the_same_gate_and_decoding(two_buses):
    """A subscriber with a channel (drained delivery) runs no callback as samples arrive: they
    wait in Zenoh until drain(), which delivers them in order on the caller's thread through
    the same gate, decoding and counters as a callback subscriber; a take is capped at the
    channel's capacity and one that finds it full is counted (channel_full)."""
    import threading

    from common.trust.clock import KeyedRateGate

    a, b = two_buses
    got: list[tuple[str, int, str]] = []
    gate = KeyedRateGate(1000.0, burst=3, keys=[pose_key(a.lab, "r7")])
    sub = b.subscribe(all_robots_key(a.lab, "pose"), RobotPose,
                      lambda m, k: got.append((m.robot, m.seq, threading.current_thread().name)),
                      gate=gate, channel=8)
    pubs = {r: a.publisher(pose_key(a.lab, r), RobotPose) for r in ("r7", "r8")}
    assert wait_until(lambda: all(p.matching for p in pubs.values()))
    for i in range(5):
        pubs["r7"].put(pose(i, robot="r7"))  # 3 admitted, 2 cut by the gate
    pubs["r8"].put(pose(100, robot="r8"))
    pubs["r8"].put_raw(b"{not json")
    time.sleep(0.3)
    assert got == [] and sub.received == 0  # nothing ran on arrival
    taken = 0
    deadline = time.monotonic() + 5
    while taken < 7 and time.monotonic() < deadline:
        taken += sub.drain()
        time.sleep(0.02)
    assert taken == 7
    me = threading.current_thread().name
    assert got == [("r7", 0, me), ("r7", 1, me), ("r7", 2, me), ("r8", 100, me)]
    counters = sub.counters()
    assert counters["received"] == 4 and counters["dropped_rate"] == 2 and counters["dropped_not_json"] == 1
    assert counters["channel_full"] == 0 and 1 <= counters["queued_max"] <= 7
    assert sub.drain() == 0

    flood: list[int] = []
    full = b.subscribe(pose_key(a.lab, "r8"), RobotPose, lambda m, k: flood.append(m.seq), channel=8)
    # a callback subscriber on the same session: what it saw, Zenoh's thread has queued for `full` too
    witness: list[int] = []
    b.subscribe(pose_key(a.lab, "r8"), RobotPose, lambda m, k: witness.append(m.seq))
    time.sleep(0.2)  # let the subscriptions reach the router
    for i in range(20):  # more than the channel holds: Zenoh's thread waits, nothing is lost
        pubs["r8"].put(pose(200 + i, robot="r8"))
    assert wait_until(lambda: len(witness) >= 8)
    assert full.drain() == 8 and full.counters()["channel_full"] == 1
    deadline = time.monotonic() + 5
    while len(flood) < 20 and time.monotonic() < deadline:
        # the wildcard subscriber's channel filled too: until it is drained as well, the
        # session's receiving thread waits on it and nothing reaches `full` either
        full.drain()
        sub.drain()
        time.sleep(0.02)
    assert flood == list(range(200, 220)) and full.received == 20
    with pytest.raises(TypeError, match="nothing to drain"):
        b.subscribe(pose_key(a.lab, "r9"), RobotPose, lambda m, k: None).drain()


def test_a_newest_only_channel_keeps_the_newest_and_never_holds_the_session_back(two_buses):
    """newest=True (a RingChannel, the progress monitor's): with nobody draining, a burst larger
    than the channel neither waits nor blocks the session (a callback subscriber on it gets
    every message at once); the drain then finds the newest `capacity` in order."""
    a, b = two_buses
    kept: list[int] = []
    meanwhile: list[int] = []
    ring = b.subscribe(pose_key(a.lab, "r5"), RobotPose, lambda m, k: kept.append(m.seq), channel=4, newest=True)
    b.subscribe(pose_key(a.lab, "r6"), RobotPose, lambda m, k: meanwhile.append(m.seq))
    p5, p6 = a.publisher(pose_key(a.lab, "r5"), RobotPose), a.publisher(pose_key(a.lab, "r6"), RobotPose)
    assert wait_until(lambda: p5.matching and p6.matching)
    for i in range(50):
        p5.put(pose(i, robot="r5"))
        p6.put(pose(i, robot="r6"))
    assert wait_until(lambda: len(meanwhile) == 50), "the session waited behind the undrained channel"
    time.sleep(0.1)
    assert ring.drain() == 4 and kept == [46, 47, 48, 49]
    assert ring.counters()["channel_full"] == 1 and ring.drain() == 0


def test_a_drained_raw_subscriber_keeps_what_was_queued_past_undeclare(two_buses):
    """The recorder's drained subscription: samples queued before undeclare (the bus closing at
    the end of a recording) are still taken by the next drain, and a failing handler is logged,
    never raised."""
    a, b = two_buses
    seen: list[bytes] = []

    def handle(sample) -> None:
        payload = sample.payload.to_bytes()
        if payload == b"boom":
            raise ValueError("boom")
        seen.append(payload)

    raw = b.subscribe_drained(f"covfleet/{a.lab}/raw/**", handle, capacity=64)
    witness: list[bytes] = []  # a callback subscriber on the same session (see above)
    b.subscribe_raw(f"covfleet/{a.lab}/raw/**", lambda sample: witness.append(sample.payload.to_bytes()))
    pub = a.publisher(f"covfleet/{a.lab}/raw/x", RobotPose)
    assert wait_until(lambda: pub.matching)
    time.sleep(0.2)  # both subscriptions at the router
    for payload in (b"one", b"boom", b"two"):
        pub.put_raw(payload)
    assert wait_until(lambda: len(witness) == 3)
    assert seen == []
    raw.undeclare()
    assert raw.drain() == 3
    assert seen == [b"one", b"two"]
    assert raw.drain() == 0  # gone and empty: no error


# -- liveliness and status across processes -------------------------------------------

def test_liveliness_token_goes_when_its_process_is_killed(lab_file, lab, two_buses):
    a, _ = two_buses
    events: list[tuple[str, bool]] = []
    a.subscribe_alive(alive_all(lab.name, "probe"), lambda k, alive: events.append((k, alive)))
    probe = Proc([sys.executable, "-c", PROBE, str(lab_file), "k9"])
    try:
        probe.wait_line("ready")
        key = alive_key(lab.name, "probe", "k9")
        assert wait_until(lambda: (key, True) in events)
        # the liveliness query goes through the router, which may learn of the token a little later
        assert wait_until(lambda: key in a.alive_keys(alive_all(lab.name)))
        t0 = time.monotonic()
        probe.popen.send_signal(signal.SIGKILL)
        probe.popen.wait()
        # the router sees the TCP link close; the lease (2 s here) bounds a silent cut
        assert wait_until(lambda: (key, False) in events, timeout=6.0), events
        gone_after = time.monotonic() - t0
        assert gone_after < 6.0
        assert key not in a.alive_keys(alive_all(lab.name))
    finally:
        probe.kill()


def test_status_queryable_answers_and_sigterm_closes_cleanly(lab_file, lab, two_buses):
    a, _ = two_buses
    probe = Proc([sys.executable, "-c", PROBE, str(lab_file), "s1"])
    try:
        probe.wait_line("ready")
        # declarations propagate asynchronously; the token is declared after the queryable
        assert wait_until(lambda: alive_key(lab.name, "probe", "s1") in a.alive_keys(alive_all(lab.name)))
        statuses = a.query_status(status_key(lab.name, "probe", "s1"))
        assert len(statuses) == 1
        st = statuses[0]
        assert (st.service, st.instance, st.lab) == ("probe", "s1", lab.name)
        assert st.pid == probe.popen.pid
        assert st.counters["ticks"] == 3
        assert st.config == {"answer": 42, "name": "probe"}
        assert st.version and st.started <= st.stamp
        assert probe.terminate() == 0
        assert any("closed cleanly" in line for line in probe.stdout)
        assert wait_until(lambda: alive_key(lab.name, "probe", "s1") not in a.alive_keys(alive_all(lab.name)))
        assert a.query_status(status_key(lab.name, "probe", "s1"), timeout=0.5) == []
    finally:
        probe.kill()


def test_sigint_also_stops_a_service(lab_file):
    probe = Proc([sys.executable, "-c", "import signal; signal.signal(signal.SIGINT, signal.default_int_handler)\n"
                  + PROBE, str(lab_file), "s2"])
    try:
        probe.wait_line("ready")
        probe.popen.send_signal(signal.SIGINT)
        assert probe.popen.wait(timeout=10) == 0
        assert any("closed cleanly" in line for line in probe.stdout)
    finally:
        probe.kill()


def test_service_in_process_declares_token_status_and_counters(lab):
    with Service("unit", "u1", lab, handle_signals=False, config={"k": 1}) as svc:
        svc.counters["events"] += 2
        svc.add_counters(lambda: {"extra": 5})
        with open_bus(lab) as other:
            assert wait_until(lambda: alive_key(lab.name, "unit", "u1") in other.alive_keys(alive_all(lab.name)))
            (st,) = other.query_status(status_key(lab.name, "unit", "u1"))
            assert st.counters["events"] == 2 and st.counters["extra"] == 5
            # the status carries the bus's traffic counters, malformed input included
            got: list[RobotPose] = []
            svc.bus.subscribe(pose_key(lab.name, "u"), RobotPose, lambda m, k: got.append(m))
            pub = other.publisher(pose_key(lab.name, "u"), RobotPose)
            assert wait_until(lambda: pub.matching)
            pub.put(pose(1, robot="u"))
            pub.put_raw(b"{oops")
            assert wait_until(lambda: len(got) == 1 and svc.bus.counters()["dropped"] == 1)
            (st,) = other.query_status(status_key(lab.name, "unit", "u1"))
            assert st.counters["received"] == 1 and st.counters["dropped"] == 1
            assert st.counters["robot/u/pose dropped_not_json"] == 1
            assert st.counters["robot/u/pose received"] == 1


def test_run_periodic_stops_on_the_event_and_counts(lab):
    with Service("unit", "u2", lab, handle_signals=False) as svc:
        calls: list[int] = []

        def step(k: int) -> None:
            calls.append(k)
            if k == 3:
                raise ValueError("boom")
            if k == 5:
                svc.stop.set()

        svc.run_periodic(0.01, step)
        assert calls == [0, 1, 2, 3, 4, 5]
        assert svc.counters["step_errors"] == 1
        assert svc.status().counters["loop_iterations"] == 6


# -- the periodic loop ---------------------------------------------------------------

def test_periodic_loop_deadlines_do_not_drift():
    start = time.monotonic()
    loop = PeriodicLoop(0.1, start=start)
    for _ in range(5):
        loop.advance()  # steps that take no time: no overrun, deadline k = start + (k+1)·T
    assert loop.overruns == 0
    assert loop.next_deadline == pytest.approx(start + 0.6, abs=1e-9)


def test_periodic_loop_counts_overruns_and_skips_missed_periods():
    start = time.monotonic() - 0.35  # as if the first step took 0.35 s with T = 0.1 s
    loop = PeriodicLoop(0.1, start=start)
    loop.advance()
    assert loop.overruns == 1
    assert loop.skipped == 2  # deadlines at +0.2 and +0.3 were missed
    assert loop.next_deadline == pytest.approx(start + 0.4, abs=1e-9)  # next grid point after now
    assert loop.max_lateness >= 0.15


def test_periodic_loop_period_is_held_on_a_busy_machine():
    stop = threading.Event()
    loop = PeriodicLoop(0.02)
    t0 = time.monotonic()
    while loop.iterations < 25 and loop.wait(stop):
        loop.advance()
    elapsed = time.monotonic() - t0
    # 25 periods of 20 ms: never early, and late only by scheduling noise
    assert 0.49 <= elapsed < 0.49 + 0.5
    with pytest.raises(ValueError, match="period"):
        PeriodicLoop(0)


# -- TLS and user/password (certificates made here with openssl) -------------------------

def _openssl(*args: str, cwd) -> None:
    import subprocess
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _make_ca(directory, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={name}", cwd=directory)


def _make_cert(directory, name: str, ca: str, cn: str | None = None) -> None:
    (directory / f"{name}.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
                                           "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n")
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", f"{name}.key",
             "-out", f"{name}.csr", "-subj", f"/CN={cn or name}", cwd=directory)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
             "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=directory)


def _tls_lab(directory, name: str, port: int, cert: str, ca: str = "ca") -> str:
    path = directory / f"{name}.toml"
    path.write_text(f'name = "tls"\n[network]\nrouter_listen = ["tls/127.0.0.1:{port}"]\n'
                    f'connect = ["tls/127.0.0.1:{port}"]\n[network.tls]\nroot_ca_certificate = "{ca}.pem"\n'
                    f'certificate = "{cert}.pem"\nprivate_key = "{cert}.key"\n')
    return str(path)


@pytest.fixture(scope="module")
def tls_dir(tmp_path_factory):
    import shutil
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make test certificates")
    d = tmp_path_factory.mktemp("tls")
    _make_ca(d, "ca")
    _make_ca(d, "rogueca")
    for name in ("router", "robot1", "planner"):
        _make_cert(d, name, "ca")
    _make_cert(d, "rogue", "rogueca", cn="robot1")  # right name, wrong CA
    return d


def test_mutual_tls_lets_certified_sessions_talk_and_refuses_the_others(tls_dir):
    port = free_port()
    router = start_router(_tls_lab(tls_dir, "router", port, "router"))
    try:
        with open_bus(load_lab(_tls_lab(tls_dir, "robot1", port, "robot1"))) as robot, \
                open_bus(load_lab(_tls_lab(tls_dir, "planner", port, "planner"))) as planner:
            got: list[RobotPose] = []
            planner.subscribe(pose_key("tls", "r1"), RobotPose, lambda m, k: got.append(m))
            pub = robot.publisher(pose_key("tls", "r1"), RobotPose)
            assert wait_until(lambda: pub.matching)
            pub.put(pose(1))
            assert wait_until(lambda: len(got) == 1)
        # a certificate from another CA is refused
        with pytest.raises(BusError, match="tls/127.0.0.1"):
            open_bus(load_lab(_tls_lab(tls_dir, "rogue", port, "rogue", ca="ca")), retry_for=0)
        # no client certificate at all is refused
        plain = zenoh_config(parse_lab({"network": {"connect": [f"tls/127.0.0.1:{port}"]}}).network)
        plain.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls_dir / "ca.pem")))
        with pytest.raises(BusError):
            from common.bus import open_session
            open_session(plain, retry_for=0)
        # plain TCP to the TLS port gets nowhere
        with pytest.raises(BusError):
            open_bus(parse_lab({"network": {"connect": [f"tcp/127.0.0.1:{port}"]}}), retry_for=0)
    finally:
        assert router.terminate() == 0


def test_user_password_admits_only_listed_users(tmp_path):
    port = free_port()
    (tmp_path / "users.txt").write_text("planner:goodpass\n")
    (tmp_path / "zrouter.json5").write_text('{ transport: { auth: { usrpwd: { dictionary_file: "users.txt" } } } }')
    router_file = tmp_path / "router.toml"
    router_file.write_text(f'name = "pw"\n[network]\nrouter_listen = ["tcp/127.0.0.1:{port}"]\nuser = "router"\n'
                           'password = "routerpass"\nconfig_file = "zrouter.json5"\n')
    router = start_router(router_file)

    def lab(user_password: str):
        return parse_lab({"name": "pw", "network": {"connect": [f"tcp/127.0.0.1:{port}"],
                                                    **({"user": user_password.split(":")[0],
                                                        "password": user_password.split(":")[1]}
                                                       if user_password else {})}})
    try:
        with open_bus(lab("planner:goodpass")) as bus:
            assert bus.session.info.routers_zid()
        for creds in ("planner:wrong", "intruder:goodpass", ""):
            with pytest.raises(BusError, match="cannot open"):
                open_bus(lab(creds), retry_for=0)
    finally:
        assert router.terminate() == 0


PUBLISHING_PROBE = """
import sys
from common.wire.keys import pose_key
from common.files.lab import load_lab
from common.wire.messages import RobotPose, now_ns
from services.service import Service
lab = load_lab(sys.argv[1])
with Service("probe", sys.argv[2], lab) as svc:
    pub = svc.bus.publisher(pose_key(lab.name, "lease"), RobotPose)
    print("ready", flush=True)
    i = 0
    while not svc.stop.is_set():
        pub.put(RobotPose(stamp=now_ns(), seq=i, robot="lease", x=0, y=0, theta=0, uncertainty=0, marker=1))
        i += 1
        svc.wait(0.05)
"""


def test_a_frozen_service_is_declared_gone_within_the_lease_and_rejoins(lab_file, lab, two_buses):
    """SIGSTOP is a silent cut (no TCP close, no keep-alives): the router expires the link after
    the lease (2 s in this lab file); after SIGCONT the client reconnects by itself."""
    a, _ = two_buses
    key = alive_key(lab.name, "probe", "frozen")
    events: list[tuple[float, bool]] = []
    poses: list[float] = []
    a.subscribe_alive(key, lambda k, alive: events.append((time.monotonic(), alive)))
    a.subscribe(pose_key(lab.name, "lease"), RobotPose, lambda m, k: poses.append(time.monotonic()))
    probe = Proc([sys.executable, "-c", PUBLISHING_PROBE, str(lab_file), "frozen"])
    try:
        probe.wait_line("ready")
        assert wait_until(lambda: any(alive for _, alive in events) and poses)
        t_stop = time.monotonic()
        probe.popen.send_signal(signal.SIGSTOP)
        assert wait_until(lambda: any(not alive for _, alive in events), timeout=6.0)
        gone = next(t for t, alive in events if not alive) - t_stop
        assert 1.0 < gone < 2.0 + 2.5, gone  # about the lease; never before a keep-alive could be missed
        t_cont = time.monotonic()
        probe.popen.send_signal(signal.SIGCONT)
        assert wait_until(lambda: any(alive and t > t_cont for t, alive in events), timeout=8.0), events
        assert wait_until(lambda: poses[-1] > t_cont + 0.2, timeout=8.0)  # and its data flows again
    finally:
        if probe.popen.poll() is None:
            probe.popen.send_signal(signal.SIGCONT)
        probe.terminate()
