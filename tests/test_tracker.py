"""The tracker pipeline on rendered frames with known truth: accuracy, conventions,
robustness, coasting, jump/outside rejection, camera-moved detection.

Real OpenCV ArUco detection on frames from the synthetic camera (distortion, blur, noise,
uneven light, vignetting, JPEG)."""
from __future__ import annotations

import logging
import math

import cv2
import numpy as np
import pytest

from common.files.lab import LabConfigError, parse_lab
from services.tracker.cvcompat import PER_MARKER_SUBPIX_WINDOW
from services.tracker.detect import FloorTracker, make_detector
from services.tracker.floor import CalibrationError, camera_pose_looking_at, load_intrinsics
from services.tracker.synthetic import SyntheticCamera, random_robot_poses, synthetic_lab

BOUNDS = (-1.1, -0.6, 1.1, 0.6)


def _errors(camera, tracker, frames, rng, ids, t0=0.0):
    """Render `frames` random scenes; (position errors m, heading errors rad, found, total)."""
    pos, head, found, total = [], [], 0, 0
    for k in range(frames):
        truth = random_robot_poses(ids, BOUNDS, rng)
        tracker.tracks.forget()   # independent scenes: no jump gating between them
        poses = tracker.process(camera.render(truth), t0 + k, k)
        total += len(ids)
        for p in poses:
            assert not p.predicted
            x, y, th = truth[p.robot_id]
            pos.append(math.hypot(p.x - x, p.y - y))
            head.append(abs(math.remainder(p.theta - th, 2 * math.pi)))
            found += 1
    return np.array(pos), np.array(head), found, total


@pytest.fixture(scope="module")
def scene720(tmp_path_factory):
    lab = synthetic_lab(tmp_path_factory.mktemp("lab720"), n_robots=8, width=1280, height=720,
                        marker_size=0.10, marker_height=0.15)
    return lab, SyntheticCamera(lab, seed=7)


def test_camera_is_about_2_3_m_up_and_tilted(scene720):
    lab, cam = scene720
    C = cam.camera_centre
    assert 2.2 <= C[2] <= 2.45
    optical_axis = cam.R[2]
    tilt = math.degrees(math.acos(-optical_axis[2]))
    assert 8 <= tilt <= 14, tilt


@pytest.mark.parametrize("res", ["1280x720 0.10 m", "640x480 0.15 m"])
def test_accuracy_on_rendered_frames(tmp_path, res):
    """p99 position error <= 5 mm and p99 heading error <= 1°, almost every robot found."""
    (w, h), marker = ((1280, 720), 0.10) if res.startswith("1280") else ((640, 480), 0.15)
    lab = synthetic_lab(tmp_path, n_robots=8, width=w, height=h, marker_size=marker, marker_height=0.15)
    cam = SyntheticCamera(lab, seed=3)
    tracker = FloorTracker(lab)
    pos, head, found, total = _errors(cam, tracker, 15, np.random.default_rng(11), [r.id for r in lab.robots])
    assert found >= 0.95 * total, f"found {found}/{total}"
    assert np.percentile(pos, 99) <= 0.005, f"p99 position error {np.percentile(pos, 99) * 1000:.2f} mm"
    assert math.degrees(np.percentile(head, 99)) <= 1.0, f"p99 heading {math.degrees(np.percentile(head, 99)):.2f}°"
    c = tracker.counters
    assert c["frames"] == 15 and c["floor_estimates"] >= 1 and c["references_residual_px"] < 1.5


def test_subpix_window_suits_the_markers_on_either_opencv(scene720):
    """OpenCV 4.9+ sizes the SUBPIX window per marker (relative 0.5 of a cell). Older ones (the
    ODROID's Debian 4.6.0) have one window: CONTOUR until the floor is known, then SUBPIX with
    half a robot-marker cell (0.10 m markers 2.15 m below a 1280-px camera: 3 px)."""
    lab, cam = scene720
    tracker = FloorTracker(lab)
    params = tracker.detector.getDetectorParameters()
    if PER_MARKER_SUBPIX_WINDOW:
        assert params.cornerRefinementMethod == cv2.aruco.CORNER_REFINE_SUBPIX
        assert params.relativeCornerRefinmentWinSize == pytest.approx(0.5)
    else:
        assert params.cornerRefinementMethod == cv2.aruco.CORNER_REFINE_CONTOUR
    tracker.process(cam.render({"r0": (0.0, 0.0, 0.0)}), 0.0, 0)
    params = tracker.detector.getDetectorParameters()
    assert tracker.extrinsics is not None and params.cornerRefinementMethod == cv2.aruco.CORNER_REFINE_SUBPIX
    assert params.cornerRefinementWinSize == (5 if PER_MARKER_SUBPIX_WINDOW else 3)


