"""Synthetic overhead camera: what CI and the loopback lab see instead of a webcam.

It renders the lab's reference markers (flat on the floor) and each robot as a chassis box
whose top, at the lab's marker_height, carries its marker with a white quiet zone. The image
goes through a pinhole camera with lens distortion, then uneven light, vignetting, blur,
sensor noise and JPEG (like a MJPG webcam).

How it stays fast (it runs at camera rate on a small machine):
- the floor, its texture and the reference markers are rendered once into a background;
- each robot is drawn per frame only inside its own region of interest, supersampled there
  (4x by default) with warpPerspective through the homography of its top plane, then reduced
  with INTER_AREA, which gives anti-aliased, sub-pixel-exact edges;
- the lens distortion is one remap with maps computed once (fixed-point);
- noise comes from a precomputed bank shifted per frame.

Pixel convention: OpenCV's, pixel centres at integers; on a canvas supersampled by s an
ideal-image point u maps to (u + 0.5) s - 0.5.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import cv2
import numpy as np

from common.files.lab import LabConfig, RobotSection
from services.tracker.cvcompat import marker_image, predefined_dictionary, undistort_points
from services.tracker.floor import (
    CameraIntrinsics,
    CalibrationError,
    UNDISTORT_CRITERIA,
    camera_pose_looking_at,
    load_intrinsics,
    marker_pose_from_robot,
    plane_homography,
    write_intrinsics,
)

# A USB webcam's horizontal field of view and a mild barrel distortion (k1, k2, p1, p2, k3).
DEFAULT_HFOV = math.radians(76.0)
DEFAULT_DISTORTION = (-0.06, 0.012, 0.0004, -0.0003, 0.0)
DEFAULT_CAMERA_HEIGHT = 2.3      # m above the floor
DEFAULT_PITCH = math.radians(10.0)
DEFAULT_ROLL = math.radians(3.0)
DEFAULT_YAW = math.radians(4.0)
CHASSIS_SIZE = 0.20              # m, side of the square robot body (an AmigoBot is ~0.28 x 0.33)
TEXTURE_CELL_PX = 24             # texture pixels per marker cell


def default_intrinsics(width: int, height: int, *, hfov: float = DEFAULT_HFOV,
                       distortion: Sequence[float] = DEFAULT_DISTORTION) -> CameraIntrinsics:
    """Square-pixel pinhole intrinsics with the given horizontal field of view (rad)."""
    f = 0.5 * width / math.tan(hfov / 2)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    return CameraIntrinsics(K=K, dist=np.array(distortion, dtype=np.float64), width=width, height=height)


def _scene_points(lab: LabConfig) -> np.ndarray:
    """Floor points (m) the camera must see: reference corners, region vertices, initial poses."""
    pts: list[Sequence[float]] = []
    for ref in lab.tracker.reference:
        s = ref.size * 0.75  # a little beyond the corners at any yaw
        pts += [(ref.position[0] + dx, ref.position[1] + dy) for dx in (-s, s) for dy in (-s, s)]
    if lab.region is not None:
        pts += list(lab.region.vertices)
    pts += [p[:2] for p in lab.sim.initial_poses.values()]
    return np.array(pts, dtype=np.float64) if pts else np.zeros((1, 2))


def default_camera_pose(lab: LabConfig, intr: CameraIntrinsics, width: int, height: int,
                        *, margin_px: float = 12.0) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a camera about 2.3 m up, tilted 10° with a few degrees of roll and yaw, aimed
    at the scene centre; raised in 0.1 m steps until every scene point is in the image."""
    pts = _scene_points(lab)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = tuple((lo + hi) / 2)
    obj = np.hstack([pts, np.full((len(pts), 1), lab.tracker.marker_height)])
    obj = np.vstack([obj, np.hstack([pts, np.zeros((len(pts), 1))])])
    for k in range(60):
        R, t = camera_pose_looking_at(centre, DEFAULT_CAMERA_HEIGHT + 0.1 * k, pitch=DEFAULT_PITCH,
                                      roll=DEFAULT_ROLL, yaw=DEFAULT_YAW)
        rvec, _ = cv2.Rodrigues(R)
        px, _ = cv2.projectPoints(obj, rvec, t, intr.K, intr.dist)
        px = px.reshape(-1, 2)
        if (px.min(axis=0) >= margin_px).all() and (px[:, 0].max() <= width - 1 - margin_px) \
                and (px[:, 1].max() <= height - 1 - margin_px):
            return R, t
    raise ValueError(f"synthetic camera: the scene (span {np.ptp(pts, axis=0).tolist()} m) does not fit "
                     f"a {width}x{height} image even from {DEFAULT_CAMERA_HEIGHT + 5.9:.1f} m")


