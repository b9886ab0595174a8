"""The OpenCV API differences the tracker meets, in one place.

Two generations of the ArUco API are in use:
- OpenCV >= 4.7 (the PyPI wheels CI uses): objects, `ArucoDetector`, `DetectorParameters()`,
  `generateImageMarker`, `CharucoBoard((sx, sy), ...)`, `CharucoDetector`.
- OpenCV <= 4.6 with the contrib module: functions, `detectMarkers(img, dictionary,
  parameters=)`, `DetectorParameters_create()`, `drawMarker`, `CharucoBoard_create`,
  `interpolateCornersCharuco`. This is Debian's python3-opencv 4.6.0, the only OpenCV of the
  lab's camera computer (an ODROID-XU4, armhf: PyPI has no armv7 wheel).

Also: 4.6's `cv2.undistortPoints` takes no termination criteria (`undistortPointsIter` does),
and its SUBPIX corner refinement uses a fixed window (the per-marker relative window came in
4.9), which is worse than CONTOUR on markers of a few pixels per cell (tracker notes §1.2).

Everything else the tracker calls (solvePnP, projectPoints, FileStorage, remap, ...) is the
same in both.
"""
from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np

__all__ = [
    "NEW_ARUCO_API", "PER_MARKER_SUBPIX_WINDOW", "MarkerDetector", "predefined_dictionary",
    "detector_parameters", "marker_detector", "marker_image", "charuco_board", "charuco_board_image",
    "CharucoFinder", "undistort_points",
]

NEW_ARUCO_API: bool = hasattr(cv2.aruco, "ArucoDetector")
"""True on OpenCV >= 4.7 (ArucoDetector and friends), False on the legacy contrib API."""


def detector_parameters():
    """Fresh cv2.aruco.DetectorParameters with OpenCV's defaults."""
    return cv2.aruco.DetectorParameters() if NEW_ARUCO_API else cv2.aruco.DetectorParameters_create()


PER_MARKER_SUBPIX_WINDOW: bool = hasattr(detector_parameters(), "relativeCornerRefinmentWinSize")
"""True when SUBPIX refinement sizes its window per marker (OpenCV >= 4.9; misspelt by OpenCV)."""


class MarkerDetector(Protocol):
    """What the tracker needs of a detector, by ArucoDetector's names. detectMarkers(gray)
    gives corners (tuple of (1, 4, 2) float32 px, TL, TR, BR, BL as printed), ids ((N, 1)
    int32, or None) and the rejected candidates."""

    def detectMarkers(self, image: np.ndarray): ...
    def getDictionary(self): ...
    def getDetectorParameters(self): ...
    def setDetectorParameters(self, parameters) -> None: ...


class _LegacyArucoDetector:
    """The functional API of OpenCV <= 4.6 behind ArucoDetector's methods."""

    def __init__(self, dictionary, parameters) -> None:
        self.dictionary, self.parameters = dictionary, parameters

    def detectMarkers(self, image: np.ndarray):
        return cv2.aruco.detectMarkers(image, self.dictionary, parameters=self.parameters)

    def getDictionary(self):
        return self.dictionary

    def getDetectorParameters(self):
        return self.parameters

    def setDetectorParameters(self, parameters) -> None:
        self.parameters = parameters


def predefined_dictionary(name: str):
    """The predefined ArUco dictionary called `name` (e.g. "DICT_4X4_50").

    Raises ValueError naming the value when OpenCV has no such dictionary."""
    code = getattr(cv2.aruco, name, None) if isinstance(name, str) and name.startswith("DICT_") else None
    if not isinstance(code, int):
        raise ValueError(f"{name!r} is not an OpenCV ArUco dictionary (e.g. DICT_4X4_50, DICT_5X5_100, "
                         "DICT_APRILTAG_36h11)")
    return cv2.aruco.getPredefinedDictionary(code)


def marker_detector(dictionary, parameters) -> MarkerDetector:
    """A detector with detectMarkers(gray): OpenCV's ArucoDetector itself where it exists (no
    wrapper on the frame path), else the legacy function bound to the dictionary and parameters."""
    if NEW_ARUCO_API:
        return cv2.aruco.ArucoDetector(dictionary, parameters)
    return _LegacyArucoDetector(dictionary, parameters)


