"""Pure floor geometry: marker conventions, plane homographies, height correction, robot
offsets, and the track rules (no images)."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from common.files.lab import RobotSection
from common.coverage.region import make_region
from services.tracker.floor import (
    CameraIntrinsics,
    apply_homography,
    camera_pose_looking_at,
    estimate_extrinsics,
    marker_corners_floor,
    marker_pose_from_plane_corners,
    marker_pose_from_robot,
    normalized_plane_homography_inv,
    pixels_to_plane,
    plane_homography,
    robot_pose_from_marker,
    undistort_normalized,
    wrap_angle,
)
from services.tracker.tracks import Measurement, RobotTracks

angles = st.floats(-10, 10, allow_nan=False)
coords = st.floats(-2, 2, allow_nan=False)


def test_marker_corner_order_and_axes():
    c = marker_corners_floor(1.0, 2.0, 0.0, 0.2)
    assert np.allclose(c, [[0.9, 2.1], [1.1, 2.1], [1.1, 1.9], [0.9, 1.9]])   # TL, TR, BR, BL
    x, y, th, side = marker_pose_from_plane_corners(c)
    assert (x, y, th) == pytest.approx((1.0, 2.0, 0.0)) and side == pytest.approx(0.2)


@given(coords, coords, angles, st.floats(0.02, 0.5))
def test_marker_pose_round_trip(x, y, yaw, size):
    cx, cy, th, side = marker_pose_from_plane_corners(marker_corners_floor(x, y, yaw, size))
    assert (cx, cy, side) == pytest.approx((x, y, size), abs=1e-9)
    assert abs(math.remainder(th - yaw, 2 * math.pi)) < 1e-9 and -math.pi < th <= math.pi


@given(angles)
def test_wrap_angle_range(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi and abs(math.remainder(w - a, 2 * math.pi)) < 1e-9


def test_wrap_angle_minus_pi_is_pi():
    assert wrap_angle(-math.pi) == math.pi and wrap_angle(3 * math.pi) == pytest.approx(math.pi)


@given(coords, coords, angles, st.tuples(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2)), angles)
def test_robot_offset_and_yaw_invert(x, y, th, offset, yaw):
    mx, my, mth = marker_pose_from_robot(x, y, th, offset, yaw)
    rx, ry, rth = robot_pose_from_marker(mx, my, mth, offset, yaw)
    assert (rx, ry) == pytest.approx((x, y), abs=1e-9)
    assert abs(math.remainder(rth - th, 2 * math.pi)) < 1e-9


def test_offset_is_in_the_robot_body_frame():
    # heading +y, offset 0.1 m forward: the robot point is 0.1 m up the floor from the marker
    x, y, th = robot_pose_from_marker(0.0, 0.0, 0.0, (0.1, 0.0), math.pi / 2)
    assert (x, y, th) == pytest.approx((0.0, 0.1, math.pi / 2))


K = np.array([[820.0, 0, 639.5], [0, 820.0, 359.5], [0, 0, 1]])
INTR = CameraIntrinsics(K=K, dist=np.array([-0.06, 0.012, 0.0004, -0.0003, 0.0]), width=1280, height=720)
R, T = camera_pose_looking_at((0.0, 0.0), 2.3, pitch=math.radians(10), roll=math.radians(3), yaw=math.radians(4))


def _project(pts3, intr=INTR):
    rvec, _ = cv2.Rodrigues(R)
    return cv2.projectPoints(np.asarray(pts3, float), rvec, T, intr.K, intr.dist)[0].reshape(-1, 2)


def test_camera_pose_looking_at():
    C = -R.T @ T
    assert C[2] == pytest.approx(2.3)
    centre = _project([[0.0, 0.0, 0.0]], CameraIntrinsics(K=K, dist=np.zeros(5)))[0]
    assert centre == pytest.approx([639.5, 359.5], abs=1e-6)      # the optical axis hits the target


@given(st.floats(-1, 1), st.floats(-0.6, 0.6), st.floats(0, 0.3))
@settings(max_examples=50, deadline=None)
def test_plane_homography_matches_projection(x, y, h):
    px = apply_homography(plane_homography(K, R, T, h), np.array([[x, y]]))[0]
    assert px == pytest.approx(_project([[x, y, h]], CameraIntrinsics(K=K, dist=np.zeros(5)))[0], abs=1e-6)
    back = apply_homography(normalized_plane_homography_inv(R, T, h),
                            undistort_normalized(_project([[x, y, h]]), INTR))[0]
    assert back == pytest.approx([x, y], abs=1e-6)                # through the lens distortion too
    # the pipeline's one-call path (undistortion and plane mapping in one undistortPoints)
    one_call = pixels_to_plane(_project([[x, y, h]]), INTR, normalized_plane_homography_inv(R, T, h))[0]
    assert one_call == pytest.approx([x, y], abs=1e-6)


def test_floor_homography_misplaces_tall_markers_and_height_correction_fixes_it():
    """tracker-notes §2.3: p_floor = N + (p - N) Hc / (Hc - h)."""
    h, Hc = 0.15, 2.3
    C = -R.T @ T
    pts = np.array([[1.0, 0.5], [-1.0, -0.5], [0.3, -0.4]])
    px = _project(np.hstack([pts, np.full((3, 1), h)]))
    norm = undistort_normalized(px, INTR)
    on_floor = apply_homography(normalized_plane_homography_inv(R, T, 0.0), norm)
    on_plane = apply_homography(normalized_plane_homography_inv(R, T, h), norm)
    N = C[:2]
    assert np.allclose(on_floor, N + (pts - N) * Hc / (Hc - h), atol=1e-6)
    assert np.linalg.norm(on_floor - pts, axis=1).max() > 0.04
    assert np.allclose(on_plane, pts, atol=1e-6)


def test_extrinsics_from_reference_corners():
    refs = [marker_corners_floor(x, y, yaw, 0.15) for x, y, yaw in
            [(-1.1, -0.6, 0.0), (1.1, -0.6, 0.5), (1.1, 0.6, 0.0), (-1.1, 0.6, -1.0)]]
    obj = np.vstack([np.hstack([c, np.zeros((4, 1))]) for c in refs])
    img = _project(obj) + np.random.default_rng(0).normal(0, 0.2, (16, 2))
    ext = estimate_extrinsics(obj, img, INTR, 4)
    assert np.allclose(ext.camera_centre, -R.T @ T, atol=0.01)
    assert 0.05 < ext.residual_px < 0.5 and ext.n_references == 4


# -- tracks --------------------------------------------------------------------------------

ROBOTS = [RobotSection(id="a", marker=1), RobotSection(id="b", marker=2, uncertainty=0.05)]


def test_jump_gate_scales_with_time_and_speed():
    tr = RobotTracks(ROBOTS, max_speed=1.0, jump_margin=0.05, coast_time=0.3)
    tr.update(0.0, 0, [Measurement("a", 0.0, 0.0, 0.0)])
    assert tr.gate(Measurement("a", 0.14, 0.0, 0.0), 0.1) is None        # 0.1 s · 1 m/s + 0.05
    assert tr.gate(Measurement("a", 0.16, 0.0, 0.0), 0.1) == "jump"
    assert tr.gate(Measurement("a", 0.5, 0.0, 0.0), 0.5) is None         # track expired: re-acquire


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.floats(-0.05, 0.4), coords, coords, angles), min_size=2, max_size=8))
def test_jump_gate_is_the_tracks_prediction_against_max_speed_times_dt(steps):
    """The gate's jump rule, against the track's own prediction (_Track.predict) computed aside:
    rejected when the measurement is farther from it than max_speed · max(dt, 0) + jump_margin,
    unless the track has expired (coast_time). Each step's time is the last plus dt (m, rad)."""
    tr = RobotTracks(ROBOTS, max_speed=1.0, jump_margin=0.05, coast_time=0.3)
    t = 0.0
    for k, (dt, x, y, th) in enumerate(steps):
        t += dt
        m = Measurement("a", x, y, th)
        track = tr._tracks.get("a")
        expected = None
        if track is not None and not t - track.t > tr.coast_time:
            px, py, _ = track.predict(t)
            if math.hypot(x - px, y - py) > tr.max_speed * max(t - track.t, 0.0) + tr.jump_margin:
                expected = "jump"
        assert tr.gate(m, t) == expected
        tr.update(t, k, [m])


