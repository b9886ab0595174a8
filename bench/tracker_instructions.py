#!/usr/bin/env python3
"""Instructions (callgrind Ir) of the tracker's frame outside detection, per stage, for any
checkout: a count that does not move with the machine's load, unlike CPU time (±30 % run to
run here when the 2 cores are shared), so two trees can be compared on a busy machine.

    .venv/bin/python bench/tracker_instructions.py [ROOT] [--frames 25]

Runs ROOT's FloorTracker.process on rendered 1280x720 grey frames of 3 robots moving slowly
(one OpenCV thread), with ROOT's PosePublisher on a Zenoh session, under `valgrind
--tool=callgrind --dump-before=time_sleep` (Debian/apt package valgrind): a time.sleep(0) at
the frame's start, around detectMarkers and after each pose's put cuts the count there. The
detector is set up as ROOT's service sets it up (a tree whose service has _TimedDetector wraps
it in that and the frame tap's watcher, as the service did before this round). Prints, per
stage, the median Ir per frame over the frames (and the mean: the reference look runs on one
frame in five) and the sum from the frame's start to each pose's put, less detection.
Instructions are not time: the stages after detection run on cold caches, which a count does not
show. About 2-4 min per tree (start-up under valgrind). A script that prints numbers, not a test.
"""
from __future__ import annotations

import atexit
import glob
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

WARMUP = 5


def _child(root: str, frames: int) -> None:
    sys.path.insert(0, root)
    import logging
    from collections import Counter

    import services.tracker  # noqa: F401
    import cv2
    import numpy as np
    import zenoh

    from common.bus import Bus, open_session
    from common.wire.keys import pose_key
    from common.wire.messages import RobotPose
    import services.tracker.service as service
    from services.stage_times import StageTimes
    from services.tracker.detect import FloorTracker
    from services.tracker.frames import FrameTap
    from services.tracker.synthetic import NOTES_REGION, SyntheticCamera, random_robot_poses, synthetic_lab

    cv2.setNumThreads(1)
    tmp = tempfile.mkdtemp(prefix="covfleet-ir-")
    atexit.register(shutil.rmtree, tmp, True)
    lab = synthetic_lab(tmp, n_robots=3, width=1280, height=720,
                        marker_size=0.10)
    cam = SyntheticCamera(lab, seed=0)
    bounds = (NOTES_REGION[0][0], NOTES_REGION[0][1], NOTES_REGION[2][0], NOTES_REGION[2][1])
    scene = random_robot_poses([r.id for r in lab.robots], bounds, np.random.default_rng(0))
    images = [cam.render({r: (x + 0.0015 * k, y, th + 0.002 * k) for r, (x, y, th) in scene.items()}, grey=True)
              for k in range(frames + WARMUP)]
    tracker = FloorTracker(lab)
    det = tracker.detector

    class Cut:  # around OpenCV's detectMarkers alone: any wrapper of the service's is counted as ours
        def detectMarkers(self, img):  # noqa: N802
            time.sleep(0)
            r = det.detectMarkers(img)
            time.sleep(0)
            return r

        def __getattr__(self, name):
            return getattr(det, name)
    tracker.detector = Cut()
    if hasattr(service, "_TimedDetector"):  # the service's wrappers before this round
        tap = FrameTap(lambda f: None, rate=0)
        tracker.detector = tap.watch(service._TimedDetector(tracker.detector, StageTimes()))
    conf = zenoh.Config()
    for k, v in (("mode", '"peer"'), ("listen/endpoints", "[]"), ("connect/endpoints", "[]"),
                 ("scouting/multicast/enabled", "false"), ("scouting/gossip/enabled", "false")):
        conf.insert_json5(k, v)
    with Bus(open_session(conf), "ir") as bus:
        pubs = {r.id: bus.publisher(pose_key("ir", r.id), RobotPose) for r in lab.robots}
        out = service.PosePublisher(pubs, Counter(), logging.getLogger("bench"))

        def emit(p):
            out.emit(p)
            time.sleep(0)
        for k, img in enumerate(images):
            time.sleep(0)
            out.begin(time.time_ns(), k)
            if len(tracker.process(img, k / 15, k, emit)) != 3:
                raise SystemExit(f"frame {k}: not every robot seen; the cuts would not line up")
        time.sleep(0)


def instructions(root: str, frames: int) -> list[list[int]]:
    """Per frame, the Ir of each segment between cuts: start -> detection, detection, detection ->
    pose 1 put, ..., last put -> the next frame's start."""
    if shutil.which("valgrind") is None:
        raise SystemExit("valgrind not found (apt-get install valgrind)")
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "cg.out")
        subprocess.run(["valgrind", "--tool=callgrind", "--dump-before=time_sleep", "--separate-threads=yes",
                        f"--callgrind-out-file={out}",
                        sys.executable, __file__, "--child", root, str(frames)],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # the main thread's parts (--separate-threads: out.<part>-01)
        parts = sorted(glob.glob(out + ".*-01"), key=lambda p: int(p.rsplit(".", 1)[1].split("-")[0]))
        totals = []
        for part in parts[1:]:  # part 1: start-up to the first cut
            with open(part) as f:
                totals.append(next(int(line.split()[1]) for line in f if line.startswith("totals:")))
    # each frame: start cut, 2 detection cuts, one per put; the segments after the frame's start cut
    per_frame, frame = [], None
    cuts = 3 + 3  # start, detection in, detection out, 3 puts (3 robots, all seen)
    for k in range(0, len(totals) - cuts + 1, cuts):
        frame = totals[k:k + cuts]
        per_frame.append(frame)
    return per_frame[WARMUP:]


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args and args[0] == "--child":
        _child(args[1], int(args[2]))
        return 0
    frames = 25
    if "--frames" in args:
        i = args.index("--frames")
        frames = int(args[i + 1])
        del args[i:i + 2]
    root = str(Path(args[0] if args else ".").resolve())
    rows = instructions(root, frames)
    names = ["frame start -> detectMarkers", "detectMarkers (not ours)", "detection -> pose 1 put",
             "pose 1 put -> pose 2 put", "pose 2 put -> pose 3 put", "pose 3 put -> next frame (report, tracks)"]
    print(f"{root}: callgrind instructions per frame, {len(rows)} frames, 3 robots, 1280x720")
    print()
    print("| segment | median Ir | mean Ir |")
    print("|---|---|---|")
    for i, name in enumerate(names):
        v = [r[i] for r in rows]
        print(f"| {name} | {statistics.median(v):,.0f} | {statistics.mean(v):,.0f} |")
    for n in range(3):
        v = [r[0] + sum(r[2:3 + n]) for r in rows]
        print(f"| frame start -> pose {n + 1} put, less detection | {statistics.median(v):,.0f} | "
              f"{statistics.mean(v):,.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
