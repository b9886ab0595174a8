"""The base every covfleet service runs on.

    lab = load_lab_for(args.config)                    # LabConfigError with the reason on a bad file
    with Service("planner", "main", lab, config={"scheme": "awgv"}) as svc:
        svc.bus.subscribe(all_robots_key(lab.name, "pose"), RobotPose, on_pose)
        svc.run_periodic(0.1, step)                    # until SIGTERM/SIGINT
    # leaving the block undeclares everything and closes the session

What it does: logging set-up, the bus opened from the lab file, the liveliness token
covfleet/<lab>/alive/<service>/<instance>, the status queryable
covfleet/<lab>/svc/<service>/<instance>/status (counters, config, version), SIGTERM and
SIGINT turned into `stop` (an Event; the default SIGTERM would kill Python without cleanup),
and a drift-free periodic loop whose overruns are counted.
"""
from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from pydantic import JsonValue

from common.bus import Bus, open_bus
from services.version import package_version
from common.wire.keys import alive_key, check_id, status_key
from common.files.lab import LabConfig, load_lab, parse_lab
from common.wire.messages import ServiceStatus, now_ns

VERSION = package_version()  # in every status; `covfleet --version` says the same


def setup_logging(level: str | int = "INFO") -> None:
    """One line per record on stderr: time, level, logger, message."""
    if isinstance(level, str):
        level = logging.getLevelName(level.upper())
        if not isinstance(level, int):
            level = logging.INFO
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)
    root.setLevel(level)


# Test-only: a service whose wall clock is this many seconds off (e.g. "+2.0"), to show that the
# time rules (common/trust/clock.py) hold with unsynchronised clocks. Read here and nowhere else.
TEST_CLOCK_OFFSET_ENV = "COVFLEET_TEST_CLOCK_OFFSET"
_clock_shift_s: float | None = None


def apply_test_clock_offset() -> float:
    """Shift this process's wall clock (time.time, time.time_ns) by $COVFLEET_TEST_CLOCK_OFFSET s,
    as a machine whose clock is off would; monotonic time is untouched. Returns the shift (0: none)."""
    global _clock_shift_s
    if _clock_shift_s is not None:
        return _clock_shift_s
    raw = os.environ.get(TEST_CLOCK_OFFSET_ENV, "")
    try:
        shift = float(raw) if raw else 0.0
    except ValueError:
        shift = 0.0
    if not (abs(shift) <= 3600.0):
        shift = 0.0
    _clock_shift_s = shift
    if shift:
        real_time, real_time_ns, shift_ns = time.time, time.time_ns, int(shift * 1e9)
        time.time = lambda: real_time() + shift  # type: ignore[assignment]
        time.time_ns = lambda: real_time_ns() + shift_ns  # type: ignore[assignment]
        logging.getLogger("covfleet").warning("TEST: this process's wall clock is shifted by %+.3f s (%s)",
                                              shift, TEST_CLOCK_OFFSET_ENV)
    return shift


def load_lab_for(path: str | None) -> LabConfig:
    """The lab file at `path` (or the defaults when None); a bad file raises LabConfigError (a CovfleetError: the CLI prints it, exit 2)."""
    apply_test_clock_offset()
    return load_lab(path) if path else parse_lab({}, source="default lab")


