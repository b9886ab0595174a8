"""Where the tracker's frame goes after detection, stage by stage, in this thread's CPU time.

    .venv/bin/python bench/tracker_stages.py [--frames 300] [--robots 3] [--threads N]

The service's loop on rendered 1280x720 grey frames (robots moving slowly, as in the lab):
FloorTracker.process and a real PosePublisher on a Zenoh session (no subscriber), OpenCV's pool
as the service has it (services.tracker's worker wait) unless --threads. Every stage boundary is
marked with time.thread_time_ns() through wrappers of the tracker's own methods (a mark costs 1-3
µs on this machine, printed; each stage carries about one), so the stages run after a real
detectMarkers, on the caches it left. Prints, per stage, the median
and p90 µs per frame (per robot for the per-robot stages), and the share before the frame's
first pose, between poses and after the last. A profile for choosing what to change, not an
A/B measure (bench/latency.py --cpu-frames is one).
"""
from __future__ import annotations

import argparse
import atexit
import logging
import os
import shutil
import statistics
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import services.tracker  # noqa: E402,F401  (OpenCV's worker wait, before cv2 loads)
import cv2  # noqa: E402
import numpy as np  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--threads", type=int, help="cv2.setNumThreads (default: the service's)")
    args = ap.parse_args()
    if args.threads is not None:
        cv2.setNumThreads(args.threads)

    import zenoh

    from common.bus import Bus, open_session
    from common.wire.keys import pose_key
    from common.wire.messages import RobotPose
    from services.tracker.detect import FloorTracker
    from services.tracker.service import PosePublisher
    from services.tracker.synthetic import NOTES_REGION, SyntheticCamera, random_robot_poses, synthetic_lab

    clock = time.thread_time_ns
    marks: list[tuple[str, int]] = []
    mark = lambda label: marks.append((label, clock()))  # noqa: E731

    conf = zenoh.Config()
    for k, v in (("mode", '"peer"'), ("listen/endpoints", "[]"), ("connect/endpoints", "[]"),
                 ("scouting/multicast/enabled", "false"), ("scouting/gossip/enabled", "false")):
        conf.insert_json5(k, v)
    tmp = tempfile.mkdtemp(prefix="covfleet-stages-")
    atexit.register(shutil.rmtree, tmp, True)
    lab = synthetic_lab(tmp, n_robots=args.robots, width=1280, height=720, marker_size=0.10)
    cam = SyntheticCamera(lab, seed=0)
    ids = [r.id for r in lab.robots]
    bounds = (NOTES_REGION[0][0], NOTES_REGION[0][1], NOTES_REGION[2][0], NOTES_REGION[2][1])
    scene = random_robot_poses(ids, bounds, np.random.default_rng(0))
    tracker = FloorTracker(lab)
    # the marks: each wraps one of the tracker's own steps (where the tree has it)
    det = tracker.detector

    class Marked:
        def detectMarkers(self, img):  # noqa: N802
            mark("before detect")
            r = det.detectMarkers(img)
            mark("detect")
            return r

        def __getattr__(self, name):
            return getattr(det, name)
    tracker.detector = Marked()

    def after(obj, name, label, wrap_result=None):
        fn = getattr(obj, name, None)
        if fn is None:
            return

        def wrapper(*a, **kw):
            r = fn(*a, **kw)
            mark(label)
            return wrap_result(r) if wrap_result else r
        setattr(obj, name, wrapper)

    def marked_measurements(measurements_of):
        def m(rid):
            r = measurements_of(rid)
            mark("robot: marker geometry")
            return r
        return m
    after(tracker, "_floor_fixed_this_frame", "detection's return, ids, floor fixed?")
    after(tracker, "_update_floor", "floor check")
    import services.tracker.detect as detect_module
    to_plane = detect_module.pixels_to_plane

    def marked_to_plane(*a, **kw):
        mark("map: robot markers' corners picked (ids loop, np.array)")
        r = to_plane(*a, **kw)
        mark("map: undistortPoints onto the plane")
        return r
    detect_module.pixels_to_plane = marked_to_plane
    after(tracker, "_robot_measurements", "map: back to floats, measurements_of", marked_measurements)
    after(tracker.tracks, "gate", "robot: gate")
    after(tracker.tracks, "_accept", "after last pose: accept (tracks)")

    with Bus(open_session(conf), "stages") as bus:
        pubs = {}
        for r in lab.robots:
            pub = bus.publisher(pose_key("stages", r.id), RobotPose)

            class MarkedPub:
                def __init__(self, pub):
                    self.pub = pub

                def put(self, msg):
                    mark("robot: build RobotPose")
                    self.pub.put(msg)
                    mark("robot: encode + put")
            pubs[r.id] = MarkedPub(pub)
        out = PosePublisher(pubs, Counter(), logging.getLogger("bench"))

        def emit(p):
            mark("robot: pose, to emit")
            out.emit(p)
            mark("robot: after put (emit)")

        per_frame: dict[str, list[float]] = defaultdict(list)
        phase_totals: dict[str, list[float]] = defaultdict(list)
        null = []
        to_put: dict[int, list[float]] = defaultdict(list)
        for k in range(args.frames + 5):
            moved = {r: (x + 0.0015 * k, y, th + 0.002 * k) for r, (x, y, th) in scene.items()}
            img = cam.render(moved, grey=True)
            marks.clear()
            mark("start")
            out.begin(time.time_ns(), k)
            tracker.process(img, k / 15, k, emit)
            mark("after last pose: report, return")
            t0 = clock()
            clock()
            null.append(clock() - t0)
            if k < 5:
                continue  # the floor's first estimate, warm-up
            frame: dict[str, float] = defaultdict(float)
            puts = [i for i, (label, _) in enumerate(marks) if label == "robot: encode + put"]
            phases = {"before first pose": 0.0, "between poses": 0.0, "after last pose": 0.0}
            for i in range(1, len(marks)):
                label, us = marks[i][0], (marks[i][1] - marks[i - 1][1]) / 1e3
                if label == "detect":
                    continue
                frame[label] += us
                where = ("before first pose" if not puts or i <= puts[0] else
                         "after last pose" if i > puts[-1] else "between poses")
                phases[where] += us
            for label, v in frame.items():
                per_frame[label].append(v / (len(puts) if label.startswith("robot:") and puts else 1))
            for p, v in phases.items():
                phase_totals[p].append(v)
            detect_ns = sum(t - tp for (_, tp), (label, t) in zip(marks, marks[1:]) if label == "detect")
            for n, i in enumerate(puts):
                to_put[n].append((marks[i][1] - marks[0][1] - detect_ns) / 1e3)
    mark_us = statistics.median(null) / 1e3
    print(f"OpenCV {cv2.__version__}, {cv2.getNumThreads()} threads, worker wait "
          f"{os.environ.get('OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER')}, {args.robots} robots, 1280x720, "
          f"{args.frames} frames, this thread's CPU time; a mark costs {mark_us:.2f} µs; load average "
          f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print()
    print("| stage | median µs | p90 µs |")
    print("|---|---|---|")
    for label, v in per_frame.items():
        unit = " (per robot)" if label.startswith("robot:") else ""
        print(f"| {label}{unit} | {statistics.median(v):.1f} | {np.percentile(v, 90):.1f} |")
    print()
    print("| part of the frame | median µs | p90 µs |")
    print("|---|---|---|")
    for p, v in phase_totals.items():
        print(f"| {p} | {statistics.median(v):.1f} | {np.percentile(v, 90):.1f} |")
    for n, v in to_put.items():
        print(f"| frame start -> pose {n + 1} put, less detection | {statistics.median(v):.1f} | "
              f"{np.percentile(v, 90):.1f} |")


if __name__ == "__main__":
    main()
