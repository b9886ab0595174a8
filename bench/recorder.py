"""Recorder throughput: messages/s it sustains without drops, beside the mcap library's raw
Writer on the same messages. Prints a table.

Rows:
- raw mcap Writer: add_message for every message, then finish (one thread, no queue);
- recorder core: Recorder.enqueue from this thread while its writer thread writes;
- covfleet recorder end to end: a `covfleet router` and a `covfleet recorder` subprocess,
  this process publishing at a paced offered rate for a few seconds; "sustained" means every
  published message was recorded and the recorder counted no drop.

    .venv/bin/python bench/recorder.py [--n 100000] [--seconds 3] [--rates 5000,10000,20000,40000]
    .venv/bin/python bench/recorder.py --replay RUN.mcap [--repeat 5]

--replay: the writer thread's own CPU per message instead (time.thread_time), with the view
channels on as the service has them: a recording's raw messages (e.g. the run.mcap that
bench/latency.py leaves in /tmp/covfleet-latency-*/) go through Recorder's write path on this
thread, log times shifted to now so none counts as lagged; the least of --repeat replays, and
per message kind (the key's last part).
"""
from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcap.writer import CompressionType, Writer  # noqa: E402

from common.wire.messages import RobotPose, Target, WheelCommand, encode, encoding_of  # noqa: E402

ROBOTS = [f"r{i}" for i in range(1, 9)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def workload(n: int, lab: str = "bench") -> list[tuple[str, str, bytes]]:
    """n messages (key, encoding, payload): poses, targets and commands of 8 robots."""
    t = time.time_ns()
    out = []
    for i in range(n):
        robot = ROBOTS[i % len(ROBOTS)]
        kind = (i // len(ROBOTS)) % 3
        if kind == 0:
            m = RobotPose(stamp=t + i, seq=i, robot=robot, x=1.2345 + i * 1e-6, y=0.5, theta=0.3,
                          uncertainty=0.032, marker=i % 8)
            key = f"covfleet/{lab}/robot/{robot}/pose"
        elif kind == 1:
            m = Target(stamp=t + i, seq=i, robot=robot, x=1.0, y=2.0, valid_until=t + i + 10**9)
            key = f"covfleet/{lab}/robot/{robot}/target"
        else:
            m = WheelCommand(stamp=t + i, robot=robot, v=0.1, omega=0.01, left=0.09, right=0.11, reason="drive")
            key = f"covfleet/{lab}/robot/{robot}/cmd"
        out.append((key, encoding_of(m), encode(m)))
    return out


def bench_raw_writer(messages, directory: Path) -> float:
    path = directory / "raw.mcap"
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="bench")
        channels: dict[str, int] = {}
        schemas: dict[str, int] = {}
        for seq, (key, enc, payload) in enumerate(messages):
            cid = channels.get(key)
            if cid is None:
                name = enc.split(";", 1)[1]
                sid = schemas.get(name)
                if sid is None:
                    sid = schemas[name] = w.register_schema(name=name, encoding="jsonschema", data=b"{}")
                cid = channels[key] = w.register_channel(topic=key, message_encoding="json", schema_id=sid)
            now = time.time_ns()
            w.add_message(channel_id=cid, log_time=now, publish_time=now, data=payload, sequence=seq)
        w.finish()
    return len(messages) / (time.perf_counter() - t0)


def bench_core(messages, directory: Path) -> tuple[float, int]:
    from services.recorder.recorder import Recorder, RecorderSettings

    rec = Recorder(RecorderSettings(out_dir=directory, name="core", queue_max=len(messages) + 1),
                   lab="bench", key_expr="covfleet/bench/**")
    rec.start()
    t0 = time.perf_counter()
    for key, enc, payload in messages:
        rec.enqueue(key, enc, payload, time.time_ns())
    rec.stop()
    return len(messages) / (time.perf_counter() - t0), rec.dropped


def recorded_traffic(path) -> tuple[dict | None, list[tuple[str, str, bytes, int]]]:
    """A recording's covfleet.lab metadata (None: absent) and its raw covfleet messages as
    (key, Zenoh encoding, payload, log_time ns), in log-time order (the derived /view channels
    left out): what a recorder's writer was given. Also bench/writer_instructions.py's input."""
    import json

    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        info = next((json.loads(m.metadata["json"]) for m in reader.iter_metadata() if m.name == "covfleet.lab"), None)
        raw = [(ch.topic, ch.metadata["zenoh_encoding"], bytes(m.data), m.log_time)
               for _, ch, m in reader.iter_messages(log_time_order=True)
               if not ch.topic.startswith("/") and "zenoh_encoding" in ch.metadata]
    return info, raw


def bench_replay(path: Path, repeat: int) -> None:
    """Print the writer's CPU per message over a recording's raw messages (see the docstring)."""
    import collections

    from services.recorder.recorder import Recorder, RecorderSettings
    from services.view.record import VIEW_MIN_INTERVAL_NS, view_deriver

    info, raw = recorded_traffic(path)
    if not raw or info is None:
        raise SystemExit(f"{path}: no raw covfleet channels or no covfleet.lab metadata to replay")
    seconds = (raw[-1][3] - raw[0][3]) / 1e9
    best, best_kinds = float("inf"), {}
    for _ in range(repeat):
        with tempfile.TemporaryDirectory(prefix="covfleet-bench-") as tmp:
            rec = Recorder(RecorderSettings(out_dir=Path(tmp), name="replay"), lab="replay", key_expr="covfleet/**")
            rec.derive = view_deriver(info, extra="recorder", min_interval_ns=VIEW_MIN_INTERVAL_NS)
            rec.check()
            rec._open_next()  # the segment, written on this thread (no writer thread)
            shift = time.time_ns() + 10**9 - raw[0][3]
            kinds: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0])
            total = 0.0
            for topic, enc, payload, log_time in raw:
                t0 = time.thread_time()
                rec._write((topic, enc, payload, log_time + shift, None))
                dt = time.thread_time() - t0
                total += dt
                k = kinds[topic.rsplit("/", 1)[-1]]
                k[0] += 1
                k[1] += dt
            rec.stop()
        if total < best:
            best, best_kinds = total, kinds
    print(f"recorder writer, {path.name}: {len(raw)} raw messages over {seconds:.1f} s recorded, view channels on; "
          f"least of {repeat} replays; load average {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(f"CPU {best * 1e3:.0f} ms: {best / len(raw) * 1e6:.1f} us per message, "
          f"{best / seconds * 1e3:.1f} ms per recorded second")
    print("| kind | messages | CPU ms | us per message |")
    print("|---|---|---|---|")
    for kind, (n, cpu) in sorted(best_kinds.items(), key=lambda kv: -kv[1][1]):
        print(f"| {kind} | {n} | {cpu * 1e3:.1f} | {cpu / n * 1e6:.1f} |")


