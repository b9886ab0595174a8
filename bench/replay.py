"""Replay and analysis speed. Prints two tables.

1. `Replayer` (what `covfleet replay` runs) publishing a synthetic recording of RobotPose
   messages through a Python Zenoh router (a separate `covfleet router` process) to a
   subscriber in this process: for --speed inf, 1 and 10, the messages sent and received, the
   wall time, the rate, and the timing error (how late the replay ran behind its schedule).
2. Reading and analysing: RunFile over a finished file and over a truncated one (salvage), and
   recover(), in messages per second.

    .venv/bin/python bench/replay.py [--messages 20000] [--rate 500]

A script that prints tables, not a test: numbers depend on the machine and its load.
"""
from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh  # noqa: E402
from mcap.writer import Writer  # noqa: E402

from common.wire.messages import RobotPose, encoding_of  # noqa: E402
from common.runs import RunFile  # noqa: E402
from services.recorder.recover import recover  # noqa: E402
from services.recorder.replay import Replayer, plan_replay  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def synthetic_recording(path: Path, n: int, rate: float, robots: int = 8) -> None:
    """n RobotPose messages spread over robots, rate msg/s on the recorded clock, 1 s flushes."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("RobotPose", "jsonschema", b"{}")
        cids = [w.register_channel(f"covfleet/bench/robot/r{k}/pose", "json", sid,
                                   {"zenoh_key": f"covfleet/bench/robot/r{k}/pose",
                                    "zenoh_encoding": encoding_of(RobotPose)}) for k in range(robots)]
        t0 = time.time_ns()
        for i in range(n):
            t = t0 + int(i * 1e9 / rate)
            k = i % robots
            msg = RobotPose(stamp=t, seq=i, robot=f"r{k}", x=0.001 * i, y=0.0, theta=0.0, uncertainty=0.03, marker=k)
            w.add_message(cids[k], t, msg.model_dump_json().encode(), t, i)
            if i and i % int(rate) == 0:
                w.flush()
        w.finish()


def bench_replay(path: Path, endpoint: str, speed: float, limit: int | None) -> dict:
    items = plan_replay(RunFile.open(path).messages())
    if limit is not None:
        items = items[:limit]
    received = []
    lock = threading.Lock()
    sub_session = client(endpoint)
    sub = sub_session.declare_subscriber("covfleet/bench/**", lambda s: (lock.acquire(), received.append(1),
                                                                         lock.release()))
    pub_session = client(endpoint)
    time.sleep(0.5)
    rep = Replayer(pub_session, items, speed=speed)
    t = time.perf_counter()
    rep.run_once()
    wall = time.perf_counter() - t
    deadline = time.monotonic() + 10
    while len(received) < len(items) and time.monotonic() < deadline:
        time.sleep(0.01)
    rep.close()
    sub.undeclare()
    sub_session.close()
    pub_session.close()
    return {"speed": speed, "sent": len(items), "received": len(received), "wall": wall,
            "rate": len(items) / wall if wall > 0 else float("inf"), "lag_ms": rep.late_max * 1e3,
            "recorded_s": items[-1].offset if items else 0.0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--messages", type=int, default=20000)
    ap.add_argument("--rate", type=float, default=500.0, help="recorded msg/s (default 500)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmpdir = Path(tmp)
        rec = tmpdir / "run.mcap"
        synthetic_recording(rec, args.messages, args.rate)
        port = free_port()
        lab = tmpdir / "lab.toml"
        lab.write_text(f'name = "bench"\n[network]\nconnect = ["tcp/127.0.0.1:{port}"]\n'
                       f'router_listen = ["tcp/127.0.0.1:{port}"]\n')
        router = subprocess.Popen([sys.executable, "-c", "import sys; from services.cli import main; sys.exit(main())",
                                   "router", "--config", str(lab), "--log-level", "WARNING"], cwd=REPO,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            time.sleep(2.0)
            endpoint = f"tcp/127.0.0.1:{port}"
            rows = [bench_replay(rec, endpoint, float("inf"), None),
                    bench_replay(rec, endpoint, 10.0, 10 * int(args.rate) * 2),  # 20 s recorded -> 2 s
                    bench_replay(rec, endpoint, 1.0, int(args.rate) * 3)]        # 3 s recorded
        finally:
            router.terminate()
            router.wait(10)
        load = os.getloadavg()[0]
        print(f"Replay through `covfleet router` ({args.messages} RobotPose messages recorded at {args.rate:g} msg/s; "
              f"load average {load:.1f})\n")
        print("| --speed | recorded s | sent | received | wall s | msg/s | max lag ms |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['speed']:g} | {r['recorded_s']:.1f} | {r['sent']} | {r['received']} | {r['wall']:.2f} | "
                  f"{r['rate']:.0f} | {r['lag_ms']:.1f} |")

        def timed(fn) -> float:
            t = time.perf_counter()
            fn()
            return time.perf_counter() - t

        data = rec.read_bytes()
        torn = tmpdir / "torn.mcap.part"
        torn.write_bytes(data[: int(len(data) * 0.7)])
        n_torn = len(list(RunFile.open(torn).messages()))
        t_read = timed(lambda: sum(1 for _ in RunFile.open(rec).messages()))
        t_salv = timed(lambda: sum(1 for _ in RunFile.open(torn).messages()))
        t_rec = timed(lambda: recover(torn, tmpdir / "fixed.mcap"))
        print("\n| reading | messages | s | msg/s |")
        print("|---|---|---|---|")
        print(f"| finished file (make_reader, log-time order) | {args.messages} | {t_read:.2f} | {args.messages / t_read:.0f} |")
        print(f"| unfinished file (StreamReader salvage) | {n_torn} | {t_salv:.2f} | {n_torn / t_salv:.0f} |")
        print(f"| recover() unfinished -> indexed | {n_torn} | {t_rec:.2f} | {n_torn / t_rec:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
