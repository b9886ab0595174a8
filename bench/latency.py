"""Latency of the loopback lab's control path: camera capture stamp -> wheel command bytes
written to the robot's serial port, beside its parts and a bare Zenoh hop. Prints a table.

    .venv/bin/python bench/latency.py [--seconds 20] [--robots 3] [--repeat 5]

How it is measured: the lab runs as in `covfleet up --sim` (every service its own process).
A bridge computes a command the moment a pose arrives and stamps its `cmd` message right
after the bytes are written to the pty; that message carries the capture stamp of the pose it
came from (pose_stamp). So cmd.stamp - pose_stamp, read from the recording, is the whole path:
render (synthetic camera) + ArUco detection + floor mapping + Zenoh pose hop + bridge
(prediction, feedback law, encoding, write). Each pose carries when the tracker put it on the
bus (`sent`, the same wall clock on one machine), so the recording also gives, per message,
pose put -> command written (the hop through the router and the bridge) and pose put ->
taken by the recorder (its log_time: the recorder drains its Zenoh channel every 20 ms, so this
is a hop plus up to 20 ms, no longer a bare hop; bench/latency_zenoh.py gives that). The tracker times its render,
detectMarkers, the rest of its pipeline, its publishing, and for each pose capture -> put less
that frame's render and detection; a bridge times each pose from reception to the command bytes
written; all in the same run (their status queryables report the percentiles). "ours" is what
the services add beyond render and detection: the tracker's per-pose share plus pose put ->
command written (sum of the two medians). The planner's step is not on this path: targets are
updated every period, commands follow each pose.

With --repeat N the lab runs N times; each row gives the median of the runs' medians (and p99s),
and the runs' own medians: on a shared machine one run says little.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def percentile(values, q):
    return float(np.percentile(np.asarray(values), q)) if len(values) else float("nan")


def median(values):
    return statistics.median(values) if len(values) else float("nan")


def process_usage(pid: int) -> tuple[float, int]:
    """(CPU s, wake-ups) of a process so far, over all its threads (Linux /proc): user + system
    time, and voluntary context switches (each a sleep that something woke)."""
    cpu, wakeups = 0.0, 0
    tick = os.sysconf("SC_CLK_TCK")
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            cpu += (int(fields[11]) + int(fields[12])) / tick  # utime, stime (fields 14, 15 of stat)
            for line in (task / "status").read_text().splitlines():
                if line.startswith("voluntary_ctxt_switches:"):
                    wakeups += int(line.split()[1])
        except (OSError, IndexError, ValueError):
            continue  # a thread that ended meanwhile
    return cpu, wakeups


def renice_threads(pid: int, increment: int) -> None:
    """Every thread of a process `increment` nicer than it is (Linux nice is per thread), so that
    it waits behind the others for a core: an experiment on who the control path waits for."""
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            tid = int(task.name)
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + increment))
        except (OSError, ValueError):
            continue


def lab_path_latency(seconds: float, robots: int, renice: dict[str, int] | None = None) -> dict:
    """One loopback-lab run: per-message latencies (ms lists) from the recording, the tracker's and a
    bridge's status counters, the lab's camera, and each service's CPU time and wake-ups over the run."""
    from common.wire.keys import status_key
    from common.runs import load_run
    from services.lab.up import LoopbackLab

    out = Path(tempfile.mkdtemp(prefix="covfleet-latency-"))
    with LoopbackLab(out, robots=robots, lab_name="latency", mode="continuous") as lab:
        tracker_key = status_key("latency", "tracker", "main")
        procs = {p.name: p.popen.pid for p in lab.fleet.procs}
        procs["monitor (this process)"] = os.getpid()
        frames0 = _frames(lab.monitor.bus.query_status(tracker_key))
        for name, increment in (renice or {}).items():
            renice_threads(procs[name], increment)
        before = {name: process_usage(pid) for name, pid in procs.items()}
        lab.run(seconds, settle=1e9)  # continuous mode keeps the robots moving: no early stop
        usage = {name: tuple(a - b for a, b in zip(process_usage(pid), before[name])) for name, pid in procs.items()}
        status = lab.monitor.bus.query_status(status_key("latency", "tracker", "main"))
        bridge = lab.monitor.bus.query_status(status_key("latency", "bridge", lab.lab.robots[0].id))
    run = load_run(out / "run.mcap")
    whole, sent_to_written, sent_to_recorder, capture_to_sent = [], [], [], []
    for robot, poses in run.poses.items():
        by_stamp = {p.stamp: p for p in poses}
        for p, logged in zip(poses, run.pose_log_times.get(robot, [])):
            if p.sent is not None:
                sent_to_recorder.append((logged - p.sent) / 1e6)
                capture_to_sent.append((p.sent - p.stamp) / 1e6)
        for c in run.commands.get(robot, []):
            if c.pose_stamp is None or c.reason not in ("drive", "arrived"):
                continue
            whole.append((c.stamp - c.pose_stamp) / 1e6)
            pose = by_stamp.get(c.pose_stamp)
            if pose is not None and pose.sent is not None:
                sent_to_written.append((c.stamp - pose.sent) / 1e6)
    counters = {**(status[0].counters if status else {}),
                **{f"bridge_{k}": v for k, v in (bridge[0].counters if bridge else {}).items()}}
    return {"whole": whole, "sent_to_written": sent_to_written, "sent_to_recorder": sent_to_recorder,
            "capture_to_sent_rec": capture_to_sent, "counters": counters, "camera": lab.lab.tracker,
            "usage": usage, "frames": _frames(status) - frames0, "recording": out / "run.mcap"}


