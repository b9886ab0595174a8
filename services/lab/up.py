"""`covfleet up --sim`: the whole lab on one machine, every service its own process.

router, sim (emulated AmigoBots on ptys), recorder, tracker (synthetic camera), one bridge
per robot, planner: started in that order on 127.0.0.1 only, watched while they run, and
stopped with SIGTERM (planner first, so no new targets; bridges next, so robots get zero and
a clean CLOSE; the recorder and router last, so the file holds everything). Leaves in DIR:
lab.toml, camera.yaml, logs/<service>.log, run.mcap, summary.json and figure.png.

Supervision, as the lab's systemd units (Restart=on-failure) do: once the lab is up, a service
that exits is started again (said in the progress, counted in summary.json's `restarts`); the
run ends only on its time, convergence, Ctrl-C, or a service that keeps failing (more than
RESTART_BURST restarts within RESTART_INTERVAL s, like systemd's StartLimitBurst). A restarted
recorder first turns the killed one's run.mcap.part into run.mcap (`covfleet recover`), then
records to run-restart<k>.mcap.

The jobs: supervisor.py starts, watches and stops the processes; monitor.py is this process's
own view of the bus; summary.py checks and draws the recorded run; this module orchestrates.
"""
from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from services.lab.monitor import Monitor
from services.lab.summary import summarise
from services.lab.supervisor import START_TIMEOUT, Fleet, LabStartError, Proc, port_open, wait_for  # noqa: F401

if TYPE_CHECKING:
    from common.bus import Bus

RESTART_BURST = 5       # restarts of one service ...
RESTART_INTERVAL = 30.0  # ... within this many s: it keeps failing, the run ends


