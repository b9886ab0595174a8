"""The loopback lab's process supervisor: starts each service as `python -m services.cli ...`
with its log file, checks that none has exited, and stops them in order (SIGTERM, then SIGKILL)."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from common.errors import CovfleetError

STOP_TIMEOUT = 10.0   # s a service gets to finish after SIGTERM before SIGKILL
START_TIMEOUT = 30.0  # s for every service to come up


class LabStartError(CovfleetError, RuntimeError):
    """A service did not come up; the message names it and quotes its log."""

    exit_status = 1  # an operational condition (cannot reach it), not bad input


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log_path: Path
    args: tuple[str, ...] = ()

    def log_tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join("    " + t for t in text[-lines:])


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM me when `up` dies, even by SIGKILL (Linux), so no
    service of a dead lab keeps running and holding its robots' ports."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Fleet:
    """The lab's processes, started and stopped in order."""

    def __init__(self, lab_path: Path, out_dir: Path) -> None:
        self.lab_path = lab_path
        self.logs = out_dir / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.procs: list[Proc] = []
        self.interrupted = threading.Event()  # set by Ctrl-C/SIGTERM: waits give up at once
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", "RUST_LOG": os.environ.get("RUST_LOG", "error")}

    def start(self, name: str, *args: str, append: bool = False) -> Proc:
        log_path = self.logs / f"{name}.log"
        log = open(log_path, "ab" if append else "wb")  # a restart keeps the crash in the log
        cmd = [sys.executable, "-m", "services.cli", *args, "--config", str(self.lab_path)]
        popen = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=self.env,
                                 start_new_session=True,  # Ctrl-C in the terminal reaches only `up`
                                 # the death signal follows the spawning *thread*: only tie it to the main one
                                 preexec_fn=_die_with_parent if threading.current_thread() is threading.main_thread()
                                 else None)
        log.close()
        proc = Proc(name, popen, log_path, tuple(args))
        self.procs.append(proc)
        return proc

    def get(self, name: str) -> Proc:
        return next(p for p in self.procs if p.name == name)

    def check(self) -> None:
        """Raise LabStartError if a service exited."""
        for p in self.procs:
            code = p.popen.poll()
            if code is not None:
                raise LabStartError(f"{p.name} exited with status {code}; its log ({p.log_path}) ends:\n{p.log_tail()}")

    def stop(self, names: list[str] | None = None) -> dict[str, int | None]:
        """SIGTERM each named service (default: all, in reverse start order, planner first).

        Neighbours in that order of one kind (the bridges) are stopped together: each has its
        own robot and nothing between them depends on the order, and one after another cost a
        lab of eight robots seconds at every stop."""
        order = names or [p.name for p in reversed(self.procs)]
        if names is None and "planner" in order:
            order.remove("planner")
            order.insert(0, "planner")
        codes: dict[str, int | None] = {}
        for procs in _groups_by_role([self.get(name) for name in order]):
            running = [p for p in procs if p.popen.poll() is None]
            for p in running:
                p.popen.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + STOP_TIMEOUT
            for p in running:
                try:
                    p.popen.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    p.popen.kill()
                    p.popen.wait()
            for p in procs:
                codes[p.name] = p.popen.returncode
        return codes


def _groups_by_role(procs: list[Proc]) -> list[list[Proc]]:
    """`procs` cut into runs of neighbours of one role (the `covfleet` subcommand each runs:
    bridge, bridge -> one group); the other services stay one per group, in order. Only the
    bridges are many of one role (one per robot)."""
    groups: list[list[Proc]] = []
    for p in procs:
        role = p.args[0] if p.args else None
        if groups and role == "bridge" and groups[-1][0].args[:1] == ("bridge",):
            groups[-1].append(p)
        else:
            groups.append([p])
    return groups


def wait_for(predicate, timeout: float, what: str, fleet: Fleet) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if fleet.interrupted.is_set():
            raise LabStartError(f"interrupted while waiting for {what}")
        fleet.check()
        if predicate():
            return
        time.sleep(0.1)
    raise LabStartError(f"timed out after {timeout:.0f} s waiting for {what}")


def port_open(endpoint: str) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    try:
        with socket.create_connection((host, int(port)), timeout=0.2):
            return True
    except OSError:
        return False