def test_height_correction_is_what_makes_it_accurate(tmp_path, scene720):
    """The same frames mapped as if the markers lay on the floor are centimetres off."""
    lab, cam = scene720
    flat = parse_lab({**lab.model_dump(exclude={"base_dir"}),
                      "tracker": {**lab.tracker.model_dump(), "marker_height": 0.0}}, base_dir=lab.base_dir)
    pos, _, found, _ = _errors(cam, FloorTracker(flat), 4, np.random.default_rng(5), [r.id for r in lab.robots])
    assert found > 0 and pos.mean() > 0.02, f"mean {pos.mean() * 1000:.1f} mm"


def test_floor_and_heading_conventions():
    """Camera straight down, image right = floor +x, image up = floor +y: a reference with
    yaw 0 shows its printed top-left corner at the image top-left, and a robot at θ = π/2
    has its marker's +x (c0 → c1) pointing up the image."""
    lab = parse_lab({"robots": [{"id": "a", "marker": 7}],
                     "tracker": {"marker_height": 0.0, "reference": [{"id": 1, "position": [0.5, 0.0], "size": 0.15}]}})
    R, t = camera_pose_looking_at((0.0, 0.0), 2.0)
    cam = SyntheticCamera(lab, width=640, height=480, camera_pose=(R, t), jpeg_quality=None, noise_sigma=0)
    gray = cv2.cvtColor(cam.render({"a": (-0.5, 0.0, math.pi / 2)}), cv2.COLOR_BGR2GRAY)
    corners, ids, _ = make_detector("DICT_4X4_50", "none").detectMarkers(gray)
    by_id = {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}
    ref = by_id[1]
    assert ref[0][0] < ref[1][0] and ref[0][1] < ref[3][1]          # TL left of TR, above BL
    assert ref.mean(axis=0)[0] > 320                                 # floor +x is image right
    robot = by_id[7]
    d = robot[1] - robot[0]
    assert d[1] < -abs(d[0]) * 5                                     # +x of the marker points image-up
    assert robot.mean(axis=0)[0] < 320


def test_robot_offset_and_yaw(tmp_path):
    lab = synthetic_lab(tmp_path, n_robots=2)
    data = lab.model_dump(exclude={"base_dir"})
    data["robots"][0].update(offset=(0.05, -0.02), yaw=math.pi / 2)
    data["robots"][1].update(yaw=-2.5)
    lab = parse_lab(data, base_dir=lab.base_dir)
    cam = SyntheticCamera(lab, seed=2)
    tracker = FloorTracker(lab)
    truth = {"r0": (0.3, 0.1, 3.0), "r1": (-0.4, -0.2, -3.0)}
    poses = {p.robot_id: p for p in tracker.process(cam.render(truth), 0.0, 0)}
    for rid, (x, y, th) in truth.items():
        p = poses[rid]
        assert math.hypot(p.x - x, p.y - y) < 0.003
        assert abs(math.remainder(p.theta - th, 2 * math.pi)) < math.radians(1)
        assert -math.pi < p.theta <= math.pi


def test_pose_fields(scene720):
    lab, cam = scene720
    tracker = FloorTracker(lab)
    poses = tracker.process(cam.render({"r0": (0.0, 0.0, 0.5)}), 12.5, 42)
    assert len(poses) == 1
    p = poses[0]
    assert (p.robot_id, p.marker, p.capture_time, p.seq, p.predicted) == ("r0", 10, 12.5, 42, False)
    assert p.uncertainty == lab.robots[0].uncertainty and 0.5 < p.quality <= 1.0


# -- robustness ------------------------------------------------------------------------------

