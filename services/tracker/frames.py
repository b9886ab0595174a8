"""The tracker's low-rate camera frames for the view and the recording (issue 13).

FrameTap watches the tracker's marker detector (so it knows the corners found in each frame),
and at most `rate` times a second hands the newest frame to its own thread, which scales it to
`width` px, JPEG-encodes it (quality lowered until it fits MAX_FRAME_JPEG_BYTES) and publishes a
CameraFrame with the markers and the intrinsics scaled to that size. The frame loop only stores
a reference: when the encoder is still busy with the previous frame the new one is dropped and
counted, so the tap never slows the tracker down.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Callable

import cv2
import numpy as np

from common.wire.messages import MAX_FRAME_JPEG_BYTES, CameraFrame, MarkerDetection

log = logging.getLogger("covfleet.tracker.frames")


class _WatchedDetector:
    """The detector with its last detectMarkers result kept (corners as OpenCV returns them, ids)."""

    def __init__(self, detector, tap: "FrameTap") -> None:
        self._detector = detector
        self._tap = tap

    def detectMarkers(self, *args, **kwargs):  # noqa: N802 - OpenCV's name
        corners, ids, rejected = self._detector.detectMarkers(*args, **kwargs)
        self._tap._last_detection = (corners, ids)
        return corners, ids, rejected

    def __getattr__(self, name):
        return getattr(self._detector, name)


def scaled_intrinsics(K: np.ndarray, scale: float) -> list[float]:
    """K (3x3, px) for the image scaled by `scale` (pixel centres at integers: u' = (u + 0.5) s - 0.5)."""
    K2 = np.array(K, dtype=float).copy()
    K2[0, 0] *= scale
    K2[1, 1] *= scale
    K2[0, 1] *= scale
    K2[0, 2] = (K2[0, 2] + 0.5) * scale - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * scale - 0.5
    return [float(v) for v in K2.ravel()]


def camera_pose(R: np.ndarray, t: np.ndarray) -> list[float]:
    """The camera in the floor frame from x_cam = R X + t: centre C = -Rᵀ t (m) and the quaternion
    (x, y, z, w) of Rᵀ (the camera's axes in floor coordinates)."""
    Rf = np.asarray(R, dtype=float).T
    C = -Rf @ np.asarray(t, dtype=float).ravel()
    tr = Rf[0, 0] + Rf[1, 1] + Rf[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = (Rf[2, 1] - Rf[1, 2]) / s, (Rf[0, 2] - Rf[2, 0]) / s, (Rf[1, 0] - Rf[0, 1]) / s, 0.25 * s
    else:  # the largest diagonal element picks the stable formula
        i = int(np.argmax(np.diag(Rf)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + Rf[i, i] - Rf[j, j] - Rf[k, k])
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (Rf[j, i] + Rf[i, j]) / s
        v[k] = (Rf[k, i] + Rf[i, k]) / s
        q = v[0], v[1], v[2], (Rf[k, j] - Rf[j, k]) / s
    n = float(np.linalg.norm(q))
    return [float(C[0]), float(C[1]), float(C[2])] + [float(c) / n for c in q]


def encode_jpeg(image: np.ndarray, quality: int, limit: int = MAX_FRAME_JPEG_BYTES) -> bytes | None:
    """JPEG bytes of `image` at `quality`, lowered in steps until they fit `limit` (None if never)."""
    q = quality
    while q >= 10:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok and buf.size <= limit:
            return buf.tobytes()
        q -= 15
    return None


class FrameTap:
    """publish(CameraFrame) at most `rate` Hz from a thread of its own.

    roles: marker id -> ("robot", robot id) or ("reference", None); intrinsics: (K, D) of the
    camera's full image or None; width: output width (0: the frame's own); delay: s the encoder
    waits after a frame is offered before it scales and encodes it."""

    def __init__(self, publish: Callable[[CameraFrame], None], *, rate: float, width: int = 0, quality: int = 80,
                 roles: dict[int, tuple[str, str | None]] | None = None,
                 intrinsics: tuple[np.ndarray, np.ndarray] | None = None, delay: float = 0.0) -> None:
        self.publish = publish
        self.delay = float(delay)
        self.period = 1.0 / rate if rate > 0 else float("inf")
        self.width, self.quality = int(width), int(quality)
        self.roles = roles or {}
        self.intrinsics = intrinsics
        self.counters = {"frames_published": 0, "frames_dropped_busy": 0, "frames_too_large": 0,
                         "frame_errors": 0}
        self._last_detection = None
        self._next_due = 0.0
        self._slot = None
        self._cond = threading.Condition()
        self._stop = False
        self._thread = None
        if rate > 0:
            self._thread = threading.Thread(target=self._run, name="frame-tap", daemon=True)
            self._thread.start()

    def watch(self, detector):
        return _WatchedDetector(detector, self)

    def offer(self, image: np.ndarray, stamp_ns: int, seq: int, extrinsics=None, detection=None) -> None:
        """From the frame loop, after detection: cheap (a reference under a lock), never waits.
        detection: the frame's (corners, ids) as detectMarkers gave them (FloorTracker.last_detection);
        None: what the watched detector (watch) last found."""
        if self._thread is None:
            return
        now = time.monotonic()
        if now < self._next_due:
            return
        if detection is None:
            detection = self._last_detection
        with self._cond:
            if self._slot is not None:  # the encoder has not taken the previous frame yet
                self.counters["frames_dropped_busy"] += 1
                return
            self._slot = (image, stamp_ns, seq, extrinsics, detection)
            self._next_due = now + self.period
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._slot is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                item = self._slot
            if self.delay > 0:
                time.sleep(self.delay)
            try:
                frame = self.frame(*item)
                if frame is not None:
                    self.publish(frame)
                    self.counters["frames_published"] += 1
            except Exception:
                self.counters["frame_errors"] += 1
                if self.counters["frame_errors"] in (1, 10, 100):
                    log.exception("camera frame not published (#%d)", self.counters["frame_errors"])
            finally:
                with self._cond:
                    self._slot = None  # only now may the loop hand over the next frame

    def frame(self, image: np.ndarray, stamp_ns: int, seq: int, extrinsics, detection) -> CameraFrame | None:
        """The CameraFrame of one frame (pure apart from the JPEG encoder); extrinsics: the tracker's
        FloorExtrinsics (R, t) or None."""
        h, w = image.shape[:2]
        scale = self.width / w if self.width and self.width != w else 1.0
        if scale != 1.0:
            image = cv2.resize(image, (self.width, max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
        out_h, out_w = image.shape[:2]
        data = encode_jpeg(image, self.quality)
        if data is None:
            self.counters["frames_too_large"] += 1
            return None
        markers = []
        if detection is not None:
            corners, ids = detection
            if ids is not None:
                for c, i in zip(corners, np.asarray(ids).ravel()):
                    pts = np.asarray(c, dtype=float).reshape(4, 2)
                    pts = (pts + 0.5) * scale - 0.5
                    role, robot = self.roles.get(int(i), ("unknown", None))
                    markers.append(MarkerDetection(id=int(i), corners=[(float(x), float(y)) for x, y in pts],
                                                   role=role, robot=robot))
        K = D = None
        if self.intrinsics is not None:
            K = scaled_intrinsics(self.intrinsics[0], scale)
            D = [float(v) for v in np.asarray(self.intrinsics[1]).ravel()][:14]
        pose = camera_pose(extrinsics.R, extrinsics.t) if extrinsics is not None else None
        return CameraFrame(stamp=stamp_ns, seq=seq, width=out_w, height=out_h, jpeg=data, markers=markers[:256],
                           K=K, D=D or [], floor_ok=extrinsics is not None, camera_pose=pose)

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


# s the tracker's encoder waits before a frame's JPEG: the frame is offered the moment its poses
# are on the bus, when the router and every bridge wake for them; the encoding's several ms of CPU
# then competed with the control path on 2 cores (in the loopback lab the pose -> command time
# of frames with a JPEG was 0.2-0.5 ms longer in median). The view waits 10 ms more for its frame.
TAP_DELAY = 0.010


def tap_for(lab, tracker, publish: Callable[[CameraFrame], None]) -> FrameTap:
    """The FrameTap the tracker service uses: the lab's [view] rate, width and quality, its markers'
    roles, the tracker's intrinsics, TAP_DELAY."""
    roles: dict[int, tuple[str, str | None]] = {r.marker: ("robot", r.id) for r in lab.robots}
    roles.update({ref.id: ("reference", None) for ref in lab.tracker.reference})
    intr = getattr(tracker, "intr", None)
    v = lab.view
    return FrameTap(publish, rate=v.camera_rate, width=v.camera_width, quality=v.jpeg_quality, roles=roles,
                    intrinsics=(intr.K, intr.dist) if intr is not None else None, delay=TAP_DELAY)
