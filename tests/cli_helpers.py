"""`covfleet ARGS` run in the test's own process, ended as the process would end.

For tests of what a command says and its exit status on input it must refuse (or accept
without starting anything): services.cli.main is what the installed `covfleet` script and
`python -m services.cli` call, so the answer is the same, without a fresh interpreter's
imports (about a CPU second each, most of such a test's time on a loaded machine)."""
from __future__ import annotations

import contextlib
import io
import logging
import subprocess
import threading
import traceback


def covfleet_in_process(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """`covfleet ARGS` as a CompletedProcess (returncode, stdout, stderr). An exception that
    escapes main() is what the interpreter prints (a traceback on stderr, exit 1); a warning
    logged while no handler is set up goes to stderr, as Python's last-resort handler puts it;
    a command still running after `timeout` s is a hang (AssertionError)."""
    from services.cli import main

    out, err = io.StringIO(), io.StringIO()
    ended: dict[str, int] = {}

    def call() -> None:
        try:
            ended["code"] = main(list(args))
        except SystemExit as exc:  # argparse's usage errors (exit 2), sys.exit in a handler
            code = exc.code
            if code is not None and not isinstance(code, int):
                print(code, file=err)
                code = 1
            ended["code"] = code or 0
        except BaseException:
            traceback.print_exc(file=err)
            ended["code"] = 1

    stderr_log = logging.StreamHandler(err)  # the interpreter's logging.lastResort: WARNING and up
    stderr_log.setLevel(logging.WARNING)
    root = logging.getLogger()
    # a service's setup_logging sets the level (and adds a handler on this call's stderr when
    # the root logger has none): neither may outlive the call
    level, handlers = root.level, list(root.handlers)
    root.addHandler(stderr_log)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            worker = threading.Thread(target=call, name=f"covfleet {' '.join(args[:1])}", daemon=True)
            worker.start()
            worker.join(timeout)
    finally:
        for handler in [h for h in root.handlers if h not in handlers]:
            root.removeHandler(handler)
        root.setLevel(level)
    assert not worker.is_alive(), f"covfleet {' '.join(args)} still running after {timeout} s (a hang)"
    return subprocess.CompletedProcess(["covfleet", *args], ended["code"], out.getvalue(), err.getvalue())