def _frames(status) -> int:
    return status[0].counters.get("frames", 0) if status else 0


ROWS = [  # key, label
    ("whole", "capture stamp -> command bytes written (whole path, per command)"),
    ("render", "synthetic render (the camera's time)"),
    ("detect", "ArUco detectMarkers"),
    ("process", "tracker: per frame, detection + floor mapping + tracks (publishing excluded)"),
    ("publish", "tracker: per frame, building, encoding and putting the poses"),
    ("capture_to_sent", "tracker: capture stamp -> each pose put on the bus"),
    ("ours_to_sent", "tracker: capture -> each pose put, less that frame's render and detection"),
    ("capture_to_published", "tracker: capture stamp -> last pose of the frame put"),
    ("unaccounted", "tracker: per frame, outside render, processing, publishing (source, CPU waits)"),
    ("sent_to_recorder", "pose put -> taken by the recorder (its log_time; drained every 20 ms, per pose)"),
    ("sent_to_written", "pose put -> command bytes written (hop + bridge, per command)"),
    ("bridge", "bridge: pose received -> command bytes written"),
    ("bridge_cpu", "bridge: its CPU time over the row above (the rest: waiting for a core)"),
    ("hop", "Zenoh hop tracker -> router -> bridge (the row above less the bridge's)"),
    ("ours", "**ours: tracker beyond render + detection, then hop + bridge (sum of the two medians)**"),
    ("whole_less", "whole path - render - detection (difference of medians, for comparison)"),
]


def summarise(r: dict) -> dict[str, tuple[float, float]]:
    """(median ms, p99 ms) per row key of one run (nan where the run does not have it)."""
    c = r["counters"]
    ms = lambda key: c.get(key, float("nan")) / 1e3  # noqa: E731
    out = {k: (median(r[k]), percentile(r[k], 99)) for k in ("whole", "sent_to_written", "sent_to_recorder")}
    for k in ("render", "detect", "process", "publish", "capture_to_sent", "ours_to_sent", "capture_to_published",
              "unaccounted"):
        out[k] = (ms(f"{k}_us_p50"), ms(f"{k}_us_p99"))
    out["bridge"] = (ms("bridge_received_to_written_us_p50"), ms("bridge_received_to_written_us_p99"))
    out["bridge_cpu"] = (ms("bridge_received_to_written_cpu_us_p50"), ms("bridge_received_to_written_cpu_us_p99"))
    nan = float("nan")
    out["hop"] = (out["sent_to_written"][0] - out["bridge"][0], nan)
    ours_tracker = out["ours_to_sent"][0]
    if ours_tracker != ours_tracker:  # a tracker without the per-pose stage (before issue 16): per frame
        ours_tracker = out["process"][0] - out["detect"][0] + out["publish"][0]
    out["ours"] = (ours_tracker + out["sent_to_written"][0], nan)
    out["whole_less"] = (out["whole"][0] - out["render"][0] - out["detect"][0], nan)
    return out


def _cpu_timed(times, stage: str, fn, clock):
    def wrapper(*a, **kw):
        t0 = clock()
        try:
            return fn(*a, **kw)
        finally:
            times.add(stage, clock() - t0)
    return wrapper


