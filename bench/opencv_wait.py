"""OpenCV's worker wait (OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER) against the tracker's frame:
detection's wall time, the pool workers' CPU after a detection, the process's CPU per frame.

    .venv/bin/python bench/opencv_wait.py [--values 200,500,1000,2000] [--frames 150] [--rounds 2]

Each value runs in its own process (OpenCV reads the variable once, when it loads), the values in
turn, --rounds times, so a busy machine slows them alike. A process does what the loopback
lab's tracker does per frame, paced at 15 fps: the synthetic camera renders a 1280x720 grey frame
(OpenCV, the same pool), FloorTracker.process detects and maps it; then it sleeps until the next
frame. Per frame: render and detectMarkers wall time (ms), the CPU of every thread but this one
(the pool's workers) from the end of detection until the next frame (ms: what they spin after
it, while the poses travel), and the process's CPU (all threads, ms). Medians over the frames.
"""
from __future__ import annotations

import argparse
import atexit
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(frames: int) -> dict:
    sys.path.insert(0, str(ROOT))
    import services.tracker  # noqa: F401  (the tree's default, unless set in the environment)
    import cv2
    import numpy as np

    from services.tracker.detect import FloorTracker
    from services.tracker.synthetic import NOTES_REGION, SyntheticCamera, random_robot_poses, synthetic_lab

    tmp = tempfile.mkdtemp(prefix="covfleet-cvwait-")
    atexit.register(shutil.rmtree, tmp, True)
    lab = synthetic_lab(tmp, n_robots=3, width=1280, height=720,
                        marker_size=0.10)
    cam = SyntheticCamera(lab, seed=0)
    bounds = (NOTES_REGION[0][0], NOTES_REGION[0][1], NOTES_REGION[2][0], NOTES_REGION[2][1])
    scene = random_robot_poses([r.id for r in lab.robots], bounds, np.random.default_rng(0))
    tracker = FloorTracker(lab)
    det = tracker.detector
    rows = {"render": [], "detect": [], "workers_after": [], "cpu": []}

    class Timed:
        def detectMarkers(self, img):  # noqa: N802
            t0 = time.perf_counter()
            r = det.detectMarkers(img)
            rows["detect"].append(time.perf_counter() - t0)
            Timed.after = (time.process_time(), time.thread_time())
            return r

        def __getattr__(self, name):
            return getattr(det, name)
    tracker.detector = Timed()
    period = 1 / 15
    due = time.monotonic()
    for k in range(frames + 10):
        due += period
        cpu0 = time.process_time()
        moved = {r: (x + 0.0015 * k, y, th) for r, (x, y, th) in scene.items()}
        t0 = time.perf_counter()
        img = cam.render(moved, grey=True)
        render = time.perf_counter() - t0
        tracker.process(img, k * period, k)
        time.sleep(max(0.0, due - time.monotonic()))
        p, t = Timed.after
        if k >= 10:
            rows["render"].append(render)
            rows["workers_after"].append((time.process_time() - p) - (time.thread_time() - t))
            rows["cpu"].append(time.process_time() - cpu0)
    rows["detect"] = rows["detect"][10:]
    return {"value": os.environ.get("OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER"), "threads": cv2.getNumThreads(),
            **{k: 1e3 * statistics.median(v) for k, v in rows.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--values", default="200,500,1000,2000")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.frames)))
        return
    print(f"{args.frames} frames at 15 fps per run, 1280x720, 3 robots; medians over the frames (ms)")
    print()
    print("| round | worker wait | UTC, load average | render | detectMarkers | workers' CPU after detection | "
          "process CPU per frame |")
    print("|---|---|---|---|---|---|---|")
    for r in range(args.rounds):
        for v in args.values.split(","):
            env = {**os.environ, "OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER": v.strip()}
            load = os.getloadavg()[0]
            when = time.strftime("%H:%M:%S", time.gmtime())
            out = subprocess.run([sys.executable, __file__, "--child", "--frames", str(args.frames)], env=env,
                                 capture_output=True, text=True, check=True).stdout
            d = json.loads(out.strip().splitlines()[-1])
            print(f"| {r + 1} | {d['value']} | {when}, {load:.2f} | {d['render']:.2f} | {d['detect']:.2f} | "
                  f"{d['workers_after']:.3f} | {d['cpu']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
