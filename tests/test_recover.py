"""recover and reading unfinished files, on a recording the loopback lab makes in the test.

A file truncated anywhere must be recovered up to its last complete (flushed) chunk: the
expected messages are found independently by walking the finished file's chunks."""
from __future__ import annotations

import random
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.records import Message as McapMessage

from common.wire.messages import RobotPose
from common.runs import NotMcapError, RunFile, load_run
from services.recorder.recover import RecoverError, recover
from tests.bus_helpers import covfleet
from tests.cli_helpers import covfleet_in_process  # commands judged by status and output: no interpreter start-up each

pytestmark = pytest.mark.slow


def chunk_ends(path: Path) -> list[tuple[int, list[tuple[int, int, bytes]]]]:
    """(byte offset where each chunk record ends, its messages as (channel, log_time, data))."""
    out = []
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True)
        for rec in reader.records:
            if isinstance(rec, Chunk):
                msgs = [(m.channel_id, m.log_time, bytes(m.data)) for m in breakup_chunk(rec)
                        if isinstance(m, McapMessage)]
                out.append((f.tell(), msgs))
    return out


def read_back(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        return [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages(log_time_order=True)]


def topics_by_channel(path: Path) -> dict[int, str]:
    with open(path, "rb") as f:
        return {cid: ch.topic for cid, ch in make_reader(f).get_summary().channels.items()}


def test_the_recording_has_several_chunks(recording):
    # The recorder flushes every second: a 12 s run must give many chunks, or the truncation
    # test below would only ever cut the first one.
    assert len(chunk_ends(recording)) >= 5


def test_truncated_at_random_points_is_recovered_up_to_its_last_complete_chunk(recording, tmp_path):
    data = recording.read_bytes()
    chunks = chunk_ends(recording)
    topic_of = topics_by_channel(recording)
    rng = random.Random(20261213)
    # random cuts, plus the edge cases: just the magic, just before / at / after a chunk end
    cuts = sorted({rng.randrange(9, len(data)) for _ in range(12)}
                  | {8, chunks[1][0] - 1, chunks[1][0], chunks[1][0] + 1, len(data) - 30})
    for cut in cuts:
        broken = tmp_path / f"cut{cut}.mcap.part"
        broken.write_bytes(data[:cut])
        with pytest.raises(Exception):  # what the notes say: make_reader cannot read a torn file
            with open(broken, "rb") as f:
                list(make_reader(f).iter_messages())
        expected = sorted(((topic_of[c], t, d) for end, msgs in chunks if end <= cut for c, t, d in msgs),
                          key=lambda m: m[1])
        fixed = tmp_path / f"fixed{cut}.mcap"
        report = recover(broken, fixed)
        got = read_back(fixed)
        assert [g[1] for g in got] == sorted(g[1] for g in got)
        assert sorted(got) == sorted(expected), f"cut at {cut} of {len(data)} bytes"
        assert report.messages == len(expected)
        assert not report.salvage.complete
        assert report.salvage.bytes_read <= cut
        # what was salvaged ends at the last complete chunk
        last_end = max((end for end, _ in chunks if end <= cut), default=0)
        assert report.salvage.bytes_read >= last_end


def test_recovered_file_keeps_channels_schemas_and_metadata(recording, tmp_path):
    cut = len(recording.read_bytes()) // 2
    broken = tmp_path / "half.mcap"
    broken.write_bytes(recording.read_bytes()[:cut])
    fixed = tmp_path / "fixed.mcap"
    recover(broken, fixed)
    with open(recording, "rb") as f:
        orig = make_reader(f).get_summary()
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        md = {m.name: m.metadata for m in reader.iter_metadata()}
    assert summary.statistics.message_count > 0 and summary.chunk_indexes
    orig_channels = {c.topic: c for c in orig.channels.values()}
    for ch in summary.channels.values():
        o = orig_channels[ch.topic]
        assert ch.metadata == o.metadata and ch.message_encoding == o.message_encoding
        assert summary.schemas[ch.schema_id].data == orig.schemas[o.schema_id].data
    assert md["covfleet.recording"]["lab"] == "h6rec"
    assert md["covfleet.recovered"]["complete"] == "false"


def test_recovering_a_finished_file_keeps_every_message(recording, tmp_path):
    fixed = tmp_path / "copy.mcap"
    report = recover(recording, fixed)
    assert report.salvage.complete
    assert read_back(fixed) == read_back(recording)


def test_unfinished_file_is_read_with_a_salvage_warning(recording, tmp_path):
    data = recording.read_bytes()
    part = tmp_path / "run.mcap.part"
    part.write_bytes(data[: int(len(data) * 0.6)])
    run = RunFile.open(part)
    assert not run.complete
    warning = run.salvage.warning()
    assert warning is not None and "salvaged" in warning and str(run.salvage.messages) in warning
    full = load_run(recording)
    partial = load_run(part)
    assert 0 < partial.messages < full.messages
    assert partial.salvage is not None and not partial.salvage.complete
    assert RunFile.open(recording).salvage.warning() is None


def test_recover_command_and_its_refusals(recording, tmp_path, capsys):
    from services.cli import main

    broken = tmp_path / "b.mcap.part"
    broken.write_bytes(recording.read_bytes()[:200_000])
    fixed = tmp_path / "f.mcap"
    assert main(["recover", str(broken), str(fixed)]) == 0
    out = capsys.readouterr().out
    assert "messages" in out and "unfinished" in out
    assert main(["recover", str(broken), str(fixed)]) == 2
    assert "already exists" in capsys.readouterr().err
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("this is a text file\n")
    bad = covfleet_in_process("recover", str(not_mcap), str(tmp_path / "x.mcap"))
    assert bad.returncode == 2
    assert str(not_mcap) in bad.stderr and "not an MCAP file" in bad.stderr and "Traceback" not in bad.stderr
    with pytest.raises(NotMcapError, match="no such file"):
        recover(tmp_path / "missing.mcap", tmp_path / "y.mcap")
    with pytest.raises(RecoverError, match="another file"):
        recover(fixed, fixed, overwrite=True)


def test_recorder_killed_mid_run_is_recovered_and_readable(tmp_path):
    """A real `covfleet recorder` SIGKILLed while recording: its .part is unreadable by
    make_reader; recover gives back every message it had flushed, in order."""
    import time

    from common.bus import open_bus
    from common.wire.keys import pose_key
    from common.files.lab import load_lab
    from tests.bus_helpers import Proc, free_port, start_router, write_lab

    port = free_port()
    lab_file = write_lab(tmp_path, "crashlab", port)
    router = start_router(lab_file)
    try:
        rec = Proc(covfleet("recorder", "--config", str(lab_file), "--out", str(tmp_path), "--name", "crash",
                            "--flush-seconds", "0.3", "--log-level", "WARNING"))
        rec.wait_line("covfleet recorder: recording")
        bus = open_bus(load_lab(lab_file))
        try:
            pub = bus.publisher(pose_key("crashlab", "r1"), RobotPose)
            time.sleep(0.5)
            sent = []
            for seq in range(300):
                msg = RobotPose(stamp=time.time_ns(), seq=seq, robot="r1", x=0.001 * seq, y=0.0, theta=0.0,
                                uncertainty=0.03, marker=10)
                pub.put(msg)
                sent.append(msg.model_dump_json().encode())
                time.sleep(0.004)
            time.sleep(1.2)  # several flush periods with nothing new: all of it is on disk
            rec.kill()       # SIGKILL: no finish(), no rename
        finally:
            bus.close()
    finally:
        router.terminate()
    part = tmp_path / "crash.mcap.part"
    assert part.exists() and not (tmp_path / "crash.mcap").exists()
    with pytest.raises(Exception):
        with open(part, "rb") as f:
            list(make_reader(f).iter_messages())
    res = covfleet_in_process("recover", str(part), str(tmp_path / "fixed.mcap"))
    assert res.returncode == 0, res.stderr
    got = [d for topic, _, d in read_back(tmp_path / "fixed.mcap") if topic.endswith("/robot/r1/pose")]
    assert got == sent
