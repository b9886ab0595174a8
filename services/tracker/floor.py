"""Floor calibration: camera intrinsics, floor extrinsics from reference markers, and the
homography of the horizontal plane at a marker's height.

Frames and units
- Floor frame F: right-handed, z up, metres. A marker lying flat with yaw 0 has its +x
  (top-left → top-right corner as printed) along floor +x and its +y (bottom edge → top
  edge) along floor +y.
- Camera frame: OpenCV convention (x right, y down, z forward), x_cam = R · X_F + t.
- Pixels: OpenCV convention, (0, 0) is the centre of the top-left pixel.

Everything here except `load_intrinsics` / `write_intrinsics` is pure numpy/OpenCV maths.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.angles import rotation, wrap_angle
from common.files.lab import LabConfigError, ReferenceMarker
from services.tracker.cvcompat import undistort_points


class CalibrationError(LabConfigError):
    """A camera calibration file or a floor calibration cannot be used (says which and why)."""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics: K (3x3, px), OpenCV distortion coefficients, calibrated image size (px)."""

    K: np.ndarray
    dist: np.ndarray
    width: int | None = None
    height: int | None = None


@dataclass(frozen=True)
class FloorExtrinsics:
    """Camera pose from the floor frame (x_cam = R X + t) and how well the references fit it."""

    R: np.ndarray          # (3, 3)
    t: np.ndarray          # (3,)  metres
    residual_px: float     # rms reprojection error of the reference corners (px)
    n_references: int      # reference markers used

    @property
    def camera_centre(self) -> np.ndarray:
        """Camera centre C = -Rᵀ t in the floor frame (m); C[2] is the camera height."""
        return -self.R.T @ self.t


# -- intrinsics files -------------------------------------------------------------------------

def load_intrinsics(path: str | Path) -> CameraIntrinsics:
    """Read an OpenCV FileStorage YAML/JSON with `camera_matrix` and `distortion_coefficients`.

    Raises CalibrationError naming the file and the problem (missing, unparsable, bad matrix)."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"tracker.camera: calibration file {str(path)!r} does not exist "
                               "(make it with `covfleet tracker calibrate-camera`)")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # the binding raises SystemError on some parse errors
        root = exc.__cause__ or exc.__context__ or exc
        text = str(root).strip()
        msg = text.splitlines()[-1].strip() if text else "parse error"
        raise CalibrationError(f"tracker.camera: {str(path)!r} is not an OpenCV FileStorage file ({msg})") from None
    try:
        if not fs.isOpened():
            raise CalibrationError(f"tracker.camera: cannot open {str(path)!r} as an OpenCV FileStorage file")
        K = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        w_node, h_node = fs.getNode("image_width"), fs.getNode("image_height")
        width = int(w_node.real()) if not w_node.empty() else None
        height = int(h_node.real()) if not h_node.empty() else None
    finally:
        fs.release()
    if K is None or K.shape != (3, 3) or not np.isfinite(K).all():
        raise CalibrationError(f"tracker.camera: {str(path)!r} has no valid 3x3 camera_matrix (got {None if K is None else K.shape})")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1:
        raise CalibrationError(f"tracker.camera: {str(path)!r} camera_matrix is not a pinhole matrix: {K.tolist()}")
    if dist is None:
        dist = np.zeros(5)
    dist = np.asarray(dist, dtype=np.float64).ravel()
    if dist.size not in (4, 5, 8, 12, 14) or not np.isfinite(dist).all():
        raise CalibrationError(f"tracker.camera: {str(path)!r} distortion_coefficients has {dist.size} values; expected 4, 5, 8, 12 or 14")
    return CameraIntrinsics(K=np.asarray(K, dtype=np.float64), dist=dist, width=width, height=height)


def write_intrinsics(path: str | Path, intr: CameraIntrinsics, *, rms: float | None = None) -> None:
    """Write intrinsics as OpenCV FileStorage (format from the extension: .yaml/.yml/.json)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if intr.width is not None:
        fs.write("image_width", int(intr.width))
        fs.write("image_height", int(intr.height))
    fs.write("camera_matrix", np.asarray(intr.K, dtype=np.float64))
    fs.write("distortion_coefficients", np.asarray(intr.dist, dtype=np.float64).reshape(1, -1))
    if rms is not None:
        fs.write("rms_px", float(rms))
    fs.release()