def _marker_texture(dictionary, marker_id: int, cell_px: int = TEXTURE_CELL_PX) -> np.ndarray:
    """Marker as printed with a one-cell white quiet zone; uint8, (n+2) cells square."""
    cells = dictionary.markerSize + 2                       # data bits plus the black border
    img = marker_image(dictionary, marker_id, cells * cell_px, border_bits=1)
    return cv2.copyMakeBorder(img, cell_px, cell_px, cell_px, cell_px, cv2.BORDER_CONSTANT, value=255)


def _texture_to_plane(tex_px: int, side_m: float) -> np.ndarray:
    """3x3: texture pixel (u, v) → marker-local plane point (a, b) m, texture centred on the
    marker, rows going towards -b (the printed top edge is row 0)."""
    k = side_m / tex_px
    half = side_m / 2
    return np.array([[k, 0, 0.5 * k - half], [0, -k, half - 0.5 * k], [0, 0, 1.0]])


def _pose_matrix(x: float, y: float, theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, x], [s, c, y], [0, 0, 1.0]])


@dataclass
class _Patch:
    """One planar patch to draw: a marker texture on the plane z = height at a floor pose."""
    texture: np.ndarray
    side_m: float            # physical side of the whole texture (m)
    pose: tuple[float, float, float]
    height: float


