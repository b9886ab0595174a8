"""The view's parts without a lab: the pure mapping to Foxglove messages, the tracker's frame
tap (bounded, drops instead of waiting), and a LiveView fed garbage (never dies), checked
through a real Foxglove WebSocket client."""
from __future__ import annotations

import asyncio
import json
import threading
import time

import cv2
import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from common.wire.messages import (MAX_FRAME_JPEG_BYTES, CameraFrame, CoverageSnapshot, MarkerDetection, PolygonRings,
                             RobotCell, RobotPose, Target, WheelCommand, encode, encoding_of)
from foxglove_helpers import collect, protobuf_class
from services.tracker.frames import FrameTap, encode_jpeg, scaled_intrinsics
from services.view.codec import encode_view, schema_of
from services.view.scene import SceneBuilder, camera_messages, circle, triangles

T0 = 1_797_000_000_000_000_000  # ns, 2026-12: stamps must lie in the wire's window (common.wire.messages)
INFO = {"region": [[-1, -1], [1, -1], [1, 1], [-1, 1]], "scheme": "awgv",
        "robots": [{"id": "r1", "sensing_radius": 0.3, "uncertainty": 0.03},
                   {"id": "r2", "sensing_radius": 0.3, "uncertainty": 0.03}]}
CELL1 = [PolygonRings(exterior=[(-1, -1), (0, -1), (0, 1), (-1, 1)])]
CELL2 = [PolygonRings(exterior=[(0, -1), (1, -1), (1, 1), (0, 1)], holes=[[(0.4, -0.1), (0.6, -0.1), (0.6, 0.1)]])]


def test_triangles_and_circle_are_the_per_point_construction():
    """The recorder's /floor is derived per coverage snapshot, so triangles() and circle() take
    the fast paths (one get_coordinates call, a cached unit circle); they must give the very
    floats, in the same order, that shapely's per-triangle coords and cos/sin per point give."""
    import math

    import shapely

    pieces = CELL2 + [PolygonRings(exterior=[(-0.9, 0.2), (-0.3, 0.25), (-0.35, 0.8), (-0.7, 0.9), (-0.95, 0.6)])]
    want = []
    for piece in pieces:
        poly = Polygon(piece.exterior, piece.holes)
        for tri in shapely.get_parts(shapely.constrained_delaunay_triangles(poly)):
            want.extend((float(x), float(y)) for x, y in list(tri.exterior.coords)[:3])
    got = triangles(pieces)
    assert len(want) > 12 and got == want
    assert all(type(v) is float for xy in got for v in xy)
    for n in (24, 72):
        assert circle(0.3, -0.7, 0.45, n) == [(0.3 + 0.45 * math.cos(2 * math.pi * k / n),
                                              -0.7 + 0.45 * math.sin(2 * math.pi * k / n)) for k in range(n)]


def decoded(message):
    """Encode a view message and decode it again with its own schema, as a Foxglove client would."""
    s = schema_of(message)
    if s.message_encoding == "json":
        return json.loads(encode_view(message))
    return protobuf_class(s.name, s.data).FromString(encode_view(message))


def snapshot(held_r2: bool = False) -> CoverageSnapshot:
    return CoverageSnapshot(stamp=T0 + 2_000_000_000, seq=3, scheme="awgv", H=0.5, Hr=40.0, Ha=90.0, step_duration=0.01,
                            plan_round=4, robots=[RobotCell(robot="r1", cell=CELL1, x=-0.5, y=0.0, guaranteed_radius=0.27),
                                                  RobotCell(robot="r2", cell=CELL2, x=0.5, y=0.5, guaranteed_radius=0.27,
                                                            held=held_r2, held_because="stale_pose" if held_r2 else None)])