# Iterate the point undistortion to convergence (px); see undistort_normalized.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 1e-6)


# -- geometry ---------------------------------------------------------------------------------

def marker_corners_local(size: float) -> np.ndarray:
    """(4, 2) corners of a square marker of side `size` (m) in its own frame, in the detector's
    order: top-left, top-right, bottom-right, bottom-left as printed (+x right, +y up)."""
    s = size / 2.0
    return np.array([[-s, s], [s, s], [s, -s], [-s, -s]], dtype=np.float64)


def marker_corners_floor(x: float, y: float, yaw: float, size: float) -> np.ndarray:
    """(4, 2) floor-frame corners (m) of a marker centred at (x, y) with its +x at `yaw` (rad)."""
    return marker_corners_local(size) @ rotation(yaw).T + np.array([x, y])


def reference_corners(ref: ReferenceMarker) -> np.ndarray:
    """(4, 3) floor corners (m, z = 0) of a surveyed reference marker, detector order."""
    xy = marker_corners_floor(ref.position[0], ref.position[1], ref.yaw, ref.size)
    return np.hstack([xy, np.zeros((4, 1))])


def estimate_extrinsics(floor_pts: np.ndarray, image_pts: np.ndarray, intr: CameraIntrinsics,
                        n_references: int) -> FloorExtrinsics:
    """Camera pose from reference corners: floor_pts (N, 3) m with z = 0, image_pts (N, 2) px
    as detected (distorted). IPPE for the coplanar set, then Levenberg-Marquardt refinement."""
    obj = np.ascontiguousarray(floor_pts, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(image_pts, dtype=np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, intr.K, intr.dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationError("tracker.reference: solvePnP found no camera pose for the reference markers")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, intr.K, intr.dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, intr.K, intr.dist)
    residual = float(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=2))))
    R, _ = cv2.Rodrigues(rvec)
    return FloorExtrinsics(R=R, t=tvec.ravel(), residual_px=residual, n_references=n_references)


def plane_homography(K: np.ndarray, R: np.ndarray, t: np.ndarray, height: float) -> np.ndarray:
    """H_h = K [r1 r2 (h r3 + t)]: floor (x, y, 1) on the plane z = height (m) → undistorted pixels."""
    M = np.column_stack([R[:, 0], R[:, 1], height * R[:, 2] + t])
    return K @ M


def normalized_plane_homography_inv(R: np.ndarray, t: np.ndarray, height: float) -> np.ndarray:
    """Inverse of [r1 r2 (h r3 + t)]: normalized image coordinates → floor (x, y) on z = height."""
    return np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], height * R[:, 2] + t]))


