"""The tracker service on a recorded video, through a real `covfleet router` on 127.0.0.1:
poses on the bus at the recording's own pace, stamped as a camera would stamp them."""
from __future__ import annotations

import contextlib
import os
import statistics
import subprocess
import sys
import threading
import time

import cv2

from bus_helpers import Proc, covfleet, free_port, start_router, wait_until, write_lab
from common.bus import open_bus
from common.wire.keys import pose_key, status_key, truth_key
from common.files.lab import load_lab
from common.wire.messages import RobotPose, TruePose, TruePoses
from services.tracker.synthetic import SyntheticCamera, synthetic_lab

FPS = 20.0
FRAMES = 24
SPEED = 0.2     # m/s along +x


def _tracker_lab_toml(lab, video) -> str:
    tr = lab.tracker
    lines = ["[tracker]", f'dictionary = "{tr.dictionary}"', f'camera = "{tr.camera}"',
             f"marker_size = {tr.marker_size}", f"marker_height = {tr.marker_height}",
             f'source = "{video}"', f"width = {tr.width}", f"height = {tr.height}", ""]
    for ref in tr.reference:
        lines += ["[[tracker.reference]]", f"id = {ref.id}", f"position = [{ref.position[0]}, {ref.position[1]}]",
                  f"size = {ref.size}", ""]
    lines += ["[[robots]]", 'id = "r0"', f"marker = {lab.robots[0].marker}", ""]
    return "\n".join(lines)


def test_a_recorded_video_is_replayed_at_its_own_pace(tmp_path):
    lab = synthetic_lab(tmp_path, n_robots=1, width=640, height=480, marker_size=0.15)
    cam = SyntheticCamera(lab, seed=4)
    video = tmp_path / "run.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (640, 480))
    truth_x = [-0.3 + SPEED * k / FPS for k in range(FRAMES)]
    for x in truth_x:
        writer.write(cam.render({"r0": (x, 0.1, 0.0)}))
    writer.release()
    port = free_port()
    # the lab file in its own folder, the video named on the command line relative to the cwd
    (tmp_path / "lab").mkdir()
    lab_file = write_lab(tmp_path / "lab", "trk", port, extra=_tracker_lab_toml(lab, "synthetic"))
    router = start_router(lab_file)
    poses: list[RobotPose] = []
    lock = threading.Lock()

    def on_pose(msg: RobotPose, _key: str) -> None:
        with lock:
            poses.append(msg)

    bus = open_bus(load_lab(lab_file))
    tracker = None
    try:
        bus.subscribe(pose_key("trk", "r0"), RobotPose, on_pose)
        tracker = Proc(covfleet("tracker", "--config", str(lab_file), "--source", video.name, "--log-level", "INFO"),
                       cwd=tmp_path)
        assert wait_until(lambda: tracker.popen.poll() is not None, timeout=60), "tracker did not end with its video"
        assert tracker.popen.returncode == 0, "".join(tracker.stderr)[-2000:]
        assert wait_until(lambda: len(poses) >= FRAMES - 1, timeout=5)
    finally:
        if tracker is not None:
            tracker.kill()
        bus.close()
        router.terminate()
    measured = [p for p in poses if not p.predicted]
    assert len(measured) >= FRAMES - 1, f"{len(measured)} measured poses of {FRAMES} frames"
    gaps = [(b.stamp - a.stamp) / 1e9 for a, b in zip(measured, measured[1:])]
    # stamped when processed, these were ~5 ms apart; at the recording's pace they are 50 ms
    assert 0.8 / FPS <= statistics.median(gaps) <= 1.3 / FPS, f"median stamp gap {statistics.median(gaps):.4f} s"
    assert min(gaps) > 0
    span = (measured[-1].stamp - measured[0].stamp) / 1e9
    assert span >= 0.9 * (len(measured) - 1) / FPS, f"{len(measured)} poses over {span:.3f} s"
    by_seq = {p.seq: p for p in measured}
    for seq, p in by_seq.items():
        assert abs(p.x - truth_x[seq]) < 0.005 and abs(p.y - 0.1) < 0.005, (seq, p.x, p.y)