def test_a_planner_step_becomes_the_floor_scene_and_the_coverage_row():
    b = SceneBuilder(INFO)
    for k in range(5):  # poses along a line: a trail
        b.feed("", RobotPose(stamp=T0 + 1_000_000_000 + k * 100_000_000, seq=k, robot="r1", x=-0.5 + 0.02 * k, y=0.0,
                             theta=0.1, uncertainty=0.03, marker=10), T0 + 1_000_000_000 + k * 100_000_000)
    b.feed("", Target(stamp=T0, seq=1, robot="r1", x=-0.4, y=0.2, valid_until=T0 + 5), T0)
    b.feed("", WheelCommand(stamp=T0, robot="r2", v=0, omega=0, left=0, right=0, reason="stale_pose"), T0)
    out = dict(b.feed("", snapshot(held_r2=True), T0 + 2_000_000_000))
    floor = decoded(out["/floor"])
    ents = {e.id: e for e in floor.entities}
    assert {"region", "robot/r1", "robot/r2", "body/r1"} <= set(ents)
    r1, r2 = ents["robot/r1"], ents["robot/r2"]
    for e, pieces in ((r1, CELL1), (r2, CELL2)):
        pts = [(p.x, p.y) for p in e.triangles[0].points]
        area = sum(Polygon(pts[k:k + 3]).area for k in range(0, len(pts), 3))
        truth = Polygon(pieces[0].exterior, pieces[0].holes)
        assert area == pytest.approx(truth.area, rel=1e-9)  # the fill is the cell, hole left out
        assert all(truth.buffer(1e-9).covers(Point(pts[k])) for k in range(len(pts)))
    assert r2.triangles[0].color.a < 0.5 and r2.triangles[0].color.r == pytest.approx(0.6)  # held: grey
    assert "(held: stale_pose)" in r2.texts[0].text and "stopped: stale_pose" in r2.texts[0].text
    assert {m.key: m.value for m in r2.metadata}["held_because"] == "stale_pose"
    assert r1.texts[0].text == "r1"
    trail = [l for l in r1.lines if len(l.colors) == 5]
    assert trail and trail[0].colors[0].a < trail[0].colors[-1].a  # fading: oldest faint
    assert len(r1.spheres) == 1 and r1.spheres[0].pose.position.x == pytest.approx(-0.4)  # the target
    body = ents["body/r1"]
    assert body.frame_id == "robot/r1" and body.frame_locked and body.cylinders
    cov = out["/coverage"]
    assert (cov.Ha, cov.Hr, cov.plan_round) == (90.0, 40.0, 4)
    rows = {r.id: r for r in cov.robots}
    assert rows["r2"].held and rows["r2"].reason == "stale_pose" and rows["r1"].target_distance > 0


def test_poses_become_transforms_and_poses_in_the_floor_frame():
    b = SceneBuilder(INFO)
    out = b.feed("", RobotPose(stamp=T0 + 1_500_000_000, seq=1, robot="r2", x=0.25, y=-0.5, theta=np.pi / 2,
                               uncertainty=0.03, marker=11), 1_500_000_000)
    topics = dict(out)
    tf = decoded(topics["/tf"]).transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("floor", "robot/r2")
    assert (tf.translation.x, tf.translation.y) == (0.25, -0.5)
    assert tf.rotation.z == pytest.approx(np.sin(np.pi / 4)) and tf.rotation.w == pytest.approx(np.cos(np.pi / 4))
    assert tf.timestamp.seconds == T0 // 10**9 + 1 and tf.timestamp.nanos == 500_000_000
    pose = decoded(topics["/robots/r2/pose"])
    assert pose.frame_id == "floor" and pose.pose.position.x == 0.25


def test_a_camera_frame_becomes_image_annotations_and_calibration():
    K = [500.0, 0, 319.5, 0, 500.0, 179.5, 0, 0, 1.0]
    frame = CameraFrame(stamp=T0 + 7, seq=1, width=640, height=360, jpeg=b"\xff\xd8jpeg", K=K, D=[0.1, 0.01, 0, 0, 0],
                        markers=[MarkerDetection(id=10, corners=[(10, 10), (20, 10), (20, 20), (10, 20)], role="robot",
                                                 robot="r1"),
                                 MarkerDetection(id=1, corners=[(50, 50), (60, 50), (60, 60), (50, 60)], role="reference")])
    out = dict(camera_messages(frame))
    img = decoded(out["/camera/image"])
    assert img.format == "jpeg" and img.data == b"\xff\xd8jpeg" and img.frame_id == "camera"
    ann = decoded(out["/camera/markers"])
    assert [t.text for t in ann.texts] == ["r1 (10)", "1"]
    loop = ann.points[0]
    assert [(p.x, p.y) for p in loop.points] == [(10.5, 10.5), (20.5, 10.5), (20.5, 20.5), (10.5, 20.5)]
    assert ann.points[0].outline_color.g > ann.points[0].outline_color.r  # robots green
    cal = decoded(out["/camera/calibration"])
    assert list(cal.K) == K and (cal.width, cal.height) == (640, 360) and cal.distortion_model == "plumb_bob"


