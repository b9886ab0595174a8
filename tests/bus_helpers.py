"""Helpers for tests that need a real bus: free ports, lab files, a `covfleet router`
subprocess, service subprocesses, polling. Everything on 127.0.0.1, scouting off."""
from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from services.lab.labfile import free_port  # noqa: F401  (re-exported for the tests)

REPO = Path(__file__).resolve().parents[1]


def write_lab(directory: Path, name: str, port: int, extra: str = "", filename: str | None = None) -> Path:
    """A minimal lab file whose services connect to (and whose router listens on) 127.0.0.1:port."""
    path = Path(directory) / (filename or f"lab-{name}.toml")
    path.write_text(
        f'name = "{name}"\n{extra}\n'
        "[network]\n"
        f'connect = ["tcp/127.0.0.1:{port}"]\n'
        f'router_listen = ["tcp/127.0.0.1:{port}"]\n'
        "lease_ms = 2000\n"
    )
    return path


def wait_until(predicate: Callable[[], bool], timeout: float = 5.0, interval: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


class Proc:
    """A subprocess whose stdout lines are collected by a thread (so it never blocks on a full pipe)."""

    def __init__(self, args: list[str], *, cwd: Path = REPO) -> None:
        # PYTHONFAULTHANDLER: a process that does not stop is sent SIGABRT, which makes it print
        # every thread's Python stack to stderr first (see terminate)
        env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONFAULTHANDLER="1")
        self.popen = subprocess.Popen(args, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True, env=env)
        self.lines: queue.Queue[str] = queue.Queue()
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        threading.Thread(target=self._pump, args=(self.popen.stdout, self.stdout, True), daemon=True).start()
        threading.Thread(target=self._pump, args=(self.popen.stderr, self.stderr, False), daemon=True).start()

    def _pump(self, stream, sink: list[str], to_queue: bool) -> None:
        for line in stream:
            sink.append(line)
            if to_queue:
                self.lines.put(line)

    def wait_line(self, needle: str, timeout: float = 15.0) -> str:
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or (self.popen.poll() is not None and self.lines.empty()):
                raise AssertionError(f"no line containing {needle!r} from {self.popen.args}; "
                                     f"rc={self.popen.poll()} stdout={''.join(self.stdout)!r} "
                                     f"stderr={''.join(self.stderr)[-2000:]!r}")
            try:
                line = self.lines.get(timeout=min(remaining, 0.1))
            except queue.Empty:
                continue
            if needle in line:
                return line

    def terminate(self, timeout: float = 15.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            # where it waits: SIGABRT makes faulthandler dump every Python thread's stack on stderr
            self.popen.send_signal(signal.SIGABRT)
            try:
                self.popen.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
            time.sleep(0.2)  # the pump threads read the last of stderr
            raise AssertionError(f"{self.popen.args} did not stop within {timeout} s of SIGTERM; its stderr "
                                 f"(with the stacks at SIGABRT) ends:\n{''.join(self.stderr)[-6000:]}") from None

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
        self.popen.wait()


def covfleet(*args: str) -> list[str]:
    # the installed entry point's own call (services.cli:main), without needing the script on PATH
    return [sys.executable, "-c", "import sys; from services.cli import main; sys.exit(main())", *args]


def start_router(lab_file: Path) -> Proc:
    proc = Proc(covfleet("router", "--config", str(lab_file), "--log-level", "WARNING"))
    proc.wait_line("covfleet router: listening on")
    return proc
