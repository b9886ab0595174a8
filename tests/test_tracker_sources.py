"""Frame sources: image folder, video file (real MJPG AVI written by OpenCV), the newest-frame
grab thread on a real VideoCapture, the synthetic source, and open_source's errors."""
from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from services.tracker.detect import FloorTracker
from services.tracker.sources import (
    ImageFolderSource,
    LatestFrameGrabber,
    SourceError,
    SyntheticSource,
    VideoFileSource,
    open_source,
    read_image,
)
from services.tracker.synthetic import SyntheticCamera, synthetic_lab


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("src")
    lab = synthetic_lab(d, n_robots=2, width=640, height=480, marker_size=0.15)
    return d, lab, SyntheticCamera(lab, seed=5)


@pytest.fixture(scope="module")
def video(scene):
    """A 40-frame MJPG AVI at 20 fps of r0 driving along +x at 0.2 m/s."""
    d, lab, cam = scene
    path = d / "run.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (640, 480))
    assert writer.isOpened()
    for k in range(40):
        writer.write(cam.render({"r0": (-0.4 + 0.01 * k, 0.1, 0.0)}))
    writer.release()
    return path


def test_image_folder_in_name_order_skipping_corrupt_files(scene, tmp_path):
    _, _, cam = scene
    for k in (2, 0, 1):
        (tmp_path / f"f{k}.jpg").write_bytes(cam.render_jpeg({"r0": (0.1 * k, 0.0, 0.0)}))
    (tmp_path / "f1b.jpg").write_bytes(b"\x00" * 100)      # corrupt, between f1 and f2
    (tmp_path / "notes.txt").write_text("not an image")
    src = ImageFolderSource(tmp_path, fps=10)
    frames = list(src)
    assert [f.seq for f in frames] == [0, 1, 3]
    assert [f.capture_time for f in frames] == pytest.approx([0.0, 0.1, 0.3])
    assert src.info["unreadable"] == 1 and src.info["frames"] == 4


def test_video_file_frames_and_poses(scene, video):
    _, lab, _ = scene
    tracker = FloorTracker(lab)
    xs, times = [], []
    with VideoFileSource(video) as src:
        assert src.info["frames"] == 40 and src.info["width"] == 640
        for f in src:
            times.append(f.capture_time)
            xs += [p.x for p in tracker.process(f.image, f.capture_time, f.seq) if not p.predicted]
    assert len(times) == 40 and all(b > a for a, b in zip(times, times[1:]))
    assert times[1] - times[0] == pytest.approx(0.05, abs=1e-3)
    assert len(xs) == 40
    assert np.allclose(xs, -0.4 + 0.01 * np.arange(40), atol=0.005)
    assert tracker.counters["rejected_jump"] == 0


def test_latest_frame_grabber_keeps_only_the_newest(video):
    """A consumer slower than the producer gets fresh frames; the rest are counted dropped."""
    cap = cv2.VideoCapture(str(video))
    clock_calls = []

    def clock():
        clock_calls.append(time.monotonic())
        return clock_calls[-1]

    grabber = LatestFrameGrabber(cap, clock=clock, name="file")
    seqs = []
    try:
        while True:
            f = grabber.read(timeout=2.0)
            if f is None:
                break
            seqs.append(f.seq)
            time.sleep(0.05)   # much slower than decoding a 640x480 MJPG frame
    finally:
        grabber.close()
    assert seqs == sorted(set(seqs))             # never the same frame twice, never backwards
    assert seqs[-1] == 39 or grabber.info["grabbed"] == 40
    assert grabber.info["grabbed"] == 40
    assert grabber.info["dropped"] == 40 - len(seqs) and grabber.info["dropped"] > 0
    assert len(clock_calls) == 40                # one capture time per grabbed frame


