"""Issue 13: the live Foxglove view, recordings that render and describe themselves, re-detection
from a recording, and the run report, on a real loopback lab (every service its own process,
the view among them) and real clients: a Foxglove WebSocket client over `websockets`, the mcap
reader with its protobuf decoder, and headless Chromium."""
from __future__ import annotations

import asyncio
import json
import math
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from shapely.geometry import Point, Polygon

from chromium_helpers import inspect_page
from cli_helpers import covfleet_in_process
from foxglove_helpers import collect

REPO = Path(__file__).resolve().parents[1]
LAB_NAME = "v13"
CAMERA_WIDTH = 800  # the view's configured JPEG width (default 640; the synthetic camera renders 1280x720)
CAMERA_HEIGHT = 450
WELL_KNOWN = {"/floor": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransforms",
              "/camera/image": "foxglove.CompressedImage", "/camera/markers": "foxglove.ImageAnnotations",
              "/camera/calibration": "foxglove.CameraCalibration", "/coverage": "covfleet.CoverageView"}

pytestmark = pytest.mark.slow


def covfleet(*args: str, cwd: Path | None = None, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd or REPO)


@pytest.fixture(scope="module")
def viewed_lab(tmp_path_factory):
    """A 3-robot loopback lab started with `covfleet view` beside it; once it has converged (robots
    still), a Foxglove client collects /floor, the camera and the simulator's truth from the view."""
    from services.lab.up import LoopbackLab

    out = tmp_path_factory.mktemp("viewlab")
    lab = LoopbackLab(out, robots=3, lab_name=LAB_NAME, view_port=0, view={"camera_width": CAMERA_WIDTH},
                      figure=False)  # what is checked is the view and the recording (figure: test_loopback_lab)
    with lab:
        converged = lab.run(90, settle=1.0)
        truth_topic = f"covfleet/{LAB_NAME}/sim/truth"
        got = asyncio.run(collect(f"ws://127.0.0.1:{lab.view_port}",
                                  ["/floor", "/camera/image", "/camera/markers", "/camera/calibration", truth_topic],
                                  want={"/floor": 5, "/camera/image": 2, "/camera/markers": 2,
                                        "/camera/calibration": 1, truth_topic: 20}, timeout=40))
    return {"lab": lab, "converged": converged, "got": got, "truth_topic": truth_topic, "out": out}


def _meta(entity) -> dict[str, str]:
    return {kv.key: kv.value for kv in entity.metadata}


