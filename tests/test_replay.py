"""covfleet replay on a recording the loopback lab makes in the test: a live subscriber behind a
real `covfleet router` must see the recorded keys, payload bytes, encodings and order."""
from __future__ import annotations

import fnmatch
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh

from common.runs import RunFile
from services.recorder.replay import is_liveliness_channel, matches, plan_replay, rename_lab
from tests.bus_helpers import covfleet, free_port, start_router, write_lab
from tests.run_helpers import LAB_NAME
from tests.cli_helpers import covfleet_in_process  # commands judged by status and output: no interpreter start-up each

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    directory = tmp_path_factory.mktemp("replay-router")
    port = free_port()
    lab_file = write_lab(directory, "replayrouter", port)
    proc = start_router(lab_file)
    yield f"tcp/127.0.0.1:{port}"
    assert proc.terminate() == 0


class Collector:
    """A client session on the router subscribed to a key expression; keeps every sample."""

    def __init__(self, endpoint: str, key_expr: str) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.samples: list[tuple[str, str, bytes, float]] = []
        self.lock = threading.Lock()
        self.sub = self.session.declare_subscriber(key_expr, self._on)

    def _on(self, sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes(),
                                 time.monotonic()))

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def recorded(path: Path):
    """What a replay publishes: every covfleet message but the recorder's liveliness channel (the Foxglove
    view channels, /floor etc., are derived from these and are no Zenoh keys)."""
    return [r for r in RunFile.open(path).messages() if not is_liveliness_channel(r.topic) and not r.topic.startswith("/")]


def replay_here(capsys, *args: str) -> subprocess.CompletedProcess:
    """`covfleet replay ...` in this process, through the same main() the console script runs."""
    from services.cli import main

    capsys.readouterr()
    code = main(["replay", *args])
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(args, code, out, err)


