"""The MCAP recorder: in-process (queue, writer thread, segments) and as `covfleet recorder`
subprocesses on a real router, read back with the mcap library."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Message as McapMessage

from bus_helpers import REPO, Proc, covfleet, free_port, start_router, wait_until, write_lab
from common.bus import open_bus
from common.wire.keys import (cells_key, cmd_key, estop_key, lab_prefix, pose_key, state_key, status_key,
                         target_key, truth_key)
from common.files.lab import load_lab
from common.wire.messages import (MESSAGE_TYPES, CoverageSnapshot, EStop, PolygonRings, RobotCell, RobotPose,
                             RobotState, Target, TruePose, TruePoses, WheelCommand, encode, encoding_of, now_ns)
from services.recorder.recorder import Recorder, RecorderError, RecorderSettings, segment_paths, stamp_of
from services.service import Service


def read_mcap(path: Path):
    """(summary, [(schema, channel, message)]) of a finished file."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        return summary, list(reader.iter_messages())


def pose(seq: int, robot: str = "r1") -> RobotPose:
    return RobotPose(stamp=now_ns(), seq=seq, robot=robot, x=0.1 * seq, y=0.5, theta=0.0, uncertainty=0.032,
                     marker=3)


# -- in process (no network) ----------------------------------------------------------

def test_recorder_core_writes_channels_schemas_and_times(tmp_path):
    rec = Recorder(RecorderSettings(out_dir=tmp_path, name="core", flush_seconds=0.05), lab="sim",
                   key_expr="covfleet/sim/**")
    part = rec.start()
    assert part == tmp_path / "core.mcap.part" and part.exists()
    messages = [pose(i) for i in range(5)]
    for m in messages:
        assert rec.enqueue(pose_key("sim", "r1"), encoding_of(m), encode(m), m.stamp + 1000)
    rec.enqueue("covfleet/sim/raw", "zenoh/bytes", b"\x00\x01", 123)
    rec.on_alive("covfleet/sim/alive/bridge/r1", False)
    files = rec.stop()
    assert files == [tmp_path / "core.mcap"] and not part.exists()
    summary, msgs = read_mcap(files[0])
    assert summary.statistics.message_count == 7
    by_topic: dict[str, list] = {}
    for schema, channel, message in msgs:
        by_topic.setdefault(channel.topic, []).append((schema, channel, message))
    poses = by_topic[pose_key("sim", "r1")]
    assert [m.data for _, _, m in poses] == [encode(m) for m in messages]  # bytes as received
    assert [m.publish_time for _, _, m in poses] == [m.stamp for m in messages]
    assert [m.log_time - m.publish_time for _, _, m in poses] == [1000] * 5
    assert [m.sequence for _, _, m in poses] == [1, 2, 3, 4, 5]
    schema, channel, _ = poses[0]
    assert schema.name == "RobotPose" and schema.encoding == "jsonschema"
    assert json.loads(schema.data) == RobotPose.model_json_schema()
    assert channel.message_encoding == "json"
    assert channel.metadata == {"zenoh_key": pose_key("sim", "r1"), "zenoh_encoding": encoding_of(RobotPose)}
    (raw_schema, raw_channel, raw_msg), = by_topic["covfleet/sim/raw"]
    assert raw_schema is None and raw_channel.schema_id == 0 and raw_msg.publish_time == 123
    (_, alive_channel, alive_msg), = by_topic["covfleet/sim/alive"]
    change = MESSAGE_TYPES["AliveChange"].model_validate_json(alive_msg.data)
    assert (change.service, change.instance, change.alive) == ("bridge", "r1", False)
    assert alive_channel.metadata["source"] == "liveliness"


def test_full_queue_drops_and_counts_instead_of_blocking(tmp_path):
    rec = Recorder(RecorderSettings(out_dir=tmp_path, name="q", queue_max=10), lab="sim", key_expr="covfleet/sim/**")
    # not started: nothing drains, so the 11th message must be dropped at once
    payload = encode(pose(0))
    t0 = time.perf_counter()
    results = [rec.enqueue("covfleet/sim/robot/r1/pose", encoding_of(RobotPose), payload, 1) for _ in range(25)]
    assert time.perf_counter() - t0 < 0.5
    assert results.count(True) == 10 and rec.dropped == 15 and rec.counters()["dropped"] == 15
    rec.start()
    rec.stop()
    summary, _ = read_mcap(tmp_path / "q.mcap")
    assert summary.statistics.message_count == 10


