"""The tracker service on a recorded video, through a real `covfleet router` on 127.0.0.1:
poses on the bus at the recording's own pace, stamped as a camera would stamp them."""
from __future__ import annotations

import statistics
import threading

import cv2

from bus_helpers import Proc, covfleet, free_port, start_router, wait_until, write_lab
from common.bus import open_bus
from common.keys import pose_key
from common.lab import load_lab
from common.messages import RobotPose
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
    lab_file = write_lab(tmp_path, "trk", port, extra=_tracker_lab_toml(lab, video))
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
        tracker = Proc(covfleet("tracker", "--config", str(lab_file), "--log-level", "INFO"))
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
