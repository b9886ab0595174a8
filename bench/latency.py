"""Latency of the loopback lab's control path: camera capture stamp -> wheel command bytes
written to the robot's serial port, beside its parts and a bare Zenoh hop. Prints a table.

    .venv/bin/python bench/latency.py [--seconds 20] [--robots 3]

How it is measured: the lab runs as in `covfleet up --sim` (every service its own process).
A bridge computes a command the moment a pose arrives and stamps its `cmd` message right
after the bytes are written to the pty; that message carries the capture stamp of the pose it
came from (pose_stamp). So cmd.stamp - pose_stamp, read from the recording, is the whole path:
render (synthetic camera) + ArUco detection + floor mapping + Zenoh pose hop + bridge
(prediction, feedback law, encoding, write). The tracker times its render, detectMarkers, the rest of
its pipeline and its publishing per frame, and a bridge times each pose from reception to
the command bytes written, all in the same run (their status queryables report the
percentiles); "ours" is the sum of the medians of what the services add: floor mapping and
tracks after detection, publishing, the Zenoh hop, and the bridge. The planner's step is not on this path: targets are
updated every period, commands follow each pose.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def percentile(values, q):
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def lab_path_latency(seconds: float, robots: int):
    """(whole-path latencies ms, tracker status counters, lab) from one loopback-lab run."""
    from common.wire.keys import status_key
    from common.runs import load_run
    from services.lab.up import LoopbackLab

    out = Path(tempfile.mkdtemp(prefix="covfleet-latency-"))
    with LoopbackLab(out, robots=robots, lab_name="latency", mode="continuous") as lab:
        lab.run(seconds, settle=1e9)  # continuous mode keeps the robots moving: no early stop
        status = lab.monitor.bus.query_status(status_key("latency", "tracker", "main"))
        bridge = lab.monitor.bus.query_status(status_key("latency", "bridge", lab.lab.robots[0].id))
    run = load_run(out / "run.mcap")
    lat = [(c.stamp - c.pose_stamp) / 1e6 for cmds in run.commands.values() for c in cmds
           if c.pose_stamp is not None and c.reason in ("drive", "arrived")]
    counters = {**(status[0].counters if status else {}),
                **{f"bridge_{k}": v for k, v in (bridge[0].counters if bridge else {}).items()}}
    return lat, counters, lab


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--robots", type=int, default=3)
    args = ap.parse_args()
    total, tracker, lab = lab_path_latency(args.seconds, args.robots)
    ms = lambda key: tracker.get(key, float("nan")) / 1e3  # noqa: E731
    med_r, med_d = ms("render_us_p50"), ms("detect_us_p50")
    w = lab.lab.tracker
    print(f"loopback lab, {args.robots} robots, {w.width}x{w.height} synthetic camera at {w.fps:g} fps, "
          f"{len(total)} pose-driven commands")
    print()
    print("| path | median ms | p99 ms |")
    print("|---|---|---|")
    print(f"| capture stamp -> command bytes written (whole path) | {statistics.median(total):.2f} | {percentile(total, 99):.2f} |")
    print(f"| synthetic render (the camera's time) | {med_r:.2f} | {ms('render_us_p99'):.2f} |")
    print(f"| ArUco detectMarkers | {med_d:.2f} | {ms('detect_us_p99'):.2f} |")
    print(f"| tracker pipeline per frame (detection + floor mapping + tracks) | {ms('process_us_p50'):.2f} | {ms('process_us_p99'):.2f} |")
    print(f"| capture stamp -> last pose of the frame published (tracker) | {ms('capture_to_published_us_p50'):.2f} | "
          f"{ms('capture_to_published_us_p99'):.2f} |")
    print(f"| tracker: publishing the frame's poses | {ms('publish_us_p50'):.2f} | {ms('publish_us_p99'):.2f} |")
    print(f"| tracker: per frame, capture to published minus render, processing, publishing | "
          f"{ms('unaccounted_us_p50'):.2f} | {ms('unaccounted_us_p99'):.2f} |")
    print(f"| capture stamp -> pose received by a bridge | {ms('bridge_capture_to_received_us_p50'):.2f} | "
          f"{ms('bridge_capture_to_received_us_p99'):.2f} |")
    print(f"| bridge: pose received -> command bytes written | {ms('bridge_received_to_written_us_p50'):.2f} | "
          f"{ms('bridge_received_to_written_us_p99'):.2f} |")
    hop = ms("bridge_capture_to_received_us_p50") - ms("capture_to_published_us_p50")
    ours = (ms("process_us_p50") - med_d) + ms("publish_us_p50") + hop + ms("bridge_received_to_written_us_p50")
    print(f"| Zenoh hop tracker -> router -> bridge (difference of the two medians above) | {hop:.2f} | |")
    print(f"| **ours: floor mapping + tracks, publishing, hop, bridge (sum of medians)** | **{ours:.2f}** | |")
    print(f"| whole path - render - detection (difference of medians, for comparison) | "
          f"{statistics.median(total) - med_r - med_d:.2f} | |")
    print()
    print("bare Zenoh put -> callback between two processes: run bench/latency_zenoh.py")


if __name__ == "__main__":
    main()