def test_scaled_intrinsics_keep_pixel_centres():
    K = np.array([[1000.0, 0, 639.5], [0, 1000.0, 359.5], [0, 0, 1]])
    K2 = scaled_intrinsics(K, 0.5)
    assert K2[0] == 500.0 and K2[2] == pytest.approx(319.5) and K2[5] == pytest.approx(179.5)


def test_frame_tap_is_bounded_and_drops_instead_of_waiting():
    rng = np.random.default_rng(1)
    noise = rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8)  # incompressible: the worst JPEG
    data = encode_jpeg(noise, 100)
    assert data is not None and len(data) <= MAX_FRAME_JPEG_BYTES
    frame = FrameTap(lambda f: None, rate=0, width=0, quality=100).frame(noise, T0, 1, None, None)
    assert len(encode(frame)) < (1 << 20)  # fits the bus's payload limit as JSON

    release = threading.Event()
    published = []

    def slow_publish(f):  # a bus that blocks: the tap must not pass the wait on to the frame loop
        release.wait(5)
        published.append(f)

    tap = FrameTap(slow_publish, rate=1000, width=320, quality=70)
    img = cv2.cvtColor(noise[:240, :320], cv2.COLOR_BGR2GRAY)
    try:
        t0 = time.perf_counter()
        for k in range(200):
            tap.offer(img, T0 + k, k, None)
            time.sleep(0.002)
        per_offer = (time.perf_counter() - t0) / 200 - 0.002
        assert per_offer < 0.002, per_offer  # the loop never waited for the encoder or the bus
        assert tap.counters["frames_dropped_busy"] > 150
    finally:
        release.set()
        time.sleep(0.2)
        tap.close()
    assert published and published[0].width == 320 and published[0].height == 240


def test_the_tracker_s_tap_encodes_a_frame_only_after_its_delay():
    """The tracker's tap (tap_for: TAP_DELAY) waits before it encodes the frame offered the moment
    its poses went out, so the JPEG's CPU does not compete with the bridges' commands; the offer
    itself still returns at once."""
    from services.tracker.frames import TAP_DELAY

    assert TAP_DELAY > 0
    published: list[float] = []
    tap = FrameTap(lambda f: published.append(time.monotonic()), rate=1000, width=320, quality=70, delay=0.08)
    try:
        t0 = time.monotonic()
        tap.offer(np.zeros((240, 320), np.uint8), T0, 1, None)
        assert time.monotonic() - t0 < 0.02
        deadline = time.monotonic() + 5
        while not published and time.monotonic() < deadline:
            time.sleep(0.005)
        assert published and published[0] - t0 >= 0.08
    finally:
        tap.close()


def test_live_view_survives_garbage_and_still_serves(tmp_path):
    from services.lab.labfile import free_port
    from services.view.server import LiveView, ViewError

    port = free_port()
    view = LiveView(INFO, port=port)
    try:
        with pytest.raises(ViewError, match="in use"):
            LiveView(INFO, port=port)
        key = "covfleet/t/robot/r1/pose"
        garbage = [(key, encoding_of(RobotPose), b"{not json"), (key, encoding_of(RobotPose), b'{"stamp": -1}'),
                   (key, "application/octet-stream", b"\x00\x01"), ("covfleet/t/planner/cells", encoding_of(CoverageSnapshot),
                                                                      b'{"stamp": 1, "robots": "x"}'),
                   ("/floor", "application/protobuf", b"\x08\x01"), ("not/a/covfleet/key", encoding_of(RobotPose), b"{}")]
        for k, e, p in garbage:
            view.feed(k, e, p)

        async def client():
            task = asyncio.create_task(collect(view.url, ["/floor", "/coverage"], want={"/floor": 1, "/coverage": 1},
                                               timeout=15))
            await asyncio.sleep(1.0)
            view.feed("covfleet/t/planner/cells", encoding_of(CoverageSnapshot), encode(snapshot()))
            return await task
        got = asyncio.run(client())
        assert view.counters["undecodable"] >= 2 and view._thread.is_alive()
        ids = {e.id for e in got["messages"]["/floor"][0].entities}
        assert {"region", "robot/r1", "robot/r2"} <= ids
        assert got["messages"]["/coverage"][0]["Ha"] == 90.0
        assert got["channels"]["covfleet/t/robot/r1/pose"]["schemaName"] == "RobotPose"  # garbage did not unmake it
    finally:
        view.close()


