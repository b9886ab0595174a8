"""`covfleet tracker detect|render|check|calibrate-camera` on rendered images and lab files
written here."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.cli import main
from services.tracker.cvcompat import charuco_board, charuco_board_image, predefined_dictionary, undistort_points
from services.tracker.floor import UNDISTORT_CRITERIA, load_intrinsics
from services.tracker.synthetic import SyntheticCamera, default_intrinsics, synthetic_lab

TRUTH = {"r0": (0.25, -0.15, 0.8), "r1": (-0.6, 0.3, -2.9), "r2": (0.7, 0.35, 3.1)}


def _write_lab(path: Path, lab, *, dictionary: str | None = None, camera: str = "camera.yaml",
               extra: str = "") -> Path:
    """The minimal lab file `tracker detect` needs: [tracker], [[tracker.reference]], [[robots]]."""
    tr = lab.tracker
    lines = ["[tracker]", f'dictionary = "{dictionary or tr.dictionary}"', f'camera = "{camera}"',
             f"marker_size = {tr.marker_size}", f"marker_height = {tr.marker_height}", ""]
    for ref in tr.reference:
        lines += ["[[tracker.reference]]", f"id = {ref.id}", f"position = [{ref.position[0]}, {ref.position[1]}]",
                  f"size = {ref.size}", ""]
    for r in lab.robots:
        lines += ["[[robots]]", f'id = "{r.id}"', f"marker = {r.marker}", ""]
    path.write_text("\n".join(lines) + extra)
    return path


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    lab = synthetic_lab(d, n_robots=4)     # writes d/camera.yaml
    cam = SyntheticCamera(lab, seed=21)
    image = d / "frame.jpg"
    image.write_bytes(cam.render_jpeg(TRUTH))
    return d, lab, cam, image, _write_lab(d / "lab.toml", lab)


def test_detect_json(scene, capsys):
    d, lab, cam, image, lab_file = scene
    assert main(["tracker", "detect", str(image), "--config", str(lab_file), "--json"]) == 0
    out, err = capsys.readouterr()
    poses = {p["id"]: p for p in json.loads(out)}
    assert set(poses) == set(TRUTH)
    assert set(poses["r0"]) == {"id", "x", "y", "theta"}
    for rid, (x, y, th) in TRUTH.items():
        assert math.hypot(poses[rid]["x"] - x, poses[rid]["y"] - y) < 0.005
        assert abs(math.remainder(poses[rid]["theta"] - th, 2 * math.pi)) < math.radians(1)
    assert "'r3' (marker 13) not found" in err


def test_detect_is_the_installed_command(scene):
    d, lab, cam, image, lab_file = scene
    res = subprocess.run([sys.executable, "-m", "services.cli", "tracker", "detect", str(image),
                          "--config", str(lab_file)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "residual" in res.stdout and "r1" in res.stdout


@pytest.mark.parametrize("content, message", [
    (None, "does not exist"),
    (b"", "not a readable image"),
    (b"\xff\xd8\xff\xe0 this is not really a jpeg", "not a readable image"),
])
def test_detect_missing_or_corrupt_image(scene, tmp_path, capsys, content, message):
    _, _, _, _, lab_file = scene
    img = tmp_path / "bad.jpg"
    if content is not None:
        img.write_bytes(content)
    assert main(["tracker", "detect", str(img), "--config", str(lab_file), "--json"]) == 2
    err = capsys.readouterr().err
    assert message in err and "bad.jpg" in err


def test_detect_wrong_dictionary(scene, tmp_path, capsys):
    d, lab, _, image, _ = scene
    lab_file = _write_lab(tmp_path / "lab.toml", lab, dictionary="DICT_5X5_100", camera=str(d / "camera.yaml"))
    assert main(["tracker", "detect", str(image), "--config", str(lab_file), "--json"]) == 1
    out, err = capsys.readouterr()
    assert out == "" and "DICT_5X5_100" in err and "tracker.dictionary" in err


@pytest.mark.parametrize("name", ["DICT_4X4_51", "ArucoDetector", "4x4"])
def test_detect_dictionary_that_does_not_exist(scene, tmp_path, capsys, name):
    """Not a predefined dictionary: status 2 naming the field and the value (the lab file
    refuses it; FloorTracker and calibrate-camera check it again for callers without one)."""
    d, lab, _, image, _ = scene
    lab_file = _write_lab(tmp_path / "lab.toml", lab, dictionary=name, camera=str(d / "camera.yaml"))
    assert main(["tracker", "detect", str(image), "--config", str(lab_file), "--json"]) == 2
    err = capsys.readouterr().err
    assert "tracker.dictionary" in err and repr(name) in err and "DICT_4X4_50" in err


def test_detect_unparsable_calibration(scene, tmp_path, capsys):
    _, lab, _, image, _ = scene
    (tmp_path / "camera.yaml").write_text("%YAML:1.0\ncamera_matrix: !!opencv-matrix\n   rows: [3\n")
    lab_file = _write_lab(tmp_path / "lab.toml", lab)
    assert main(["tracker", "detect", str(image), "--config", str(lab_file)]) == 2
    err = capsys.readouterr().err
    assert "tracker.camera" in err and "camera.yaml" in err


def test_detect_bad_lab_file(scene, tmp_path, capsys):
    _, lab, _, image, _ = scene
    lab_file = _write_lab(tmp_path / "lab.toml", lab, dictionary="DICT_9X9_1")
    assert main(["tracker", "detect", str(image), "--config", str(lab_file)]) == 2
    assert "tracker.dictionary = 'DICT_9X9_1'" in capsys.readouterr().err


def test_detect_image_of_the_wrong_size(scene, tmp_path, capsys):
    _, _, _, _, lab_file = scene
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((480, 640, 3), 128, np.uint8))
    assert main(["tracker", "detect", str(small), "--config", str(lab_file)]) == 2
    assert "640x480" in capsys.readouterr().err


def test_detect_reference_occluded_still_works(scene, tmp_path, capsys):
    d, lab, cam, _, lab_file = scene
    img = tmp_path / "occluded.jpg"
    img.write_bytes(cam.render_jpeg(TRUTH, hidden_references=[lab.tracker.reference[2].id]))
    assert main(["tracker", "detect", str(img), "--config", str(lab_file), "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)) == 3


def test_render_then_detect_round_trip(tmp_path, scene, capsys):
    """A user's lab file without a calibration yet: render writes frames and the camera file."""
    _, lab, _, _, _ = scene
    lab_file = _write_lab(tmp_path / "lab.toml", lab, camera="cam/camera.yaml")
    assert main(["tracker", "render", "--config", str(lab_file), "--out", str(tmp_path / "frames"),
                 "--pose", "r0=0.1,0.2,1.0", "--pose", "r2=-0.3,-0.1,-1.5", "--frames", "3"]) == 0
    out = capsys.readouterr().out
    assert "camera calibration written" in out
    frames = sorted((tmp_path / "frames").glob("frame_*.jpg"))
    assert len(frames) == 3 and (tmp_path / "cam" / "camera.yaml").is_file()
    assert main(["tracker", "detect", str(frames[1]), "--config", str(lab_file), "--json"]) == 0
    poses = {p["id"]: p for p in json.loads(capsys.readouterr().out)}
    assert math.hypot(poses["r0"]["x"] - 0.1, poses["r0"]["y"] - 0.2) < 0.005
    assert math.hypot(poses["r2"]["x"] + 0.3, poses["r2"]["y"] + 0.1) < 0.005