def test_a_reference_occluded(scene720):
    lab, cam = scene720
    tracker = FloorTracker(lab)
    hidden = lab.tracker.reference[0].id
    truth = {"r0": (0.2, 0.1, 1.0), "r1": (-0.5, 0.2, -2.0)}
    poses = tracker.process(cam.render(truth, hidden_references=[hidden]), 0.0, 0)
    assert {p.robot_id for p in poses} == set(truth)
    for p in poses:
        assert math.hypot(p.x - truth[p.robot_id][0], p.y - truth[p.robot_id][1]) < 0.005
    assert hidden not in tracker.last_report.references_seen


def test_all_references_hidden_then_cached_floor(scene720):
    lab, cam = scene720
    tracker = FloorTracker(lab)
    all_refs = [r.id for r in lab.tracker.reference]
    truth = {"r0": (0.2, 0.1, 1.0)}
    assert tracker.process(cam.render(truth, hidden_references=all_refs), 0.0, 0) == []
    assert tracker.counters["frames_without_floor"] == 1 and tracker.extrinsics is None
    assert len(tracker.process(cam.render(truth), 0.1, 1)) == 1
    # the references disappear again (someone stands in front of them): the floor is kept
    poses = tracker.process(cam.render(truth, hidden_references=all_refs), 0.2, 2)
    assert len(poses) == 1 and not poses[0].predicted
    assert math.hypot(poses[0].x - 0.2, poses[0].y - 0.1) < 0.005


def test_robot_marker_missing_and_empty_frame(scene720):
    lab, cam = scene720
    tracker = FloorTracker(lab)
    poses = tracker.process(cam.render({"r0": (0.0, 0.0, 0.0)}), 0.0, 0)
    assert [p.robot_id for p in poses] == ["r0"]        # the other 7 robots are absent, not guessed
    empty = np.full((720, 1280, 3), 128, np.uint8)
    fresh = FloorTracker(lab)
    assert fresh.process(empty, 0.0, 0) == []
    assert fresh.counters["frames"] == 1 and fresh.counters["frames_without_floor"] == 1


def test_bad_frames_are_counted_not_raised(scene720, caplog):
    lab, _ = scene720
    tracker = FloorTracker(lab)
    with caplog.at_level(logging.WARNING, logger="covfleet.tracker"):
        assert tracker.process(None, 0.0, 0) == []
        assert tracker.process(np.zeros((480, 640), np.uint8), 0.0, 1) == []     # wrong size
        assert tracker.process(np.zeros((0,), np.uint8), 0.0, 2) == []
        assert tracker.process(np.zeros((720, 1280, 3), np.float64), 0.0, 3) == []
        assert tracker.process(np.zeros((720, 1280, 2), np.uint8), 0.0, 4) == []
        assert tracker.process(np.full((720, 1280), None, object), 0.0, 5) == []
    assert tracker.counters["bad_frames"] == 6
    assert "1280x720" in caplog.text


def test_wrong_dictionary_finds_nothing(scene720):
    lab, cam = scene720
    data = lab.model_dump(exclude={"base_dir"})
    data["tracker"]["dictionary"] = "DICT_6X6_250"
    wrong = FloorTracker(parse_lab(data, base_dir=lab.base_dir))
    assert wrong.process(cam.render({"r0": (0.0, 0.0, 0.0)}), 0.0, 0) == []
    assert wrong.extrinsics is None and wrong.counters["detections"] == 0


def test_make_detector_refuses_names_that_are_not_dictionaries():
    for name in ("ArucoDetector", "DICT_4X4_51", "CORNER_REFINE_SUBPIX"):
        with pytest.raises(LabConfigError, match=f"tracker.dictionary: '{name}' is not an OpenCV ArUco dictionary"):
            make_detector(name)
    with pytest.raises(LabConfigError, match="tracker.corner_refinement = 'lines'"):
        make_detector("DICT_4X4_50", "lines")


def test_calibration_file_problems(tmp_path, scene720):
    lab, _ = scene720
    data = lab.model_dump(exclude={"base_dir"})
    bad = tmp_path / "camera.yaml"
    bad.write_text("%YAML:1.0\ncamera_matrix: [this is: not {a matrix\n")
    data["tracker"]["camera"] = str(bad)
    with pytest.raises(CalibrationError, match="tracker.camera.*camera.yaml"):
        FloorTracker(parse_lab(data))
    data["tracker"]["camera"] = str(tmp_path / "nope.yaml")
    with pytest.raises(LabConfigError, match="does not exist"):
        FloorTracker(parse_lab(data))
    empty = tmp_path / "empty.yaml"
    empty.write_text("%YAML:1.0\nimage_width: 640\n")
    data["tracker"]["camera"] = str(empty)
    with pytest.raises(CalibrationError, match="camera_matrix"):
        FloorTracker(parse_lab(data))
    data["tracker"]["camera"] = None
    with pytest.raises(LabConfigError, match="tracker.camera"):
        FloorTracker(parse_lab(data))
    data["tracker"]["camera"] = lab.tracker.camera
    data["tracker"]["reference"] = []
    with pytest.raises(LabConfigError, match="tracker.reference"):
        FloorTracker(parse_lab(data))