def test_view_serves_the_floor_and_the_camera_to_a_foxglove_client(viewed_lab):
    lab, got = viewed_lab["lab"], viewed_lab["got"]
    assert viewed_lab["converged"], lab.monitor
    assert got["server_info"]["op"] == "serverInfo"
    for topic, schema in WELL_KNOWN.items():
        assert got["channels"][topic]["schemaName"] == schema, topic
    for r in lab.lab.robots:
        assert got["channels"][f"/robots/{r.id}/pose"]["schemaName"] == "foxglove.PoseInFrame"
        assert got["channels"][f"covfleet/{LAB_NAME}/robot/{r.id}/pose"]["encoding"] == "json"  # raw, as on the bus

    # the newest frame with every robot in the round: a robot held for a moment's stale pose (a
    # loaded machine) has no cell in that frame, and any frame with a held robot says why
    robot_ids = [f"robot/{r.id}" for r in lab.lab.robots]
    in_round = []
    for frame in got["messages"]["/floor"]:
        metas = {e.id: _meta(e) for e in frame.entities if e.id in robot_ids}
        assert set(metas) == set(robot_ids), sorted(metas)
        assert all(m["held"] == "False" or m["held_because"] == "stale_pose" for m in metas.values()), metas
        if all(m["held"] == "False" for m in metas.values()):
            in_round.append(frame)
    assert in_round, f"none of {len(got['messages']['/floor'])} /floor frames had every robot in the round"
    entities = {e.id: e for e in in_round[-1].entities}
    region = [tuple(v) for v in lab.lab.region.vertices]
    outline = [(p.x, p.y) for p in entities["region"].lines[0].points]
    assert len(outline) == len(region) and Polygon(outline).symmetric_difference(Polygon(region)).area < 1e-12

    truth = got["messages"][viewed_lab["truth_topic"]][-1]
    true_xy = {p["robot"]: (p["x"], p["y"]) for p in truth["poses"]}
    cells = []
    for r in lab.lab.robots:
        e = entities[f"robot/{r.id}"]
        m = _meta(e)
        x, y = float(m["x"]), float(m["y"])
        # the cell's robot position is the tracked one: within the tracker's bound r of the truth
        assert math.dist((x, y), true_xy[r.id]) <= r.uncertainty, (r.id, (x, y), true_xy[r.id])
        assert m["held"] == "False", m
        (tris,) = e.triangles  # the cell, filled
        pts = [(p.x, p.y) for p in tris.points]
        assert len(pts) % 3 == 0 and len(pts) >= 3
        cell = [Polygon(pts[k:k + 3]) for k in range(0, len(pts), 3)]
        assert any(t.buffer(1e-9).covers(Point(x, y)) for t in cell), f"{r.id}'s cell does not hold its position"
        cells.append(sum(t.area for t in cell))
        assert entities[f"body/{r.id}"].frame_id == f"robot/{r.id}" and entities[f"body/{r.id}"].frame_locked
    assert all(a > 0.05 for a in cells), cells  # three real cells, not slivers

    image = got["messages"]["/camera/image"][-1]
    assert image.format == "jpeg"
    img = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[:2] == (CAMERA_HEIGHT, CAMERA_WIDTH)
    cal = got["messages"]["/camera/calibration"][-1]
    assert (cal.width, cal.height) == (CAMERA_WIDTH, CAMERA_HEIGHT) and cal.K[0] > 0
    labels = {t.text for t in got["messages"]["/camera/markers"][-1].texts}
    assert {f"{r.id} ({r.marker})" for r in lab.lab.robots} <= labels
    assert {str(ref.id) for ref in lab.lab.tracker.reference} <= labels


def test_recording_holds_the_well_known_channels_and_each_message_decodes(viewed_lab):
    path = viewed_lab["out"] / "run.mcap"
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        for topic, name in WELL_KNOWN.items():
            assert schemas[topic].name == name, topic
        view_topics = [t for t in schemas if t.startswith("/")]
        for schema, channel, message in reader.iter_messages(topics=view_topics):
            if schema.encoding == "jsonschema":
                doc = json.loads(message.data)
                assert {"Ha", "Hr", "H", "plan_round", "robots"} <= set(doc)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        decoded = 0
        for schema, channel, message, msg in reader.iter_decoded_messages(
                topics=[t for t in view_topics if schemas[t].encoding == "protobuf"]):
            assert type(msg).DESCRIPTOR.full_name == schema.name
            decoded += 1
    assert decoded == sum(n for t, n in counts.items() if schemas[t].encoding == "protobuf") > 500
    for topic in WELL_KNOWN:
        assert counts.get(topic, 0) > 0, topic
    assert counts["/floor"] > 30 and counts["/camera/image"] >= 5


def test_recording_attaches_the_lab_file_and_calibration_byte_for_byte(viewed_lab):
    out = viewed_lab["out"]
    with open(out / "run.mcap", "rb") as f:
        reader = make_reader(f)
        attachments = {a.name: bytes(a.data) for a in reader.iter_attachments()}
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    lab = viewed_lab["lab"].lab
    assert attachments["lab.toml"] == (out / "lab.toml").read_bytes()
    cal = lab.resolve(lab.tracker.camera)
    assert attachments[cal.name] == cal.read_bytes()
    info = json.loads(metadata["covfleet.lab"]["json"])
    assert info["scheme"] == "awgv" and [r["id"] for r in info["robots"]] == ["r1", "r2", "r3"]
    assert Polygon(info["region"]).symmetric_difference(Polygon(lab.region.vertices)).area < 1e-12


@pytest.fixture(scope="module")
def moved(viewed_lab, tmp_path_factory):
    """The recording copied alone into an empty folder."""
    folder = tmp_path_factory.mktemp("moved")
    copy = folder / "copy.mcap"
    shutil.copyfile(viewed_lab["out"] / "run.mcap", copy)
    assert sorted(p.name for p in folder.iterdir()) == ["copy.mcap"]
    return copy