def test_render_never_writes_a_synthetic_calibration_for_a_real_camera(tmp_path, scene, capsys):
    """A lab whose source is a real camera: its missing tracker.camera is left for
    calibrate-camera (the real tracker would load a synthetic one without a word)."""
    _, lab, _, _, _ = scene
    lab_file = _write_lab(tmp_path / "lab.toml", lab, camera="cam/camera.yaml")
    lab_file.write_text(lab_file.read_text().replace("[tracker]\n", '[tracker]\nsource = "v4l2:/dev/video0"\n', 1))
    assert main(["tracker", "render", "--config", str(lab_file), "--out", str(tmp_path / "frames")]) == 0
    out, err = capsys.readouterr()
    assert not (tmp_path / "cam" / "camera.yaml").exists()
    assert "not writing" in err and "v4l2:/dev/video0" in err and "calibrate-camera" in err
    assert "only the references" in out and (tmp_path / "frames" / "frame_0000.jpg").is_file()
    assert main(["tracker", "render", "--config", str(lab_file), "--out", str(tmp_path / "frames"),
                 "--camera-out", str(tmp_path / "synthetic.yaml")]) == 0
    assert (tmp_path / "synthetic.yaml").is_file() and not (tmp_path / "cam" / "camera.yaml").exists()


@pytest.mark.parametrize("argv, message", [
    (["render", "--out", "frames", "--frames", "0"], "--frames 0: must be positive"),
    (["render", "--out", "frames", "--width", "-640"], "--width -640: must be positive"),
    (["check", "--frames", "-3"], "--frames -3: must be positive"),
    (["check", "--duration", "nan"], "--duration nan: must be positive"),
    (["check", "--every", "0"], "--every 0.0: must be positive"),
])
def test_numeric_options_must_be_positive(scene, tmp_path, capsys, argv, message):
    _, _, _, _, lab_file = scene
    argv = [a if a != "frames" else str(tmp_path / "frames") for a in argv]
    assert main(["tracker", argv[0], "--config", str(lab_file), *argv[1:]]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "frames").exists()