def test_rotation_by_size_keeps_every_message_in_ordered_segments(tmp_path):
    rec = Recorder(RecorderSettings(out_dir=tmp_path, name="rot", rotate_bytes=1500), lab="sim",
                   key_expr="covfleet/sim/**")
    rec.start()
    sent = [pose(i) for i in range(60)]
    for m in sent:
        rec.enqueue(pose_key("sim", "r1"), encoding_of(m), encode(m), m.stamp)
        time.sleep(0.001)
    files = rec.stop()
    assert len(files) >= 3
    assert files == segment_paths(tmp_path, "rot")
    assert files[0].name == "rot.mcap" and files[1].name == "rot-2.mcap"
    seen = []
    for f in files:
        summary, msgs = read_mcap(f)
        assert summary.schemas and all(s.name == "RobotPose" for s in summary.schemas.values())
        seen += [RobotPose.model_validate_json(m.data).seq for _, _, m in msgs]
    assert seen == list(range(60))
    assert not list(tmp_path.glob("*.part"))


def test_settings_are_validated_with_the_field_named(tmp_path):
    with pytest.raises(RecorderError, match="flush_seconds = 0"):
        RecorderSettings(out_dir=tmp_path, name="x", flush_seconds=0)
    with pytest.raises(RecorderError, match="name 'a/b'"):
        RecorderSettings(out_dir=tmp_path, name="a/b")
    (tmp_path / "taken.mcap").write_bytes(b"")
    rec = Recorder(RecorderSettings(out_dir=tmp_path, name="taken"), lab="sim", key_expr="covfleet/sim/**")
    with pytest.raises(RecorderError, match="taken.mcap already exists"):
        rec.start()


def test_stamp_is_read_from_the_payload_head():
    m = pose(1)
    assert stamp_of(encode(m), 7) == m.stamp
    assert stamp_of(b'{"x":1,"stamp":5}', 7) == 7
    assert stamp_of(b"garbage", 7) == 7
    assert stamp_of(BAD_STAMP, 7) == 7 and stamp_of(b'{"stamp":5}', 7) == 7  # outside the wire's window


# -- as a service on a real router --------------------------------------------------------

@pytest.fixture(scope="module")
def router_lab(tmp_path_factory):
    directory = tmp_path_factory.mktemp("rec")
    port = free_port()
    lab_file = write_lab(directory, "rectest", port)
    other_file = write_lab(directory, "otherlab", port)  # same router, another lab name
    router = start_router(lab_file)
    yield lab_file, other_file
    assert router.terminate() == 0


def start_recorder(lab_file: Path, out: Path, name: str, *extra: str) -> Proc:
    proc = Proc(covfleet("recorder", "--config", str(lab_file), "--out", str(out), "--name", name,
                         "--log-level", "WARNING", *extra))
    proc.wait_line("covfleet recorder: recording")
    return proc


def one_of_each(lab: str, seq: int) -> list[tuple[str, object]]:
    t = now_ns()
    cell = PolygonRings(exterior=[(0, 0), (1, 0), (1, 1)])
    return [
        (pose_key(lab, "r1"), pose(seq)),
        (target_key(lab, "r1"), Target(stamp=t, seq=seq, robot="r1", x=1, y=1, valid_until=t + 10**9)),
        (cmd_key(lab, "r1"), WheelCommand(stamp=t, robot="r1", v=0.1, omega=0, left=0.1, right=0.1, reason="drive")),
        (state_key(lab, "r1"), RobotState(stamp=t, robot="r1", battery=12.5, link="up", sonar=[1.0] * 8)),
        (cells_key(lab), CoverageSnapshot(stamp=t, seq=seq, scheme="awgv", H=1, Hr=0.5, Ha=0.4, step_duration=0.01,
                                          robots=[RobotCell(robot="r1", cell=[cell], x=0.3, y=0.3,
                                                            guaranteed_radius=0.27)])),
        (truth_key(lab), TruePoses(stamp=t, poses=[TruePose(robot="r1", x=0, y=0, theta=0)])),
        (estop_key(lab), EStop(stamp=t, engaged=seq % 2 == 0, reason="test", source="pytest")),
    ]