def test_analyze_and_compare_on_a_moved_copy_give_the_same_answer(viewed_lab, moved):
    beside = covfleet_in_process("analyze", str(viewed_lab["out"] / "run.mcap"), "--config",
                                 str(viewed_lab["out"] / "lab.toml"), "--json")
    alone = covfleet("analyze", str(moved), "--json", cwd=moved.parent)
    assert beside.returncode == 0, beside.stderr
    assert alone.returncode == 0, alone.stderr
    a, b = json.loads(beside.stdout), json.loads(alone.stdout)
    assert b["context"]["source"].endswith("(covfleet.lab metadata)")
    assert a["coverage"] == b["coverage"] and a["coverage"]["Ha_final"] >= 95
    assert a["agreement"] == b["agreement"] and a["robots"] == b["robots"] and a["loop"] == b["loop"]
    assert b["undecodable"] == 0  # the view channels are not mistaken for covfleet messages
    cmp = covfleet("compare", str(moved), str(viewed_lab["out"] / "run.mcap"), "--json", cwd=moved.parent)
    assert cmp.returncode == 0, cmp.stderr
    assert json.loads(cmp.stdout)["final_position_error"]["mean_m"] == 0.0


def test_tracker_check_redetects_the_recorded_frames(viewed_lab, moved):
    res = covfleet("tracker", "check", "--source", str(moved), cwd=moved.parent)  # lab from the attachment
    assert res.returncode == 0, res.stdout + res.stderr
    m = re.search(r"(\d+) recorded frames of (\d+)x(\d+), floor frame in (\d+)", res.stdout)
    assert m, res.stdout
    frames, w, h, floor = map(int, m.groups())
    assert (w, h) == (CAMERA_WIDTH, CAMERA_HEIGHT) and frames >= 5 and floor == frames
    bound_mm = viewed_lab["lab"].lab.robots[0].uncertainty * 1e3
    for r in viewed_lab["lab"].lab.robots:
        line = re.search(rf"{r.id}\s+found in (\d+) of the (\d+) frames where the tracker saw its marker \(of (\d+)\); "
                         rf"median ([\d.]+) mm, max ([\d.]+) mm", res.stdout)
        assert line, res.stdout
        found, seen, total, worst = int(line[1]), int(line[2]), int(line[3]), float(line[5])
        assert seen >= total - 2, res.stdout   # the first frames may come before the simulator's first truth
        # the recorded JPEG is half the camera's size: a marker the live tracker saw may be missed now and then
        assert found >= 0.85 * seen, res.stdout
        assert worst <= bound_mm, res.stdout   # same poses as the tracker published, within its bound


def test_report_html_renders_in_headless_chromium(viewed_lab, moved, tmp_path):
    out = tmp_path / "report"
    res = covfleet_in_process("analyze", str(moved), "--out", str(out))
    assert res.returncode == 0, res.stderr
    page = out / "report.html"
    html = page.read_text()
    assert "src='http" not in html and 'src="http' not in html and "<script" not in html  # self-contained
    analysis = json.loads((out / "analysis.json").read_text())
    shot = tmp_path / "report.png"
    info = inspect_page(page, shot)
    assert len(info["images"]) == 4, info["images"]
    assert all(i["complete"] and i["naturalWidth"] > 0 for i in info["images"]), info["images"]
    assert f"{analysis['coverage']['Ha_final']:.2f} %" in info["text"]
    assert "H_a final" in info["text"] and "Robots" in info["text"] and "Loop timing" in info["text"]
    png = cv2.imread(str(shot))
    assert png is not None and png.shape[1] == 1280 and png.shape[0] > 2000
    print(f"screenshot of the report: {shot}")