class PeriodicLoop:
    """A drift-free schedule: deadline k is start + k·period (monotonic clock, seconds).

    When a step overruns its deadline the overrun is counted; if whole periods were missed
    they are skipped (counted in `skipped`) instead of run back to back, so the phase stays
    anchored to the start.
    """

    def __init__(self, period: float, *, start: float | None = None) -> None:
        if not period > 0:
            raise ValueError(f"period {period!r} s must be > 0")
        self.period = float(period)
        self.next_deadline = (time.monotonic() if start is None else start) + self.period
        self.iterations = 0
        self.overruns = 0
        self.skipped = 0
        self.max_lateness = 0.0  # s by which a step ended after its next deadline

    def wait(self, stop: threading.Event) -> bool:
        """Sleep until the next deadline; False when `stop` was set meanwhile."""
        delay = self.next_deadline - time.monotonic()
        if delay > 0:
            if stop.wait(delay):
                return False
        return not stop.is_set()

    def advance(self) -> None:
        """Call after each step: moves the deadline on by one period, counting overruns."""
        self.iterations += 1
        now = time.monotonic()
        self.next_deadline += self.period
        late = now - self.next_deadline
        if late > 0:
            self.overruns += 1
            self.max_lateness = max(self.max_lateness, late)
            missed = int(late // self.period) + 1
            self.skipped += missed
            self.next_deadline += missed * self.period

    def counters(self) -> dict[str, int]:
        return {"loop_iterations": self.iterations, "loop_overruns": self.overruns,
                "loop_skipped": self.skipped, "loop_max_lateness_us": int(self.max_lateness * 1e6)}


class Service:
    """One running service instance on the lab's bus (a context manager)."""

    def __init__(self, name: str, instance: str, lab: LabConfig, *,
                 config: dict[str, JsonValue] | None = None, mode: str | None = None,
                 connect: list[str] | None = None, listen: list[str] | None = None,
                 handle_signals: bool = True, open_retry: float = 5.0) -> None:
        shift = apply_test_clock_offset()
        self.name = check_id(name, "service")
        self.instance = check_id(instance, "instance")
        self.lab = lab
        self.log = logging.getLogger(f"covfleet.{name}.{instance}")
        self.stop = threading.Event()
        self.counters: Counter[str] = Counter()
        self.config: dict[str, JsonValue] = dict(config or {})
        if shift:
            self.config["test_clock_offset_s"] = shift  # said in the status: this clock is off on purpose
        self.started = now_ns()
        self.loop: PeriodicLoop | None = None
        self._status_hooks: list[Callable[[], dict[str, int]]] = []
        self._old_handlers: dict[int, Any] = {}
        self.alive_key = alive_key(lab.name, self.name, self.instance)
        self.status_key = status_key(lab.name, self.name, self.instance)
        try:
            ServiceStatus(stamp=self.started, service=self.name, instance=self.instance, version=VERSION, started=self.started,
                          lab=lab.name, config=self.config)
        except ValueError as exc:  # fail at start, not at the first status query
            raise ValueError(f"service {name}: config is not a finite JSON object: {exc}") from None
        if handle_signals:
            self._install_signal_handlers()
        # certificate role for {role} in the lab file's TLS paths
        self._bus_args = dict(mode=mode, connect=connect, listen=listen, retry_for=open_retry, logger=self.log,
                              role=f"bridge-{self.instance}" if self.name == "bridge" else self.name)
        self._safety_bus: Bus | None = None
        try:
            self.bus: Bus = open_bus(lab, **self._bus_args)
        except BaseException:
            self._restore_signal_handlers()
            raise
        try:
            self.bus.declare_status(self.status_key, self.status)
            self.bus.declare_token(self.alive_key)
        except BaseException:
            self.bus.close()
            self._restore_signal_handlers()
            raise
        self.log.info("started (lab %s, pid %d)", lab.name, os.getpid())

    # -- status ----------------------------------------------------------------
    def add_counters(self, hook: Callable[[], dict[str, int]]) -> None:
        """Add a source of counters to the status (e.g. a TypedSubscriber.counters)."""
        self._status_hooks.append(hook)

    def status(self) -> ServiceStatus:
        counters = dict(self.counters)
        counters.update(self.bus.counters())
        if self.loop is not None:
            counters.update(self.loop.counters())
        for hook in self._status_hooks:
            try:
                counters.update(hook())
            except Exception:
                self.log.exception("status hook failed")
        return ServiceStatus(stamp=now_ns(), service=self.name, instance=self.instance, version=VERSION,
                             started=self.started, lab=self.lab.name, pid=os.getpid(),
                             counters={k[:64]: int(v) for k, v in list(counters.items())[:256]},
                             config=self.config)

    # -- signals and loops -----------------------------------------------------
    def _install_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return  # signal handlers can only be set from the main thread
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._old_handlers[sig] = signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, _frame: Any) -> None:
        self.log.info("received %s: stopping", signal.Signals(signum).name)
        self.stop.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until stop (True) or timeout (False)."""
        return self.stop.wait(timeout)

    def run_periodic(self, period: float, step: Callable[[int], None], *,
                     duration: float | None = None) -> PeriodicLoop:
        """Call step(k) every `period` s on a drift-free schedule until stop (or `duration` s).

        An exception in step is logged, counted (`step_errors`) and the loop goes on.
        """
        loop = PeriodicLoop(period)
        self.loop = loop
        end = None if duration is None else time.monotonic() + duration
        while loop.wait(self.stop):
            if end is not None and time.monotonic() >= end:
                break
            try:
                step(loop.iterations)
            except Exception:
                self.counters["step_errors"] += 1
                if self.counters["step_errors"] in (1, 10, 100) or self.counters["step_errors"] % 1000 == 0:
                    self.log.exception("step %d failed (#%d)", loop.iterations, self.counters["step_errors"])
            loop.advance()
        return loop

    def safety_bus(self) -> Bus:
        """A second session to the same router, for the e-stop alone: its own link and its own
        receive task, so a flood on any data key (queued on the main session's socket) is never
        in front of an engage. Opened on first use, closed with the service."""
        if self._safety_bus is None:
            if (self._bus_args["mode"] or self.lab.network.mode) == "router":
                raise ValueError(f"service {self.name}: a router has no second session")
            self._safety_bus = open_bus(self.lab, **{**self._bus_args, "listen": []})  # it listens nowhere
        return self._safety_bus

    # -- lifecycle -------------------------------------------------------------
    def close(self) -> None:
        """Undeclare everything, close the sessions, restore the signal handlers."""
        self.stop.set()
        if self._safety_bus is not None:
            self._safety_bus.close()
        self.bus.close()
        self._restore_signal_handlers()
        self.log.info("stopped")

    def _restore_signal_handlers(self) -> None:
        for sig, handler in self._old_handlers.items():
            try:
                signal.signal(sig, handler)
            except (ValueError, TypeError):
                pass
        self._old_handlers.clear()

    def __enter__(self) -> "Service":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