class _CpuTimedDetector:
    """The tracker's detector with detectMarkers timed on `clock` as stage "detect" (the service
    itself has no wrapper: FloorTracker times detection in wall time; this share needs its CPU)."""

    def __init__(self, detector, times, clock) -> None:
        self._detector = detector
        self.detectMarkers = _cpu_timed(times, "detect", detector.detectMarkers, clock)

    def __getattr__(self, name):
        return getattr(self._detector, name)


def tracker_share_cpu(frames: int, robots: int) -> list[tuple[str, float, float, float]]:
    """The tracker's share of the path in this thread's CPU time (ms), robust to other jobs: per pose,
    from the frame reaching FloorTracker.process to that pose put on the bus, less detectMarkers.

    Two ways on the same rendered 1280x720 frames, interleaved frame by frame: as the tracker did
    before issue 16 (the camera's BGR frame, every pose built and put after the whole frame) and as
    it does now (a grey frame, each pose put from emit as soon as it is known). One OpenCV thread,
    so detection's CPU is this thread's. The publisher is a real TypedPublisher on a Zenoh session
    with no subscriber: the put's own cost, not the hop. Returns (way, median ms per pose, p90,
    median ms to the frame's last pose, median ms to its first)."""
    import logging
    from collections import Counter

    import cv2
    import zenoh

    from common.bus import Bus, open_session
    from common.wire.keys import pose_key
    from common.wire.messages import RobotPose
    from services.tracker.detect import FloorTracker
    from services.tracker.service import PosePublisher
    from services.stage_times import StageTimes
    from services.tracker.synthetic import NOTES_REGION, SyntheticCamera, random_robot_poses, synthetic_lab

    cv2.setNumThreads(1)
    clock = time.thread_time
    conf = zenoh.Config()
    for k, v in (("mode", '"peer"'), ("listen/endpoints", "[]"), ("connect/endpoints", "[]"),
                 ("scouting/multicast/enabled", "false"), ("scouting/gossip/enabled", "false")):
        conf.insert_json5(k, v)
    tmp = tempfile.mkdtemp(prefix="covfleet-share-")
    lab = synthetic_lab(tmp, n_robots=robots, width=1280, height=720, marker_size=0.10)
    cam = SyntheticCamera(lab, seed=0)
    rng = np.random.default_rng(0)
    ids = [r.id for r in lab.robots]
    bounds = (NOTES_REGION[0][0], NOTES_REGION[0][1], NOTES_REGION[2][0], NOTES_REGION[2][1])
    scene = random_robot_poses(ids, bounds, rng)
    ways = ("before: BGR frame, the frame's poses put after it", "now: grey frame, each pose put as it is known")
    per_pose = {w: [] for w in ways}
    last = {w: [] for w in ways}
    first = {w: [] for w in ways}
    with Bus(open_session(conf), "share") as bus:
        pubs = {r.id: bus.publisher(pose_key("share", r.id), RobotPose) for r in lab.robots}
        out = PosePublisher(pubs, Counter(), logging.getLogger("bench"))
        trackers = {}
        for w in ways:
            tr = FloorTracker(lab)
            times = StageTimes()
            tr.detector = _CpuTimedDetector(tr.detector, times, clock)
            trackers[w] = (tr, times)
        for k in range(frames + 1):
            # robots moving slowly, as in the lab, so the tracks accept every measurement
            moved = {r: (x + 0.002 * k, y, th) for r, (x, y, th) in scene.items()}
            jpeg = np.frombuffer(cam.render_jpeg(moved), np.uint8)
            images = {ways[0]: cv2.imdecode(jpeg, cv2.IMREAD_COLOR), ways[1]: cv2.imdecode(jpeg, cv2.IMREAD_GRAYSCALE)}
            t = k / 15
            for w in ways:
                tr, times = trackers[w]
                stamp = time.time_ns()
                out.begin(stamp, k)
                puts = []
                emit = out.emit
                t0 = clock()
                if w == ways[0]:
                    for p in tr.process(images[w], t, k):
                        emit(p)
                        puts.append(clock())
                else:
                    def emit_timed(p):
                        emit(p)
                        puts.append(clock())
                    tr.process(images[w], t, k, emit_timed)
                if k == 0 or not puts:
                    continue  # the first frame fixes the floor
                detect = times.latest("detect")
                per_pose[w] += [1e3 * (t_put - t0 - detect) for t_put in puts]
                last[w].append(1e3 * (puts[-1] - t0 - detect))
                first[w].append(1e3 * (puts[0] - t0 - detect))
    return [(w, median(per_pose[w]), percentile(per_pose[w], 90), median(last[w]), median(first[w])) for w in ways]