@contextlib.contextmanager
def synthetic_tracker(tmp_path, name: str):
    """A router, a bus and `covfleet tracker` on the synthetic source of a one-robot lab `name`:
    (bus, the sim-truth publisher, the tracker's Proc, r0's poses as they arrive)."""
    lab = synthetic_lab(tmp_path, n_robots=1, width=640, height=480, marker_size=0.15)
    lab_file = write_lab(tmp_path, name, free_port(), extra=_tracker_lab_toml(lab, "synthetic"))
    router = start_router(lab_file)
    poses: list[RobotPose] = []
    bus = open_bus(load_lab(lab_file))
    tracker = None
    try:
        bus.subscribe(pose_key(name, "r0"), RobotPose, lambda msg, _k: poses.append(msg))
        truth_pub = bus.publisher(truth_key(name), TruePoses)
        tracker = Proc(covfleet("tracker", "--config", str(lab_file), "--log-level", "INFO"))
        yield bus, truth_pub, tracker, poses
    finally:
        if tracker is not None:
            tracker.terminate()
        bus.close()
        router.terminate()


def test_sim_truth_with_a_robot_the_lab_does_not_list_is_not_fatal(tmp_path):
    """The synthetic source draws the simulator's truth; a robot in it that the lab file does
    not list (a sim started with another lab file) is dropped and counted, and the tracker
    keeps publishing the robots it knows."""
    with synthetic_tracker(tmp_path, "trk2") as (bus, truth_pub, tracker, poses):
        def publish_and_see_pose() -> bool:
            truth_pub.put(TruePoses(stamp=time.time_ns(), poses=[
                TruePose(robot="r0", x=0.2, y=-0.1, theta=0.5), TruePose(robot="ghost", x=0.0, y=0.0, theta=0.0)]))
            return any(not p.predicted for p in poses)

        assert wait_until(publish_and_see_pose, timeout=30, interval=0.1), "".join(tracker.stderr)[-2000:]
        time.sleep(0.5)
        assert tracker.popen.poll() is None, "".join(tracker.stderr)[-2000:]
        status = bus.query_status(status_key("trk2", "tracker", "main"))
        assert status and status[0].counters["truth_unknown_robots"] >= 1
        # the stage times bench/latency.py reads: each pose's capture -> put, and that less the
        # frame's render and detection (the tracker's own share of the control path)
        c = status[0].counters
        assert c["poses_published"] >= 1
        assert 0 <= c["ours_to_sent_us_p50"] <= c["capture_to_sent_us_p50"] <= c["capture_to_sent_us_p99"]
        assert c["render_us_p50"] + c["detect_us_p50"] <= c["capture_to_sent_us_p99"]
        assert "'ghost'" in "".join(tracker.stderr)
    seen = [p for p in poses if not p.predicted]
    assert abs(seen[-1].x - 0.2) < 0.005 and abs(seen[-1].y + 0.1) < 0.005
    assert all(p.sent is not None and p.sent >= p.stamp for p in poses)  # put after the frame's capture


@contextlib.contextmanager
def pose_publisher_on_a_bus(got: list, counters):
    """A PosePublisher for robot r0 on a real Zenoh session alone in this process (no listen,
    connect or scouting), its poses' payloads appended to `got` by a subscriber of their key."""
    import json
    import logging

    import zenoh

    from common.bus import Bus, open_session
    from services.tracker.service import PosePublisher

    conf = zenoh.Config()
    for k, v in (("mode", "peer"), ("listen/endpoints", []), ("connect/endpoints", []),
                 ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False)):
        conf.insert_json5(k, json.dumps(v))
    with Bus(open_session(conf), "t") as bus:
        key = pose_key("t", "r0")
        bus.session.declare_subscriber(key, lambda sample: got.append(sample.payload.to_bytes()))
        yield PosePublisher({"r0": bus.publisher(key, RobotPose)}, counters, logging.getLogger("test"))