def test_render_bad_pose(scene, tmp_path, capsys):
    _, _, _, _, lab_file = scene
    out = str(tmp_path / "frames")
    assert main(["tracker", "render", "--config", str(lab_file), "--out", out, "--pose", "r0=1,2"]) == 2
    assert "ID=X,Y,THETA" in capsys.readouterr().err
    assert main(["tracker", "render", "--config", str(lab_file), "--out", out, "--pose", "zz=1,2,3"]) == 2
    assert "'zz'" in capsys.readouterr().err
    assert not (tmp_path / "frames").exists()


def test_check_on_an_image_folder(scene, tmp_path, capsys):
    d, lab, cam, _, lab_file = scene
    folder = tmp_path / "rec"
    folder.mkdir()
    for k in range(5):
        pose = {"r0": (-0.2 + 0.01 * k, 0.0, 0.0)}
        (folder / f"{k:03d}.jpg").write_bytes(cam.render_jpeg(pose))
    (folder / "005.jpg").write_bytes(b"broken")
    assert main(["tracker", "check", "--config", str(lab_file), "--source", str(folder)]) == 0
    out = capsys.readouterr().out
    assert "frames/s" in out and "residual" in out and "floor ok" in out
    assert "r0" in out and "frames=5" in out


def test_check_without_references_fails_clearly(scene, tmp_path, capsys):
    d, lab, cam, _, lab_file = scene
    folder = tmp_path / "rec"
    folder.mkdir()
    all_refs = [r.id for r in lab.tracker.reference]
    (folder / "0.jpg").write_bytes(cam.render_jpeg({"r0": (0, 0, 0)}, hidden_references=all_refs))
    assert main(["tracker", "check", "--config", str(lab_file), "--source", str(folder)]) == 1
    assert "NOT calibrated" in capsys.readouterr().out


def test_check_missing_source(scene, capsys):
    _, _, _, _, lab_file = scene
    assert main(["tracker", "check", "--config", str(lab_file), "--source", "/no/such/video.avi"]) == 2
    assert "/no/such/video.avi" in capsys.readouterr().err


def _charuco_views(board, intr, n, rng):
    """Views of a flat ChArUco board from varied camera poses, rendered through the distorted
    camera (planar warp of the printed board into the ideal image, then the distortion remap)."""
    w, h = intr.width, intr.height
    sx, sy = board.getChessboardSize()
    side = board.getSquareLength()
    ppm = 2000                                  # printed-board pixels per metre
    printed = charuco_board_image(board, (int(sx * side * ppm), int(sy * side * ppm)))
    ph, pw = printed.shape
    # board pixel (u, v) -> board point (X, Y, 0) with OpenCV's ChArUco convention (y down the print)
    T = np.array([[1 / ppm, 0, 0.5 / ppm], [0, 1 / ppm, 0.5 / ppm], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    pts = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
    ideal = undistort_points(pts, intr.K, intr.dist, None, intr.K, UNDISTORT_CRITERIA).reshape(h, w, 2)
    views = []
    centre = np.array([sx * side / 2, sy * side / 2, 0])
    for _ in range(n):
        rvec = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)])
        R, _ = cv2.Rodrigues(rvec)
        dist_m = rng.uniform(0.35, 0.6)
        shift = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.07, 0.07), dist_m])
        t = shift - R @ centre
        H = intr.K @ np.column_stack([R[:, 0], R[:, 1], t]) @ T
        # ideal image padded by 200 px on each side so distorted corners find content
        P = np.array([[1, 0, 200], [0, 1, 200], [0, 0, 1.0]])
        canvas = cv2.warpPerspective(printed, P @ H, (w + 400, h + 400), borderValue=200, flags=cv2.INTER_LINEAR)
        img = cv2.remap(canvas, ideal[..., 0] + 200, ideal[..., 1] + 200, cv2.INTER_LINEAR)
        img = cv2.GaussianBlur(img, (0, 0), 0.7)
        views.append(img)
    return views