def test_wrong_survey_is_refused(scene720, caplog):
    """References surveyed 0.3 m wrong do not fit one camera pose: no floor, a warning."""
    lab, cam = scene720
    data = lab.model_dump(exclude={"base_dir"})
    data["tracker"]["reference"][0]["position"] = [data["tracker"]["reference"][0]["position"][0] + 0.3,
                                                   data["tracker"]["reference"][0]["position"][1]]
    tracker = FloorTracker(parse_lab(data, base_dir=lab.base_dir))
    with caplog.at_level(logging.WARNING, logger="covfleet.tracker"):
        assert tracker.process(cam.render({"r0": (0, 0, 0)}), 0.0, 0) == []
    assert tracker.counters["floor_rejected"] == 1 and "refused" in caplog.text


# -- tracks over time --------------------------------------------------------------------------

def test_coasting_then_absent(scene720):
    lab, cam = scene720
    tracker = FloorTracker(lab)     # coast_time 0.3 s (lab default)
    dt = 1 / 30
    for k in range(6):              # r0 moves at 0.3 m/s along +x
        poses = tracker.process(cam.render({"r0": (-0.2 + 0.3 * k * dt, 0.0, 0.0)}), k * dt, k)
        assert len(poses) == 1 and not poses[0].predicted
    last_x = -0.2 + 0.3 * 5 * dt
    t_lost = 5 * dt
    coasted = []
    for k in range(6, 20):
        t = k * dt
        poses = tracker.process(cam.render({}), t, k)
        if t - t_lost <= 0.3 - 1e-9:
            assert len(poses) == 1 and poses[0].predicted, k
            p = poses[0]
            assert abs(p.x - (last_x + 0.3 * (t - t_lost))) < 0.02    # constant-velocity prediction
            coasted.append(p.quality)
        else:
            assert poses == [], k
    assert coasted == sorted(coasted, reverse=True) and coasted[-1] < 0.2
    assert tracker.counters["lost"] == 1 and tracker.counters["predicted"] == len(coasted)


def test_jump_is_rejected_then_reacquired(scene720):
    lab, cam = scene720
    tracker = FloorTracker(lab)
    tracker.process(cam.render({"r0": (-0.5, 0.0, 0.0)}), 0.0, 0)
    poses = tracker.process(cam.render({"r0": (0.5, 0.0, 0.0)}), 0.033, 1)   # 1 m in 33 ms: 30 m/s
    assert tracker.counters["rejected_jump"] == 1
    assert len(poses) == 1 and poses[0].predicted and abs(poses[0].x + 0.5) < 0.01
    poses = tracker.process(cam.render({"r0": (0.5, 0.0, 0.0)}), 0.5, 2)     # track expired: accepted
    assert len(poses) == 1 and not poses[0].predicted and abs(poses[0].x - 0.5) < 0.005
    assert tracker.counters["reacquired"] == 1


def test_outside_region_is_rejected(scene720):
    lab, cam = scene720
    tracker = FloorTracker(lab)      # region x in [-1.1, 1.1]
    poses = tracker.process(cam.render({"r0": (1.25, 0.0, 0.0), "r1": (0.0, 0.0, 0.0)}), 0.0, 0)
    assert [p.robot_id for p in poses] == ["r1"]
    assert tracker.counters["rejected_outside"] == 1


def test_stale_frame_dropped(scene720):
    lab, cam = scene720
    tracker = FloorTracker(lab)
    img = cam.render({"r0": (0.0, 0.0, 0.0)})
    assert len(tracker.process(img, 1.0, 0)) == 1
    assert tracker.process(img, 0.5, 1) == []
    assert tracker.counters["stale_frames"] == 1