def test_outside_margin_uses_the_robots_uncertainty():
    region = make_region([[0, 0], [1, 0], [1, 1], [0, 1]])
    tr = RobotTracks(ROBOTS, region=region, outside_margin=0.02)
    assert tr.gate(Measurement("a", -0.05, 0.5, 0), 0.0) is None         # r = 0.032 + 0.02
    assert tr.gate(Measurement("a", -0.06, 0.5, 0), 0.0) == "outside"
    assert tr.gate(Measurement("b", -0.06, 0.5, 0), 0.0) is None         # r = 0.05 + 0.02


def test_prediction_is_constant_velocity_and_speed_capped():
    tr = RobotTracks(ROBOTS, max_speed=0.5, coast_time=1.0, velocity_smoothing=1.0, jump_margin=1.0)
    tr.update(0.0, 0, [Measurement("a", 0.0, 0.0, 0.0)])
    tr.update(0.1, 1, [Measurement("a", 0.04, 0.0, 0.1)])                # 0.4 m/s, 1 rad/s
    (p,) = tr.update(0.3, 2, [])
    assert p.predicted and p.x == pytest.approx(0.12) and p.theta == pytest.approx(0.3)
    tr.update(0.4, 3, [Measurement("a", 0.22, 0.0, 0.3)])               # 1 m/s measured: capped to 0.5
    (p,) = tr.update(0.6, 4, [])
    assert p.x == pytest.approx(0.22 + 0.5 * 0.2)


def test_best_quality_measurement_wins_and_unknown_ids_ignored():
    tr = RobotTracks(ROBOTS)
    out = tr.update(0.0, 0, [Measurement("a", 0.1, 0, 0, 0.4), Measurement("a", 0.2, 0, 0, 0.9),
                             Measurement("zz", 0, 0, 0)])
    assert [(p.robot_id, p.x) for p in out] == [("a", 0.2)]