def test_recorder_records_every_model_and_sigterm_finishes_the_file(router_lab, tmp_path):
    lab_file, other_file = router_lab
    lab, other = load_lab(lab_file), load_lab(other_file)
    rec = start_recorder(lab_file, tmp_path, "run", "--flush-seconds", "0.5")
    try:
        with Service("pub", "p1", lab, handle_signals=False) as svc, open_bus(other) as other_bus:
            bus = svc.bus
            pubs = {key: bus.publisher(key, type(msg)) for key, msg in one_of_each(lab.name, 0)}
            assert wait_until(lambda: all(p.matching for p in pubs.values()), timeout=10)
            other_pub = other_bus.publisher(pose_key(other.name, "r1"), RobotPose)
            raw_pub = bus.publisher(f"{lab_prefix(lab.name)}/debug/raw", RobotPose)
            assert wait_until(lambda: raw_pub.matching, timeout=10)
            sent: dict[str, list[bytes]] = {}
            for seq in range(20):
                for key, msg in one_of_each(lab.name, seq):
                    pubs[key].put(msg)
                    sent.setdefault(key, []).append(encode(msg))
                other_pub.put(pose(seq))
                time.sleep(0.002)
            raw_pub.put_raw(b"\x01\x02binary", "zenoh/bytes")
            total = 20 * len(pubs) + 1

            def status():
                found = bus.query_status(status_key(lab.name, "recorder", "main"))
                return found[0].counters if found else {}
            assert wait_until(lambda: status().get("messages", 0) >= total, timeout=10), status()
            counters = status()
            assert counters["dropped"] == 0 and counters["bytes"] > 0 and counters["write_errors"] == 0
        assert rec.terminate() == 0
    finally:
        rec.kill()
    assert any("wrote" in line and "run.mcap" in line for line in rec.stdout)
    path = tmp_path / "run.mcap"
    assert path.exists() and not (tmp_path / "run.mcap.part").exists()

    summary, msgs = read_mcap(path)
    topics = {c.topic for c in summary.channels.values()}
    assert set(sent) <= topics
    assert not any(other.name in t for t in topics)  # the other lab on the same router is not recorded
    recorded: dict[str, list[bytes]] = {}
    for schema, channel, message in msgs:
        recorded.setdefault(channel.topic, []).append(message.data)
        if channel.topic.endswith("/debug/raw"):
            assert schema is None and message.data == b"\x01\x02binary"
            continue
        assert schema is not None and schema.encoding == "jsonschema", channel.topic
        model = MESSAGE_TYPES[schema.name]
        assert channel.metadata["zenoh_encoding"] == encoding_of(model)
        decoded = model.model_validate_json(message.data)  # every message validates against its model
        assert message.publish_time == decoded.stamp
        assert message.log_time >= message.publish_time - 5 * 10**9
    for key, payloads in sent.items():
        assert recorded[key] == payloads, key  # all of them, in order, bytes as sent
    # the publishing service's liveliness token appeared and went
    changes = [MESSAGE_TYPES["AliveChange"].model_validate_json(d) for d in recorded[f"{lab_prefix(lab.name)}/alive"]]
    pub_changes = [c.alive for c in changes if c.service == "pub" and c.instance == "p1"]
    assert pub_changes == [True, False]


BAD_STAMP = b'{"stamp": 99999999999999999999, "x": 1}'  # > 2^64: MCAP cannot hold it as publish_time