def test_pose_publisher_puts_each_pose_as_the_wire_encodes_it_and_drops_out_of_range_ones():
    """PosePublisher (the frame loop's emit) on a real Zenoh session: the bytes on the bus are
    encode(RobotPose(...)) of the pose, and a pose outside the wire's bounds is counted, not sent."""
    import json
    from collections import Counter

    from common.wire.messages import COORD_LIMIT, encode
    from services.tracker.tracks import TrackedPose

    got: list[bytes] = []
    counters: Counter = Counter()
    with pose_publisher_on_a_bus(got, counters) as out:
        stamp = time.time_ns()
        out.begin(stamp, 7)
        good = TrackedPose("r0", 3, 0.25, -0.5, 1.0, stamp / 1e9, 7, 0.032, 1.2, False)
        out.emit(good)
        out.emit(good._replace(x=2 * COORD_LIMIT))
        assert wait_until(lambda: len(got) >= 1, timeout=5)
        time.sleep(0.1)
    assert counters["poses_published"] == 1 and counters["poses_out_of_range"] == 1
    assert len(got) == 1 and len(out.sent) == 1 and out.publishing > 0
    sent = json.loads(got[0])["sent"]
    assert got[0] == encode(RobotPose(stamp=stamp, seq=7, robot="r0", x=0.25, y=-0.5, theta=1.0, uncertainty=0.032,
                                      marker=3, quality=1.0, predicted=False, sent=sent))


def test_pose_publisher_sends_and_drops_what_the_models_constructor_would():
    """PosePublisher validates a pose by the model's validator, not RobotPose(**fields): over random
    poses of every magnitude (inside, at and beyond the wire's bounds, NaN, infinities, qualities
    to clamp) the bytes on the bus are encode(RobotPose(...)) of the same fields, in the same order,
    and exactly the poses whose RobotPose(...) raises are dropped and counted."""
    import json
    import math
    import random
    from collections import Counter

    from common.wire.messages import ANGLE_LIMIT, COORD_LIMIT, RADIUS_LIMIT, encode
    from services.tracker.tracks import TrackedPose

    rng = random.Random(16)
    edges = (0.0, -0.0, 1e-300, COORD_LIMIT, -COORD_LIMIT, math.nextafter(COORD_LIMIT, math.inf), ANGLE_LIMIT,
             math.nextafter(ANGLE_LIMIT, math.inf), -ANGLE_LIMIT, RADIUS_LIMIT, math.nan, math.inf, -math.inf)

    def number(limit):
        k = rng.random()
        if k < 0.15:
            return rng.choice(edges)
        return rng.uniform(-1.2, 1.2) * limit * 10 ** rng.randint(-12, 0)

    got: list[bytes] = []
    expected: list[dict] = []
    dropped = 0
    counters: Counter = Counter()
    with pose_publisher_on_a_bus(got, counters) as out:
        stamp = time.time_ns()
        for seq in range(400):
            out.begin(stamp + seq, seq)
            pose = TrackedPose("r0", rng.choice((0, 3, 999, 1000, -1)), number(COORD_LIMIT), number(COORD_LIMIT),
                               number(ANGLE_LIMIT), stamp / 1e9, seq, abs(number(RADIUS_LIMIT)),
                               rng.choice((1.2, -0.1, 0.5, 1.0, math.nan, number(1.0))), rng.random() < 0.5)
            before = len(out.sent)
            out.emit(pose)
            fields = dict(stamp=stamp + seq, seq=seq, robot="r0", x=pose.x, y=pose.y, theta=pose.theta,
                          uncertainty=pose.uncertainty, marker=pose.marker,
                          quality=min(1.0, max(0.0, pose.quality)), predicted=pose.predicted)
            try:
                RobotPose(**fields, sent=stamp + seq)
            except ValueError:
                dropped += 1
                assert len(out.sent) == before, pose
            else:
                assert len(out.sent) == before + 1, pose
                expected.append(fields)
        assert wait_until(lambda: len(got) >= len(expected), timeout=5)
        time.sleep(0.1)
    assert 50 < dropped < 350 and counters["poses_out_of_range"] == dropped
    assert counters["poses_published"] == len(expected) == len(got)
    for fields, payload in zip(expected, got):
        sent = json.loads(payload)["sent"]
        assert payload == encode(RobotPose(**fields, sent=sent))


