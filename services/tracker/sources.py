"""Frame sources: a V4L2 camera (newest frame only), a video file, an image folder, and the
synthetic camera. Each yields `Frame`s: the image, its capture time (s) and a sequence number.

Capture times: V4L2 and synthetic frames carry time.monotonic() taken right after the grab;
video files carry their media time (s from the start of the file); image folders carry
index / fps. A source never raises for one bad frame: it logs it, counts it and moves on.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Mapping, Protocol, Sequence

import cv2
import numpy as np

from common.errors import CovfleetError

log = logging.getLogger("covfleet.tracker.sources")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
VIDEO_SUFFIXES = (".avi", ".mp4", ".mkv", ".mov", ".mjpg", ".mjpeg", ".webm")


class SourceError(CovfleetError, RuntimeError):
    """A frame source cannot be opened; the message says which and why."""


@dataclass(frozen=True)
class Frame:
    image: np.ndarray     # BGR or grey, uint8
    capture_time: float   # s (see module docstring for the clock)
    seq: int


class FrameSource(Protocol):
    info: dict

    def read(self, timeout: float | None = None) -> Frame | None: ...
    def close(self) -> None: ...


class _Base:
    info: dict

    def __iter__(self) -> Iterator[Frame]:
        while True:
            f = self.read()
            if f is None:
                return
            yield f

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:  # pragma: no cover - overridden where there is something to close
        pass


class LatestFrameGrabber(_Base):
    """Reads an opened cv2.VideoCapture in a thread and keeps only the newest frame.

    read(timeout) returns the newest frame not returned before (waiting up to timeout s),
    so a slow consumer gets fresh frames instead of a queue of old ones. info["dropped"]
    counts frames overwritten unread.

    live=False (a file): 5 failed grabs in a row end the stream and read returns None.
    live=True (a camera): failures never end it; it backs off (up to 1 s), logs, and after
    `reopen_after` failures in a row calls reopen() for a new capture (a replugged camera)."""

    def __init__(self, capture: "cv2.VideoCapture", *, clock: Callable[[], float] = time.monotonic,
                 name: str = "camera", live: bool = False,
                 reopen: Callable[[], "cv2.VideoCapture | None"] | None = None, reopen_after: int = 20) -> None:
        self._cap, self._clock = capture, clock
        self._live, self._reopen, self._reopen_after = live, reopen, reopen_after
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._returned_seq = -1
        self._ended = False
        self._stop = threading.Event()
        self.info = {"name": name, "grabbed": 0, "dropped": 0, "failed_reads": 0, "reopened": 0}
        self._thread = threading.Thread(target=self._run, name=f"grab-{name}", daemon=True)
        self._thread.start()

    def _failed(self, failures: int) -> bool:
        """Handle the n-th failed grab in a row; False ends the stream."""
        self.info["failed_reads"] += 1
        if not self._live:
            if failures >= 5:  # end of the file
                return False
            time.sleep(0.01)
            return True
        if failures in (1, 10) or failures % 100 == 0:
            log.warning("camera %s: %d failed grabs in a row", self.info["name"], failures)
        if self._reopen is not None and failures % self._reopen_after == 0:
            try:
                cap = self._reopen()
            except Exception as exc:  # a replug may fail in many ways; keep trying
                log.warning("camera %s: reopening failed (%s)", self.info["name"], exc)
                cap = None
            if cap is not None:
                self._cap.release()
                self._cap = cap
                self.info["reopened"] += 1
        self._stop.wait(min(1.0, 0.01 * 2 ** min(failures, 7)))
        return True

    def _run(self) -> None:
        seq = 0
        failures = 0
        while not self._stop.is_set():
            if not self._cap.grab():
                failures += 1
                if not self._failed(failures):
                    break
                continue
            t = self._clock()
            ok, img = self._cap.retrieve()
            if not ok or img is None:
                failures += 1
                if not self._failed(failures):
                    break
                continue
            failures = 0
            with self._cond:
                if self._latest is not None and self._latest.seq > self._returned_seq:
                    self.info["dropped"] += 1
                self._latest = Frame(img, t, seq)
                self.info["grabbed"] += 1
                self._cond.notify_all()
            seq += 1
        with self._cond:
            self._ended = True
            self._cond.notify_all()

    def read(self, timeout: float | None = 2.0) -> Frame | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._latest is None or self._latest.seq <= self._returned_seq:
                if self._ended:
                    return None
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining)
            self._returned_seq = self._latest.seq
            return self._latest

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._cap.release()


def open_v4l2(device: str | int, *, width: int, height: int, fps: float,
              fourcc: str = "MJPG", exposure: float | None = None) -> LatestFrameGrabber:
    """Open a V4L2 camera: MJPG first, then size and rate (drivers pick modes by format), read
    the values back into info (drivers silently substitute), start the newest-frame thread."""
    dev = int(device) if str(device).isdigit() else str(device)

    def opened() -> "cv2.VideoCapture | None":
        cap = cv2.VideoCapture(dev, cv2.CAP_V4L2)
        if not cap.isOpened():
            return None
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        cap.set(cv2.CAP_PROP_FPS, fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        cap.set(cv2.CAP_PROP_AUTOFOCUS, 0)           # K is only valid at a fixed focus
        if exposure is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)   # V4L2 menu value 1 = manual
            cap.set(cv2.CAP_PROP_EXPOSURE, exposure)
        return cap

    if isinstance(dev, str) and not Path(dev).exists():   # say so before OpenCV's own warning
        raise SourceError(f"camera {device!r}: cannot open it: no such device (is it plugged in? "
                          "`ls /dev/video*` lists the cameras)")
    cap = opened()
    if cap is None:
        raise SourceError(f"camera {device!r}: cannot open it with V4L2 (does the device exist, is it in use, "
                          "is the user in the 'video' group?)")
    code = int(cap.get(cv2.CAP_PROP_FOURCC))
    got = {"width": int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), "height": int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
           "fps": float(cap.get(cv2.CAP_PROP_FPS)),
           "fourcc": "".join(chr((code >> 8 * i) & 0xFF) for i in range(4)).strip("\0")}
    if (got["width"], got["height"]) != (width, height) or got["fourcc"] != fourcc:
        log.warning("camera %s: asked for %dx%d %s @ %.0f fps, driver gives %dx%d %s @ %.1f fps",
                    device, width, height, fourcc, fps, got["width"], got["height"], got["fourcc"], got["fps"])
    src = LatestFrameGrabber(cap, name=str(device), live=True, reopen=opened)
    src.info.update({"kind": "v4l2", "requested": {"width": width, "height": height, "fps": fps, "fourcc": fourcc},
                     **got})
    return src


class VideoFileSource(_Base):
    """Frames of a video file in order; capture time = media time (s from the file start)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise SourceError(f"video {str(self.path)!r}: file does not exist")
        self._cap = cv2.VideoCapture(str(self.path))
        if not self._cap.isOpened():
            raise SourceError(f"video {str(self.path)!r}: OpenCV cannot decode it")
        self._fps = self._cap.get(cv2.CAP_PROP_FPS) or 30.0
        self._seq = 0
        self.info = {"kind": "video", "path": str(self.path), "fps": self._fps,
                     "frames": int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT)),
                     "width": int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                     "height": int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))}

    def read(self, timeout: float | None = None) -> Frame | None:
        ok, img = self._cap.read()
        if not ok or img is None:
            return None
        t = self._cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
        if t <= 0 and self._seq > 0:
            t = self._seq / self._fps
        f = Frame(img, t, self._seq)
        self._seq += 1
        return f

    def close(self) -> None:
        self._cap.release()