def replay(path: Path, endpoint: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(covfleet("replay", str(path), "--connect", endpoint, "--settle", "1.0", *args),
                          capture_output=True, text=True, timeout=timeout)


def test_plan_renames_filters_and_keeps_order_and_bytes(recording):
    recs = list(RunFile.open(recording).messages())
    items = plan_replay(recs, lab="elsewhere")
    kept = recorded(recording)
    assert len(items) == len(kept) > 1000
    assert [i.key for i in items] == [rename_lab(r.topic, "elsewhere") for r in kept]
    assert all(i.key.startswith("covfleet/elsewhere/") for i in items)
    assert [i.data for i in items] == [r.data for r in kept]
    assert [i.offset for i in items] == sorted(i.offset for i in items) and items[0].offset == 0.0
    t0 = recs[0].log_time
    first_pose = min((r.log_time - t0) / 1e9 for r in recs if r.topic.endswith("/pose"))
    start, end = first_pose + 1.0, first_pose + 4.0
    poses = plan_replay(recs, topics=["*/pose"], start=start, end=end)
    want = [r for r in recorded(recording) if r.topic.endswith("/pose") and start <= (r.log_time - t0) / 1e9 <= end]
    assert len(poses) == len(want) > 20 and [i.data for i in poses] == [r.data for r in want]
    assert poses[0].offset == 0.0 and 2.5 < poses[-1].offset <= 3.0 + 1e-9  # the 3 s window, re-based
    assert rename_lab("covfleet/a/robot/r1/pose", "b") == "covfleet/b/robot/r1/pose"
    assert rename_lab("other/a/x", "b") == "other/a/x"
    assert matches("covfleet/x/robot/r1/cmd", ["covfleet/*/robot/*/cmd"]) and not matches("covfleet/x/sim/truth", ["*/cmd"])


def test_replay_under_another_lab_name_reproduces_the_sequence(recording, router):
    expected = recorded(recording)
    target = "replayed"
    col = Collector(router, f"covfleet/{target}/**")
    try:
        time.sleep(0.5)
        started = time.monotonic()
        res = replay(recording, router, "--lab", target, "--speed", "8")
        elapsed = time.monotonic() - started
        assert res.returncode == 0, res.stderr
        deadline = time.monotonic() + 10
        while len(col.samples) < len(expected) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        col.close()
    got = col.samples
    assert [s[0] for s in got] == [rename_lab(r.topic, target) for r in expected]
    assert [s[2] for s in got] == [r.data for r in expected]
    assert [s[1] for s in got] == [r.encoding for r in expected]
    assert f"published {len(expected)} messages" in res.stderr
    # timing: the recording spans ~duration s; at x8 the arrivals span about duration/8
    duration = (expected[-1].log_time - expected[0].log_time) / 1e9
    span = got[-1][3] - got[0][3]
    assert span >= 0.8 * duration / 8, (span, duration)
    assert span <= duration / 8 + 3.0, (span, duration)
    assert elapsed >= duration / 8


def test_replay_with_original_keys_topics_and_window(recording, router, capsys):
    recs = recorded(recording)
    t0 = RunFile.open(recording).messages().__next__().log_time  # --start/--end count from the file's first message
    want = [r for r in recs if fnmatch.fnmatchcase(r.topic, "*/robot/r2/*") and 5.0 <= (r.log_time - t0) / 1e9 <= 8.0]
    assert len(want) > 20
    col = Collector(router, f"covfleet/{LAB_NAME}/**")
    try:
        time.sleep(0.5)
        res = replay_here(capsys, str(recording), "--connect", router, "--topics", "*/robot/r2/*", "--start", "5",
                          "--end", "8", "--speed", "inf", "--settle", "1.0")
        assert res.returncode == 0, res.stderr
        deadline = time.monotonic() + 10
        while len(col.samples) < len(want) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # nothing else may arrive
    finally:
        col.close()
    assert [(s[0], s[2]) for s in col.samples] == [(r.topic, r.data) for r in want]


def test_replay_refuses_a_lab_whose_bridges_are_alive(recording, router):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{router}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    token = session.liveliness().declare_token("covfleet/livelab/alive/bridge/r1")
    col = Collector(router, "covfleet/livelab/**")
    try:
        time.sleep(0.5)
        res = replay(recording, router, "--lab", "livelab", "--speed", "inf")
        assert res.returncode == 2
        assert "live bridges" in res.stderr and "covfleet/livelab/alive/bridge/r1" in res.stderr
        assert "Traceback" not in res.stderr
        time.sleep(0.3)
        assert col.samples == []  # nothing reached the live lab
        forced = replay(recording, router, "--lab", "livelab", "--speed", "inf", "--topics", "*/planner/cells",
                        "--force")
        assert forced.returncode == 0, forced.stderr
    finally:
        col.close()
        token.undeclare()
        session.close()


def test_replay_without_a_router_says_so(recording, capsys):
    port = free_port()  # nothing listens there
    res = replay_here(capsys, str(recording), "--connect", f"tcp/127.0.0.1:{port}", "--wait", "0.5")
    assert res.returncode == 2
    assert "no Zenoh router or listening peer reachable" in res.stderr and f"127.0.0.1:{port}" in res.stderr
    assert "Traceback" not in res.stderr


def test_replay_of_a_file_that_is_not_mcap(tmp_path):
    bogus = tmp_path / "run.mcap"
    bogus.write_bytes(b"PK\x03\x04 a zip file, not a recording")
    res = covfleet_in_process("replay", str(bogus), "--connect", "tcp/127.0.0.1:9")
    assert res.returncode == 2
    assert str(bogus) in res.stderr and "not an MCAP file" in res.stderr and "Traceback" not in res.stderr


def test_replay_of_an_unfinished_file_warns_and_publishes_what_was_salvaged(recording, router, tmp_path, capsys):
    data = recording.read_bytes()
    part = tmp_path / "run.mcap.part"
    part.write_bytes(data[: len(data) // 3])
    salvaged = recorded(part)
    assert 0 < len(salvaged) < len(recorded(recording))
    col = Collector(router, "covfleet/partial/**")
    try:
        time.sleep(0.5)
        # settle long enough for a loaded router to deliver the burst before the session closes
        res = replay_here(capsys, str(part), "--connect", router, "--lab", "partial", "--speed", "inf", "--settle", "3.0")
        assert res.returncode == 0, res.stderr
        assert "warning" in res.stderr and "unfinished MCAP file" in res.stderr and "salvaged" in res.stderr
        deadline = time.monotonic() + 10
        while len(col.samples) < len(salvaged) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        col.close()
    assert [s[2] for s in col.samples] == [r.data for r in salvaged]


def test_bad_options_are_refused(recording, capsys):
    for args, needle in ((["--speed", "0"], "--speed"), (["--lab", "bad/name"], "--lab"),
                         (["--start", "5", "--end", "1"], "--end")):
        res = replay_here(capsys, str(recording), "--connect", "tcp/127.0.0.1:9", *args)
        assert res.returncode == 2 and needle in res.stderr and "Traceback" not in res.stderr, (args, res.stderr)


def test_loop_repeats_until_sigterm(recording, router):
    cells = [r for r in recorded(recording) if r.topic.endswith("/planner/cells")]
    col = Collector(router, "covfleet/looped/**")
    proc = subprocess.Popen(covfleet("replay", str(recording), "--connect", router, "--lab", "looped", "--loop",
                                     "--speed", "inf", "--topics", "*/planner/cells", "--settle", "1.0"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while len(col.samples) < 2 * len(cells) + 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read()  # still looping
        proc.terminate()  # SIGTERM: stop cleanly
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        col.close()
    assert proc.returncode == 0, err
    got = [s[2] for s in col.samples]
    assert len(got) > 2 * len(cells)
    one_pass = [r.data for r in cells]
    assert got[: 2 * len(cells)] == one_pass + one_pass  # the second pass starts again at the beginning
    assert "published" in err


def test_progress_bar_on_a_terminal(recording, router):
    import os
    import pty

    master, slave = pty.openpty()
    try:
        proc = subprocess.Popen(covfleet("replay", str(recording), "--connect", router, "--lab", "ontty",
                                         "--speed", "inf", "--topics", "*/planner/cells", "--settle", "0.2"),
                                stdout=subprocess.DEVNULL, stderr=slave, stdin=subprocess.DEVNULL)
        os.close(slave)
        chunks = []
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:  # EIO: the child closed the terminal
                break
            if not data:
                break
            chunks.append(data)
        assert proc.wait(timeout=30) == 0
    finally:
        os.close(master)
    text = b"".join(chunks).decode(errors="replace")
    n = len([r for r in recorded(recording) if r.topic.endswith("/planner/cells")])
    assert "\r[" in text and "#" in text and f"{n}/{n} msgs" in text, text[-500:]
