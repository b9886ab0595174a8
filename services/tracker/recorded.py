"""`covfleet tracker check --source RUN.mcap`: the camera frames a run recorded
(covfleet/<lab>/tracker/frame, CameraFrame JPEGs at the view's low rate) detected again with
the tracker's pipeline, and the poses found compared with the poses the tracker published
then (same capture stamp). The lab comes from --config or the recording's attached lab file;
the intrinsics from the frames themselves (scaled to the recorded JPEG size)."""
from __future__ import annotations

import math
import statistics
import sys
from dataclasses import dataclass, field

import cv2
import numpy as np

from common.wire.messages import CameraFrame, DecodeError, RobotPose, decode


@dataclass
class Redetection:
    frames: int = 0
    floor_frames: int = 0
    found: dict[str, int] = field(default_factory=dict)              # robot -> frames it was found in
    seen: dict[str, int] = field(default_factory=dict)               # robot -> frames the live tracker saw it in
    errors_m: dict[str, list[float]] = field(default_factory=dict)    # robot -> |re-detected - recorded| (m)


def recorded_frames(path):
    """(CameraFrames in log order, {(robot, stamp): RobotPose}) of a recording."""
    from common.runs import RunFile

    frames, poses = [], {}
    for rec in RunFile.open(path).messages():
        if rec.topic.endswith("/tracker/frame"):
            try:
                m = decode(rec.encoding, rec.data, CameraFrame)
            except DecodeError:
                continue
            frames.append(m)
        elif rec.topic.endswith("/pose") and rec.topic.startswith("covfleet/"):
            try:
                p = decode(rec.encoding, rec.data, RobotPose)
            except DecodeError:
                continue
            poses[(p.robot, p.stamp)] = p
    return frames, poses


def redetect(lab, frames: list[CameraFrame], poses: dict) -> Redetection:
    from services.tracker.detect import FloorTracker
    from services.tracker.floor import CameraIntrinsics

    first = next(f for f in frames if f.K is not None)
    intr = CameraIntrinsics(K=np.array(first.K, dtype=float).reshape(3, 3), dist=np.array(first.D, dtype=float),
                            width=first.width, height=first.height)
    tracker = FloorTracker(lab, intrinsics=intr)
    out = Redetection()
    for f in frames:
        img = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            continue
        found = tracker.process(img, f.stamp / 1e9, f.seq)
        out.frames += 1
        out.floor_frames += tracker.extrinsics is not None
        for m in f.markers:
            if m.robot:
                out.seen[m.robot] = out.seen.get(m.robot, 0) + 1
        for p in found:
            if p.predicted:
                continue
            out.found[p.robot_id] = out.found.get(p.robot_id, 0) + 1
            rec = poses.get((p.robot_id, f.stamp))
            if rec is not None and not rec.predicted:
                out.errors_m.setdefault(p.robot_id, []).append(math.hypot(p.x - rec.x, p.y - rec.y))
    return out


def check_recording(args, path: str) -> int:
    from common.files.lab import LabConfigError, load_lab
    from common.errors import UsageError
    from common.runs import NotMcapError
    from services.view.labinfo import attached_lab

    try:
        frames, poses = recorded_frames(path)
    except NotMcapError as exc:
        raise UsageError(str(exc)) from None
    if getattr(args, "config", None):
        try:
            lab = load_lab(args.config)
        except LabConfigError as exc:
            raise UsageError(str(exc)) from None
    else:
        lab = attached_lab(path)
        if lab is None:
            raise UsageError(f"{path}: no lab file attached to the recording; pass --config LAB.toml")
    if args.frames is not None:
        frames = frames[:args.frames]
    if not frames or all(f.K is None for f in frames):
        raise UsageError(f"{path}: no camera frames with intrinsics recorded (covfleet/<lab>/tracker/frame; the "
                         "lab's view.camera_rate must be > 0 while recording)")
    try:
        result = redetect(lab, frames, poses)
    except LabConfigError as exc:
        raise UsageError(str(exc)) from None
    print(f"source: {path}: {result.frames} recorded frames of {frames[0].width}x{frames[0].height}, "
          f"floor frame in {result.floor_frames}")
    for r in lab.robots:
        errs = result.errors_m.get(r.id, [])
        detail = (f"median {statistics.median(errs) * 1e3:.1f} mm, max {max(errs) * 1e3:.1f} mm from the recorded "
                  f"poses ({len(errs)} compared)") if errs else "no recorded pose at those stamps"
        print(f"    {r.id:>12}  found in {result.found.get(r.id, 0)} of the {result.seen.get(r.id, 0)} frames where the "
              f"tracker saw its marker (of {result.frames}); {detail}")
    if result.floor_frames == 0:
        print("covfleet tracker check: no floor frame from the recorded frames", file=sys.stderr)
        return 1
    return 0