def test_calibrate_camera_from_charuco_views(tmp_path, capsys):
    intr = default_intrinsics(640, 480)
    board = charuco_board((7, 5), 0.04, 0.03, predefined_dictionary("DICT_5X5_100"))
    paths = []
    for k, img in enumerate(_charuco_views(board, intr, 12, np.random.default_rng(1))):
        p = tmp_path / f"view{k:02d}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    (tmp_path / "broken.png").write_bytes(b"nope")
    out = tmp_path / "camera.yaml"
    rc = main(["tracker", "calibrate-camera", *paths, str(tmp_path / "broken.png"), "--board", "7x5",
               "--square", "0.04", "--marker", "0.03", "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "rms reprojection error" in captured.out and "broken.png" in captured.err
    got = load_intrinsics(out)
    assert got.width == 640 and got.height == 480
    assert abs(got.K[0, 0] - intr.K[0, 0]) / intr.K[0, 0] < 0.02
    assert abs(got.K[0, 2] - intr.K[0, 2]) < 10
    rms = float(captured.out.split("rms reprojection error ")[1].split()[0])
    assert rms < 1.0


def test_calibrate_camera_bad_arguments(tmp_path, capsys):
    assert main(["tracker", "calibrate-camera", "x.png", "--board", "seven", "--square", "0.04",
                 "--marker", "0.03", "--out", str(tmp_path / "c.yaml")]) == 2
    assert "--board 'seven'" in capsys.readouterr().err
    assert main(["tracker", "calibrate-camera", "x.png", "--board", "7x5", "--square", "0.04",
                 "--marker", "0.05", "--out", str(tmp_path / "c.yaml")]) == 2
    assert "--marker 0.05" in capsys.readouterr().err
    img = tmp_path / "blank.png"
    cv2.imwrite(str(img), np.full((480, 640), 200, np.uint8))
    assert main(["tracker", "calibrate-camera", str(img), "--board", "7x5", "--square", "0.04",
                 "--marker", "0.03", "--out", str(tmp_path / "c.yaml")]) == 2
    assert "usable views" in capsys.readouterr().err


def test_check_on_the_synthetic_source(tmp_path, capsys):
    lab = synthetic_lab(tmp_path, n_robots=2, width=640, height=480, marker_size=0.15)
    lab_file = _write_lab(tmp_path / "lab.toml", lab, extra='\n[sim.initial_poses]\nr0 = [0.1, 0.2, 0.3]\n')
    assert main(["tracker", "check", "--config", str(lab_file), "--source", "synthetic", "--frames", "3"]) == 0
    out = capsys.readouterr().out
    assert "'kind': 'synthetic'" in out and "frames=3" in out
    line = [ln for ln in out.splitlines() if ln.strip().startswith("r0")][-1]
    # "x +0.0998" is as right as "x +0.1002": compare the numbers, not their printed digits
    words = line.split()
    x, y = float(words[words.index("x") + 1]), float(words[words.index("y") + 1])
    assert abs(x - 0.10) < 0.005 and abs(y - 0.20) < 0.005, line


def test_tracker_without_subcommand_runs_the_service_or_says_why(tmp_path, capsys):
    """No subcommand: the service with the group's --config (a lab without references is refused)."""
    lab_file = tmp_path / "lab.toml"
    lab_file.write_text('[[robots]]\nid = "a"\nmarker = 3\n')
    assert main(["tracker", "--config", str(lab_file)]) == 2
    assert "tracker.reference: at least one [[tracker.reference]]" in capsys.readouterr().err


def test_detect_says_why_a_seen_robot_is_left_out(scene, tmp_path, capsys):
    d, lab, cam, _, _ = scene
    region = '\n[region]\nvertices = [[-1.1, -0.6], [1.1, -0.6], [1.1, 0.6], [-1.1, 0.6]]\n'
    lab_file = _write_lab(tmp_path / "lab.toml", lab, camera=str(d / "camera.yaml"), extra=region)
    img = tmp_path / "out.jpg"
    img.write_bytes(cam.render_jpeg({"r0": (1.3, 0.0, 0.0), "r1": (0.0, 0.0, 0.0)}))
    assert main(["tracker", "detect", str(img), "--config", str(lab_file), "--json"]) == 0
    out, err = capsys.readouterr()
    assert [p["id"] for p in json.loads(out)] == ["r1"]
    assert "'r0' (marker 10) seen but rejected: it is outside the region" in err