class LoopbackLab:
    """The loopback lab as an object: tests and `up` start it, poke it and stop it.

        with LoopbackLab(out_dir, robots=3) as lab:   # writes lab.toml, starts every service
            lab.run(seconds=60)                       # until convergence (or the time is up)
            lab.fleet.get("bridge-r1").popen.kill()   # faults: kill, restart, query, ...
        summary = lab.summary                         # after stop(): from the recorded run.mcap
    """

    def __init__(self, out_dir: str | Path, *, robots: int = 3, lab_name: str = "sim", scheme: str = "awgv",
                 mode: str = "experiment", view_port: int | None = None, figure: bool = True,
                 **lab_options) -> None:
        from services.lab.labfile import free_port, write_sim_lab

        self.figure = figure  # stop() draws figure.png; False: summary.json only (see summarise)
        # view_port: None = no `covfleet view`, 0 = a free port; in the lab file, so a restart keeps it
        self.view_port = None if view_port is None else (view_port or free_port())
        if self.view_port is not None:
            lab_options["view"] = {**lab_options.get("view", {}), "port": self.view_port}
        self.out_dir = Path(out_dir).resolve()
        self.lab_path, self.lab = write_sim_lab(self.out_dir, robots=robots, name=lab_name, scheme=scheme,
                                                mode=mode, **lab_options)
        for stale in (self.out_dir / "run.mcap", self.out_dir / "run.mcap.part",
                      *self.out_dir.glob("run-restart*.mcap*"), *(Path(r.port) for r in self.lab.robots)):
            stale.unlink(missing_ok=True)  # a crashed earlier run's file or pty link must not pass for this one's
        self.fleet = Fleet(self.lab_path, self.out_dir)
        self.monitor: Monitor | None = None
        self.t_start = time.monotonic()
        self.converged = False
        self.summary: dict | None = None
        self.exit_codes: dict[str, int | None] = {}
        self.restarts: dict[str, int] = {}          # service -> times restarted
        self.restart_events: list[dict] = []        # {"service", "status", "t_s"} in order
        self._restart_times: dict[str, list[float]] = {}

    # -- life cycle ------------------------------------------------------------
    def start(self, *, planner: bool = True, on_bus: Callable[[Bus], None] | None = None) -> "LoopbackLab":
        """Start every service; planner=False: all but the planner (a test drives the robots).
        on_bus(bus): called with the monitor's bus before the recorder starts (a test's own
        subscriptions, so they see all that is recorded)."""
        lab, fleet = self.lab, self.fleet
        endpoint = lab.network.router_listen[0]
        fleet.start("router", "router")
        wait_for(lambda: port_open(endpoint), START_TIMEOUT, f"the router on {endpoint}", fleet)
        self.monitor = Monitor(lab)
        if on_bus is not None:
            on_bus(self.monitor.bus)
        fleet.start("recorder", "recorder", "--out", str(self.out_dir), "--name", "run")
        fleet.start("sim", "sim")
        wait_for(lambda: all(Path(r.port).exists() for r in lab.robots), START_TIMEOUT,
                 "the emulated robots' ptys", fleet)
        fleet.start("tracker", "tracker")
        for r in lab.robots:
            self.start_service(f"bridge-{r.id}", wait=False)
        needed = {"recorder/main", "sim/main", "tracker/main", *(f"bridge/{r.id}" for r in lab.robots)}
        if self.view_port is not None:
            fleet.start("view", "view")  # host and port from the lab file's [view]
            needed.add("view/main")
        self.wait_alive(needed)
        if planner:
            self.start_service("planner")
        self.t_start = time.monotonic()
        return self

    def start_service(self, name: str, *, wait: bool = True) -> Proc:
        """(Re)start one service by its process name: planner, tracker, recorder, sim, bridge-<id>."""
        if name.startswith("bridge-"):
            args, token = ("bridge", "--robot", name[len("bridge-"):]), f"bridge/{name[len('bridge-'):]}"
        else:
            args, token = (name,), f"{name}/main"
        self.fleet.procs = [p for p in self.fleet.procs if p.name != name or p.popen.poll() is None]
        proc = self.fleet.start(name, *args)
        if wait:
            self.wait_alive({token})
        return proc

    def supervise(self, notice=None) -> list[str]:
        """Restart every service that exited (Restart=on-failure); returns their names. Raises
        LabStartError when one has been restarted RESTART_BURST times within RESTART_INTERVAL s."""
        restarted = []
        for proc in list(self.fleet.procs):
            code = proc.popen.poll()
            if code is None:
                continue
            now = time.monotonic()
            recent = [t for t in self._restart_times.get(proc.name, []) if now - t < RESTART_INTERVAL]
            if len(recent) >= RESTART_BURST:
                raise LabStartError(f"{proc.name} keeps failing: exited with status {code} after {len(recent)} "
                                    f"restarts within {RESTART_INTERVAL:.0f} s; its log ({proc.log_path}) ends:\n"
                                    f"{proc.log_tail()}")
            self._restart_times[proc.name] = recent + [now]
            count = self.restarts[proc.name] = self.restarts.get(proc.name, 0) + 1
            self.restart_events.append({"service": proc.name, "status": code, "t_s": round(now - self.t_start, 2)})
            if notice is not None:
                notice(f"{proc.name} exited with status {code}: restarting it (restart {count})")
            self._restart(proc)
            restarted.append(proc.name)
        return restarted

    def _restart(self, proc: Proc) -> Proc:
        args = proc.args
        if proc.name == "recorder":
            self._recover_recording()
            args = ("recorder", "--out", str(self.out_dir), "--name", f"run-restart{self.restarts['recorder']}")
        self.fleet.procs = [p for p in self.fleet.procs if p is not proc]
        return self.fleet.start(proc.name, *args, append=True)

    def _recover_recording(self) -> None:
        """The killed recorder's NAME.mcap.part -> NAME.mcap (what `covfleet recover` does)."""
        from services.recorder.recover import recover

        for part in sorted(self.out_dir.glob("run*.mcap.part")):
            final = part.with_name(part.name[: -len(".part")])
            try:
                recover(part, final)
                part.unlink()
            except Exception as exc:  # an unreadable part: keep it for `covfleet recover` by hand
                print(f"covfleet up: could not recover {part}: {exc}", file=sys.stderr)

    def wait_alive(self, tokens: set[str], timeout: float = START_TIMEOUT) -> None:
        assert self.monitor is not None
        wait_for(lambda: tokens <= self.monitor.alive, timeout, "services " + ", ".join(sorted(tokens)), self.fleet)

    def run(self, seconds: float, *, settle: float = 1.5, progress=None, notice=None,
            stop_event: threading.Event | None = None, stop_on_convergence: bool = True) -> bool:
        """Watch the lab until the planner has reported convergence for `settle` s (True) or
        `seconds` pass (False), restarting a service that dies (see supervise; `notice` gets
        one line per restart, default: `progress`); raises LabStartError if one keeps failing.
        stop_on_convergence=False (`up --view`): note the convergence but keep watching until `seconds`."""
        notice = notice or progress
        assert self.monitor is not None
        t0 = time.monotonic()
        last_print = -1.0
        while not (stop_event is not None and stop_event.is_set()):
            elapsed = time.monotonic() - t0
            if elapsed >= seconds:
                break
            if self.supervise(notice):
                with self.monitor.lock:  # convergence is judged again after a restart
                    self.monitor.converged_since = None
            if self.monitor.converged_for() >= settle:
                self.converged = True
                if stop_on_convergence:
                    break
            if progress is not None and elapsed - last_print >= 0.5:
                progress(self.monitor.line(time.monotonic() - self.t_start))
                last_print = elapsed
            time.sleep(0.05)
        if progress is not None:
            progress(self.monitor.line(time.monotonic() - self.t_start) + ("  converged" if self.converged else ""))
        return self.converged

    def stop(self) -> dict:
        """SIGTERM everything (planner first), then summarise the recorded run."""
        duration = time.monotonic() - self.t_start
        if self.monitor is not None:
            self.monitor.close()
            self.monitor = None
        self.exit_codes = self.fleet.stop()
        recordings = ["run.mcap"] + sorted(p.name for p in self.out_dir.glob("run-restart*.mcap"))
        self.summary = summarise(self.out_dir, self.lab, duration=duration, converged=self.converged,
                                 exit_codes=self.exit_codes, restarts=dict(self.restarts),
                                 restart_events=list(self.restart_events),
                                 recordings=recordings, figure=self.figure)
        return self.summary

    def __enter__(self) -> "LoopbackLab":
        try:
            return self.start()
        except BaseException:
            if self.monitor is not None:  # an open Zenoh session would keep the process alive
                self.monitor.close()
                self.monitor = None
            self.exit_codes = self.fleet.stop()
            raise

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.stop()
        else:  # keep the original error; the processes must still go
            if self.monitor is not None:
                self.monitor.close()
            self.exit_codes = self.fleet.stop()


