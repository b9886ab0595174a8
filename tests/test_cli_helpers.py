"""tests/cli_helpers.py's in-process command runner: a command's output is its own thread's
writes only, whatever other threads print or log meanwhile; one command at a time; the
process's streams and logging as they were afterwards, a hung command's included."""
from __future__ import annotations

import logging
import sys
import threading

from tests.cli_helpers import covfleet_in_process, run_routed

WAIT = 10.0  # s: generous on a loaded machine; every wait below ends on an event first


def test_another_threads_prints_and_warnings_are_not_the_commands_output(capsys):
    started, spoke = threading.Event(), threading.Event()
    log = logging.getLogger("covfleet.test_cli_helpers")

    def command() -> int:
        print("the command's line")
        started.set()
        assert spoke.wait(WAIT)
        print("the command's second line")
        print("the command's error line", file=sys.stderr)
        log.warning("the command's warning")
        return 3

    def bystander() -> None:
        assert started.wait(WAIT)
        print("a bystander's line")
        print("a bystander's error line", file=sys.stderr)
        log.warning("a bystander's warning")
        spoke.set()

    other = threading.Thread(target=bystander)
    other.start()
    finished, code, out, err = run_routed(command, name="test command", timeout=WAIT)
    other.join(WAIT)
    assert finished and code == 3
    assert out == "the command's line\nthe command's second line\n", out
    assert "the command's error line\n" in err and "the command's warning" in err, err
    assert "bystander" not in out + err, (out, err)
    # the bystander's writes went where they go outside a command (here, pytest's capture)
    seen = capsys.readouterr()
    assert "a bystander's line" in seen.out and "a bystander's error line" in seen.err, seen
    assert "command's" not in seen.out + seen.err, seen


def test_two_callers_at_once_each_get_their_own_output_and_the_streams_are_restored():
    before = sys.stdout, sys.stderr
    handlers, level = list(logging.getLogger().handlers), logging.getLogger().level
    results: dict[str, tuple] = {}

    def caller(tag: str) -> None:
        def command() -> int:
            for k in range(200):
                print(f"{tag} {k}")
            logging.getLogger().setLevel(logging.DEBUG)  # as a service's setup_logging does
            return 0
        results[tag] = run_routed(command, name=tag, timeout=WAIT)

    threads = [threading.Thread(target=caller, args=(tag,)) for tag in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT)
    for tag in ("a", "b"):
        finished, code, out, _err = results[tag]
        assert finished and code == 0
        assert out == "".join(f"{tag} {k}\n" for k in range(200)), out[:200]
    assert (sys.stdout, sys.stderr) == before
    assert logging.getLogger().handlers == handlers and logging.getLogger().level == level


def test_a_command_that_runs_another_in_process_is_an_error_not_a_deadlock():
    def command() -> int:
        run_routed(lambda: 0, name="inner", timeout=WAIT)
        return 0

    finished, code, _out, err = run_routed(command, name="outer", timeout=WAIT)
    assert finished and code == 1
    assert "RuntimeError: inner: an in-process covfleet command may not run another one" in err, err


def test_a_hung_command_is_reported_and_its_later_writes_are_the_processes(capsys):
    release, done = threading.Event(), threading.Event()

    def command() -> int:
        print("before the hang")
        release.wait(WAIT)
        print("after the hang")
        done.set()
        return 0

    before = sys.stdout
    finished, code, out, _err = run_routed(command, name="hung", timeout=0.3)
    assert not finished and code is None and out == "before the hang\n"
    assert sys.stdout is before
    release.set()
    assert done.wait(WAIT)
    assert "after the hang" in capsys.readouterr().out
    # and the next command runs (the hung one holds nothing)
    finished, code, out, _err = run_routed(lambda: print("next") or 0, name="next", timeout=WAIT)
    assert finished and code == 0 and out == "next\n"


def test_covfleet_in_process_gives_the_commands_exit_status_and_words(tmp_path):
    missing = tmp_path / "missing.toml"
    res = covfleet_in_process("check", "--config", str(missing))
    assert res.returncode == 2, res
    assert str(missing) in res.stderr and res.stdout == "", res
