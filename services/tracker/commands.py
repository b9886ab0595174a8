"""`covfleet tracker ...`: the tracker service (no subcommand) and its tools:
detect (one image → robot poses), calibrate-camera (ChArUco → intrinsics YAML), check (live or
recorded frames → residual, poses, rate) and render (synthetic frames of a scene).

Light module: cv2 and the pipeline are imported inside the handlers."""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from common.errors import UsageError
from services.arguments import add_service_arguments


def register(subparsers) -> None:
    p = subparsers.add_parser("tracker", help="ArUco tracker: the service, or detect|calibrate-camera|check|render",
                              description="Without a subcommand: run the tracker service for a lab file.")
    add_service_arguments(p)
    p.add_argument("--source", help="override tracker.source: v4l2:/dev/video0, a video file, an image folder, "
                                    "or synthetic")
    p.set_defaults(func=_service)
    sub = p.add_subparsers(dest="tracker_command", metavar="SUBCOMMAND")
    # subcommand options must not overwrite the group's --config with their defaults
    cfg = dict(default=argparse.SUPPRESS)

    d = sub.add_parser("detect", help="robot poses in one image, floor frame (m, rad)")
    d.add_argument("image", help="image file (PNG, JPEG, ...)")
    d.add_argument("--config", required=True, help="lab file: [tracker], [[tracker.reference]], [[robots]]", **cfg)
    d.add_argument("--json", action="store_true", help='print [{"id", "x", "y", "theta"}]')
    d.set_defaults(func=_detect)

    c = sub.add_parser("calibrate-camera", help="ChArUco camera calibration to an OpenCV FileStorage YAML")
    c.add_argument("images", nargs="+", help="views of the board (15-40, tilted, covering the image corners)")
    c.add_argument("--board", required=True, help="squares across x down, e.g. 7x5")
    c.add_argument("--square", type=float, required=True, help="square side (m)")
    c.add_argument("--marker", type=float, required=True, help="marker side (m)")
    c.add_argument("--dictionary", default="DICT_5X5_100", help="board's ArUco dictionary (default DICT_5X5_100)")
    c.add_argument("--legacy-pattern", action="store_true", help="board printed by OpenCV < 4.6 (even rows)")
    c.add_argument("--min-corners", type=int, default=6, help="ChArUco corners a view needs (default 6)")
    c.add_argument("--out", required=True, help="calibration file to write (.yaml or .json)")
    c.set_defaults(func=_calibrate)

    k = sub.add_parser("check", help="run the pipeline on live or recorded frames; print residual, poses, rate")
    k.add_argument("--config", help="lab file (required unless --source is a recording with its lab file attached)",
                   **cfg)
    k.add_argument("--source", help="v4l2:/dev/video0, a video file, an image folder, 'synthetic', or a recorded "
                                    "RUN.mcap (its camera frames re-detected; default: the lab's tracker.source)", **cfg)
    k.add_argument("--frames", type=int, help="stop after this many frames")
    k.add_argument("--duration", type=float, help="stop after this many seconds")
    k.add_argument("--every", type=float, default=1.0, help="seconds between status lines (default 1)")
    k.set_defaults(func=_check)

    r = sub.add_parser("render", help="write synthetic camera frames of a scene (to test a lab file)")
    r.add_argument("--config", required=True, help="lab file", **cfg)
    r.add_argument("--out", required=True, help="folder for frame_NNNN.jpg")
    r.add_argument("--pose", action="append", default=[], metavar="ID=X,Y,THETA",
                   help="a robot's floor pose (m, m, rad); repeatable; default the lab's sim.initial_poses")
    r.add_argument("--frames", type=int, default=1)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--width", type=int, help="default the lab's tracker.width")
    r.add_argument("--height", type=int, help="default the lab's tracker.height")
    r.add_argument("--hide-reference", type=int, action="append", default=[], metavar="ID",
                   help="leave this reference marker out (as if occluded); repeatable")
    r.add_argument("--camera-out", help="also write the rendered camera's calibration here "
                                        "(default: the lab's tracker.camera when that file does not exist and "
                                        "tracker.source is synthetic)")
    r.set_defaults(func=_render)