def run_lab(out_dir: Path, *, robots: int = 3, seconds: float = 60.0, lab_name: str = "sim", scheme: str = "awgv",
            mode: str = "experiment", settle: float = 1.5, progress=None, notice=None,
            stop_event: threading.Event | None = None, view_port: int | None = None, figure: bool = True) -> dict:
    """Run the loopback lab until `seconds` pass or the planner has reported convergence for
    `settle` s; returns the summary (also written to out_dir/summary.json; figure.png unless
    figure=False)."""
    lab = LoopbackLab(out_dir, robots=robots, lab_name=lab_name, scheme=scheme, mode=mode, view_port=view_port,
                      figure=figure)
    if stop_event is not None:
        lab.fleet.interrupted = stop_event  # Ctrl-C during start-up stops the waits too
    with lab:
        if lab.view_port is not None and progress is not None:
            print(f"\ncovfleet up: Foxglove view at ws://127.0.0.1:{lab.view_port} (Foxglove: Open connection -> "
                  "Foxglove WebSocket; layout deploy/foxglove/covfleet-layout.json)", file=sys.stderr, flush=True)
        # with a view someone is watching: keep the lab up until --seconds or Ctrl-C
        lab.run(seconds, settle=settle, progress=progress, notice=notice, stop_event=stop_event,
                stop_on_convergence=view_port is None)
    return lab.summary