def test_a_simulated_run_carries_its_scenario_and_the_view_channels(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    repo = Path(__file__).resolve().parents[1]
    scenario = repo / "scenarios" / "lab_experiment.json"
    res = subprocess.run([sys.executable, "-m", "services.cli", "simulate", str(scenario), "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=300, cwd=repo)
    assert res.returncode == 0, res.stderr
    with open(tmp_path / "run.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        attachments = {a.name: bytes(a.data) for a in reader.iter_attachments()}
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        floors = [m for _, _, _, m in reader.iter_decoded_messages(topics=["/floor"])]
        snaps = [m for _, ch, m in reader.iter_messages(topics=["covfleet/sim/planner/cells"])]
    assert attachments == {scenario.name: scenario.read_bytes()}
    assert json.loads(metadata["covfleet.lab"]["json"])["scheme"] == "awgv"
    assert len(snaps) <= len(floors) <= len(snaps) + 1 and len(snaps) > 10  # a scene per step (+ the first poses)
    ids = {e.id for e in floors[-1].entities}
    assert {"region", "robot/r1", "robot/r2", "robot/r3"} <= ids


def test_the_camera_pose_and_calibration_put_the_floor_where_the_image_shows_it(tmp_path):
    """What Foxglove does with /tf (floor -> camera) and /camera/calibration: project floor points into
    the image. The reference markers' surveyed corners must land on the corners the tracker detected."""
    from services.lab.labfile import start_poses, write_sim_lab
    from services.tracker.detect import FloorTracker
    from services.tracker.floor import reference_corners
    from services.tracker.synthetic import SyntheticCamera

    _, lab = write_sim_lab(tmp_path, robots=3)
    cam = SyntheticCamera(lab)
    image = cam.render({r.id: p for r, p in zip(lab.robots, start_poses(3))})
    tracker = FloorTracker(lab)
    tap = FrameTap(lambda f: None, rate=0, width=640, quality=90, intrinsics=(tracker.intr.K, tracker.intr.dist),
                   roles={ref.id: ("reference", None) for ref in lab.tracker.reference})
    tracker.detector = tap.watch(tracker.detector)
    tracker.process(image, 0.0, 0)
    assert tracker.extrinsics is not None
    frame = tap.frame(image, T0, 0, tracker.extrinsics, tap._last_detection)
    out = dict(camera_messages(frame))
    tf = decoded(out["/tf"]).transforms[0]
    cal = decoded(out["/camera/calibration"])
    assert (tf.parent_frame_id, tf.child_frame_id) == ("floor", "camera")
    C = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
    qx, qy, qz, qw = tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w
    R_fc = np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
                     [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
                     [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]])
    assert C[2] > 1.5  # overhead
    R = R_fc.T
    rvec, _ = cv2.Rodrigues(R)
    K = np.array(cal.K).reshape(3, 3)
    detected = {m.id: np.array(m.corners) for m in frame.markers if m.role == "reference"}
    assert len(detected) == len(lab.tracker.reference)
    for ref in lab.tracker.reference:
        floor_pts = reference_corners(ref)  # (4, 3) m, same corner order as the detector's
        px, _ = cv2.projectPoints(np.asarray(floor_pts, dtype=float), rvec, -R @ C, K, np.array(cal.D))
        err = np.linalg.norm(px.reshape(4, 2) - detected[ref.id], axis=1)
        assert err.max() < 1.5, (ref.id, err)  # px of the 640-wide image


def test_the_recordings_lab_document_analyses_as_the_lab_file_does(tmp_path):
    """The covfleet.lab metadata a recording carries gives the same analysis context as its lab file
    (region, radii, gains, scheme, period, pose timeout and the acceptance rules)."""
    from services.lab.labfile import write_sim_lab
    from services.recorder.context import context_from_lab, context_from_metadata
    from services.view.labinfo import lab_info

    _, lab = write_sim_lab(tmp_path, robots=3)
    from_file = context_from_lab(lab)
    from_metadata = context_from_metadata(json.loads(json.dumps(lab_info(lab))))
    from_file.source = from_metadata.source = ""
    assert from_metadata == from_file


def test_an_anisotropic_pattern_is_drawn_in_the_robots_frame_at_its_heading():
    """The body entity is frame-locked to robot/<id> (which /tf turns to the robot's heading), so
    the pattern's body-frame outline is drawn there: an offset ellipse ahead of the axle."""
    info = {**INFO, "scheme": "anisotropic",
            "robots": [{"id": "r1", "sensing_radius": 0.5, "uncertainty": 0.0,
                        "pattern": {"kind": "ellipse", "a": 0.45, "b": 0.18, "offset": [0.3, 0.0]}},
                       {"id": "r2", "sensing_radius": 0.3, "uncertainty": 0.03}]}
    b = SceneBuilder(info)
    b.feed("", RobotPose(stamp=T0, seq=1, robot="r1", x=0.1, y=0.2, theta=1.0, uncertainty=0.0, marker=10), 10**9)
    b.feed("", RobotPose(stamp=T0, seq=1, robot="r2", x=0.5, y=0.2, theta=0.0, uncertainty=0.03, marker=11), 10**9)
    bodies = {e.id: e for e in decoded(b.floor(T0)).entities if e.id.startswith("body/")}
    r1 = bodies["body/r1"]
    assert r1.frame_id == "robot/r1" and r1.frame_locked
    (outline,) = r1.lines
    xs = np.array([p.x for p in outline.points])
    ys = np.array([p.y for p in outline.points])
    # body frame: the ellipse x in 0.3 ± 0.45, y in ± 0.18 (not rotated by the heading here)
    assert xs.min() == pytest.approx(-0.15, abs=1e-3) and xs.max() == pytest.approx(0.75, abs=1e-3)
    assert ys.max() == pytest.approx(0.18, abs=1e-3) and ys.min() == pytest.approx(-0.18, abs=1e-3)
    assert not bodies["body/r2"].lines  # a disk robot's circle is the floor entity's sensing circle


def lab_stream(lab: str = "t") -> list[tuple[str, object, int]]:
    """A lab's view traffic as the recorder's writer gets it (key, message, log time ns): three
    robots driving (poses at 15 Hz, a few predicted), the planner's AWGV cells at 10 Hz (one
    robot held for a while, one step with a holed cell), targets, commands whose reasons stop a
    robot and free it again, an e-stop engaged and released, and a robot the lab file does not
    list."""
    from common.coverage.disk.cells import awgv_cells
    from common.coverage.region import make_region
    from common.coverage.types import Agent
    from common.wire.keys import cells_key, cmd_key, estop_key, pose_key, target_key
    from common.wire.messages import EStop
    from common.wire.rings import polygon_rings

    region = make_region(INFO["region"])
    out = []
    t = T0
    for step in range(60):
        xy = {"r1": (-0.5 + 0.01 * step, -0.3 + 0.005 * step), "r2": (0.4, 0.5 - 0.012 * step),
              "r3": (0.2 * np.cos(step / 9), -0.6 + 0.1 * np.sin(step / 7))}
        for k in range(3):  # a camera frame every 1/15 s: a pose per robot
            t += 66_666_667
            for i, (rid, (x, y)) in enumerate(xy.items()):
                out.append((pose_key(lab, rid), RobotPose(stamp=t - 30_000_000, seq=3 * step + k, robot=rid,
                                                          x=x + 0.002 * k, y=y, theta=0.1 * step, uncertainty=0.03,
                                                          marker=10 + i, predicted=step % 11 == 5), t))
                reason = "stale_pose" if rid == "r2" and 20 <= step < 30 else "drive"
                out.append((cmd_key(lab, rid), WheelCommand(stamp=t, robot=rid, v=0.1, omega=0, left=10, right=10,
                                                            reason=reason), t + 1000))
            if step % 4 == 0 and k == 0:
                out.append((target_key(lab, "r1"), Target(stamp=t, seq=step, robot="r1", x=xy["r1"][0] + 0.2,
                                                          y=xy["r1"][1], valid_until=t + 10**9), t + 2000))
            if step == 50 and k == 0:
                out.append((pose_key(lab, "r9"), RobotPose(stamp=t, seq=1, robot="r9", x=0.0, y=0.0, theta=0.0,
                                                           uncertainty=0.0, marker=19), t + 3000))
        if step in (33, 40):
            out.append((estop_key(lab), EStop(stamp=t, engaged=step == 33, reason="test"), t + 4000))
        agents = [Agent(id=rid, position=np.array(p), sensing_radius=0.3, uncertainty=0.03) for rid, p in xy.items()]
        cells = [polygon_rings(c) for c in awgv_cells(region, agents)]
        if step == 45:
            cells[1] = CELL2
        robots = [RobotCell(robot=a.id, cell=c, x=a.position[0], y=a.position[1], guaranteed_radius=a.guaranteed_radius,
                            held=a.id == "r3" and 10 <= step < 15, held_because="teleop" if a.id == "r3" else None)
                  for a, c in zip(agents, cells)]
        if step == 47:
            robots[0] = robots[0].model_copy(update={"cell": []})  # an empty cell
        out.append((cells_key(lab), CoverageSnapshot(stamp=t, seq=step, scheme="awgv", H=0.5, Hr=40.0, Ha=90.0,
                                                     step_duration=0.01, plan_round=step, robots=robots), t + 5000))
    return out


def test_the_floor_scene_is_the_per_object_builders_byte_for_byte():
    """floor() builds the scene from parts it keeps between scenes (the region, the bodies, the
    trail's points and colours, a snapshot's cells triangulated at once); every message it gives
    on a lab's traffic must be the bytes the old builder's scene encodes to
    (tests/scene_reference.py), the disk robots' info and an anisotropic robot's both."""
    from scene_reference import ReferenceSceneBuilder

    aniso = {**INFO, "robots": INFO["robots"] + [
        {"id": "r3", "sensing_radius": 0.5, "uncertainty": 0.0,
         "pattern": {"kind": "ellipse", "a": 0.45, "b": 0.18, "offset": [0.3, 0.0]}}]}
    for info, trail in ((INFO, 30.0), (aniso, 5.0)):  # 5 s: the 12 s stream's trails lose their oldest points
        fast, old = SceneBuilder(info, trail_seconds=trail), ReferenceSceneBuilder(info, trail_seconds=trail)
        floors = 0
        for key, message, log_time in lab_stream():
            got, want = fast.feed(key, message, log_time), old.feed(key, message, log_time)
            assert [t for t, _ in got] == [t for t, _ in want]
            for (topic, g), (_, w) in zip(got, want):
                assert schema_of(g) == schema_of(w)
                assert encode_view(g) == encode_view(w), (topic, key, log_time)
                floors += topic == "/floor"
        assert floors > 60


def test_a_recorded_floor_reads_back_as_the_per_object_builders_scene(tmp_path):
    """The recorder's view channels through a real MCAP file: each /floor read back with the mcap
    library is the old builder's scene for the same messages, byte for byte and decoded."""
    from mcap.reader import make_reader
    from mcap.writer import Writer
    from mcap_protobuf.decoder import DecoderFactory
    from scene_reference import ReferenceSceneBuilder

    from services.view.record import ViewDeriver

    stream = lab_stream()
    path = tmp_path / "view.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        derive = ViewDeriver(INFO)
        for key, message, log_time in stream:
            derive(writer, key, encoding_of(type(message)), encode(message), log_time)
        writer.finish()
    assert derive.errors == 0
    old = ReferenceSceneBuilder(INFO)
    want = [(log_time, encode_view(m)) for key, message, log_time in stream
            for topic, m in old.feed(key, message, log_time) if topic == "/floor"]
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        got = [(m.log_time, bytes(m.data), d) for _, ch, m, d in reader.iter_decoded_messages(topics=["/floor"])]
    assert len(got) == len(want) > 60
    assert [(t, data) for t, data, _ in got] == want
    ids = {e.id for e in got[-1][2].entities}
    assert ids == {"region", "robot/r1", "robot/r2", "robot/r3", "robot/r9", "body/r1", "body/r2", "body/r3", "body/r9"}