def _scripted_frames():
    """Frames that exercise every branch of update: accept, jump and outside rejections,
    coasting, expiry (lost), re-acquisition, both robots at once."""
    a, b = "a", "b"
    return [(0.00, [Measurement(a, 0.0, 0.0, 0.0), Measurement(b, 0.5, 0.5, 1.0, 0.7)]),
            (0.05, [Measurement(a, 0.02, 0.0, 0.1)]),                        # b coasts
            (0.10, [Measurement(a, 0.9, 0.0, 0.1), Measurement(b, 0.5, 0.52, 1.1)]),   # a jumps: rejected
            (0.20, [Measurement(b, -3.0, 0.5, 1.0)]),                         # b outside: rejected
            (0.70, []),                                                      # both expire: lost
            (0.75, [Measurement(a, 0.3, 0.3, -3.0)]),                         # a re-acquired
            (0.80, [Measurement(a, 0.31, 0.3, 3.1), Measurement(b, 0.6, 0.6, 0.0)])]


def test_emit_gets_each_pose_in_order_and_the_tracks_end_up_the_same():
    """update(emit=...) hands over every pose as update returns them, in the same order, while the
    bookkeeping moved after the poses leaves the tracks and counters exactly as without emit."""
    region = make_region([[-1, -1], [1, -1], [1, 1], [-1, 1]])
    plain, emitting = (RobotTracks(ROBOTS, region=region, coast_time=0.3, max_speed=1.0) for _ in range(2))
    for k, (t, ms) in enumerate(_scripted_frames()):
        emitted = []
        expected = plain.update(t, k, ms)
        got = emitting.update(t, k, ms, emitted.append)
        assert got == expected == emitted
        assert emitting.last_rejected == plain.last_rejected
        assert emitting.counters_dict() == plain.counters_dict()
        assert {r: vars(tk) for r, tk in emitting._tracks.items()} == {r: vars(tk) for r, tk in plain._tracks.items()}
    c = plain.counters_dict()
    assert c["rejected_jump"] == 1 and c["rejected_outside"] == 1 and c["lost"] == 2 and c["reacquired"] == 2
    assert c["predicted"] >= 2


def test_emit_runs_before_the_frames_bookkeeping():
    """A pose is handed over before the track it came from is updated: the first robot's pose leaves
    while the tracks still hold the previous frame (nothing on the bus waits for the bookkeeping)."""
    tr = RobotTracks(ROBOTS, coast_time=1.0, jump_margin=1.0)
    tr.update(0.0, 0, [Measurement("a", 0.0, 0.0, 0.0), Measurement("b", 0.1, 0.0, 0.0)])
    seen = []
    tr.update(0.1, 1, [Measurement("a", 0.05, 0.0, 0.0), Measurement("b", 0.15, 0.0, 0.0)],
              lambda p: seen.append((p.robot_id, tr._tracks["a"].t, tr.counters.accepted)))
    assert seen == [("a", 0.0, 2), ("b", 0.0, 2)]
    assert tr._tracks["a"].t == 0.1 and tr.counters.accepted == 4


def test_update_each_asks_for_each_robots_measurements_after_the_previous_pose_left():
    """update_each calls measurements_of once per robot in lab order, the next robot only after the
    previous one's pose went to emit, and ends with the same poses, rejections, counters and tracks
    as update given every measurement at once, in any order."""
    region = make_region([[-1, -1], [1, -1], [1, 1], [-1, 1]])
    eager, lazy = (RobotTracks(ROBOTS, region=region, coast_time=0.3, max_speed=1.0) for _ in range(2))
    rng = np.random.default_rng(16)
    for k, (t, ms) in enumerate(_scripted_frames()):
        ms = ms + [m._replace(x=m.x + 0.001, quality=0.5) for m in ms[:1]]  # a worse duplicate of one
        shuffled = [ms[i] for i in rng.permutation(len(ms))]
        expected = eager.update(t, k, shuffled)
        events = []

        def measurements_of(rid):
            events.append(("asked", rid))
            return [m for m in ms if m.robot_id == rid]
        got = lazy.update_each(t, k, measurements_of, lambda p: events.append(("pose", p.robot_id)))
        assert got == expected
        order = [r.id for r in ROBOTS]
        assert [rid for what, rid in events if what == "asked"] == order
        for what, rid in events:  # nothing of a later robot is asked for before an earlier one's pose
            if what == "pose":
                assert events.index(("asked", rid)) < events.index(("pose", rid))
                later = order[order.index(rid) + 1:]
                assert all(events.index(("asked", r)) > events.index(("pose", rid)) for r in later)
        assert lazy.last_rejected == eager.last_rejected
        assert lazy.counters_dict() == eager.counters_dict()
        assert {r: vars(tk) for r, tk in lazy._tracks.items()} == {r: vars(tk) for r, tk in eager._tracks.items()}