def test_camera_moved_is_detected_and_recalibrated(scene720, caplog):
    lab, cam = scene720
    tracker = FloorTracker(lab)
    truth = {"r0": (0.3, -0.2, 0.4)}
    for k in range(3):
        tracker.process(cam.render(truth), k * 0.1, k)
    # someone bumps the camera: 2° more pitch, 3 cm sideways
    R, t = camera_pose_looking_at((0.03, 0.0), 2.3, pitch=math.radians(12), roll=math.radians(3),
                                  yaw=math.radians(4))
    bumped = SyntheticCamera(lab, seed=9, camera_pose=(R, t))
    with caplog.at_level(logging.WARNING, logger="covfleet.tracker"):
        for k in range(3, 15):   # references are looked at every 5th frame, then every frame
            poses = tracker.process(bumped.render(truth), k * 0.1, k)
    assert tracker.counters["camera_moved"] == 1 and "moved" in caplog.text
    p = [p for p in poses if not p.predicted][0]
    assert math.hypot(p.x - 0.3, p.y + 0.2) < 0.005


# -- the synthetic camera itself -----------------------------------------------------------------

def test_synthetic_frames_look_like_a_webcam(scene720, tmp_path):
    lab, _ = scene720
    a = SyntheticCamera(lab, seed=4)
    b = SyntheticCamera(lab, seed=4)
    truth = {"r0": (0.0, 0.0, 0.0)}
    fa, fb = a.render(truth), b.render(truth)
    assert fa.shape == (720, 1280, 3) and fa.dtype == np.uint8
    assert np.array_equal(fa, fb)                            # same seed, same frames
    assert not np.array_equal(a.render(truth), fa)           # noise changes per frame
    g = cv2.cvtColor(fa, cv2.COLOR_BGR2GRAY).astype(float)
    centre = g[310:410, 590:690].mean()
    corners = np.mean([g[:60, :60].mean(), g[:60, -60:].mean(), g[-60:, :60].mean(), g[-60:, -60:].mean()])
    assert corners < 0.85 * centre                           # vignetting (the light gradient cancels out)
    assert a.render_jpeg(truth)[:2] == b"\xff\xd8"           # JPEG, like MJPG
    K, dist = a.intrinsics
    assert abs(dist[0]) > 0.01                               # lens distortion is modelled
    a.write_calibration(tmp_path / "cam.yaml")
    intr = load_intrinsics(tmp_path / "cam.yaml")
    assert np.allclose(intr.K, K) and np.allclose(intr.dist, dist) and intr.width == 1280


def test_synthetic_render_rejects_unknown_robot(scene720):
    _, cam = scene720
    with pytest.raises(ValueError, match="'nobody' is not in the lab"):
        cam.render({"nobody": (0, 0, 0)})


def test_default_sim_tracker_setup_for_the_chapter_region(tmp_path):
    """What the loopback lab uses: references around the chapter's region with ids the robots
    do not use, a loadable camera file, and a camera that sees it all from about 2.3 m."""
    from common.coverage.region import CHAPTER_REGION_VERTICES
    from services.tracker.synthetic import default_sim_tracker_setup

    robots = [{"id": f"r{k}", "marker": k} for k in range(3)]          # markers 0, 1, 2
    tracker, camera_yaml = default_sim_tracker_setup(CHAPTER_REGION_VERTICES, robots, tmp_path)
    ref_ids = [r["id"] for r in tracker["reference"]]
    assert len(ref_ids) == 4 and not set(ref_ids) & {0, 1, 2}
    assert load_intrinsics(camera_yaml).width == 1280
    lab = parse_lab({"region": {"vertices": CHAPTER_REGION_VERTICES}, "robots": robots, "tracker": tracker})
    region = lab.region_polygon()
    for ref in lab.tracker.reference:                      # outside the region: robots do not cover them
        assert not region.contains(ref.position)
    cam = SyntheticCamera(lab, seed=1)
    assert 2.2 <= cam.camera_centre[2] <= 2.8
    truth = {"r0": (-0.3, -0.2, 0.5), "r1": (0.2, 0.3, -1.0), "r2": (0.35, -0.3, 3.0)}
    poses = {p.robot_id: p for p in FloorTracker(lab).process(cam.render(truth), 0.0, 0)}
    assert set(poses) == set(truth)
    for rid, (x, y, _) in truth.items():
        assert math.hypot(poses[rid].x - x, poses[rid].y - y) < 0.005