def test_recorder_survives_a_stamp_beyond_64_bits_and_loses_nothing_after_it(router_lab, tmp_path):
    """Issue 10 point 2: the put that made the recorder fail with struct.error mid-record."""
    lab_file, _ = router_lab
    lab = load_lab(lab_file)
    rec = start_recorder(lab_file, tmp_path, "bad", "--flush-seconds", "0.2")
    try:
        with Service("pub", "p2", lab, handle_signals=False) as svc:
            bus = svc.bus
            pose_pub = bus.publisher(pose_key(lab.name, "r1"), RobotPose)
            other_pub = bus.publisher(f"{lab_prefix(lab.name)}/anything/here", RobotPose)
            assert wait_until(lambda: pose_pub.matching and other_pub.matching, timeout=10)
            sent = []
            for seq in range(20):
                pose_pub.put(m := pose(seq))
                sent.append(encode(m))
            pose_pub.put_raw(BAD_STAMP)                                # its own key, its model's encoding
            other_pub.put_raw(BAD_STAMP, "application/json")           # any key under the lab
            other_pub.put_raw(b'{"stamp": 10000000000000000000000000000, "x": 1}', "text/plain")  # 29 digits
            for seq in range(20, 60):
                pose_pub.put(m := pose(seq))
                sent.append(encode(m))
                time.sleep(0.002)

            def status():
                found = bus.query_status(status_key(lab.name, "recorder", "main"))
                return found[0].counters if found else {}
            assert wait_until(lambda: status().get("messages", 0) >= 63, timeout=10), status()
            counters = status()
            assert counters["bad_stamps"] == 3, counters
            assert counters["refused"] == 0 and counters["write_errors"] == 0, counters
        assert rec.terminate() == 0
    finally:
        rec.kill()
    summary, msgs = read_mcap(tmp_path / "bad.mcap")
    poses = [m.data for _, c, m in msgs if c.topic == pose_key(lab.name, "r1")]
    assert poses == sent[:20] + [BAD_STAMP] + sent[20:]  # nothing lost after the bad message
    bad = [m for _, c, m in msgs if m.data == BAD_STAMP]
    assert len(bad) == 2
    t_first = min(m.log_time for _, _, m in msgs)
    for m in bad:  # recorded with the recorder's own clock for both times
        assert m.publish_time == m.log_time and abs(m.log_time - t_first) < 60 * 10**9
    # the file's own statistics agree with what reads back
    assert summary.statistics.message_count == len(msgs)


def test_a_sample_that_cannot_be_written_is_refused_and_the_next_is_written(tmp_path):
    rec = Recorder(RecorderSettings(out_dir=tmp_path, name="refuse"), lab="sim", key_expr="covfleet/sim/**")
    rec.start()
    good = encode(pose(1))
    rec.enqueue("covfleet/sim/robot/r1/pose", encoding_of(RobotPose), good, now_ns())
    rec.enqueue("covfleet/sim/robot/r1/pose", encoding_of(RobotPose), "not bytes", now_ns())  # type: ignore[arg-type]
    rec.enqueue("covfleet/sim/robot/r1/pose", encoding_of(RobotPose), good, -5)  # a log time MCAP cannot hold
    rec.enqueue("covfleet/sim/robot/r1/pose", encoding_of(RobotPose), BAD_STAMP, now_ns())
    rec.enqueue("covfleet/sim/robot/r1/pose", encoding_of(RobotPose), good, now_ns())
    files = rec.stop()
    counters = rec.counters()
    assert counters["refused"] == 2 and counters["bad_stamps"] == 1 and counters["messages"] == 3
    assert counters["write_errors"] == 0
    summary, msgs = read_mcap(files[0])
    assert [m.data for _, _, m in msgs] == [good, BAD_STAMP, good]
    assert summary.statistics.message_count == 3


