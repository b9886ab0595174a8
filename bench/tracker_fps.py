"""Tracker throughput: the whole per-frame pipeline (JPEG decode, ArUco detection, floor
poses, tracks) beside bare `detectMarkers` on the same frames, at 640x480 and 1280x720 with
3 and 8 robots, on rendered frames from the synthetic camera. Also the synthetic camera's
own render time (it runs at camera rate in the loopback lab).

    .venv/bin/python bench/tracker_fps.py [--frames 60] [--repeat 3] [--threads N | --cpu-time]

Times are medians over the frames of the best of --repeat runs (ms); frames/s = 1000 / median of decode + pipeline.
overhead = pipeline (colour → grey, detect, poses, tracks) over bare detection on the
already-grey frame, in %. render = the synthetic camera producing the JPEG (median, one run
per frame).
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import cv2
import numpy as np

from services.tracker.detect import FloorTracker
from services.tracker.synthetic import NOTES_REGION, SyntheticCamera, random_robot_poses, synthetic_lab

CASES = [((640, 480), 0.15), ((1280, 720), 0.10)]
ROBOTS = (3, 8)


_clock = time.perf_counter


def _paired_ms(fns, items, repeat: int) -> list[float]:
    """Median over items of the best of `repeat` runs of each fn, the fns interleaved on
    the same item so a busy machine slows them alike (ms)."""
    best = [[float("inf")] * len(items) for _ in fns]
    for _ in range(repeat):
        for k, it in enumerate(items):
            for f, fn in enumerate(fns):
                t0 = _clock()
                fn(it)
                best[f][k] = min(best[f][k], _clock() - t0)
    return [1000 * statistics.median(b) for b in best]


def run_case(size, marker, n_robots, frames, seed=0, repeat=3):
    w, h = size
    with tempfile.TemporaryDirectory() as d:
        lab = synthetic_lab(d, n_robots=n_robots, width=w, height=h, marker_size=marker)
        cam = SyntheticCamera(lab, seed=seed)
        rng = np.random.default_rng(seed)
        ids = [r.id for r in lab.robots]
        bounds = (NOTES_REGION[0][0], NOTES_REGION[0][1], NOTES_REGION[2][0], NOTES_REGION[2][1])
        scenes = [random_robot_poses(ids, bounds, rng) for _ in range(frames)]
        jpegs, render_times = [], []
        for scene in scenes:
            t0 = time.perf_counter()
            jpegs.append(cam.render_jpeg(scene))
            render_times.append(time.perf_counter() - t0)
        render_ms = 1000 * statistics.median(render_times)   # render to JPEG bytes, once per frame
        bgr = [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in jpegs]
        gray = [cv2.cvtColor(b, cv2.COLOR_BGR2GRAY) for b in bgr]
        tracker = FloorTracker(lab)
        det = tracker.detector
        tracker.process(bgr[0], -1.0, 0)   # warm-up; fixes the floor (on OpenCV < 4.9 also the SUBPIX window)
        clock = iter(range(10**9))

        def pipeline(img):
            # independent scenes: forget the tracks so the jump gate does not reject them
            tracker.tracks.forget()
            return tracker.process(img, float(next(clock)), 0)

        items = list(range(frames))
        decode, bare, pipe = _paired_ms(
            [lambda k: cv2.imdecode(np.frombuffer(jpegs[k], np.uint8), cv2.IMREAD_COLOR),
             lambda k: det.detectMarkers(gray[k]),
             lambda k: pipeline(bgr[k])], items, repeat)
        found = sum(len([p for p in pipeline(b) if not p.predicted]) for b in bgr)
    return {"res": f"{w}x{h}", "marker": marker, "robots": n_robots, "render": render_ms, "decode": decode,
            "bare": bare, "pipeline": pipe, "overhead": 100 * (pipe / bare - 1), "fps": 1000 / (decode + pipe),
            "fps_no_decode": 1000 / pipe, "found": found / (n_robots * frames)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeat", type=int, default=3, help="runs per frame, the best one counts")
    ap.add_argument("--threads", type=int, help="cv2.setNumThreads (default: OpenCV's choice)")
    ap.add_argument("--cpu-time", action="store_true",
                    help="time with this thread's CPU clock and one OpenCV thread: robust to other jobs "
                         "on the machine (frames/s then means per core)")
    args = ap.parse_args()
    global _clock
    if args.cpu_time:
        cv2.setNumThreads(1)
        _clock = time.thread_time
    elif args.threads is not None:
        cv2.setNumThreads(args.threads)
    clock = "thread CPU time" if args.cpu_time else "wall clock"
    print(f"OpenCV {cv2.__version__}, {cv2.getNumThreads()} threads, {clock}, {args.frames} frames per case, "
          f"load average {os.getloadavg()[0]:.1f}\n")
    print("| resolution | marker | robots | render ms | decode ms | bare detect ms | pipeline ms | overhead | "
          "frames/s (decode+pipeline) | frames/s (pipeline) | robots found |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for size, marker in CASES:
        for n in ROBOTS:
            r = run_case(size, marker, n, args.frames, repeat=args.repeat)
            print(f"| {r['res']} | {r['marker']:.2f} m | {r['robots']} | {r['render']:.1f} | {r['decode']:.2f} | "
                  f"{r['bare']:.2f} | {r['pipeline']:.2f} | {r['overhead']:+.1f} % | {r['fps']:.0f} | "
                  f"{r['fps_no_decode']:.0f} | {100 * r['found']:.0f} % |", flush=True)


if __name__ == "__main__":
    main()