def test_default_sim_tracker_setup_refuses_a_region_too_big_to_see(tmp_path):
    from services.tracker.synthetic import default_sim_tracker_setup

    with pytest.raises(ValueError, match="does not fit"):
        default_sim_tracker_setup([[-8, -5], [8, -5], [8, 5], [-8, 5]], [{"id": "a", "marker": 10}], tmp_path)


def test_references_laid_at_any_yaw(tmp_path):
    """Surveyed yaw is honoured: references turned by 90°, 180° and -45° still fit one camera."""
    lab = synthetic_lab(tmp_path, n_robots=1)
    data = lab.model_dump(exclude={"base_dir"})
    for ref, yaw in zip(data["tracker"]["reference"], (math.pi / 2, math.pi, -math.pi / 4, 0.3)):
        ref["yaw"] = yaw
    lab = parse_lab(data, base_dir=lab.base_dir)
    cam = SyntheticCamera(lab, seed=8)
    tracker = FloorTracker(lab)
    (p,) = tracker.process(cam.render({"r0": (0.4, -0.3, 2.0)}), 0.0, 0)
    assert tracker.counters["floor_residual_px"] < 1.0
    assert math.hypot(p.x - 0.4, p.y + 0.3) < 0.005
    # the same frames with the yaws forgotten cannot be fitted: the survey matters
    for ref in data["tracker"]["reference"]:
        ref["yaw"] = 0.0
    wrong = FloorTracker(parse_lab(data, base_dir=lab.base_dir))
    assert wrong.process(cam.render({"r0": (0.4, -0.3, 2.0)}), 0.0, 0) == []
    assert wrong.counters["floor_rejected"] == 1


def test_grey_frames_are_the_colour_frames_converted_and_give_the_same_poses(scene720):
    """The service's synthetic source hands the tracker grey frames (no colour planes to convert
    back): the same pixels as the BGR frame converted, so the same poses, each handed to emit as
    soon as it is known, in the order process returns them."""
    lab, _ = scene720
    truth = random_robot_poses([r.id for r in lab.robots], BOUNDS, np.random.default_rng(3))
    colour_cam, grey_cam = SyntheticCamera(lab, seed=11), SyntheticCamera(lab, seed=11)
    colour, grey = colour_cam.render(truth), grey_cam.render(truth, grey=True)
    assert colour.ndim == 3 and grey.ndim == 2 and grey.dtype == np.uint8
    assert np.array_equal(cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY), grey)
    emitted = []
    from_grey = FloorTracker(lab).process(grey, 0.0, 0, emitted.append)
    assert from_grey == FloorTracker(lab).process(colour, 0.0, 0) == emitted
    assert len(from_grey) == len(lab.robots)


def test_synthetic_source_grey_frames():
    from services.tracker.sources import SyntheticSource

    class Camera:
        width, height = 4, 3

        def render(self, poses, grey=False):
            return np.zeros((3, 4) if grey else (3, 4, 3), np.uint8)

    assert SyntheticSource(Camera(), lambda t: {}, realtime=False, grey=True).read().image.shape == (3, 4)
    assert SyntheticSource(Camera(), lambda t: {}, realtime=False).read().image.shape == (3, 4, 3)


def test_a_robots_marker_is_mapped_only_when_its_pose_is_due(scene720):
    """process_detections makes each robot's measurement from its corners when the tracks come to
    that robot: r0's pose is handed to emit before r1's wrong-size duplicate is even looked at.
    The duplicates (r0's at 1.1x its size: accepted, lower quality; r1's at 1.5x: rejected) change
    no pose."""
    lab, cam = scene720
    frame = cam.render({"r0": (-0.4, 0.1, 0.3), "r1": (0.5, -0.2, -2.0)})
    plain, perturbed = FloorTracker(lab), FloorTracker(lab)
    corners, ids, _ = plain.detector.detectMarkers(frame)
    expected = plain.process_detections(corners, ids, 0.0, 0)
    assert [p.robot_id for p in expected] == ["r0", "r1"]
    marker = {r.id: r.marker for r in lab.robots}
    ids_list = np.asarray(ids).ravel().tolist()
    c0, c1 = corners[ids_list.index(marker["r0"])], corners[ids_list.index(marker["r1"])]
    def scaled(c, s):
        mid = c.mean(axis=1, keepdims=True)
        return (mid + s * (c - mid)).astype(np.float32)
    corners2 = tuple(corners) + (scaled(c0, 1.1), scaled(c1, 1.5))
    ids2 = np.array(ids_list + [marker["r0"], marker["r1"]], np.int32).reshape(-1, 1)
    at_emit = []
    got = perturbed.process_detections(corners2, ids2, 0.0, 0,
                                       lambda p: at_emit.append((p.robot_id, perturbed.counters["rejected_size"])))
    assert at_emit == [("r0", 0), ("r1", 1)]
    assert got == expected  # bit for bit: the better of r0's kept, r1's wrong size dropped
    c = perturbed.counters
    assert c["duplicate_markers"] == 2 and c["rejected_size"] == 1 and c["detections"] == 4
    assert perturbed.last_report.rejected == {"r1": "size"}


