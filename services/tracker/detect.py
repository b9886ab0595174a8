"""Per-frame pipeline: ArUco detection → floor frame from the reference markers → robot
marker corners mapped onto the plane at the marker height → gated, coasted robot poses.

FloorTracker is what the tracker service, `covfleet tracker detect|check` and the loopback
lab call. It owns no camera and no network: give it frames with their capture times.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from common.files.lab import LabConfig, LabConfigError
from services.tracker.cvcompat import (
    PER_MARKER_SUBPIX_WINDOW,
    MarkerDetector,
    detector_parameters,
    marker_detector,
    predefined_dictionary,
)
from services.tracker.floor import (
    CalibrationError,
    CameraIntrinsics,
    FloorExtrinsics,
    estimate_extrinsics,
    load_intrinsics,
    marker_pose_from_plane_corners,
    normalized_plane_homography_inv,
    pixels_to_plane,
    reference_corners,
    robot_pose_from_marker,
)
from services.tracker.tracks import Measurement, RobotTracks, TrackedPose

__all__ = ["FloorTracker", "TrackedPose", "make_detector", "CalibrationError"]

log = logging.getLogger("covfleet.tracker")

_REFINEMENT = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}


def make_detector(dictionary: str, corner_refinement: str = "subpix") -> MarkerDetector:
    """A marker detector (detectMarkers(gray) -> corners, ids, rejected) for a predefined
    dictionary name (e.g. "DICT_4X4_50") and refinement ("none", "subpix", "contour",
    "apriltag"), on either OpenCV ArUco API (services.tracker.cvcompat).

    On OpenCV < 4.9 "subpix" starts as CONTOUR: its one fixed SUBPIX window (5 px) spans
    several cells of a small marker (4.6 at 640x480: 5.4 mm mean, CONTOUR 0.43 mm); FloorTracker
    switches to SUBPIX with a window sized to the markers once it knows the floor."""
    try:
        dic = predefined_dictionary(dictionary)
    except ValueError as exc:
        raise LabConfigError(f"tracker.dictionary: {exc}") from None
    if corner_refinement not in _REFINEMENT:
        raise LabConfigError(f"tracker.corner_refinement = {corner_refinement!r}: use one of {', '.join(_REFINEMENT)}")
    params = detector_parameters()
    if PER_MARKER_SUBPIX_WINDOW:
        # SUBPIX window = min(5 px, this x cell size). OpenCV's 0.3 is too small for ~5 px cells
        # (0.15 m markers at 640x480): 1.35 mm / 1.9° p99 there, 0.35 mm / 0.5° with 0.5 (measured
        # on rendered frames; 720p improves too).
        params.relativeCornerRefinmentWinSize = 0.5
    elif corner_refinement == "subpix":
        corner_refinement = "contour"
    params.cornerRefinementMethod = _REFINEMENT[corner_refinement]
    return marker_detector(dic, params)


@dataclass(frozen=True)
class FrameReport:
    """What one frame showed: marker ids found, references seen, their residual (px, None
    when not looked at), whether the floor frame is known, and robots whose marker was seen
    but rejected, with the reason ("size", "jump", "outside")."""
    seq: int
    capture_time: float
    marker_ids: tuple[int, ...]
    references_seen: tuple[int, ...]
    residual_px: float | None
    floor_ok: bool
    rejected: dict[str, str] = field(default_factory=dict)


class FloorTracker:
    """Robot poses in the floor frame from camera frames.

    lab: needs tracker.camera (intrinsics file), tracker.dictionary, marker_size,
    marker_height, at least one [[tracker.reference]], and [[robots]]; the region, when
    present, rejects poses outside it.
    intrinsics: use these instead of reading tracker.camera.
    max_residual_px: a floor calibration whose reference reprojection rms is larger is refused.
    moved_threshold_px: references seen this far (rms, px) from where the calibration puts
        them for `moved_frames` frames in a row mean the camera moved: warn, re-calibrate.
    reference_every: once calibrated, look at the references every this many frames (every
        frame while they disagree with the calibration).
    refresh_frames: re-solve the floor pose from the averaged reference corners after this
        many reference looks.
    min_references: reference markers a floor calibration needs (default: all of 1 or 2, else
        half of them and at least 3).
    size_tolerance: a robot marker whose mean side on its plane is off tracker.marker_size by
        more than this fraction is rejected ("size": wrong height, wrong id or a misdetection).

    Raises LabConfigError (CalibrationError) naming the field when the configuration cannot
    give floor poses."""

    def __init__(self, lab: LabConfig, *, intrinsics: CameraIntrinsics | None = None,
                 max_residual_px: float = 2.0, moved_threshold_px: float = 3.0, moved_frames: int = 3,
                 reference_every: int = 5, refresh_frames: int = 6, min_references: int | None = None,
                 size_tolerance: float = 0.2) -> None:
        tr = lab.tracker
        if not tr.reference:
            raise LabConfigError("tracker.reference: at least one [[tracker.reference]] marker (id, position, size) "
                                 "is needed to fix the floor frame")
        if intrinsics is None:
            if tr.camera is None:
                raise LabConfigError("tracker.camera: the path of the camera calibration (OpenCV FileStorage YAML "
                                     "with camera_matrix and distortion_coefficients) is required")
            intrinsics = load_intrinsics(lab.resolve(tr.camera))
        self.lab, self.intr = lab, intrinsics
        self.detector = make_detector(tr.dictionary, tr.corner_refinement)
        # OpenCV < 4.9: SUBPIX has one window for every marker, sized once the floor is known
        self._size_subpix = tr.corner_refinement == "subpix" and not PER_MARKER_SUBPIX_WINDOW
        self.marker_height, self.marker_size = tr.marker_height, tr.marker_size
        self._refs = {r.id: reference_corners(r) for r in tr.reference}
        n = len(self._refs)
        self.min_references = min_references if min_references is not None else (n if n < 3 else max(3, (n + 1) // 2))
        self.robots_by_marker = {r.marker: r for r in lab.robots}
        self.robots_by_id = {r.id: r for r in lab.robots}
        region = lab.region_polygon() if lab.region is not None else None
        self.tracks = RobotTracks(lab.robots, coast_time=tr.coast_time, max_speed=tr.max_speed, region=region)
        self.max_residual_px, self.moved_threshold_px = max_residual_px, moved_threshold_px
        self.moved_frames, self.refresh_frames = moved_frames, refresh_frames
        self.reference_every = max(1, int(reference_every))
        self._ref_frames = 0
        self.size_tolerance = size_tolerance
        self.extrinsics: FloorExtrinsics | None = None
        self._H_inv: np.ndarray | None = None       # normalized image → plane at marker height
        self._ref_sum: dict[int, np.ndarray] = {}   # running sums of reference corners (px)
        self._ref_n: dict[int, int] = {}
        self._since_refresh = 0
        self._moved_run = 0
        self._last_time = -math.inf
        self.last_report: FrameReport | None = None
        # the last detectMarkers: its wall time (s; None while the frame in hand has none) and what it
        # found (corners, ids), for the service's stage times and camera frames, so that no wrapper
        # of the detector's sits between detection and the frame's first pose
        self.detect_seconds: float | None = None
        self.last_detection: tuple | None = None
        self._c = {"frames": 0, "bad_frames": 0, "stale_frames": 0, "frames_without_floor": 0,
                   "detections": 0, "unknown_markers": 0, "rejected_size": 0, "duplicate_markers": 0,
                   "floor_estimates": 0, "floor_rejected": 0, "camera_moved": 0}
        self._residual: float | None = None
        self._rejected: dict[str, str] = {}
        self._wrong_size = 0
        self._gray: np.ndarray | None = None
        self._rvec_for: FloorExtrinsics | None = None
        self._rvec = np.zeros(3)

    # -- public --------------------------------------------------------------------------------

    @property
    def counters(self) -> dict:
        """Frame, detection and rejection counters plus the latest reference residual (px)."""
        c = dict(self._c)
        c.update(self.tracks.counters_dict())
        c["references_residual_px"] = self._residual
        c["floor_residual_px"] = self.extrinsics.residual_px if self.extrinsics else None
        return c

    def process(self, frame: np.ndarray, capture_time: float, seq: int,
                emit: Callable[[TrackedPose], None] | None = None) -> list[TrackedPose]:
        """Poses of the robots at this frame's capture time (s): measured, or predicted while
        coasting; absent robots omitted. A frame that cannot be used is counted and logged,
        never raised. emit(pose), when given, gets each pose as soon as it is known (the
        service publishes it there), before the frame's bookkeeping (RobotTracks.update) and, when
        it cannot change the floor, the frame's look at the reference markers."""
        self.detect_seconds = None
        try:
            gray = self._to_gray(frame, seq)
        except (cv2.error, TypeError, ValueError) as exc:   # e.g. a float or object array
            self._c["bad_frames"] += 1
            log.warning("frame %d: cannot convert it to grey (%s); dropped", seq, str(exc).strip().splitlines()[-1])
            return []
        if gray is None:
            return []
        if capture_time < self._last_time:
            self._c["stale_frames"] += 1
            log.warning("frame %d: capture time %.3f s is older than the previous frame's; dropped", seq, capture_time)
            return []
        self._last_time = capture_time
        self._c["frames"] += 1
        t0 = time.perf_counter()
        corners, ids, _ = self.detector.detectMarkers(gray)
        self.detect_seconds = time.perf_counter() - t0
        self.last_detection = (corners, ids)
        return self.process_detections(corners, ids, capture_time, seq, emit)

    def process_detections(self, corners, ids, capture_time: float, seq: int,
                           emit: Callable[[TrackedPose], None] | None = None) -> list[TrackedPose]:
        """The pipeline after detectMarkers (corners as the detector returns them)."""
        ids_list = [] if ids is None else np.asarray(ids).ravel().tolist()  # Python ints
        # a look at the references (reprojection, corner averages: ~0.1-0.2 ms every few frames)
        # that cannot change the floor this frame's robots are mapped with waits until their poses
        # are out; one that may (first estimate, re-calibration, refresh) comes first, as it must
        floor_after = self._floor_fixed_this_frame()
        if not floor_after:
            ref_idx = [k for k, i in enumerate(ids_list) if i in self._refs]
            self._update_floor(corners, ids_list, ref_idx, seq)
        self._rejected = {}
        if self.extrinsics is not None:
            measurements_of = self._robot_measurements(corners, ids_list)
        else:
            self._c["frames_without_floor"] += 1
            measurements_of = _no_measurements
        # each robot's marker is turned into its pose only when the tracks come to that robot, right
        # after the previous robot's pose went out: the frame's first pose does not wait for the others
        poses = self.tracks.update_each(capture_time, seq, measurements_of, emit)
        if floor_after:
            ref_idx = [k for k, i in enumerate(ids_list) if i in self._refs]
            self._update_floor(corners, ids_list, ref_idx, seq)
        if self.tracks.last_rejected:
            self._rejected.update(self.tracks.last_rejected)
        self.last_report = FrameReport(seq, capture_time, tuple(ids_list), tuple(ids_list[k] for k in ref_idx),
                                       self._residual, self.extrinsics is not None, self._rejected)
        return poses

    def poses_dict(self, poses: list[TrackedPose]) -> list[dict]:
        """The `tracker detect` JSON shape: [{"id", "x", "y", "theta"}]."""
        return [{"id": p.robot_id, "x": p.x, "y": p.y, "theta": p.theta} for p in poses]

    # -- steps ---------------------------------------------------------------------------------

    def _to_gray(self, frame, seq: int) -> np.ndarray | None:
        if not isinstance(frame, np.ndarray) or frame.size == 0 or frame.ndim not in (2, 3):
            self._c["bad_frames"] += 1
            log.warning("frame %d: not an image (%s); dropped", seq, type(frame).__name__)
            return None
        h, w = frame.shape[:2]
        if (self.intr.width and w != self.intr.width) or (self.intr.height and h != self.intr.height):
            self._c["bad_frames"] += 1
            self._wrong_size += 1
            if self._wrong_size == 1 or self._wrong_size % 100 == 0:  # say it, but not 30 times a second
                log.warning("frame %d: %dx%d px but the camera calibration is for %dx%d; dropped",
                            seq, w, h, self.intr.width, self.intr.height)
            return None
        if frame.ndim == 2:
            return frame if frame.dtype == np.uint8 else cv2.convertScaleAbs(frame)
        code = {3: cv2.COLOR_BGR2GRAY, 4: cv2.COLOR_BGRA2GRAY}.get(frame.shape[2])
        if code is None:
            if frame.shape[2] == 1:
                return np.ascontiguousarray(frame[:, :, 0])
            self._c["bad_frames"] += 1
            log.warning("frame %d: %d channels (expected 1, 3 or 4); dropped", seq, frame.shape[2])
            return None
        # into a reused buffer: a fresh 0.3-0.9 MB array per frame costs page faults
        if self._gray is None or self._gray.shape != (h, w):
            self._gray = np.empty((h, w), np.uint8)
        return cv2.cvtColor(frame, code, dst=self._gray)

    def _floor_fixed_this_frame(self) -> bool:
        """Whether _update_floor cannot replace the extrinsics in this frame, whatever the
        references show: the floor is known, a residual above the threshold would not yet make
        the run of moved frames long enough to re-calibrate, and a residual below it would not
        yet make the refresh due. (The only calls of _try_estimate are behind those three.)"""
        return (self.extrinsics is not None and self._moved_run + 1 < self.moved_frames
                and self._since_refresh + 1 < self.refresh_frames)

    def _update_floor(self, corners, ids_list: list[int], ref_idx: list[int], seq: int) -> None:
        if not ref_idx:
            self._residual = None
            return
        self._ref_frames += 1
        if self.extrinsics is not None and self._moved_run == 0 and self._ref_frames % self.reference_every:
            return  # the floor is fixed: checking the references every few frames is enough
        seen = {ids_list[k]: np.asarray(corners[k], dtype=np.float64).reshape(4, 2) for k in ref_idx}
        if self.extrinsics is not None:
            self._residual = self._reprojection_rms(seen, self.extrinsics)
            if self._residual > self.moved_threshold_px:
                self._moved_run += 1
                if self._moved_run >= self.moved_frames:
                    self._c["camera_moved"] += 1
                    log.warning("frame %d: reference markers are %.1f px (rms) from where the floor calibration "
                                "puts them for %d frames: the camera seems to have moved; re-calibrating",
                                seq, self._residual, self._moved_run)
                    self._ref_sum.clear()
                    self._ref_n.clear()
                    self._moved_run = 0
                    self._try_estimate(seen, seq, replace=True)
                return  # do not average corners that disagree with the calibration
            self._moved_run = 0
        for rid, c in seen.items():  # average reference corners while the camera is still
            if self._ref_n.get(rid, 0) >= 200:
                self._ref_sum[rid] *= 199 / 200
                self._ref_n[rid] = 199
            self._ref_sum[rid] = self._ref_sum.get(rid, 0) + c
            self._ref_n[rid] = self._ref_n.get(rid, 0) + 1
        self._since_refresh += 1
        if self.extrinsics is None:
            self._try_estimate(seen, seq, replace=True)
        elif self._since_refresh >= self.refresh_frames:
            averaged = {rid: self._ref_sum[rid] / self._ref_n[rid] for rid in self._ref_sum}
            self._try_estimate(averaged, seq, replace=False)
        else:
            return
        self._since_refresh = 0

    def _try_estimate(self, seen: dict[int, np.ndarray], seq: int, *, replace: bool) -> None:
        if len(seen) < self.min_references:
            return
        rids = sorted(seen)
        obj = np.vstack([self._refs[r] for r in rids])
        img = np.vstack([seen[r] for r in rids])
        try:
            ext = estimate_extrinsics(obj, img, self.intr, len(rids))
        except (CalibrationError, cv2.error) as exc:
            self._c["floor_rejected"] += 1
            log.warning("frame %d: floor calibration failed (%s)", seq, exc)
            return
        C = ext.camera_centre
        if ext.residual_px > self.max_residual_px or C[2] <= self.marker_height:
            self._c["floor_rejected"] += 1
            if self._c["floor_rejected"] in (1, 10, 100) or self._c["floor_rejected"] % 1000 == 0:
                log.warning("frame %d: floor calibration from references %s refused: residual %.2f px "
                            "(limit %.2f), camera height %.2f m; check the survey in [[tracker.reference]]",
                            seq, rids, ext.residual_px, self.max_residual_px, C[2])
            return
        if replace or self.extrinsics is None or len(rids) >= self.extrinsics.n_references:
            if self.extrinsics is None:
                log.info("floor calibrated from references %s: residual %.2f px, camera at (%.2f, %.2f, %.2f) m",
                         rids, ext.residual_px, *C)
            self.extrinsics = ext
            self._H_inv = normalized_plane_homography_inv(ext.R, ext.t, self.marker_height)
            if self._size_subpix:
                self._size_subpix_window(C[2])
            self._c["floor_estimates"] += 1
            self._residual = self._reprojection_rms(seen, ext)

    def _size_subpix_window(self, camera_height: float) -> None:
        """OpenCV < 4.9: SUBPIX with the window 4.9+ would pick per marker, half a cell of a
        robot marker seen from the camera height (m) above the floor; CONTOUR until the floor
        is known. At 640x480 with 0.15 m markers on 4.6 this gave 0.39 mm / 0.41° p99 heading
        against CONTOUR's 0.43 mm / 1.01° and a 5 px window's 5.4 mm."""
        cell_m = self.marker_size / (self.detector.getDictionary().markerSize + 2)
        cell_px = self.intr.K[0, 0] * cell_m / max(camera_height - self.marker_height, 1e-3)
        params = self.detector.getDetectorParameters()
        params.cornerRefinementWinSize = int(max(1, min(5, round(0.5 * cell_px))))
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self.detector.setDetectorParameters(params)

    def _reprojection_rms(self, seen: dict[int, np.ndarray], ext: FloorExtrinsics) -> float:
        obj = np.vstack([self._refs[r] for r in seen])
        img = np.vstack(list(seen.values()))
        if self._rvec_for is not ext:
            self._rvec, _ = cv2.Rodrigues(ext.R)
            self._rvec_for = ext
        proj, _ = cv2.projectPoints(obj, self._rvec, ext.t, self.intr.K, self.intr.dist)
        return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))

    def _robot_measurements(self, corners, ids_list: list[int]) -> Callable[[str], list[Measurement] | None]:
        """This frame's robot markers, their corners mapped onto the marker plane in one OpenCV
        call; returns measurements_of(robot id) for RobotTracks.update_each, which makes that
        robot's measurements from its corners when asked (a marker of the wrong size is rejected
        there: "size")."""
        robots_by_marker = self.robots_by_marker
        at: dict[str, list[int]] = {}  # robot id -> its markers' places among the robot markers
        n = 0
        robot_idx = []
        for k, i in enumerate(ids_list):
            robot = robots_by_marker.get(i)
            if robot is not None:
                robot_idx.append(k)
                if robot.id in at:
                    self._c["duplicate_markers"] += 1
                    at[robot.id].append(n)
                else:
                    at[robot.id] = [n]
                n += 1
            elif i not in self._refs:
                self._c["unknown_markers"] += 1
        if not robot_idx:
            return _no_measurements
        self._c["detections"] += n
        # as float64 in one step (float32 -> float64 is exact), in undistortPoints' (N, 1, 2) layout
        px = np.array([corners[k] for k in robot_idx], dtype=np.float64).reshape(-1, 1, 2)
        # corners on the plane at marker height: one OpenCV call for all markers
        flat = pixels_to_plane(px, self.intr, self._H_inv).ravel().tolist()
        size, tol = self.marker_size, self.size_tolerance

        def measurements_of(rid: str) -> list[Measurement] | None:
            places = at.get(rid)
            if places is None:
                return None
            out: list[Measurement] = []
            for n in places:
                cx, cy, theta, side = marker_pose_from_plane_corners(flat[8 * n:8 * n + 8])
                size_error = abs(side / size - 1.0)
                if size_error > tol:  # wrong height, wrong id, or a misdetection
                    self._c["rejected_size"] += 1
                    self._rejected[rid] = "size"
                    continue
                robot = self.robots_by_id[rid]
                x, y, th = robot_pose_from_marker(cx, cy, theta, robot.offset, robot.yaw)
                out.append(Measurement(rid, x, y, th, max(0.0, 1.0 - size_error / tol)))
            return out
        return measurements_of


def _no_measurements(rid: str) -> None:
    """measurements_of for a frame without robot markers (or without the floor)."""
    return None
