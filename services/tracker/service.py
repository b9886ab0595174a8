"""`covfleet tracker`: frames -> ArUco -> robot poses in the floor frame, on the lab's bus.

The frame source is the lab's tracker.source: a V4L2 camera, a video file, an image folder,
or "synthetic" (the loopback lab: the simulator's true poses rendered through a camera
model, so this process sees pixels exactly as it would from a webcam). Each pose carries
the frame's capture time (wall clock, ns), the frame number and the robot's bound r.
"""
from __future__ import annotations

import threading
import time

from common.wire.keys import pose_key, truth_key
from common.files.lab import LabConfig
from common.wire.messages import RobotPose, TruePoses
from services.stage_times import StageTimes


TRUTH_MAX_AGE = 0.2  # s: ten of the simulator's truth periods; older truth draws no frame


def wall_clock_of(source_kind: str):
    """Maps a source's capture time (s) to wall-clock seconds (the pose stamp's clock).

    V4L2 and synthetic frames carry time.monotonic(). A recorded video or an image folder
    carries its media time (s from its first frame): it is replayed at its recorded pace, so
    the call waits until the frame is due, and the frame is stamped with that moment. (Stamped
    when processed, a 20 fps video read at 200 fps made the robots move 10x too fast for the
    tracks' velocities and everyone downstream.)"""
    if source_kind in ("v4l2", "synthetic"):
        return lambda t: time.time() - (time.monotonic() - t)
    origin: list[float] = []

    def paced(t: float) -> float:
        if not origin:
            origin.append(time.time() - t)
        due = origin[0] + t
        delay = due - time.time()
        if delay > 0:
            time.sleep(delay)
        return due
    return paced


def status_counters(counters: dict) -> dict[str, int]:
    """The tracker's counters as the status's integers: floats (residuals in px) in thousandths."""
    out = {}
    for k, v in counters.items():
        if isinstance(v, bool) or v is None:
            continue
        if isinstance(v, int):
            out[k] = v
        elif isinstance(v, float):
            out[f"{k}_milli"] = int(round(v * 1000))
    return out


_validate_pose = RobotPose.__pydantic_validator__.validate_python  # a RobotPose from its fields, validated


class PosePublisher:
    """The frame loop's emit(pose): each TrackedPose as a RobotPose on its robot's key, at once.

    Per frame (begin) it keeps when each pose was put (wall clock, s) and the time spent
    building, encoding and putting them (s), for the stage times. A pose outside the wire's
    bounds (e.g. at the horizon) is dropped and counted (poses_out_of_range)."""

    def __init__(self, pubs: dict, counters, log) -> None:
        self.pubs, self.counters, self.log = pubs, counters, log
        self.begin(0, 0)

    def begin(self, stamp: int, seq: int) -> None:
        self.stamp, self.seq = stamp, seq
        self.sent: list[float] = []
        self.last: float | None = None
        self.publishing = 0.0

    def emit(self, p) -> None:
        t0 = time.perf_counter()
        try:
            sent = time.time_ns()
            # validated, the check that keeps an out-of-range pose off the wire: by the model's own
            # validator, what RobotPose(**fields) calls, without __init__'s frame and keywords (2.6-2.9
            # against 3.8-4.2 us warm; model_construct is slower still on pydantic 2.14)
            pose = _validate_pose({"stamp": self.stamp, "seq": self.seq, "robot": p.robot_id, "x": p.x, "y": p.y,
                                   "theta": p.theta, "uncertainty": p.uncertainty, "marker": p.marker,
                                   "quality": min(1.0, max(0.0, p.quality)), "predicted": p.predicted,
                                   "sent": sent})
        except ValueError as exc:  # outside the wire's bounds (a pose at the horizon): drop, count
            self.counters["poses_out_of_range"] += 1
            self.log.debug("pose of %s dropped: %s", p.robot_id, exc)
        else:
            self.pubs[p.robot_id].put(pose)
            self.counters["poses_published"] += 1
            self.last = time.time()  # this pose is on the bus
            self.sent.append(self.last)
        self.publishing += time.perf_counter() - t0