def test_a_reference_look_that_cannot_move_the_floor_waits_for_the_poses_and_changes_nothing(scene720):
    """The references are looked at after the frame's poses are out when the look cannot
    replace the floor (no re-calibration or refresh due); a look that may replace it comes
    first. On rendered frames of moving robots, with references hidden now and then, a camera
    bump (re-calibration) and refreshes, every pose, frame report, counter and floor is the same,
    to the bit, as with every look before the poses (the order before this change)."""
    lab, cam = scene720
    R, t = camera_pose_looking_at((0.03, 0.0), 2.3, pitch=math.radians(12), roll=math.radians(3),
                                  yaw=math.radians(4))
    bumped = SyntheticCamera(lab, seed=9, camera_pose=(R, t))

    class LooksFirst(FloorTracker):
        def _floor_fixed_this_frame(self) -> bool:
            return False

    now, before = FloorTracker(lab), LooksFirst(lab)
    start = {"r0": (-0.6, -0.3, 0.2), "r1": (0.1, 0.25, -1.0), "r2": (0.7, -0.1, 2.5)}
    looked_after_first_pose = 0
    for k in range(48):
        truth = {r: (x + 0.004 * k, y - 0.002 * k, th + 0.01 * k) for r, (x, y, th) in start.items()}
        camera = cam if k < 24 else bumped
        hidden = {0} if k % 11 == 3 else set()
        corners, ids, _ = before.detector.detectMarkers(camera.render(truth, hidden_references=hidden))
        looks = now._ref_frames
        at_first_emit = []
        got = now.process_detections(corners, ids, 0.1 * k, k,
                                     lambda p: at_first_emit.append(now._ref_frames) if not at_first_emit else None)
        expected = before.process_detections(corners, ids, 0.1 * k, k)
        assert got == expected and len(got) == 3, k
        assert now.last_report == before.last_report, k
        assert now.counters == before.counters, k
        assert now.extrinsics.R.tobytes() == before.extrinsics.R.tobytes(), k
        assert now.extrinsics.t.tobytes() == before.extrinsics.t.tobytes(), k
        if at_first_emit and at_first_emit[0] == looks and now._ref_frames == looks + 1:
            looked_after_first_pose += 1
    c = now.counters
    assert c["camera_moved"] == 1 and c["floor_estimates"] >= 3, c
    assert looked_after_first_pose >= 35  # most frames' references waited for the poses


def test_the_tracker_keeps_its_last_detection_and_its_time_for_the_service(scene720):
    """FloorTracker times detectMarkers itself and keeps what it found (the service's stage time
    and camera frames, with no wrapper around the detector): a frame without detection has no time."""
    lab, cam = scene720
    tracker = FloorTracker(lab)
    frame = cam.render({"r0": (0.2, 0.1, 0.5)}, grey=True)
    corners, ids, _ = make_detector(lab.tracker.dictionary, lab.tracker.corner_refinement).detectMarkers(frame)
    assert tracker.detect_seconds is None and tracker.last_detection is None
    tracker.process(frame, 0.0, 0)
    assert 0 < tracker.detect_seconds < 5.0
    got_corners, got_ids = tracker.last_detection
    assert sorted(np.asarray(got_ids).ravel().tolist()) == sorted(np.asarray(ids).ravel().tolist())
    assert len(got_corners) == len(corners) == 5   # r0 and the four references
    tracker.process(np.zeros((4, 4), np.uint8), 0.1, 1)   # the wrong size: dropped before detection
    assert tracker.detect_seconds is None and tracker.last_detection[1] is got_ids
