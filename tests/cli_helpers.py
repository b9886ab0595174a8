"""`covfleet ARGS` run in the test's own process, ended as the process would end.

For tests of what a command says and its exit status on input it must refuse (or accept
without starting anything): services.cli.main is what the installed `covfleet` script and
`python -m services.cli` call, so the answer is the same, without a fresh interpreter's
imports (about a CPU second each, most of such a test's time on a loaded machine).

sys.stdout and sys.stderr are the process's, shared by every thread: while a command runs they
are routers that send a write to the command's own buffers only when the command's thread
makes it, and any other thread's (a lab fixture's monitor, a bus callback, the test itself)
where it went before. Logging is the process's too, and a command sets it up (services'
setup_logging sets the root logger's level and may add a handler): so one command runs at a
time (a second caller waits for the first), and a nested call from inside a command, which
would wait for itself, is an error. A thread that a command starts writes to the process's
streams, not the command's: run such commands as processes."""
from __future__ import annotations

import io
import logging
import subprocess
import sys
import threading
import traceback

_ONE_AT_A_TIME = threading.Lock()  # logging's set-up is process-wide
_ROUTES: dict[int, tuple[io.StringIO, io.StringIO]] = {}  # thread ident -> (stdout, stderr) buffers
_ROUTES_LOCK = threading.Lock()


class _ThreadRouter:
    """A text stream that writes to the calling thread's routed buffer (stream index 0: stdout,
    1: stderr), else to `fallback`, the stream that was in place when it was installed."""

    def __init__(self, index: int, fallback) -> None:
        self._index = index
        self.fallback = fallback

    def _target(self):
        route = _ROUTES.get(threading.get_ident())
        return route[self._index] if route is not None else self.fallback

    def write(self, text: str) -> int:
        return self._target().write(text)

    def flush(self) -> None:
        self._target().flush()

    def __getattr__(self, name: str):  # isatty, encoding, fileno, ...: the target's
        return getattr(self._target(), name)


def run_routed(fn, *, name: str, timeout: float) -> tuple[bool, int | None, str, str]:
    """Run fn() (returning an exit status) in a thread of its own, its prints and its own
    WARNING-and-up log records captured: (finished, exit status, stdout, stderr). An exception
    that escapes fn is what the interpreter prints (a traceback on stderr, exit 1); SystemExit
    is an exit status. Not finished within `timeout` s: (False, None, ...) and the thread left
    running, its writes going to the process's streams from then on."""
    if threading.get_ident() in _ROUTES:
        raise RuntimeError(f"{name}: an in-process covfleet command may not run another one "
                           "(it would wait for itself)")
    if not _ONE_AT_A_TIME.acquire(timeout=timeout):
        raise AssertionError(f"{name}: another in-process covfleet command still running after {timeout} s")
    try:
        return _run_routed(fn, name, timeout)
    finally:
        _ONE_AT_A_TIME.release()


def _run_routed(fn, name: str, timeout: float) -> tuple[bool, int | None, str, str]:
    out, err = io.StringIO(), io.StringIO()
    ended: dict[str, int] = {}

    def call() -> None:
        with _ROUTES_LOCK:
            _ROUTES[threading.get_ident()] = (out, err)
        try:
            ended["code"] = fn()
        except SystemExit as exc:  # argparse's usage errors (exit 2), sys.exit in a handler
            code = exc.code
            if code is not None and not isinstance(code, int):
                print(code, file=err)
                code = 1
            ended["code"] = code or 0
        except BaseException:
            traceback.print_exc(file=err)
            ended["code"] = 1
        finally:
            with _ROUTES_LOCK:
                _ROUTES.pop(threading.get_ident(), None)

    worker = threading.Thread(target=call, name=name, daemon=True)
    # the interpreter's logging.lastResort (WARNING and up, to stderr), for the command's own
    # thread only: another thread's record is not this command's output
    stderr_log = logging.StreamHandler(err)
    stderr_log.setLevel(logging.WARNING)
    stderr_log.addFilter(lambda record: record.thread == worker.ident)
    root = logging.getLogger()
    # a service's setup_logging sets the level (and adds a handler on this call's stderr when
    # the root logger has none): neither may outlive the call
    level, handlers = root.level, list(root.handlers)
    saved = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = _ThreadRouter(0, saved[0]), _ThreadRouter(1, saved[1])
    root.addHandler(stderr_log)
    try:
        worker.start()
        worker.join(timeout)
    finally:
        with _ROUTES_LOCK:  # a hung command's later writes go to the process's streams
            _ROUTES.pop(worker.ident, None)
        for handler in [h for h in root.handlers if h not in handlers]:
            root.removeHandler(handler)
        root.setLevel(level)
        sys.stdout, sys.stderr = saved
    if worker.is_alive():
        return False, None, out.getvalue(), err.getvalue()
    return True, ended["code"], out.getvalue(), err.getvalue()


def covfleet_in_process(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """`covfleet ARGS` as a CompletedProcess (returncode, stdout, stderr). An exception that
    escapes main() is what the interpreter prints (a traceback on stderr, exit 1); a warning
    logged while no handler is set up goes to stderr, as Python's last-resort handler puts it;
    a command still running after `timeout` s is a hang (AssertionError)."""
    from services.cli import main

    finished, code, out, err = run_routed(lambda: main(list(args)), name=f"covfleet {' '.join(args[:1])}",
                                          timeout=timeout)
    assert finished, f"covfleet {' '.join(args)} still running after {timeout} s (a hang)"
    return subprocess.CompletedProcess(["covfleet", *args], code, out, err)