def test_a_stalled_simulator_truth_stops_the_synthetic_camera_instead_of_freezing_the_robots(tmp_path):
    """The synthetic camera draws the simulator's truth. When that truth stops arriving (the
    sim starved on a loaded machine), drawing the last poses as if they were now would tell every
    bridge its robot stands still while it drives on, blind. Instead the camera gives no frame
    (a stalled camera: no pose at all, so the bridges stop on stale poses), counts it, and
    draws again once the truth is back."""
    from services.tracker.service import TRUTH_MAX_AGE

    with synthetic_tracker(tmp_path, "trk3") as (bus, truth_pub, tracker, poses):
        def put_truth() -> None:
            truth_pub.put(TruePoses(stamp=time.time_ns(), poses=[TruePose(robot="r0", x=0.2, y=-0.1, theta=0.5)]))

        def publish_and_see_pose() -> bool:
            put_truth()
            return any(not p.predicted for p in poses)

        assert wait_until(publish_and_see_pose, timeout=30, interval=0.02), "".join(tracker.stderr)[-2000:]
        for _ in range(25):  # 0.5 s of truth at 50 Hz, as the sim sends it
            put_truth()
            time.sleep(0.02)
        last_truth_ns = time.time_ns()
        time.sleep(1.5)  # no truth: the camera must stall within TRUTH_MAX_AGE (and a frame)
        late = [p for p in poses if p.stamp > last_truth_ns + int((TRUTH_MAX_AGE + 0.15) * 1e9)]
        assert not late, f"{len(late)} poses drawn from truth {(late[-1].stamp - last_truth_ns) / 1e9:.2f} s old"
        status = bus.query_status(status_key("trk3", "tracker", "main"))
        assert status and status[0].counters["frames_truth_stale"] >= 1
        assert tracker.popen.poll() is None, "".join(tracker.stderr)[-2000:]
        t_back = time.time_ns()
        assert wait_until(lambda: put_truth() or any(p.stamp > t_back and not p.predicted for p in poses),
                          timeout=10, interval=0.02), "no pose once the truth was back"


_POOL_PROBE = """
import time
import services.tracker.detect  # the tracker's own import path: the package comes first
import cv2
import numpy as np
frame = (np.random.default_rng(0).random((720, 1280)) * 255).astype(np.uint8)
detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                                   cv2.aruco.DetectorParameters())
idle = []
for _ in range(10):
    detector.detectMarkers(frame)
    process, thread = time.process_time(), time.thread_time()
    time.sleep(0.05)
    idle.append((time.process_time() - process) - (time.thread_time() - thread))
print(cv2.getNumThreads(), sorted(idle)[5])
"""


def test_opencvs_workers_sleep_after_a_detection_instead_of_spinning():
    """After detectMarkers the frame's poses go out; OpenCV's pool workers must not hold a core
    meanwhile (by default each spins about 1 ms after its share, ~0.97 ms measured here; with
    the tracker's setting ~0.09 ms)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("OPENCV_")}
    env["OPENCV_FOR_THREADS_NUM"] = "2"  # a worker thread even on a one-core runner
    out = subprocess.run([sys.executable, "-c", _POOL_PROBE], env=env, capture_output=True, text=True,
                         timeout=120, check=True).stdout.split()
    threads, workers_idle_cpu = int(out[0]), float(out[1])
    assert threads == 2
    assert workers_idle_cpu < 0.3e-3, f"OpenCV's workers used {workers_idle_cpu * 1e3:.3f} ms in 50 ms of idle"


def test_an_operators_opencv_pool_setting_wins():
    env = {**os.environ, "OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER": "500"}
    out = subprocess.run([sys.executable, "-c", "import os, services.tracker; "
                          "print(os.environ['OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER'])"],
                         env=env, capture_output=True, text=True, timeout=60, check=True).stdout
    assert out.strip() == "500"