def marker_image(dictionary, marker_id: int, side_px: int, border_bits: int = 1) -> np.ndarray:
    """The marker as printed, side_px square, uint8 (black 0, white 255), no quiet zone."""
    if NEW_ARUCO_API:
        return cv2.aruco.generateImageMarker(dictionary, int(marker_id), int(side_px), borderBits=border_bits)
    return cv2.aruco.drawMarker(dictionary, int(marker_id), int(side_px), borderBits=border_bits)


def charuco_board(squares: tuple[int, int], square_m: float, marker_m: float, dictionary, *,
                  legacy_pattern: bool = False):
    """A ChArUco board of squares (across x, down y), square and marker sides in metres.

    legacy_pattern: the layout OpenCV < 4.6 printed for an even number of rows; only OpenCV
    >= 4.8 can read it (ValueError otherwise)."""
    sx, sy = squares
    if NEW_ARUCO_API:
        board = cv2.aruco.CharucoBoard((sx, sy), square_m, marker_m, dictionary)
        if legacy_pattern:
            if not hasattr(board, "setLegacyPattern"):
                raise ValueError(f"--legacy-pattern needs OpenCV >= 4.8 (this is {cv2.__version__})")
            board.setLegacyPattern(True)
        return board
    if legacy_pattern:
        raise ValueError(f"--legacy-pattern needs OpenCV >= 4.8 (this is {cv2.__version__})")
    return cv2.aruco.CharucoBoard_create(sx, sy, square_m, marker_m, dictionary)


def charuco_board_image(board, size_px: tuple[int, int], margin_px: int = 0) -> np.ndarray:
    """The board as printed, (width, height) px, uint8."""
    if hasattr(board, "generateImage"):
        return board.generateImage(size_px, marginSize=margin_px)
    return board.draw(size_px, marginSize=margin_px)


class CharucoFinder:
    """ChArUco corners of one board in grey views, for camera calibration (build once, call
    per view)."""

    def __init__(self, board) -> None:
        self.board = board
        if NEW_ARUCO_API:
            self._detector = cv2.aruco.CharucoDetector(board)
        else:
            self._dictionary = board.dictionary
            self._params = detector_parameters()

    def find(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(object points (N, 1, 3) m on the board, image points (N, 1, 2) px) of the board's
        inner corners seen in the view; N = 0 when none."""
        if NEW_ARUCO_API:
            corners, ids, _, _ = self._detector.detectBoard(gray)
            if ids is None or len(ids) == 0:
                return np.zeros((0, 1, 3), np.float32), np.zeros((0, 1, 2), np.float32)
            return self.board.matchImagePoints(corners, ids)
        marker_corners, marker_ids, _ = cv2.aruco.detectMarkers(gray, self._dictionary, parameters=self._params)
        n = 0
        if marker_ids is not None and len(marker_ids):
            n, corners, ids = cv2.aruco.interpolateCornersCharuco(marker_corners, marker_ids, gray, self.board)
        if not n:
            return np.zeros((0, 1, 3), np.float32), np.zeros((0, 1, 2), np.float32)
        obj = np.asarray(self.board.chessboardCorners, np.float32)[ids.ravel()]
        return obj.reshape(-1, 1, 3), np.asarray(corners, np.float32).reshape(-1, 1, 2)


# <= 4.x: the criteria overload has its own name; chosen once (a failed hasattr on cv2 per call
# cost the tracker's per-frame marker mapping about a microsecond)
_UNDISTORT_POINTS_ITER = getattr(cv2, "undistortPointsIter", None)


def undistort_points(points: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray | None,
                     P: np.ndarray | None, criteria: tuple) -> np.ndarray:
    """cv2.undistortPoints iterated to `criteria`: (N, 1, 2) distorted px → (N, 1, 2) points
    of the rectified camera P·R·(normalized ray); R, P None for normalized coordinates."""
    if _UNDISTORT_POINTS_ITER is not None:
        return _UNDISTORT_POINTS_ITER(points, K, dist, R, P, criteria)
    return cv2.undistortPoints(points, K, dist, None, R, P, criteria)