def test_grabber_read_times_out_without_frames():
    class Stalled:
        def grab(self):
            time.sleep(0.05)
            return False

        def retrieve(self):
            return False, None

        def release(self):
            pass

    g = LatestFrameGrabber(Stalled(), name="stalled")
    t0 = time.monotonic()
    assert g.read(timeout=0.1) is None
    assert time.monotonic() - t0 < 2.0
    g.close()


def test_synthetic_source(scene):
    _, lab, cam = scene
    src = SyntheticSource(cam, lambda t: {"r0": (0.1 * t, 0.0, 0.0)}, fps=25, realtime=False, frames=3)
    frames = list(src)
    assert [f.seq for f in frames] == [0, 1, 2]
    assert frames[2].capture_time - frames[0].capture_time == pytest.approx(0.08)
    assert frames[0].image.shape == (480, 640, 3)


def test_synthetic_source_paces_real_time(scene):
    _, _, cam = scene
    src = SyntheticSource(cam, lambda t: {}, fps=20, realtime=True, frames=5)
    t0 = time.monotonic()
    frames = list(src)
    elapsed = time.monotonic() - t0
    assert len(frames) == 5 and elapsed >= 0.15     # 4 intervals of 50 ms, minus scheduling slack


def test_open_source_dispatch_and_errors(scene, video, tmp_path):
    d, _, cam = scene
    assert isinstance(open_source(str(video)), VideoFileSource)
    (tmp_path / "a.png").write_bytes(cv2.imencode(".png", cam.render({}))[1].tobytes())
    assert isinstance(open_source(str(tmp_path)), ImageFolderSource)
    assert isinstance(open_source(str(tmp_path / "a.png")), ImageFolderSource)
    with pytest.raises(SourceError, match="no such file"):
        open_source(str(tmp_path / "missing.avi"))
    with pytest.raises(SourceError, match="synthetic"):
        open_source("synthetic")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SourceError, match="no images"):
        ImageFolderSource(empty)
    bad_video = tmp_path / "bad.avi"
    bad_video.write_bytes(b"RIFF0000AVI garbage")
    with pytest.raises(SourceError, match="cannot decode"):
        VideoFileSource(bad_video)


def test_v4l2_missing_device_is_a_clear_error():
    with pytest.raises(SourceError, match="/dev/video97.*cannot open.*no such device"):
        open_source("v4l2:/dev/video97")
    with pytest.raises(SourceError, match="/dev/video96.*cannot open.*no such device"):
        open_source("/dev/video96")


def test_read_image_errors(tmp_path):
    with pytest.raises(SourceError, match="does not exist"):
        read_image(tmp_path / "x.png")
    (tmp_path / "x.png").write_bytes(b"\x89PNG broken")
    with pytest.raises(SourceError, match="not a readable image"):
        read_image(tmp_path / "x.png")
    assert read_image(tmp_path / "x.png", strict=False) is None


def test_live_camera_survives_failed_grabs_and_is_reopened(video):
    """A camera whose grabs start failing (unplugged; here a real capture played to its end)
    is backed off, reopened after `reopen_after` failures in a row, and frames flow again from
    the new capture (here the same real video opened afresh)."""
    first = cv2.VideoCapture(str(video))
    while first.grab():             # every further grab fails, as on a dead camera
        pass
    g = LatestFrameGrabber(first, name="flaky", live=True, reopen=lambda: cv2.VideoCapture(str(video)),
                           reopen_after=5)
    try:
        f = g.read(timeout=5.0)
        assert f is not None and f.image.shape == (480, 640, 3)
        assert g.info["reopened"] == 1 and not first.isOpened()     # the dead capture was released
        assert g.info["failed_reads"] >= 5
    finally:
        g.close()


def test_file_capture_ends_after_failures(tmp_path):
    g = LatestFrameGrabber(cv2.VideoCapture(str(tmp_path / "gone.avi")), name="file", live=False)
    assert g.read(timeout=5.0) is None
    g.close()


def test_open_source_relative_to_the_lab_folder(video):
    src = open_source(video.name, base_dir=video.parent)
    assert isinstance(src, VideoFileSource) and src.path == video
    src.close()