# -- helpers ---------------------------------------------------------------------------------

def _lab(path: str):
    from common.files.lab import load_lab
    return load_lab(path)


def _positive(args, *options: str) -> None:
    """Refuse a zero, negative or non-finite value of these numeric options, naming it."""
    for opt in options:
        v = getattr(args, opt)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise UsageError(f"--{opt.replace('_', '-')} {v}: must be positive")


def _tracker(lab):
    from services.tracker.detect import FloorTracker
    return FloorTracker(lab)


def _service(args) -> int:
    from services.tracker.service import run
    return int(run(args) or 0)


def _floor_problem(ft, lab) -> str:
    rep = ft.last_report
    want = sorted(r.id for r in lab.tracker.reference)
    seen = sorted(set(rep.marker_ids)) if rep else []
    if not seen:
        return (f"no ArUco markers of {lab.tracker.dictionary} in the image; check tracker.dictionary, "
                "the lighting and the focus")
    refs = sorted(set(rep.references_seen))
    if len(refs) < ft.min_references:
        return (f"only {len(refs)} of the reference markers {want} visible (saw {refs}; all markers seen: {seen}); "
                f"the floor frame needs at least {ft.min_references}")
    return (f"the reference markers {refs} do not fit their surveyed positions (residual above "
            f"{ft.max_residual_px} px); check [[tracker.reference]] position, size and yaw, and tracker.camera")


# -- detect ----------------------------------------------------------------------------------

def _detect(args) -> int:
    from services.tracker.sources import read_image

    lab = _lab(args.config)
    ft = _tracker(lab)
    img = read_image(args.image)
    h, w = img.shape[:2]
    if (ft.intr.width and w != ft.intr.width) or (ft.intr.height and h != ft.intr.height):
        raise UsageError(f"image {args.image!r} is {w}x{h} px but the camera calibration "
                         f"{lab.tracker.camera!r} is for {ft.intr.width}x{ft.intr.height}")
    poses = ft.process(img, 0.0, 0)
    if not ft.last_report.floor_ok:
        print(f"covfleet tracker detect: no floor frame: {_floor_problem(ft, lab)}", file=sys.stderr)
        return 1
    found = {p.robot_id for p in poses}
    why = {"size": "its marker's size on the plane does not match tracker.marker_size / marker_height",
           "outside": "it is outside the region", "jump": "it jumped"}
    for r in lab.robots:
        if r.id in ft.last_report.rejected:
            print(f"covfleet tracker detect: robot {r.id!r} (marker {r.marker}) seen but rejected: "
                  f"{why.get(ft.last_report.rejected[r.id], ft.last_report.rejected[r.id])}", file=sys.stderr)
        elif r.id not in found:
            print(f"covfleet tracker detect: robot {r.id!r} (marker {r.marker}) not found", file=sys.stderr)
    if args.json:
        print(json.dumps(ft.poses_dict(poses)))
    else:
        print(f"floor frame from references {list(ft.last_report.references_seen)}, "
              f"residual {ft.extrinsics.residual_px:.2f} px")
        for p in poses:
            print(f"{p.robot_id:>12}  marker {p.marker:3d}  x {p.x:+.4f} m  y {p.y:+.4f} m  "
                  f"theta {p.theta:+.4f} rad ({math.degrees(p.theta):+.1f}°)")
    return 0


# -- calibrate-camera ------------------------------------------------------------------------

