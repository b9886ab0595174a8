"""Bare Zenoh put -> callback latency between two processes on 127.0.0.1 (the baseline under
every covfleet message). One-way times on CLOCK_MONOTONIC (shared by processes on one host),
one message in flight at a time, warm-up discarded. Prints a table.

    .venv/bin/python bench/latency_zenoh.py [--n 1000] [--size 64] [--frame-bytes 60000] [--burst 8]

The covfleet rows use sessions configured as the services' (common.bus.zenoh_config) through a
router configured as `covfleet router`: a typed RobotPose in the bus's default lane, express,
and in DATA (as before issue 16's lanes); the same just after a camera-frame-sized message put
on the same session (what a priority lane is for); and bursts of poses back to back, counted.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh  # noqa: E402

KEY = "bench/latency/ping"
TYPED_KEY = "covfleet/bench/robot/r1/pose"
FRAME_KEY = "covfleet/bench/camera/frame"  # a camera-frame-sized message on the same link (--frame-bytes)
WARMUP = 100


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def config(mode: str, *, listen: list[str] = (), connect: list[str] = ()) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def run_subscriber(args: argparse.Namespace) -> None:
    """Child: receive n + warm-up pings, print one-way latencies (us) as JSON."""
    zenoh.init_log_from_env_or("error")
    if args.mode == "client":
        conf = config("client", connect=[args.endpoint])
    else:
        conf = config("peer", listen=[args.endpoint])
    latencies: list[float] = []
    done = threading.Event()
    total = args.n + WARMUP

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        sent = struct.unpack_from("<q", sample.payload.to_bytes())[0]
        latencies.append((now - sent) / 1000.0)
        if len(latencies) >= total:
            done.set()

    def on_pose(message, _key: str) -> None:  # the typed path: decode + validate, then the callback
        now = time.monotonic_ns()
        latencies.append((now - message.seq) / 1000.0)  # seq carries the send time in this bench
        if len(latencies) >= total:
            done.set()

    if args.typed:
        from common.bus import Bus, open_session
        from common.wire.messages import RobotPose
        with Bus(open_session(conf), "bench") as bus:
            bus.subscribe(TYPED_KEY, RobotPose, on_pose)
            bus.subscribe_raw(FRAME_KEY, lambda _s: None)  # a view/recorder: the frames reach this link too
            print("ready", flush=True)
            done.wait(args.wait)
    else:
        with zenoh.open(conf) as session:
            session.declare_subscriber(KEY, on_sample)
            print("ready", flush=True)
            done.wait(120)
    print(json.dumps(latencies[WARMUP:]), flush=True)


def measure_typed(n: int, router_endpoint: str, *, qos: dict | None = None, frame_bytes: int = 0,
                  burst: int = 1) -> list[float]:
    """covfleet's own path: TypedPublisher.put(RobotPose) -> router -> TypedSubscriber callback, both
    sessions configured as covfleet's (common.bus.zenoh_config). qos: the pose publisher's
    express/priority/congestion_control (None: the bus's default for RobotPose). frame_bytes: a
    message that size (a camera frame) put on the same session just before each pose, at the bus's
    default QoS for data. burst: poses put back to back each time (only the first is timed, all are
    counted: the list's length says how many of n * burst arrived)."""
    from common.bus import Bus, open_session
    from common.wire.messages import RobotPose

    total = (n + WARMUP) * burst
    child = subprocess.Popen([sys.executable, __file__, "--role", "sub", "--mode", "client", "--endpoint",
                              router_endpoint, "--n", str(total - WARMUP), "--typed", "--wait", "20" if burst > 1 else "120"],
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout is not None
    assert child.stdout.readline().strip() == "ready"
    with Bus(open_session(bus_config("client", router_endpoint)), "bench") as bus:
        pub = bus.publisher(TYPED_KEY, RobotPose, **(qos or {}))
        frame = bus.session.declare_publisher(FRAME_KEY) if frame_bytes else None
        blob = b"x" * frame_bytes
        deadline = time.monotonic() + 10
        while not pub.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        for _ in range(n + WARMUP):
            if frame is not None:
                frame.put(blob)
            for _ in range(burst):
                pub.put(RobotPose(stamp=time.time_ns(), seq=time.monotonic_ns(), robot="r1", x=1.0, y=2.0, theta=0.5,
                                  uncertainty=0.032, marker=1))
            time.sleep(0.001 if burst == 1 and not frame_bytes else 0.01)
        out = child.stdout.readline()
    child.wait(timeout=60)
    return json.loads(out) if burst == 1 else [0.0] * (len(json.loads(out)) + WARMUP)


def bus_config(mode: str, endpoint: str) -> zenoh.Config:
    """A session configured as covfleet's services are (common.bus.zenoh_config), on loopback."""
    from common.bus import zenoh_config
    from common.files.lab import NetworkSection

    if mode == "router":
        return zenoh_config(NetworkSection(router_listen=[endpoint]), mode="router")
    return zenoh_config(NetworkSection(connect=[endpoint]), mode="client")


def measure(mode: str, express: bool, n: int, size: int, router_endpoint: str | None) -> list[float]:
    endpoint = router_endpoint or f"tcp/127.0.0.1:{free_port()}"
    child = subprocess.Popen([sys.executable, __file__, "--role", "sub", "--mode", mode, "--endpoint", endpoint,
                              "--n", str(n)], stdout=subprocess.PIPE, text=True)
    assert child.stdout is not None
    assert child.stdout.readline().strip() == "ready"
    conf = config("client" if mode == "client" else "peer", connect=[endpoint])
    with zenoh.open(conf) as session:
        pub = session.declare_publisher(KEY, express=express, congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        pad = b"\0" * max(0, size - 8)
        for _ in range(n + WARMUP):
            pub.put(struct.pack("<q", time.monotonic_ns()) + pad)
            time.sleep(0.001)  # one in flight at a time
        out = child.stdout.readline()
    child.wait(timeout=30)
    return json.loads(out)


def _version() -> str:
    from importlib.metadata import version
    return version("eclipse-zenoh")


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--role", default="main", choices=("main", "sub"))
    ap.add_argument("--mode", default="peer")
    ap.add_argument("--endpoint", default="")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--typed", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--wait", type=float, default=120.0, help=argparse.SUPPRESS)
    ap.add_argument("--frame-bytes", type=int, default=60_000,
                    help="size of the camera-frame-sized message put before each pose in the head-of-line rows")
    ap.add_argument("--burst", type=int, default=8, help="poses put back to back in the burst rows (a frame of 8 robots)")
    args = ap.parse_args()
    if args.role == "sub":
        run_subscriber(args)
        return
    zenoh.init_log_from_env_or("error")

    rows = []
    rows.append(("peer -> peer, express", measure("peer", True, args.n, args.size, None)))
    rows.append(("peer -> peer, batched (bus default)", measure("peer", False, args.n, args.size, None)))
    # through a router: the way covfleet services run
    port = free_port()
    router = zenoh.open(config("router", listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        for express in (True, False):
            rows.append((f"client -> router -> client, {'express' if express else 'batched'}",
                         measure("client", express, args.n, args.size, f"tcp/127.0.0.1:{port}")))
    finally:
        router.close()
    # covfleet's own sessions (common.bus.zenoh_config) through a router configured as `covfleet router`
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = zenoh.open(bus_config("router", endpoint))
    data = {"express": False, "priority": zenoh.Priority.DATA}  # what every pose had before issue 16's QoS
    express = {"express": True}  # the pose's priority lane, express (one batch per message)
    bursts = []
    try:
        ways = (("bus default (its lane)", None), ("its lane, express", express), ("DATA (before)", data))
        for label, qos in ways:
            rows.append((f"covfleet bus: RobotPose, {label}", measure_typed(args.n, endpoint, qos=qos)))
        for label, qos in ways:
            rows.append((f"  after a {args.frame_bytes // 1000} kB frame, {label}",
                         measure_typed(args.n // 2, endpoint, qos=qos, frame_bytes=args.frame_bytes)))
        for label, qos in ways:
            got = measure_typed(args.n // 5, endpoint, qos=qos, burst=args.burst)
            bursts.append((label, len(got), (args.n // 5 + WARMUP) * args.burst))
    finally:
        router.close()

    print(f"eclipse-zenoh {_version()} put -> callback, two processes, {args.size}-byte payload, "
          f"n={args.n}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    print(f"| {'path':<50} | {'median us':>9} | {'p90 us':>7} | {'p99 us':>7} | {'max us':>8} |")
    print(f"|{'-' * 52}|{'-' * 11}|{'-' * 9}|{'-' * 9}|{'-' * 10}|")
    for name, lat in rows:
        print(f"| {name:<50} | {pct(lat, .5):9.0f} | {pct(lat, .9):7.0f} | {pct(lat, .99):7.0f} | {max(lat):8.0f} |")
    print()
    for label, got, sent in bursts:
        print(f"bursts of {args.burst} RobotPose back to back, {label}: {got} of {sent} arrived")


if __name__ == "__main__":
    main()