def _cell(v: float) -> str:
    return "" if v != v else f"{v:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=1, help="lab runs; the table gives the median of the runs' medians")
    ap.add_argument("--cpu-frames", type=int, default=0,
                    help="instead of the lab: the tracker's share in CPU time over this many frames, before and now")
    ap.add_argument("--renice", action="append", default=[], metavar="SERVICE=N",
                    help="an experiment: that service's threads N nicer once started (e.g. recorder=9)")
    args = ap.parse_args()
    renice = {k: int(v) for k, v in (item.split("=", 1) for item in args.renice)}
    if args.cpu_frames:
        rows = tracker_share_cpu(args.cpu_frames, args.robots)
        print(f"the tracker's share beyond detection, this thread's CPU time, {args.robots} robots, 1280x720, "
              f"{args.cpu_frames} frames; load average {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
        print()
        print("| way | per pose, median ms | per pose, p90 ms | frame's last pose, median ms | frame's first pose, median ms |")
        print("|---|---|---|---|---|")
        for way, med, p90, last, first in rows:
            print(f"| {way} | {med:.3f} | {p90:.3f} | {last:.3f} | {first:.3f} |")
        return
    runs, loads, usages, frames = [], [], [], []
    for k in range(args.repeat):
        loads.append(os.getloadavg())
        r = lab_path_latency(args.seconds, args.robots, renice)
        runs.append(summarise(r))
        usages.append(r["usage"])
        frames.append(r["frames"])
        s = runs[-1]
        print(f"run {k + 1}/{args.repeat} ({time.strftime('%H:%M:%S', time.gmtime())} UTC, load average "
              f"{loads[-1][0]:.2f} at its start): {len(r['whole'])} pose-driven commands, whole {s['whole'][0]:.2f} ms, "
              f"ours {s['ours'][0]:.2f} ms (tracker {s['ours'][0] - s['sent_to_written'][0]:.2f}, hop + bridge "
              f"{s['sent_to_written'][0]:.2f}), whole - render - detection {s['whole_less'][0]:.2f} ms; "
              f"{r['recording']} (bench/latency_split.py splits it)", flush=True)
    w = r["camera"]
    print()
    print(f"loopback lab, {args.robots} robots, {w.width}x{w.height} synthetic camera at {w.fps:g} fps, "
          f"{args.seconds:g} s per run, {args.repeat} run(s); {os.cpu_count()} cores, load average "
          f"{', '.join(f'{v:.2f}' for v in os.getloadavg())} at the end")
    print()
    many = args.repeat > 1
    print("| path | median ms | p99 ms |" + (" runs' medians |" if many else ""))
    print("|---|---|---|" + ("---|" if many else ""))
    for key, label in ROWS:
        meds = [s[key][0] for s in runs]
        p99s = [s[key][1] for s in runs]
        row = f"| {label} | {_cell(median(meds))} | {_cell(median(p99s))} |"
        if many:
            row += " " + ", ".join(_cell(v) for v in meds) + " |"
        print(row)
    print()
    print("each process over the run, per frame the tracker processed: CPU ms (user + system, all threads) and "
          "wake-ups (voluntary context switches), median over the runs")
    print()
    print("| process | CPU ms per frame | wake-ups per frame |" + (" runs' CPU ms |" if many else ""))
    print("|---|---|---|" + ("---|" if many else ""))
    names = list(usages[0])
    for name in names + ["all"]:
        cpu = [(sum(u[n][0] for n in names) if name == "all" else u[name][0]) * 1e3 / max(1, f)
               for u, f in zip(usages, frames)]
        wake = [(sum(u[n][1] for n in names) if name == "all" else u[name][1]) / max(1, f)
                for u, f in zip(usages, frames)]
        row = f"| {name} | {median(cpu):.2f} | {median(wake):.1f} |"
        if many:
            row += " " + ", ".join(f"{v:.2f}" for v in cpu) + " |"
        print(row)
    print()
    print("bare Zenoh put -> callback between two processes: run bench/latency_zenoh.py")


if __name__ == "__main__":
    main()