def covfleet_cmd(*args: str) -> list[str]:
    return [sys.executable, "-c", "import sys; from services.cli import main; sys.exit(main())", *args]


def wait_line(proc: subprocess.Popen, needle: str, timeout: float = 20) -> None:
    deadline = time.monotonic() + timeout
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if needle in line:
            return
        if not line and proc.poll() is not None:
            raise RuntimeError(f"{proc.args} exited with {proc.returncode}")
    raise RuntimeError(f"no {needle!r} from {proc.args}")


def count_recorded(path: Path) -> int:
    """Messages on the benchmark's robot topics in a finished file (liveliness changes excluded)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    return sum(n for cid, n in summary.statistics.channel_message_counts.items() if "/robot/" in topics[cid])


def bench_end_to_end(messages, directory: Path, rates: list[int], seconds: float) -> list[dict]:
    import zenoh

    from common.bus import open_bus
    from common.wire.keys import status_key
    from common.files.lab import load_lab

    port = free_port()
    lab_file = directory / "bench.toml"
    lab_file.write_text(f'name = "bench"\n[network]\nconnect = ["tcp/127.0.0.1:{port}"]\n'
                        f'router_listen = ["tcp/127.0.0.1:{port}"]\n')
    lab = load_lab(lab_file)
    router = subprocess.Popen(covfleet_cmd("router", "--config", str(lab_file), "--log-level", "WARNING"),
                              stdout=subprocess.PIPE, text=True)
    wait_line(router, "listening")
    rows = []
    try:
        for rate in rates:
            name = f"e2e-{rate}"
            rec = subprocess.Popen(covfleet_cmd("recorder", "--config", str(lab_file), "--out", str(directory),
                                                "--name", name, "--log-level", "WARNING"),
                                   stdout=subprocess.PIPE, text=True)
            wait_line(rec, "recording")
            with open_bus(lab) as bus:
                pubs = {}
                for key, enc, _ in messages[: 3 * len(ROBOTS)]:
                    pubs[key] = bus.session.declare_publisher(
                        key, encoding=zenoh.Encoding(enc), congestion_control=zenoh.CongestionControl.BLOCK)
                deadline = time.monotonic() + 10
                while not all(p.matching_status.matching for p in pubs.values()) and time.monotonic() < deadline:
                    time.sleep(0.01)
                total = min(len(messages), int(rate * seconds))
                per_ms = max(1, rate // 1000)
                t0 = time.monotonic()
                sent = 0
                while sent < total:
                    burst_end = min(total, sent + per_ms)
                    for key, _, payload in messages[sent:burst_end]:
                        pubs[key].put(payload)
                    sent = burst_end
                    target = t0 + sent / rate
                    delay = target - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                offered = sent / (time.monotonic() - t0)

                def counters() -> dict:
                    st = bus.query_status(status_key("bench", "recorder", "main"))
                    return st[0].counters if st else {}
                # wait until the recorder stops making progress
                last, stable_since = -1, time.monotonic()
                while time.monotonic() - stable_since < 1.0:
                    c = counters()
                    got = c.get("messages", 0) - c.get("queue_depth", 0)
                    if got != last:
                        last, stable_since = got, time.monotonic()
                    if got >= sent:
                        break
                    time.sleep(0.1)
                c = counters()
            rec.send_signal(signal.SIGTERM)
            rec.wait(timeout=60)
            recorded = count_recorded(directory / f"{name}.mcap")
            rows.append({"rate": rate, "offered": offered, "sent": sent, "recorded": recorded,
                         "dropped": c.get("dropped", 0), "queue_high_water": c.get("queue_high_water", 0),
                         "ok": recorded == sent and c.get("dropped", 0) == 0})
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=30)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100_000, help="messages for the in-process rows")
    ap.add_argument("--seconds", type=float, default=3.0, help="seconds per offered rate end to end")
    ap.add_argument("--rates", default="5000,10000,20000,40000", help="offered rates (msg/s), comma separated")
    ap.add_argument("--replay", type=Path, help="a recording: the writer's CPU per message over its messages instead")
    ap.add_argument("--repeat", type=int, default=5, help="replays with --replay (the least is printed)")
    args = ap.parse_args()
    if args.replay is not None:
        bench_replay(args.replay, args.repeat)
        return
    rates = [int(r) for r in args.rates.split(",") if r]
    messages = workload(max(args.n, int(max(rates) * args.seconds)))
    size = sum(len(p) for _, _, p in messages[: args.n]) / args.n
    with tempfile.TemporaryDirectory(prefix="covfleet-bench-") as tmp:
        directory = Path(tmp)
        raw = bench_raw_writer(messages[: args.n], directory)
        core, core_drops = bench_core(messages[: args.n], directory)
        rows = bench_end_to_end(messages, directory, rates, args.seconds)

    print(f"Recorder throughput, {size:.0f}-byte JSON messages, zstd 1 MiB chunks, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}")
    print("| path | offered msg/s | recorded | dropped | msg/s sustained |")
    print("|---|---|---|---|---|")
    print(f"| mcap raw Writer, one thread | - | {args.n} | - | {raw:,.0f} |")
    print(f"| recorder core (queue + writer thread) | - | {args.n - core_drops} | {core_drops} | {core:,.0f} "
          f"({core / raw:.0%} of raw) |")
    best = 0.0
    for r in rows:
        ok = "yes" if r["ok"] else "NO"
        if r["ok"]:
            best = max(best, r["offered"])
        print(f"| covfleet recorder via router, {r['rate']:,}/s offered | {r['offered']:,.0f} | "
              f"{r['recorded']}/{r['sent']} | {r['dropped']} | {ok} (queue high water {r['queue_high_water']}) |")
    print(f"\nhighest offered rate recorded without loss end to end: {best:,.0f} msg/s "
          f"({best / raw:.0%} of the raw writer)")


if __name__ == "__main__":
    main()