def test_recorder_rotates_by_duration(router_lab, tmp_path):
    lab_file, _ = router_lab
    lab = load_lab(lab_file)
    rec = start_recorder(lab_file, tmp_path, "timed", "--rotate-seconds", "0.5", "--flush-seconds", "0.2")
    try:
        with open_bus(lab) as bus:
            pub = bus.publisher(pose_key(lab.name, "r2"), RobotPose)
            assert wait_until(lambda: pub.matching, timeout=10)
            t_end = time.monotonic() + 1.8
            n = 0
            while time.monotonic() < t_end:
                pub.put(pose(n, robot="r2"))
                n += 1
                time.sleep(0.01)
            assert wait_until(lambda: sum(
                s.counters.get("messages", 0) for s in bus.query_status(status_key(lab.name, "recorder", "main"))
            ) >= n, timeout=10)
        assert rec.terminate() == 0
    finally:
        rec.kill()
    files = segment_paths(tmp_path, "timed")
    assert len(files) >= 3
    seqs = []
    for f in files:
        _, msgs = read_mcap(f)
        seqs += [RobotPose.model_validate_json(m.data).seq for _, c, m in msgs if c.topic.endswith("/pose")]
    assert seqs == list(range(n))


def test_recorder_killed_keeps_what_it_flushed(router_lab, tmp_path):
    lab_file, _ = router_lab
    lab = load_lab(lab_file)
    rec = start_recorder(lab_file, tmp_path, "crash", "--flush-seconds", "0.3")
    try:
        with open_bus(lab) as bus:
            pub = bus.publisher(pose_key(lab.name, "r3"), RobotPose)
            assert wait_until(lambda: pub.matching, timeout=10)
            for i in range(200):
                pub.put(pose(i, robot="r3"))
            time.sleep(1.0)  # at least two flush periods
            rec.popen.send_signal(signal.SIGKILL)
            rec.popen.wait()
    finally:
        rec.kill()
    part = tmp_path / "crash.mcap.part"
    assert part.exists() and not (tmp_path / "crash.mcap").exists()
    salvaged = []
    with open(part, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, McapMessage):
                    salvaged.append(record)
        except Exception:
            pass  # the torn tail
    poses = [RobotPose.model_validate_json(m.data) for m in salvaged if m.data.startswith(b'{"stamp"')
             and b'"robot":"r3"' in m.data]
    assert [p.seq for p in poses] == list(range(200))


def test_recorder_refuses_to_overwrite_a_recording(router_lab, tmp_path):
    lab_file, _ = router_lab
    (tmp_path / "exists.mcap").write_bytes(b"precious")
    out = subprocess.run(covfleet("recorder", "--config", str(lab_file), "--out", str(tmp_path),
                                  "--name", "exists"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "exists.mcap already exists" in out.stderr
    assert (tmp_path / "exists.mcap").read_bytes() == b"precious"


def test_sighup_starts_a_new_segment(router_lab, tmp_path):
    lab_file, _ = router_lab
    lab = load_lab(lab_file)
    rec = start_recorder(lab_file, tmp_path, "hup")
    try:
        with open_bus(lab) as bus:
            pub = bus.publisher(pose_key(lab.name, "r4"), RobotPose)
            assert wait_until(lambda: pub.matching, timeout=10)
            for i in range(5):
                pub.put(pose(i, robot="r4"))
            assert wait_until(lambda: (tmp_path / "hup.mcap").exists() is False and any(
                s.counters.get("messages", 0) >= 5
                for s in bus.query_status(status_key(lab.name, "recorder", "main"))), timeout=10)
            rec.popen.send_signal(signal.SIGHUP)
            assert wait_until(lambda: (tmp_path / "hup.mcap").exists(), timeout=10)
            for i in range(5, 10):
                pub.put(pose(i, robot="r4"))
            time.sleep(0.3)
        assert rec.terminate() == 0
    finally:
        rec.kill()
    files = segment_paths(tmp_path, "hup")
    assert [f.name for f in files] == ["hup.mcap", "hup-2.mcap"]
    seqs = [[RobotPose.model_validate_json(m.data).seq for _, c, m in read_mcap(f)[1] if c.topic.endswith("/pose")]
            for f in files]
    assert seqs == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9]]