def _calibrate(args) -> int:
    import cv2
    import numpy as np

    from services.tracker.cvcompat import CharucoFinder, charuco_board, predefined_dictionary
    from services.tracker.floor import CameraIntrinsics, write_intrinsics
    from services.tracker.sources import SourceError, read_image

    try:
        sx, sy = (int(v) for v in args.board.lower().split("x"))
    except ValueError:
        raise UsageError(f"--board {args.board!r}: expected SQUARESxSQUARES, e.g. 7x5") from None
    if sx < 2 or sy < 2:
        raise UsageError(f"--board {args.board!r}: needs at least 2x2 squares")
    if not 0 < args.marker < args.square:
        raise UsageError(f"--marker {args.marker}: must be positive and smaller than --square {args.square}")
    try:
        dictionary = predefined_dictionary(args.dictionary)
    except ValueError as exc:
        raise UsageError(f"--dictionary: {exc}") from None
    try:
        board = charuco_board((sx, sy), args.square, args.marker, dictionary, legacy_pattern=args.legacy_pattern)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    finder = CharucoFinder(board)
    objs, imgs, size, used = [], [], None, 0
    for path in args.images:
        try:
            img = read_image(path)
        except SourceError as exc:
            print(f"covfleet tracker calibrate-camera: {exc}; skipped", file=sys.stderr)
            continue
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if size is None:
            size = gray.shape[::-1]
        elif gray.shape[::-1] != size:
            raise UsageError(f"image {path!r} is {gray.shape[1]}x{gray.shape[0]} px, the first was {size[0]}x{size[1]}")
        o, i = finder.find(gray)
        n = len(o)
        if n < args.min_corners:
            print(f"{path}: {n} ChArUco corners (< {args.min_corners}); skipped", file=sys.stderr)
            continue
        objs.append(o)
        imgs.append(i)
        used += 1
        print(f"{path}: {n} corners")
    if used < 3:
        raise UsageError(f"only {used} usable views of the {args.board} board; need at least 3 (15-40 is usual)"
                         + (" (boards printed by old OpenCV may need --legacy-pattern)" if used == 0 else ""))
    rms, K, dist, _, _ = cv2.calibrateCamera(objs, imgs, size, None, None)
    write_intrinsics(args.out, CameraIntrinsics(K=K, dist=np.asarray(dist).ravel(), width=size[0], height=size[1]),
                     rms=rms)
    print(f"rms reprojection error {rms:.3f} px from {used} views; fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} "
          f"cx {K[0, 2]:.1f} cy {K[1, 2]:.1f}; written to {args.out}")
    return 0


# -- check -----------------------------------------------------------------------------------