class SyntheticCamera:
    """A rendered overhead webcam for a lab file.

    lab: the lab (tracker.dictionary, marker_size, marker_height, reference markers, robots).
    width, height: image size (px); default the calibration's size, else the lab's
        tracker.width/height.
    intrinsics: camera model; default the lab's tracker.camera file if it exists, else a 76°
        HFOV pinhole with mild barrel distortion.
    camera_pose: (R, t) floor → camera; default `default_camera_pose`.
    seed: makes the texture, lighting and per-frame noise reproducible.
    blur_sigma, noise_sigma (DN), jpeg_quality (None for no JPEG), gain_range, supersample.
    """

    def __init__(self, lab: LabConfig, *, width: int | None = None, height: int | None = None,
                 seed: int = 0, camera_pose: tuple[np.ndarray, np.ndarray] | None = None,
                 intrinsics: CameraIntrinsics | None = None,
                 blur_sigma: tuple[float, float] = (0.5, 0.9), noise_sigma: float = 3.0,
                 jpeg_quality: int | None = 85, gain_range: tuple[float, float] = (0.85, 1.1),
                 supersample: int = 4, chassis_size: float = CHASSIS_SIZE) -> None:
        self.lab = lab
        if intrinsics is None:
            intrinsics = self._lab_intrinsics(lab)
        # the size: asked for, else the calibration's (the camera is what it is), else the lab's
        calibrated = (intrinsics.width, intrinsics.height) if intrinsics and intrinsics.width else (None, None)
        self.width = int(width or calibrated[0] or lab.tracker.width)
        self.height = int(height or calibrated[1] or lab.tracker.height)
        if intrinsics is None:
            intrinsics = default_intrinsics(self.width, self.height)
        if intrinsics.width not in (None, self.width) or intrinsics.height not in (None, self.height):
            raise CalibrationError(
                f"synthetic camera: calibration is for {intrinsics.width}x{intrinsics.height} px "
                f"but frames are {self.width}x{self.height}")
        self._intr = CameraIntrinsics(K=intrinsics.K, dist=intrinsics.dist, width=self.width, height=self.height)
        self.R, self.t = camera_pose if camera_pose is not None else default_camera_pose(
            lab, self._intr, self.width, self.height)
        self.R, self.t = np.asarray(self.R, float), np.asarray(self.t, float).ravel()
        self.rng = np.random.default_rng(seed)
        self.blur_sigma, self.noise_sigma = blur_sigma, noise_sigma
        self.jpeg_quality, self.gain_range = jpeg_quality, gain_range
        self.ss = int(supersample)
        self.chassis_size = chassis_size
        self.dictionary = predefined_dictionary(lab.tracker.dictionary)
        self._robots: dict[str, RobotSection] = {r.id: r for r in lab.robots}
        self._textures: dict[int, np.ndarray] = {}
        self._build_distortion_maps()
        self._build_background()
        self._backgrounds: dict[frozenset, tuple[np.ndarray, np.ndarray]] = {}
        self.frames_rendered = 0

    # -- set-up ------------------------------------------------------------------------------

    @staticmethod
    def _lab_intrinsics(lab: LabConfig) -> CameraIntrinsics | None:
        if lab.tracker.camera is None:
            return None
        path = lab.resolve(lab.tracker.camera)
        return load_intrinsics(path) if path.is_file() else None

    @property
    def intrinsics(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, dist) of the rendered camera."""
        return self._intr.K.copy(), self._intr.dist.copy()

    @property
    def camera_centre(self) -> np.ndarray:
        """Camera centre in the floor frame (m)."""
        return -self.R.T @ self.t

    def write_calibration(self, path: str | Path) -> None:
        """Write the camera's true intrinsics as the FileStorage YAML the tracker reads."""
        write_intrinsics(path, self._intr)

    def _build_distortion_maps(self) -> None:
        """For each output (distorted) pixel, where it looks in the ideal pinhole image.
        The ideal image is padded so that every looked-up point lies inside it."""
        w, h = self.width, self.height
        u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        px = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        ideal = undistort_points(px, self._intr.K, self._intr.dist, None, self._intr.K,
                                 UNDISTORT_CRITERIA).reshape(h, w, 2)
        lo = np.floor(ideal.reshape(-1, 2).min(axis=0)) - 4
        hi = np.ceil(ideal.reshape(-1, 2).max(axis=0)) + 4
        self._pad = (int(-min(lo[0], 0)), int(-min(lo[1], 0)))
        self._ideal_size = (int(max(hi[0], w - 1)) + 1 + self._pad[0], int(max(hi[1], h - 1)) + 1 + self._pad[1])
        mx = (ideal[..., 0] + self._pad[0]).astype(np.float32)
        my = (ideal[..., 1] + self._pad[1]).astype(np.float32)
        self._map1, self._map2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        # K of the padded ideal image.
        self._K_ideal = self._intr.K.copy()
        self._K_ideal[0, 2] += self._pad[0]
        self._K_ideal[1, 2] += self._pad[1]

    def _build_background(self) -> None:
        iw, ih = self._ideal_size
        rng = np.random.default_rng(self.rng.integers(1 << 31))
        # Floor: low-frequency blotches plus grain, around a mid-light grey.
        low = cv2.resize(rng.normal(0, 1, (ih // 40 + 2, iw // 40 + 2)).astype(np.float32), (iw, ih),
                         interpolation=cv2.INTER_CUBIC)
        grain = rng.normal(0, 1, (ih, iw)).astype(np.float32)
        floor = 165 + 12 * low + 4 * grain
        self._floor_albedo = np.clip(floor, 0, 255).astype(np.uint8)
        # Light: a linear gradient of ±20 % across the image and vignetting (-35 % at the corners).
        yy, xx = np.mgrid[0:ih, 0:iw].astype(np.float32)
        ang = rng.uniform(0, 2 * math.pi)
        cx, cy = self._K_ideal[0, 2], self._K_ideal[1, 2]
        diag = math.hypot(self.width / 2, self.height / 2)
        grad = 1.0 + 0.20 * (((xx - cx) * math.cos(ang) + (yy - cy) * math.sin(ang)) / diag)
        rr = ((xx - cx) ** 2 + (yy - cy) ** 2) / diag**2
        self._light = (grad * (1.0 - 0.35 * rr)).astype(np.float32)

    def _background(self, hidden: frozenset) -> tuple[np.ndarray, np.ndarray]:
        """(albedo, lit) ideal images of the floor with the visible reference markers."""
        if hidden not in self._backgrounds:
            albedo = self._floor_albedo.copy()
            for ref in self.lab.tracker.reference:
                if ref.id in hidden:
                    continue
                tex = self._texture(ref.id)
                side = ref.size * (self.dictionary.markerSize + 4) / (self.dictionary.markerSize + 2)
                self._draw_patches(albedo, [_Patch(tex, side, (ref.position[0], ref.position[1], ref.yaw), 0.0)],
                                   boxes=())
            lit = cv2.multiply(albedo.astype(np.float32), self._light).clip(0, 255).astype(np.uint8)
            self._backgrounds[hidden] = (albedo, lit)
        return self._backgrounds[hidden]

    def _texture(self, marker_id: int) -> np.ndarray:
        if marker_id not in self._textures:
            self._textures[marker_id] = _marker_texture(self.dictionary, marker_id)
        return self._textures[marker_id]

    # -- drawing -----------------------------------------------------------------------------

    def _project_ideal(self, pts3: np.ndarray) -> np.ndarray:
        """(N, 3) floor points → (N, 2) pixels of the padded ideal (undistorted) image."""
        cam = pts3 @ self.R.T + self.t
        p = cam @ self._K_ideal.T
        return p[:, :2] / p[:, 2:3]

    def _draw_patches(self, albedo: np.ndarray, patches: list[_Patch],
                      boxes: Iterable[tuple[np.ndarray, float]]) -> tuple[int, int, int, int] | None:
        """Draw chassis boxes (floor corners (4, 2), height m) and then patches into one
        supersampled ROI of `albedo`; returns the ROI (x0, y0, x1, y1) or None if off-image."""
        boxes = list(boxes)
        outline = []
        for corners, h in boxes:
            outline.append(self._project_ideal(np.hstack([corners, np.zeros((4, 1))])))
            outline.append(self._project_ideal(np.hstack([corners, np.full((4, 1), h)])))
        for p in patches:
            half = p.side_m / 2 * math.sqrt(2)
            ring = np.array([[p.pose[0] + dx, p.pose[1] + dy, p.height] for dx in (-half, half) for dy in (-half, half)])
            outline.append(self._project_ideal(ring))
        pts = np.vstack(outline)
        ih, iw = albedo.shape
        x0, y0 = np.floor(pts.min(axis=0)).astype(int) - 2
        x1, y1 = np.ceil(pts.max(axis=0)).astype(int) + 3
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, iw), min(y1, ih)
        if x1 <= x0 or y1 <= y0:
            return None
        s = self.ss
        roi = albedo[y0:y1, x0:x1]
        canvas = cv2.resize(roi, ((x1 - x0) * s, (y1 - y0) * s), interpolation=cv2.INTER_NEAREST)
        # ideal pixel → canvas pixel, respecting pixel centres
        A = np.array([[s, 0, s * (0.5 - x0) - 0.5], [0, s, s * (0.5 - y0) - 0.5], [0, 0, 1.0]])
        shift = 4
        for corners, h in boxes:
            bottom = self._project_ideal(np.hstack([corners, np.zeros((4, 1))]))
            top = self._project_ideal(np.hstack([corners, np.full((4, 1), h)]))
            both = np.vstack([bottom, top]) @ A[:2, :2].T + A[:2, 2]
            hull = cv2.convexHull(np.round(both * (1 << shift)).astype(np.int32))
            cv2.fillConvexPoly(canvas, hull, 55, cv2.LINE_8, shift)         # dark sides
            top_c = top @ A[:2, :2].T + A[:2, 2]
            cv2.fillConvexPoly(canvas, np.round(top_c * (1 << shift)).astype(np.int32), 125, cv2.LINE_8, shift)
        for p in patches:
            H = plane_homography(self._K_ideal, self.R, self.t, p.height)
            M = A @ H @ _pose_matrix(*p.pose) @ _texture_to_plane(p.texture.shape[0], p.side_m)
            # warp only into the patch's own bounding box on the canvas (the costly step)
            n = p.texture.shape[0]
            quad = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]]) @ M[:2, :2].T + M[:2, 2]
            quad = quad / (np.array([[-0.5, -0.5, 1], [n - 0.5, -0.5, 1], [n - 0.5, n - 0.5, 1],
                                     [-0.5, n - 0.5, 1]]) @ M[2])[:, None]
            bx0, by0 = np.maximum(np.floor(quad.min(axis=0)).astype(int) - 1, 0)
            bx1, by1 = np.minimum(np.ceil(quad.max(axis=0)).astype(int) + 2, canvas.shape[1::-1])
            if bx1 <= bx0 or by1 <= by0:
                continue
            sub = canvas[by0:by1, bx0:bx1]
            Ms = np.array([[1, 0, -bx0], [0, 1, -by0], [0, 0, 1.0]]) @ M
            cv2.warpPerspective(p.texture, Ms, (bx1 - bx0, by1 - by0), dst=sub,
                                flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
        albedo[y0:y1, x0:x1] = cv2.resize(canvas, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        return x0, y0, x1, y1

    def _robot_items(self, robot_poses: Mapping[str, Sequence[float]]):
        items = []
        for rid, pose in robot_poses.items():
            robot = self._robots.get(rid)
            if robot is None:
                known = ", ".join(self._robots) or "none"
                raise ValueError(f"synthetic camera: robot {rid!r} is not in the lab's [[robots]] (known: {known})")
            x, y, theta = (float(v) for v in pose[:3])
            items.append((robot.marker, marker_pose_from_robot(x, y, theta, robot.offset, robot.yaw)))
        return items

    def render_ideal(self, robot_poses: Mapping[str, Sequence[float]] = {}, *,
                     hidden_references: Iterable[int] = (),
                     extra_markers: Iterable[tuple[int, float, float, float]] = ()) -> np.ndarray:
        """Lit, undistorted, noise-free grey image (padded ideal frame) of the scene."""
        albedo0, lit0 = self._background(frozenset(int(i) for i in hidden_references))
        albedo, lit = albedo0.copy(), lit0.copy()
        items = self._robot_items(robot_poses) + [(int(m), (float(x), float(y), float(th))) for m, x, y, th in extra_markers]
        C = self.camera_centre
        # far ones first, so a near box's side covers a far one (never the other way round)
        items.sort(key=lambda it: -math.hypot(it[1][0] - C[0], it[1][1] - C[1]))
        h = self.lab.tracker.marker_height
        ms = self.lab.tracker.marker_size
        n = self.dictionary.markerSize
        for marker_id, (mx, my, mth) in items:
            tex = self._texture(marker_id)
            side = ms * (n + 4) / (n + 2)
            box = _pose_matrix(mx, my, mth)
            half = self.chassis_size / 2
            corners = (np.array([[-half, -half, 1], [half, -half, 1], [half, half, 1], [-half, half, 1]]) @ box.T)[:, :2]
            boxes = [(corners, h)] if h > 0 else []
            roi = self._draw_patches(albedo, [_Patch(tex, side, (mx, my, mth), h)], boxes)
            if roi is not None:
                x0, y0, x1, y1 = roi
                lit[y0:y1, x0:x1] = cv2.multiply(albedo[y0:y1, x0:x1].astype(np.float32),
                                                 self._light[y0:y1, x0:x1]).clip(0, 255).astype(np.uint8)
        return lit

    def _noise_bank(self) -> np.ndarray:
        if not hasattr(self, "_noise"):
            self._noise = np.round(self.rng.normal(0, self.noise_sigma, (2 * self.height, self.width))).astype(np.int16)
        return self._noise

    def render_gray(self, robot_poses: Mapping[str, Sequence[float]] = {}, **kw) -> np.ndarray:
        """Camera-side grey frame before JPEG: distortion, gain, blur and noise applied."""
        lit = self.render_ideal(robot_poses, **kw)
        gain = float(self.rng.uniform(*self.gain_range))
        if gain != 1.0:
            lit = cv2.convertScaleAbs(lit, alpha=gain)
        img = cv2.remap(lit, self._map1, self._map2, cv2.INTER_LINEAR)
        sigma = float(self.rng.uniform(*self.blur_sigma))
        if sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), sigma)
        if self.noise_sigma > 0:
            bank = self._noise_bank()
            o = int(self.rng.integers(0, self.height))
            img = cv2.add(img, bank[o:o + self.height], dtype=cv2.CV_8U)
        self.frames_rendered += 1
        return img

    def render_jpeg(self, robot_poses: Mapping[str, Sequence[float]] = {}, **kw) -> bytes:
        """The frame as the camera sends it (MJPG-like JPEG bytes)."""
        img = self.render_gray(robot_poses, **kw)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality or 95)])
        if not ok:
            raise RuntimeError("synthetic camera: JPEG encoding failed")
        return buf.tobytes()

    def render(self, robot_poses: Mapping[str, Sequence[float]] = {}, *, grey: bool = False, **kw) -> np.ndarray:
        """BGR frame with each robot (id → (x, y, θ) floor frame, m, rad) and the references;
        with grey=True the same frame as one channel (the camera is a grey one: its JPEG decoded
        straight to grey, no colour planes that the tracker would only convert back).

        Keyword options: hidden_references (ids left out, as if occluded), extra_markers
        ((marker_id, x, y, θ) of loose markers on robot tops)."""
        if self.jpeg_quality is None:
            img = self.render_gray(robot_poses, **kw)
            return img if grey else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        buf = np.frombuffer(self.render_jpeg(robot_poses, **kw), np.uint8)
        return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)