@pytest.mark.parametrize("args, message", [
    (["--flush-seconds", "0"], "flush_seconds = 0.0: must be > 0 (option --flush-seconds)"),
    (["--rotate-bytes", "-5"], "rotate_bytes = -5: must be > 0 (option --rotate-bytes)"),
    (["--queue-max", "0"], "queue_max = 0: must be > 0 (option --queue-max)"),
    (["--name", "../escape"], "name '../escape'"),
    (["--out", "/proc/covfleet-cannot-exist"], "--out /proc/covfleet-cannot-exist: cannot create"),
])
def test_recorder_refuses_bad_settings_with_the_field(router_lab, tmp_path, args, message):
    from tests.cli_helpers import covfleet_in_process  # a refusal: no interpreter start-up per case

    lab_file, _ = router_lab
    out = covfleet_in_process("recorder", "--config", str(lab_file), "--name", "x", "--out", str(tmp_path), *args)
    assert out.returncode == 2, out.stderr
    assert message in out.stderr


# -- without foxglove-sdk (an older recorder extra) ------------------------------------------------
WITHOUT_FOXGLOVE = ("import sys; sys.modules['foxglove'] = None; "  # import foxglove -> ModuleNotFoundError
                    "from services.cli import main; sys.exit(main())")
REGION_AND_ROBOT = ('\n[region]\nvertices = [[0, 0], [2, 0], [2, 2], [0, 2]]\n'
                    '\n[[robots]]\nid = "r1"\nmarker = 3\n')