def _check(args) -> int:
    from services.tracker.sources import SyntheticSource, open_source

    _positive(args, "frames", "duration", "every")
    given = getattr(args, "source", None)
    if given and given.endswith((".mcap", ".mcap.part")):
        from services.tracker.recorded import check_recording
        return check_recording(args, given)
    if not getattr(args, "config", None):
        raise UsageError("--config LAB.toml is required (unless --source is a recorded RUN.mcap)")
    lab = _lab(args.config)
    ft = _tracker(lab)
    given = getattr(args, "source", None)
    spec = given or lab.tracker.source

    def synthetic():
        from services.tracker.synthetic import SyntheticCamera
        cam = SyntheticCamera(lab)
        poses = {rid: p for rid, p in lab.sim.initial_poses.items() if any(r.id == rid for r in lab.robots)}
        return SyntheticSource(cam, lambda t: poses, fps=lab.tracker.fps, realtime=False)

    # the lab file's paths are relative to the lab file, the command line's to the cwd
    src = open_source(spec, width=lab.tracker.width, height=lab.tracker.height, fps=lab.tracker.fps,
                      synthetic=synthetic, base_dir=None if given else lab.base_dir)
    print(f"source: {src.info}")
    start = last = time.monotonic()
    n = n_last = 0
    poses = []
    try:
        while True:
            if args.frames is not None and n >= args.frames:
                break
            if args.duration is not None and time.monotonic() - start >= args.duration:
                break
            frame = src.read()
            if frame is None:
                break
            poses = ft.process(frame.image, frame.capture_time, frame.seq)
            n += 1
            now = time.monotonic()
            if now - last >= args.every:
                _status(ft, poses, (n - n_last) / (now - last))
                last, n_last = now, n
    except KeyboardInterrupt:
        pass
    finally:
        src.close()
    elapsed = max(time.monotonic() - start, 1e-9)
    _status(ft, poses, n / elapsed)
    c = ft.counters
    print("counters: " + ", ".join(f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}" for k, v in c.items()))
    if n == 0:
        print("covfleet tracker check: the source gave no frames", file=sys.stderr)
        return 1
    return 0 if ft.extrinsics is not None else 1


def _status(ft, poses, rate: float) -> None:
    rep = ft.last_report
    res = "n/a" if ft.counters["references_residual_px"] is None else f"{ft.counters['references_residual_px']:.2f} px"
    refs = list(rep.references_seen) if rep else []
    print(f"{rate:6.1f} frames/s  references {refs} residual {res}  floor {'ok' if ft.extrinsics else 'NOT calibrated'}")
    for p in poses:
        print(f"    {p.robot_id:>12}  x {p.x:+.4f}  y {p.y:+.4f}  theta {p.theta:+.4f}"
              f"{'  (predicted)' if p.predicted else ''}  quality {p.quality:.2f}")


# -- render ----------------------------------------------------------------------------------

def _parse_pose(text: str) -> tuple[str, tuple[float, float, float]]:
    try:
        rid, rest = text.split("=", 1)
        x, y, th = (float(v) for v in rest.split(","))
    except ValueError:
        raise UsageError(f"--pose {text!r}: expected ID=X,Y,THETA (m, m, rad)") from None
    if not all(map(math.isfinite, (x, y, th))):
        raise UsageError(f"--pose {text!r}: values must be finite")
    return rid, (x, y, th)


def _render(args) -> int:
    from common.files.lab import LabConfigError
    from services.tracker.synthetic import SyntheticCamera

    _positive(args, "frames", "width", "height")
    lab = _lab(args.config)
    poses = dict(_parse_pose(p) for p in args.pose) if args.pose else dict(lab.sim.initial_poses)
    known = {r.id for r in lab.robots}
    unknown = sorted(set(poses) - known)
    if unknown:
        raise UsageError(f"--pose: robot(s) {unknown} not in the lab's [[robots]] (known: {sorted(known)})")
    try:
        cam = SyntheticCamera(lab, width=args.width, height=args.height, seed=args.seed)
    except (LabConfigError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    camera_out = args.camera_out
    if camera_out is None and lab.tracker.camera is not None and not lab.resolve(lab.tracker.camera).is_file():
        # a real camera's calibration must come from calibrate-camera: a synthetic one there
        # would be loaded by the real tracker without a word
        if lab.tracker.source == "synthetic":
            camera_out = str(lab.resolve(lab.tracker.camera))
        else:
            print(f"tracker.camera {str(lab.resolve(lab.tracker.camera))!r} does not exist; not writing the synthetic "
                  f"camera's calibration there because tracker.source is {lab.tracker.source!r} (calibrate that "
                  "camera with `covfleet tracker calibrate-camera`; --camera-out FILE writes the synthetic one)",
                  file=sys.stderr)
    if camera_out:
        cam.write_calibration(camera_out)
        print(f"camera calibration written to {camera_out}")
    for k in range(args.frames):
        path = out / f"frame_{k:04d}.jpg"
        path.write_bytes(cam.render_jpeg(poses, hidden_references=args.hide_reference))
    C = cam.camera_centre
    print(f"{args.frames} frame(s) of {cam.width}x{cam.height} written to {out}; camera at "
          f"({C[0]:.2f}, {C[1]:.2f}, {C[2]:.2f}) m; robots {sorted(poses)}"
          + ("" if poses else " (no --pose given and the lab has no [sim.initial_poses]: only the references)"))
    return 0