def run(args) -> int:
    from services.service import Service, load_lab_for, setup_logging
    from services.tracker.detect import FloorTracker
    from services.tracker.sources import SyntheticSource, open_source

    setup_logging(args.log_level)
    lab: LabConfig = load_lab_for(args.config)
    tracker = FloorTracker(lab)
    spec = getattr(args, "source", None) or lab.tracker.source
    with Service("tracker", "main", lab, config={"source": spec, "dictionary": lab.tracker.dictionary,
                                                 "width": lab.tracker.width, "height": lab.tracker.height}) as svc:
        pubs = {r.id: svc.bus.publisher(pose_key(lab.name, r.id), RobotPose) for r in lab.robots}
        times = StageTimes()
        svc.add_counters(times.counters)
        from common.wire.keys import camera_frame_key
        from common.wire.messages import CameraFrame
        from services.tracker.frames import tap_for
        # low-rate JPEG + detections for the view
        tap = tap_for(lab, tracker, svc.bus.publisher(camera_frame_key(lab.name), CameraFrame).put)
        svc.add_counters(lambda: dict(tap.counters))
        truth: dict[str, tuple[float, float, float]] = {}
        truth_at: list[float | None] = [None]  # time.monotonic() the newest truth arrived
        truth_lock = threading.Lock()

        out = PosePublisher(pubs, svc.counters, svc.log)
        known = {r.id for r in lab.robots}
        unknown_named: set[str] = set()

        def on_truth(msg: TruePoses, _key: str) -> None:
            # a robot the lab file does not list cannot be drawn (no marker): drop it here, or
            # the camera's render would raise in the frame loop and end the service
            poses = {p.robot: (p.x, p.y, p.theta) for p in msg.poses if p.robot in known}
            if len(poses) < len(msg.poses):
                svc.counters["truth_unknown_robots"] += 1
                new = {p.robot for p in msg.poses} - known - unknown_named
                if new:
                    unknown_named.update(new)
                    svc.log.warning("sim truth has robots %s that the lab's [[robots]] does not list; "
                                    "not drawn", sorted(new))
            with truth_lock:
                truth.clear()
                truth.update(poses)
                truth_at[0] = time.monotonic()

        def synthetic():
            from services.tracker.synthetic import SyntheticCamera

            camera = SyntheticCamera(lab)
            camera.render = times.timed("render", camera.render)  # the "camera's" own time, not ours
            sub = svc.bus.subscribe(truth_key(lab.name), TruePoses, on_truth)
            svc.add_counters(lambda: {f"truth_{k}": v for k, v in sub.counters().items()})

            def poses(t: float):
                # a camera shows the world as it is: with the simulator's truth older than
                # TRUTH_MAX_AGE (the sim stalled or its messages are starved) there is nothing true
                # to draw, so no frame (a stalled camera), never the last poses passed off as now
                # (a robot would drive on them blind); before the first truth, an empty floor
                with truth_lock:
                    if truth_at[0] is not None and t - truth_at[0] > TRUTH_MAX_AGE:
                        svc.counters["frames_truth_stale"] += 1
                        return None
                    return dict(truth)
            return SyntheticSource(camera, poses, fps=lab.tracker.fps, realtime=True, grey=True)

        # the lab file's paths are relative to the lab file, the command line's to the cwd
        base_dir = None if getattr(args, "source", None) else lab.base_dir
        source = open_source(spec, width=lab.tracker.width, height=lab.tracker.height, fps=lab.tracker.fps,
                             synthetic=synthetic, base_dir=base_dir)
        kind = source.info.get("kind", "")
        to_wall = wall_clock_of(kind)
        svc.config.update({k: v for k, v in source.info.items() if isinstance(v, (int, float, str))})
        svc.add_counters(lambda: status_counters(tracker.counters))
        svc.log.info("frames from %s", source.info)
        try:
            while not svc.stop.is_set():
                frame = source.read(timeout=1.0)
                if frame is None:
                    if kind in ("video", "images", "folder"):
                        svc.log.info("source ended")
                        break
                    svc.counters["frame_timeouts"] += 1
                    continue
                capture = to_wall(frame.capture_time)
                stamp = int(capture * 1e9)
                out.begin(stamp, frame.seq)
                t0 = time.perf_counter()
                tracker.process(frame.image, capture, frame.seq, out.emit)  # each pose leaves as it is known
                t1 = time.perf_counter()
                # off the control path from here on: the poses are out
                tap.offer(frame.image, stamp, frame.seq, tracker.extrinsics, tracker.last_detection)
                if tracker.detect_seconds is not None:  # the bare detectMarkers (FloorTracker times it)
                    times.add("detect", tracker.detect_seconds)
                times.add("process", t1 - t0 - out.publishing)  # detection, floor mapping, tracks
                times.add("publish", out.publishing)            # building, encoding and putting the poses
                render = times.latest("render") if kind == "synthetic" else 0.0
                if out.last is not None:
                    # capture -> each pose put on the bus, and what of it was neither the camera's
                    # render nor detection: the services' share before the hop (bench/latency.py)
                    detect = times.latest("detect")
                    for sent in out.sent:
                        times.add("capture_to_sent", sent - capture)
                        times.add("ours_to_sent", sent - capture - render - detect)
                    times.add("capture_to_published", out.last - capture)
                # what the frame spent outside the camera's render and our processing and
                # publishing: the source's own overhead and waiting for the CPU
                times.add("unaccounted", time.time() - capture - render - (time.perf_counter() - t0))
                svc.counters["frames"] += 1
        finally:
            tap.close()
            source.close()
    return 0