def test_replay_view_shows_a_moved_recording(moved, tmp_path):
    from services.lab.labfile import free_port

    router_port, view_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    (tmp_path / "router.toml").write_text(f'name = "replayed"\n[network]\nrouter_listen = ["{endpoint}"]\n'
                                          f'connect = ["{endpoint}"]\n')
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--config", str(tmp_path / "router.toml")],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    replay = None
    try:
        replay = subprocess.Popen([sys.executable, "-m", "services.cli", "replay", str(moved), "--connect", endpoint,
                                   "--lab", "replayed", "--view", str(view_port), "--speed", "1", "--quiet",
                                   "--wait", "10"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
        deadline = time.monotonic() + 30
        got = None
        while time.monotonic() < deadline and got is None:
            try:
                got = asyncio.run(collect(f"ws://127.0.0.1:{view_port}", ["/floor", "/camera/image"],
                                          want={"/floor": 3, "/camera/image": 1}, timeout=30))
            except OSError:
                time.sleep(0.3)
        assert got is not None, "the replay's view never listened"
        floor = got["messages"]["/floor"][-1]
        ids = {e.id for e in floor.entities}
        assert {"region", "robot/r1", "robot/r2", "robot/r3"} <= ids
        assert got["messages"]["/camera/image"]
    finally:
        for p in (replay, router):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


def test_layout_file_is_the_generated_one_and_names_the_served_topics():
    from services.view.layout import layout_json

    text = (REPO / "deploy" / "foxglove" / "covfleet-layout.json").read_text()
    assert text == layout_json(), "regenerate it: python -m services.view.layout > deploy/foxglove/covfleet-layout.json"
    doc = json.loads(text)
    panels = []

    def walk(node):
        if node.get("type") == "panel":
            panels.append(node)
        for item in node.get("items", []):
            walk(item["content"])
    walk(doc["content"])
    kinds = {p["panelType"] for p in panels}
    assert {"ThreeDee", "Image", "Plot", "Table"} <= kinds
    assert "/floor" in text and "/camera/image" in text and "/camera/markers" in text and "/coverage.Ha" in text


# -- bad input ----------------------------------------------------------------------------------

def test_view_without_a_router_says_so_and_exits_2(tmp_path):
    from services.lab.labfile import free_port

    port = free_port()
    (tmp_path / "lab.toml").write_text(f'[network]\nconnect = ["tcp/127.0.0.1:{port}"]\n')
    res = covfleet("view", "--config", str(tmp_path / "lab.toml"), "--port", str(free_port()), timeout=60)
    assert res.returncode == 2, res.stderr
    assert "no Zenoh router reachable" in res.stderr and f"127.0.0.1:{port}" in res.stderr
    assert "Traceback" not in res.stderr


def test_view_on_a_port_in_use_says_so_and_exits_2(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        res = covfleet_in_process("view", "--port", str(port))  # refused before anything is served
    assert res.returncode == 2, res.stderr
    assert f"127.0.0.1:{port}" in res.stderr and "in use" in res.stderr and "Traceback" not in res.stderr


def test_replay_of_a_file_that_is_not_mcap_exits_2(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("not a recording\n")
    # refusals before anything starts: in this process (tests/cli_helpers.py), not two fresh interpreters
    res = covfleet_in_process("replay", str(bad), "--view", "0")
    assert res.returncode == 2 and "not an MCAP file" in res.stderr and "Traceback" not in res.stderr
    res = covfleet_in_process("tracker", "check", "--source", str(bad))
    assert res.returncode == 2 and "not an MCAP file" in res.stderr, res.stderr


def test_a_failed_take_of_the_bus_samples_is_counted_and_logged_rate_limited(caplog):
    """LiveView's worker takes the bus's samples every TAKE_SECONDS; a take that raises was
    counted in `errors` and said nowhere. Now it is logged with its traceback, the first and
    every 1000th (as common/bus.py logs a full take), and the worker goes on taking."""
    import logging

    from services.view.server import LiveView

    failures = []

    def take() -> int:
        failures.append(time.monotonic())
        raise RuntimeError("the subscriber's channel is gone")

    view = LiveView({"robots": []}, port=0)
    try:
        with caplog.at_level(logging.WARNING, logger="covfleet.view"):
            view.take = take
            deadline = time.monotonic() + 10
            while len(failures) < 5 and time.monotonic() < deadline:
                time.sleep(0.02)
            view.take = None
    finally:
        view.close()
    assert len(failures) >= 5, failures                      # the worker kept taking
    assert view.take_failures == view.counters["errors"] == len(failures)
    logged = [r for r in caplog.records if "taking the bus's samples failed" in r.getMessage()]
    assert len(logged) == 1, [r.getMessage() for r in logged]
    assert "#1" in logged[0].getMessage() and "the subscriber's channel is gone" in logged[0].exc_text