def test_a_recorder_without_foxglove_records_and_names_the_extra(router_lab, tmp_path):
    """The view channels need foxglove-sdk: a recorder without it still starts, records the raw
    channels, the lab's metadata and the lab file, and says once (log and status) which extra
    brings the view; a CovfleetError is not needed since nothing the lab relies on is missing."""
    import tomllib

    lab_file, _ = router_lab
    viewed = tmp_path / "lab.toml"
    viewed.write_text(lab_file.read_text() + REGION_AND_ROBOT)
    lab = load_lab(viewed)
    extra = "recorder"
    assert any(d.startswith("foxglove-sdk") for d in
               tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"][extra])
    rec = Proc([sys.executable, "-c", WITHOUT_FOXGLOVE, "recorder", "--config", str(viewed), "--out", str(tmp_path),
                "--name", "nofox", "--log-level", "WARNING"])
    try:
        rec.wait_line("covfleet recorder: recording")
        with Service("pub", "nofox", lab, handle_signals=False) as svc:
            pub = svc.bus.publisher(pose_key(lab.name, "r1"), RobotPose)
            assert wait_until(lambda: pub.matching, timeout=10)
            for seq in range(5):
                pub.put(pose(seq))
                time.sleep(0.01)
            def status():
                found = svc.bus.query_status(status_key(lab.name, "recorder", "main"))
                return found[0] if found else None
            assert wait_until(lambda: (s := status()) is not None and s.counters.get("messages", 0) >= 5, timeout=10)
            status = status()
        assert rec.terminate() == 0
    finally:
        rec.kill()
    view = status.config["view_channels"]
    assert view.startswith("off:") and f"pip install 'covfleet[{extra}]'" in view and "foxglove-sdk" in view, view
    warnings = [line for line in rec.stderr if "foxglove-sdk is not installed" in line]
    assert len(warnings) == 1 and f"covfleet[{extra}]" in warnings[0], rec.stderr
    assert "Traceback" not in "".join(rec.stderr), "".join(rec.stderr)
    with open(tmp_path / "nofox.mcap", "rb") as f:
        reader = make_reader(f)
        topics = {c.topic for c in reader.get_summary().channels.values()}
        metadata = {m.name for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
        poses = list(reader.iter_messages(topics=[pose_key(lab.name, "r1")]))
    assert len(poses) == 5
    assert not [t for t in topics if t.startswith("/")], topics  # no Foxglove view channel
    assert "covfleet.lab" in metadata and attachments["lab.toml"] == viewed.read_bytes()


def test_the_view_modules_load_without_foxglove_until_the_view_is_made():
    code = ("import sys; sys.modules['foxglove'] = None\n"
            "import services.view.record as r, services.recorder.recorder, services.coverage.simrun\n"
            "try:\n    r.view_deriver({}, extra='analysis')\n"
            "except r.ViewUnavailable as exc:\n    print(exc)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "pip install 'covfleet[analysis]'" in out.stdout and "foxglove-sdk" in out.stdout, out.stdout


# -- trial metadata (issue 14): one covfleet.trial record per trial ---------------------------------
def test_each_trial_gets_a_covfleet_trial_metadata_record(tmp_path):
    """The recorder follows the trial markers it writes: a trial that closed (its summary) gets
    its record as it closes, one still open when the recording ends gets one with outcome
    "open"; the mcap library reads them back, and so do load_run and `covfleet replay --list-trials`."""
    from common.runs import load_run
    from common.wire.keys import trial_event_key, trial_summary_key
    from common.wire.messages import RobotTrialStats, TrialEvent, TrialSummary, TruePose
    from services.recorder.trial_meta import TRIAL_METADATA, trials_from_metadata

    rec = Recorder(RecorderSettings(out_dir=tmp_path, name="trials", flush_seconds=0.05), lab="sim",
                   key_expr="covfleet/sim/**")
    rec.trials.scheme, rec.trials.lab_file = "awgv", "/etc/covfleet/lab.toml"
    t0 = now_ns()
    poses = [TruePose(robot="r1", x=0.1, y=0.2, theta=0.3), TruePose(robot="r2", x=1.0, y=1.0, theta=0.0)]
    markers = [
        (trial_event_key("sim"), TrialEvent(stamp=t0, trial="t1", event="start", who="ann@lab", lab_file="lab.toml",
                                            lab="sim", robots=["r1", "r2"], poses=poses)),
        (pose_key("sim", "r1"), pose(1)),
        (trial_event_key("sim"), TrialEvent(stamp=t0 + 6 * 10**9, trial="t1", event="stop", who="ann@lab",
                                            lab="sim", robots=["r1", "r2"], reason="ann@lab")),
        (trial_summary_key("sim"), TrialSummary(stamp=t0 + 6 * 10**9, trial="t1", started=t0, ended=t0 + 6 * 10**9,
                                                duration=6.0, Ha_start=80.5, Ha_end=97.25, plan_rounds=4,
                                                robots=[RobotTrialStats(robot="r1", stops={"estop": 1})],
                                                reason="ann@lab")),
        (trial_event_key("sim"), TrialEvent(stamp=t0 + 7 * 10**9, trial="t2", event="start", who="bob@lab",
                                            lab="sim", robots=["r1"], poses=poses[:1])),
    ]
    rec.start()
    for key, msg in markers:
        assert rec.enqueue(key, encoding_of(msg), encode(msg), msg.stamp)
    files = rec.stop()
    with open(files[0], "rb") as f:
        records = [(m.name, dict(m.metadata)) for m in make_reader(f).iter_metadata() if m.name == TRIAL_METADATA]
    assert [r["trial"] for _, r in records] == ["t1", "t2"]
    t1, t2 = (r for _, r in records)
    assert (t1["outcome"], t1["reason"], t1["start_ns"], t1["stop_ns"], t1["duration_s"]) == \
        ("closed", "ann@lab", str(t0), str(t0 + 6 * 10**9), "6.0")
    assert (t1["scenario"], t1["lab"], t1["scheme"], t1["who"], t1["robots"]) == ("lab.toml", "sim", "awgv", "ann@lab", "r1,r2")
    assert (t1["Ha_start"], t1["Ha_end"], t1["plan_rounds"]) == ("80.5", "97.25", "4")
    assert json.loads(t1["json"])["start_poses"]["r1"] == [0.1, 0.2, 0.3]
    assert json.loads(t1["json"])["stops"] == {"r1": {"estop": 1}}
    # the recording ended with t2 running; its scenario is the recorder's lab file (the marker named none)
    assert (t2["outcome"], t2["stop_ns"], t2["duration_s"], t2["scenario"]) == ("open", "", "", "/etc/covfleet/lab.toml")
    trials = trials_from_metadata(load_run(files[0]).metadata_records)
    assert [(t["trial"], t["outcome"], t["start_ns"]) for t in trials] == [("t1", "closed", t0), ("t2", "open", t0 + 7 * 10**9)]
    listed = subprocess.run(covfleet("replay", str(files[0]), "--list-trials"), capture_output=True, text=True,
                            timeout=60)
    assert listed.returncode == 0, listed.stderr
    lines = listed.stdout.splitlines()
    assert len(lines) == 2 and lines[0].startswith("trial t1: closed (ann@lab), 6.0 s, H_a 80.5 -> 97.25 %"), lines
    assert lines[1].startswith("trial t2: open, no stop"), lines


def test_a_flood_on_a_key_is_thinned_in_the_view_channels_not_in_the_raw_ones(tmp_path):
    """The recorder derives the Foxglove view channels on its writer thread: a flood (1 000 poses
    in 1 s, log times 1 ms apart) is thinned there to 100/s per topic, so the writer keeps up
    with the bus; the raw channel keeps every message."""
    from services.view.record import describe_recording

    lab_file = tmp_path / "lab.toml"
    lab_file.write_text('name = "sim"\n' + REGION_AND_ROBOT)
    lab = load_lab(lab_file)
    rec = Recorder(RecorderSettings(out_dir=tmp_path, name="flood"), lab="sim", key_expr="covfleet/sim/**")
    assert describe_recording(rec, lab, str(lab_file)) == "on"
    rec.start()
    t0 = now_ns()
    for seq in range(1000):
        m = pose(seq)
        assert rec.enqueue(pose_key("sim", "r1"), encoding_of(m), encode(m), t0 + seq * 1_000_000)
    files = rec.stop()
    counters = rec.counters()
    with open(files[0], "rb") as f:
        per_topic: dict[str, int] = {}
        for _s, ch, _m in make_reader(f).iter_messages():
            per_topic[ch.topic] = per_topic.get(ch.topic, 0) + 1
    assert per_topic[pose_key("sim", "r1")] == 1000
    view = {t: n for t, n in per_topic.items() if t.startswith("/")}
    assert view and max(view.values()) <= 101, view
    assert counters["view_skipped"] >= 899 and counters["view_written"] == sum(view.values()), counters


def test_a_writer_behind_the_bus_records_every_raw_message_and_no_stale_view(tmp_path):
    """A message the writer reaches more than VIEW_MAX_LAG_NS after it arrived (a starved
    machine; the backlog SIGTERM finds) gets its raw channel only, counted as view_lagged, so the
    writer catches up and finishes its file within the supervisor's stop time; a message reached
    in time still gets its view channels."""
    from services.recorder.recorder import VIEW_MAX_LAG_NS
    from services.view.record import describe_recording

    lab_file = tmp_path / "lab.toml"
    lab_file.write_text('name = "sim"\n' + REGION_AND_ROBOT)
    lab = load_lab(lab_file)
    rec = Recorder(RecorderSettings(out_dir=tmp_path, name="behind"), lab="sim", key_expr="covfleet/sim/**")
    assert describe_recording(rec, lab, str(lab_file)) == "on"
    rec.start()
    arrived = now_ns() - 3 * VIEW_MAX_LAG_NS   # a backlog: arrived 3 s .. 2 s ago
    for seq in range(500):
        m = pose(seq)
        assert rec.enqueue(pose_key("sim", "r1"), encoding_of(m), encode(m), arrived + seq * 2_000_000)
    fresh = now_ns()
    for seq in range(5):
        m = pose(seq, "r2")
        assert rec.enqueue(pose_key("sim", "r2"), encoding_of(m), encode(m), fresh + seq * 20_000_000)
    files = rec.stop()
    counters = rec.counters()
    raw: dict[str, int] = {}
    view_times = []
    with open(files[0], "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages():
            if ch.topic.startswith("/"):
                view_times.append(msg.log_time)
            else:
                raw[ch.topic] = raw.get(ch.topic, 0) + 1
    assert raw[pose_key("sim", "r1")] == 500 and raw[pose_key("sim", "r2")] == 5, raw
    assert counters["view_lagged"] == 500, counters
    assert view_times and min(view_times) >= fresh, "a stale message was drawn in the view channels"
    assert counters["view_written"] == len(view_times) and counters["dropped"] == 0, counters