def _free_ids(used: set[int], n: int, limit: int) -> list[int]:
    out = [i for i in range(limit) if i not in used][:n]
    if len(out) < n:
        raise ValueError(f"not enough free marker ids for {n} reference markers in a {limit}-id dictionary")
    return out


def default_sim_tracker_setup(region_vertices: Sequence[Sequence[float]], robots: Sequence[RobotSection | Mapping],
                              out_dir: str | Path, *, width: int = 1280, height: int = 720,
                              marker_size: float = 0.10, marker_height: float = 0.15,
                              reference_size: float = 0.15, dictionary: str = "DICT_4X4_50",
                              margin: float = 0.25) -> tuple[dict, Path]:
    """A [tracker] section and a camera calibration for the loopback lab.

    Four reference markers level with the region's bounding-box corners and margin m outside
    it along the image's long side, ids the robots do not use; the synthetic camera's calibration is written to out_dir/camera.yaml.
    The camera itself is the SyntheticCamera default: about 2.3 m up, tilted, aimed at the
    scene centre (raised until everything is in view)."""
    from common.files.lab import parse_lab

    v = np.asarray(region_vertices, dtype=float)
    lo, hi = v.min(axis=0), v.max(axis=0)
    # beside the region along the image's long side, level with its bounding box corners: the
    # camera then needs no extra height for them (a 1.6 m region stays in view from ~2.3 m)
    along = 0 if width >= height else 1
    lo[along] -= margin
    hi[along] += margin
    used = {int(r["marker"] if isinstance(r, Mapping) else r.marker) for r in robots}
    ids = _free_ids(used, 4, len(predefined_dictionary(dictionary).bytesList))
    corners = [(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    camera_path = (out_dir / "camera.yaml").resolve()
    tracker = {
        "dictionary": dictionary, "camera": str(camera_path), "marker_size": marker_size,
        "marker_height": marker_height, "source": "synthetic", "width": width, "height": height,
        "reference": [{"id": i, "position": [float(x), float(y)], "size": reference_size, "yaw": 0.0}
                      for i, (x, y) in zip(ids, corners)],
    }
    intr = default_intrinsics(width, height)
    write_intrinsics(camera_path, intr)
    # Check that the whole scene is in view (raises with the reason if not).
    robot_dicts = [dict(r) if isinstance(r, Mapping) else r.model_dump() for r in robots]
    lab = parse_lab({"region": {"vertices": [list(map(float, p)) for p in v]}, "robots": robot_dicts,
                     "tracker": tracker}, source="default_sim_tracker_setup")
    default_camera_pose(lab, intr, width, height)
    return tracker, camera_path


# -- scenes for tests, benchmarks and `tracker render` -------------------------------------

NOTES_REGION = [[-1.1, -0.6], [1.1, -0.6], [1.1, 0.6], [-1.1, 0.6]]   # 2.2 x 1.2 m, as in the tracker notes


def synthetic_lab(out_dir: str | Path, *, n_robots: int = 8, width: int = 1280, height: int = 720,
                  marker_size: float = 0.10, marker_height: float = 0.15,
                  region: Sequence[Sequence[float]] = NOTES_REGION, margin: float = 0.0,
                  first_marker: int = 10, **tracker: object) -> LabConfig:
    """A lab with robots r0..r{n-1} (markers first_marker...), the region, reference markers
    at the region's corners (margin m outside) and a camera.yaml in out_dir. Extra keyword
    arguments go into [tracker] (e.g. corner_refinement="contour")."""
    from common.files.lab import parse_lab

    robots = [{"id": f"r{i}", "marker": first_marker + i} for i in range(n_robots)]
    tr, _ = default_sim_tracker_setup(region, robots, out_dir, width=width, height=height,
                                      marker_size=marker_size, marker_height=marker_height, margin=margin)
    tr.update(tracker)
    return parse_lab({"region": {"vertices": [list(p) for p in region]}, "robots": robots, "tracker": tr},
                     source="synthetic_lab", base_dir=out_dir)


def random_robot_poses(robot_ids: Sequence[str], bounds: tuple[float, float, float, float],
                       rng: np.random.Generator, *, min_separation: float = 0.32,
                       inset: float = 0.1) -> dict[str, tuple[float, float, float]]:
    """Uniform random poses (m, m, rad) inside bounds (xmin, ymin, xmax, ymax) shrunk by
    inset, robots at least min_separation apart (chassis must not overlap)."""
    x0, y0, x1, y1 = bounds[0] + inset, bounds[1] + inset, bounds[2] - inset, bounds[3] - inset
    for _ in range(100):
        poses: dict[str, tuple[float, float, float]] = {}
        for rid in robot_ids:
            for _ in range(200):
                p = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)), float(rng.uniform(-math.pi, math.pi)))
                if all(math.hypot(p[0] - q[0], p[1] - q[1]) >= min_separation for q in poses.values()):
                    poses[rid] = p
                    break
            else:
                break
        if len(poses) == len(robot_ids):
            return poses
    raise ValueError(f"cannot place {len(robot_ids)} robots {min_separation} m apart in {bounds}")