def undistort_normalized(pixels: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    """(N, 2) detected pixels → (N, 2) undistorted normalized coordinates (x/z, y/z)."""
    pts = np.ascontiguousarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    # The default is a fixed 5 iterations, which leaves a bias near the image corners.
    return undistort_points(pts, intr.K, intr.dist, None, None, UNDISTORT_CRITERIA).reshape(-1, 2)


def pixels_to_plane(pixels: np.ndarray, intr: CameraIntrinsics, H_inv_normalized: np.ndarray) -> np.ndarray:
    """(N, 2) detected pixels → (N, 2) floor (x, y) m on the plane of H_inv_normalized (from
    normalized_plane_homography_inv). One OpenCV call: undistortPoints applies its R argument
    projectively, so undistortion and the plane mapping happen together. (float64 pixels in
    the (N, 1, 2) layout are used as they are.)"""
    pts = pixels
    if pts.dtype != np.float64 or pts.ndim != 3 or not pts.flags.c_contiguous:
        pts = np.ascontiguousarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    return undistort_points(pts, intr.K, intr.dist, H_inv_normalized, None, UNDISTORT_CRITERIA).reshape(-1, 2)


def apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N, 2) points through a 3x3 homography (projective division included)."""
    p = pts @ H[:, :2].T + H[:, 2]
    return p[:, :2] / p[:, 2:3]


def marker_pose_from_plane_corners(corners) -> tuple[float, float, float, float]:
    """Marker centre (m), heading of its +x axis (rad, (-π, π]) and mean side (m) from its
    four corners mapped onto its plane, detector order TL, TR, BR, BL: a (4, 2) array or the
    8 floats x0, y0, ..., x3, y3. Plain float arithmetic: it runs for every robot marker of
    every frame, where a dozen small numpy calls would cost more than the maths."""
    if isinstance(corners, np.ndarray):
        corners = corners.ravel().tolist()
    x0, y0, x1, y1, x2, y2, x3, y3 = corners
    # the two edges along the marker's +x, plus the two along +y turned by -90°
    ex, ey = (x1 - x0) + (x2 - x3), (y1 - y0) + (y2 - y3)
    fx, fy = (x0 - x3) + (x1 - x2), (y0 - y3) + (y1 - y2)
    theta = wrap_angle(math.atan2(ey - fx, ex + fy))
    side = 0.25 * (math.hypot(x1 - x0, y1 - y0) + math.hypot(x2 - x1, y2 - y1)
                   + math.hypot(x3 - x2, y3 - y2) + math.hypot(x0 - x3, y0 - y3))
    return 0.25 * (x0 + x1 + x2 + x3), 0.25 * (y0 + y1 + y2 + y3), theta, side


def robot_pose_from_marker(cx: float, cy: float, marker_theta: float,
                           offset: tuple[float, float], yaw: float) -> tuple[float, float, float]:
    """Robot point and heading from its marker: θ = marker θ + yaw; (x, y) = marker centre +
    offset rotated by θ (offset is in the robot's body frame, m)."""
    theta = wrap_angle(marker_theta + yaw)
    ox, oy = offset
    c, s = math.cos(theta), math.sin(theta)
    return cx + c * ox - s * oy, cy + s * ox + c * oy, theta


def marker_pose_from_robot(x: float, y: float, theta: float,
                           offset: tuple[float, float], yaw: float) -> tuple[float, float, float]:
    """Inverse of robot_pose_from_marker: where the marker centre is and where its +x points."""
    ox, oy = offset
    c, s = math.cos(theta), math.sin(theta)
    return x - (c * ox - s * oy), y - (s * ox + c * oy), wrap_angle(theta - yaw)


def camera_pose_looking_at(target_xy: tuple[float, float], height: float, *, pitch: float = 0.0,
                           roll: float = 0.0, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a camera `height` m above the floor whose optical axis hits `target_xy`.

    With all angles 0 the camera looks straight down with image right = floor +x and image up
    = floor +y. pitch tilts the axis about the camera x axis, roll about its optical axis, yaw
    about the floor z axis (rad)."""
    R0 = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    Rx, _ = cv2.Rodrigues(np.array([pitch, 0.0, 0.0]))
    Rz, _ = cv2.Rodrigues(np.array([0.0, 0.0, roll]))
    Rw, _ = cv2.Rodrigues(np.array([0.0, 0.0, yaw]))   # yaw about floor z
    R = Rz @ Rx @ R0 @ Rw.T
    axis = R[2]                      # optical axis in the floor frame
    if axis[2] >= -1e-6:
        raise ValueError(f"camera pose: pitch {pitch} rad does not look down at the floor")
    s = height / -axis[2]
    C = np.array([target_xy[0], target_xy[1], 0.0]) - s * axis
    t = -R @ C
    return R, t
