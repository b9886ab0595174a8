"""Issue 10 point 7: `covfleet up --sim` supervises its services as the lab's systemd units do
(Restart=on-failure): a service killed with SIGKILL is started again, the run goes on, and
summary.json counts the restart; a service that keeps failing ends the run (exit 1)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parents[1]


def children(pid: int, service: str) -> list[int]:
    """PIDs of `pid`'s child processes running `covfleet <service>`."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid and b"services.cli" in argv and service.encode() in argv[argv.index(b"services.cli") + 1:][:1]:
            found.append(int(entry.name))
    return found


def wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def start_up(out: Path, seconds: float, robots: int = 3) -> tuple[subprocess.Popen, Path]:
    """`covfleet up --sim` with its stderr (progress) in a file the test can read while it runs."""
    out.mkdir(parents=True)
    err = out.parent / "up.stderr"
    with open(err, "wb") as f:
        up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--sim", "--seconds", str(seconds),
                               "--robots", str(robots), "--out", str(out),
                               "--no-figure"],  # summary.json is what is checked (figure: test_loopback_lab)
                              cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=f, text=True)
    return up, err


def running(err: Path) -> bool:
    """The lab is up and watched: `up` prints progress lines (`... s  H_a ...`) only then."""
    return " H_a " in err.read_text(errors="replace")


# the restarted planner's snapshots (10 per s) the test waits to see before it ends the run with
# Ctrl-C: four times what the recording must hold, so the recorder (stopped last) has them all
SEEN_AFTER_RESTART = 20


def test_a_killed_planner_is_restarted_and_the_run_goes_on(tmp_path):
    from common.bus import open_bus
    from common.files.lab import load_lab
    from common.wire.keys import cells_key
    from common.wire.messages import CoverageSnapshot

    out = tmp_path / "up"
    up, err = start_up(out, seconds=40)
    bus = None
    try:
        wait_for(lambda: running(err), 120, "the lab to start")
        first = children(up.pid, "planner")[0]
        assert up.poll() is None, up.communicate()
        # the test's own view of the planner's snapshots: the run ends once the restarted planner
        # has published for a while, not after all 40 s (still at 40 s at the latest, as before)
        lab = load_lab(out / "lab.toml")
        bus = open_bus(lab, retry_for=10.0)
        seen: list[int] = []
        bus.subscribe(cells_key(lab.name), CoverageSnapshot, lambda s, _k: seen.append(s.stamp))
        killed_ns = time.time_ns()
        os.kill(first, signal.SIGKILL)
        second = wait_for(lambda: [p for p in children(up.pid, "planner") if p != first], 10,
                          "the planner to be restarted")[0]
        assert second != first
        deadline = time.monotonic() + 120
        while up.poll() is None and time.monotonic() < deadline:
            if sum(s > killed_ns + 1_000_000_000 for s in list(seen)) >= SEEN_AFTER_RESTART:
                up.send_signal(signal.SIGINT)  # Ctrl-C: `up` stops the lab and writes its summary, exit 0
                break
            time.sleep(0.1)
        bus.close()  # before the lab's router goes
        bus = None
        stdout, _ = up.communicate(timeout=120)
        stderr = err.read_text()
    finally:
        if bus is not None:
            bus.close()
        if up.poll() is None:
            up.send_signal(signal.SIGINT)
            up.communicate(timeout=60)
    assert up.returncode == 0, stderr[-3000:]
    assert "planner exited with status -9: restarting it (restart 1)" in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary == json.loads(stdout[stdout.index("{"):])
    assert summary["restarts"] == {"planner": 1}
    assert [(e["service"], e["status"]) for e in summary["restart_events"]] == [("planner", -9)]
    assert summary["exit_codes"]["planner"] == 0  # the restarted planner, stopped by SIGTERM at the end
    assert not (out / "figure.png").exists()  # --no-figure: summary.json only
    # the run went on: the restarted planner's snapshots are in the recording, read back with mcap
    with open(out / "run.mcap", "rb") as f:
        stamps = [json.loads(m.data)["stamp"] for _, c, m in make_reader(f).iter_messages()
                  if c.topic.endswith("/planner/cells")]
    after = [s for s in stamps if s > killed_ns + 1_000_000_000]
    assert len(after) >= 5, (len(stamps), len(after))
    log = (out / "logs" / "planner.log").read_text()
    assert log.count("covfleet") >= 1  # the dead planner's log is kept, the restart appends


def test_a_service_that_keeps_failing_ends_the_run(tmp_path):
    from services.lab.up import RESTART_BURST

    out = tmp_path / "up"
    # one robot: what is tested is the supervision of the tracker, and two more bridges to start
    # (a few CPU seconds on a loaded machine) would add nothing to it
    up, err = start_up(out, seconds=90, robots=1)
    killed: set[int] = set()
    try:  # (a death while the lab starts ends it at once, with the log: wait for the running lab)
        wait_for(lambda: running(err), 120, "the lab to start")
        for _ in range(RESTART_BURST + 1):
            assert up.poll() is None, up.communicate()
            try:
                pid = wait_for(lambda: [p for p in children(up.pid, "tracker") if p not in killed], 15,
                               "a (restarted) tracker")[0]
            except AssertionError:
                up.send_signal(signal.SIGINT)
                up.communicate(timeout=60)
                raise AssertionError(err.read_text()[-3000:]) from None
            os.kill(pid, signal.SIGKILL)
            killed.add(pid)
        up.communicate(timeout=60)
        stderr = err.read_text()
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGINT)
            up.communicate(timeout=60)
    assert up.returncode == 1, stderr[-3000:]
    assert f"tracker keeps failing: exited with status -9 after {RESTART_BURST} restarts" in stderr
    assert stderr.count("tracker exited with status -9: restarting it") == RESTART_BURST
    assert "Traceback" not in stderr