class ImageFolderSource(_Base):
    """The images of a folder in name order (or one image file); capture time = index / fps
    (s). Unreadable files are logged, counted (info["unreadable"]) and skipped."""

    def __init__(self, path: str | Path, *, fps: float = 30.0) -> None:
        self.path = Path(path)
        if self.path.is_file():
            self.files = [self.path]
        elif not self.path.is_dir():
            raise SourceError(f"image folder {str(self.path)!r}: no such folder")
        else:
            self.files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise SourceError(f"image folder {str(self.path)!r}: no images ({', '.join(IMAGE_SUFFIXES)})")
        self.fps = fps
        self._k = 0
        self.info = {"kind": "images", "path": str(self.path), "frames": len(self.files), "fps": fps, "unreadable": 0}

    def read(self, timeout: float | None = None) -> Frame | None:
        while self._k < len(self.files):
            k = self._k
            self._k += 1
            img = read_image(self.files[k], strict=False)
            if img is None:
                self.info["unreadable"] += 1
                continue
            return Frame(img, k / self.fps, k)
        return None


def read_image(path: str | Path, *, strict: bool = True) -> np.ndarray | None:
    """An image file as BGR uint8. strict: raise SourceError saying why (missing, not an
    image); otherwise log and return None."""
    path = Path(path)
    why = None
    if not path.is_file():
        why = "file does not exist"
        img = None
    else:
        data = np.fromfile(str(path), dtype=np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
        if img is None:
            why = "not a readable image (empty, corrupt or unknown format)"
    if img is None:
        if strict:
            raise SourceError(f"image {str(path)!r}: {why}")
        log.warning("image %s: %s; skipped", path, why)
    return img


class SyntheticSource(_Base):
    """Frames from a SyntheticCamera. poses(t) gives the robots' true poses at time t
    (id → (x, y, θ)), or None when they are not known (read then gives no frame); fps paces real time when realtime is True (the loopback lab), else
    frames come as fast as they render with t advancing by 1/fps (tests, benchmarks).
    frames: stop after this many (None: never). grey: one-channel frames (the synthetic camera
    is a grey one; BGR copies of it only cost the tracker a conversion back)."""

    def __init__(self, camera, poses: Callable[[float], Mapping[str, Sequence[float]] | None], *, fps: float = 30.0,
                 realtime: bool = True, frames: int | None = None, clock: Callable[[], float] = time.monotonic,
                 grey: bool = False) -> None:
        self.camera, self.poses, self.fps, self.realtime = camera, poses, fps, realtime
        self.grey = grey
        self.frames, self._clock = frames, clock
        self._seq = 0
        self._t0 = clock()
        self._next = self._t0
        self.info = {"kind": "synthetic", "width": camera.width, "height": camera.height, "fps": fps}

    def read(self, timeout: float | None = None) -> Frame | None:
        if self.frames is not None and self._seq >= self.frames:
            return None
        if self.realtime:
            delay = self._next - self._clock()
            if delay > 0:
                time.sleep(delay)
            self._next = max(self._next + 1.0 / self.fps, self._clock() - 1.0 / self.fps)
            t = self._clock()
        else:
            t = self._t0 + self._seq / self.fps
        seen = self.poses(t)
        if seen is None:  # the world at t is not known: no frame, as from a camera that stalled
            return None
        img = self.camera.render(seen, grey=True) if self.grey else self.camera.render(seen)
        f = Frame(img, t, self._seq)
        self._seq += 1
        return f


def open_source(spec: str, *, width: int = 1280, height: int = 720, fps: float = 30.0,
                synthetic: Callable[[], FrameSource] | None = None,
                base_dir: str | Path | None = None) -> FrameSource:
    """A source from its lab-file spelling: "v4l2:/dev/video0" (or "v4l2:0"), a video file,
    an image folder, or "synthetic" (built by the `synthetic` factory the caller passes).
    base_dir: folder that relative file paths are relative to (the lab file's folder)."""
    if spec == "synthetic":
        if synthetic is None:
            raise SourceError("source 'synthetic': needs the simulator's poses; use SyntheticSource")
        return synthetic()
    if spec.startswith("v4l2:"):
        return open_v4l2(spec[5:], width=width, height=height, fps=fps)
    if spec.startswith("/dev/video"):
        return open_v4l2(spec, width=width, height=height, fps=fps)
    path = Path(spec).expanduser()
    if base_dir is not None and not path.is_absolute():
        path = Path(base_dir) / path
    if path.is_dir():
        return ImageFolderSource(path, fps=fps)
    if path.is_file():
        if path.suffix.lower() in IMAGE_SUFFIXES:
            return ImageFolderSource(path, fps=fps)
        return VideoFileSource(path)
    raise SourceError(f"source {spec!r}: not 'synthetic', 'v4l2:DEVICE', a video file or an image folder "
                      "(no such file or folder)")

