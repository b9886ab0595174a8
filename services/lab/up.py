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
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from common.keys import parse_key

STOP_TIMEOUT = 10.0   # s a service gets to finish after SIGTERM before SIGKILL
START_TIMEOUT = 30.0  # s for every service to come up
RESTART_BURST = 5       # restarts of one service ...
RESTART_INTERVAL = 30.0  # ... within this many s: it keeps failing, the run ends


class LabStartError(RuntimeError):
    """A service did not come up; the message names it and quotes its log."""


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
        """SIGTERM each named service (default: all, in reverse start order, planner first)."""
        order = names or [p.name for p in reversed(self.procs)]
        if names is None and "planner" in order:
            order.remove("planner")
            order.insert(0, "planner")
        codes: dict[str, int | None] = {}
        for name in order:
            p = self.get(name)
            if p.popen.poll() is None:
                try:
                    p.popen.send_signal(signal.SIGTERM)
                    p.popen.wait(STOP_TIMEOUT)
                except subprocess.TimeoutExpired:
                    p.popen.kill()
                    p.popen.wait()
            codes[name] = p.popen.returncode
        return codes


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


class Monitor:
    """The `up` process's own view of the lab: snapshots, commands and liveliness."""

    def __init__(self, lab) -> None:
        from common.bus import open_bus
        from common.keys import alive_all, all_robots_key, cells_key
        from common.messages import CoverageSnapshot, WheelCommand

        self.bus = open_bus(lab, retry_for=10.0)
        self.lock = threading.Lock()
        self.snapshot: CoverageSnapshot | None = None
        self.converged_since: float | None = None
        self.reasons: dict[str, str] = {}
        self.alive: set[str] = set()  # "service/instance" of every live token
        self.health: dict[str, str] = {}  # robot -> RobotState.health when not ok
        self.bus.subscribe(cells_key(lab.name), CoverageSnapshot, self._on_snapshot)
        self.bus.subscribe(all_robots_key(lab.name, "cmd"), WheelCommand, self._on_cmd)
        self.bus.subscribe_alive(alive_all(lab.name), self._on_alive)
        from common.messages import RobotState
        self.bus.subscribe(all_robots_key(lab.name, "state"), RobotState, self._on_state)

    def _on_state(self, st, _key) -> None:
        with self.lock:
            if st.health in ("ok", "unknown"):
                self.health.pop(st.robot, None)
            else:
                self.health[st.robot] = f"{st.health} {st.battery:.1f} V"

    def _on_snapshot(self, snap, _key) -> None:
        with self.lock:
            self.snapshot = snap
            if snap.converged:
                self.converged_since = self.converged_since or time.monotonic()
            else:
                self.converged_since = None

    def _on_cmd(self, cmd, _key) -> None:
        with self.lock:
            self.reasons[cmd.robot] = cmd.reason

    def _on_alive(self, key: str, alive: bool) -> None:
        info = parse_key(key)
        name = f"{info.service}/{info.instance}"
        with self.lock:
            (self.alive.add if alive else self.alive.discard)(name)

    def converged_for(self) -> float:
        with self.lock:
            return 0.0 if self.converged_since is None else time.monotonic() - self.converged_since

    def line(self, elapsed: float) -> str:
        with self.lock:
            snap = self.snapshot
            reasons = dict(self.reasons)
            health = dict(self.health)
        tracked = snap is not None and any(not r.held for r in snap.robots)
        ha = f"{snap.Ha:6.2f} %" if tracked else "   -    "
        rnd = f"round {snap.plan_round:3d}" if snap else "round   -"
        robots = "  ".join(f"{rid} {reasons.get(rid, '-'):<12}" + (f" [{health[rid]}]" if rid in health else "")
                           for rid in sorted(reasons))
        return f"{elapsed:6.1f} s  H_a {ha}  {rnd}  {robots}"

    def close(self) -> None:
        self.bus.close()


class LoopbackLab:
    """The loopback lab as an object: tests and `up` start it, poke it and stop it.

        with LoopbackLab(out_dir, robots=3) as lab:   # writes lab.toml, starts every service
            lab.run(seconds=60)                       # until convergence (or the time is up)
            lab.fleet.get("bridge-r1").popen.kill()   # faults: kill, restart, query, ...
        summary = lab.summary                         # after stop(): from the recorded run.mcap
    """

    def __init__(self, out_dir: str | Path, *, robots: int = 3, lab_name: str = "sim", scheme: str = "awgv",
                 mode: str = "experiment", **lab_options) -> None:
        from services.lab.labfile import write_sim_lab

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
    def start(self) -> "LoopbackLab":
        lab, fleet = self.lab, self.fleet
        endpoint = lab.network.router_listen[0]
        fleet.start("router", "router")
        wait_for(lambda: port_open(endpoint), START_TIMEOUT, f"the router on {endpoint}", fleet)
        self.monitor = Monitor(lab)
        fleet.start("recorder", "recorder", "--out", str(self.out_dir), "--name", "run")
        fleet.start("sim", "sim")
        wait_for(lambda: all(Path(r.port).exists() for r in lab.robots), START_TIMEOUT,
                 "the emulated robots' ptys", fleet)
        fleet.start("tracker", "tracker")
        for r in lab.robots:
            self.start_service(f"bridge-{r.id}", wait=False)
        needed = {"recorder/main", "sim/main", "tracker/main", *(f"bridge/{r.id}" for r in lab.robots)}
        self.wait_alive(needed)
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
            stop_event: threading.Event | None = None) -> bool:
        """Watch the lab until the planner has reported convergence for `settle` s (True) or
        `seconds` pass (False), restarting a service that dies (see supervise; `notice` gets
        one line per restart, default: `progress`); raises LabStartError if one keeps failing."""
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
                                 recordings=recordings)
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
            stop_event: threading.Event | None = None) -> dict:
    """Run the loopback lab until `seconds` pass or the planner has reported convergence for
    `settle` s; returns the summary (also written to out_dir/summary.json)."""
    lab = LoopbackLab(out_dir, robots=robots, lab_name=lab_name, scheme=scheme, mode=mode)
    if stop_event is not None:
        lab.fleet.interrupted = stop_event  # Ctrl-C during start-up stops the waits too
    with lab:
        lab.run(seconds, settle=settle, progress=progress, notice=notice, stop_event=stop_event)
    return lab.summary


def summarise(out_dir: Path, lab, *, duration: float, converged: bool, exit_codes: dict,
              restarts: dict[str, int] | None = None, restart_events: list[dict] | None = None,
              recordings: list[str] | None = None) -> dict:
    """summary.json and figure.png from the recorded run (not from the live monitor)."""
    from services.lab.runfile import load_run

    mcap_path = out_dir / "run.mcap"
    if not mcap_path.exists():
        raise LabStartError(f"{mcap_path} was not written (recorder exit status {exit_codes.get('recorder')})")
    run = load_run(mcap_path)
    snaps = [s for s in run.snapshots if s.robots and not any(r.held for r in s.robots)]
    if not snaps:
        raise LabStartError(f"{mcap_path}: no coverage snapshot with every robot tracked was recorded")
    first, last = snaps[0], snaps[-1]
    inside = guaranteed_disks_inside_cells(lab, last)
    summary = {
        "Ha_initial": round(first.Ha, 3), "Ha_final": round(last.Ha, 3), "Hr_final": round(last.Hr, 3),
        "converged": bool(converged), "robots": len(lab.robots), "duration_s": round(duration, 2),
        "guaranteed_disks_inside_cells": inside, "plan_rounds": last.plan_round,
        "messages_recorded": run.messages, "exit_codes": exit_codes,
        "restarts": dict(restarts or {}), "restart_events": list(restart_events or []),
    }
    if recordings and len(recordings) > 1:  # a restarted recorder: the run continues in these files
        summary["recordings"] = recordings
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    lab_figure(out_dir / "figure.png", lab, run, first, last)
    return summary


def guaranteed_disks_inside_cells(lab, snapshot) -> dict[str, bool]:
    """Per robot: is S_i^g inside G_i, recomputed with the core from the snapshot's poses (AWGV)."""
    from common.cells import Agent, awgv_cells
    from shapely import Point

    region = lab.region_polygon()
    robots = {r.id: r for r in lab.robots}
    agents = [Agent(id=c.robot, position=(c.x, c.y), sensing_radius=robots[c.robot].sensing_radius,
                    uncertainty=robots[c.robot].uncertainty) for c in snapshot.robots]
    cells = awgv_cells(region, agents)
    out = {}
    for a, cell in zip(agents, cells):
        disk = Point(a.position).buffer(a.guaranteed_radius, quad_segs=64)
        out[a.id] = bool(disk.difference(cell).area <= 1e-4 * disk.area)
    return out


def _configuration(lab, snap):
    import numpy as np
    from shapely import Point
    from shapely.geometry import MultiPolygon, Polygon

    from services.figures import Configuration

    robots = {r.id: r for r in lab.robots}
    cells = []
    for c in snap.robots:
        polys = [Polygon(p.exterior, p.holes) for p in c.cell]
        cells.append(MultiPolygon(polys) if len(polys) > 1 else (polys[0] if polys else Polygon()))
    return Configuration(
        positions=np.array([[c.x, c.y] for c in snap.robots]),
        cells=cells,
        sensing=[Point(c.x, c.y).buffer(robots[c.robot].sensing_radius, quad_segs=32) for c in snap.robots],
        uncertainty=np.array([robots[c.robot].uncertainty for c in snap.robots]),
    )


def lab_figure(path: Path, lab, run, first, last) -> Path:
    """The chapter's four panels for a lab run: start, trajectories (tracked poses), end, H_a/H_r."""
    import numpy as np

    from services.figures import coverage_figure

    ids = [c.robot for c in first.robots]
    t0 = first.stamp
    # trajectories sampled on the snapshots' clock from each snapshot's robot positions
    traj, times, ha, hr = [], [], [], []
    for s in run.snapshots:
        if s.stamp < t0:
            continue
        pos = {c.robot: (c.x, c.y) for c in s.robots}
        if all(i in pos for i in ids):
            traj.append([pos[i] for i in ids])
        times.append((s.stamp - t0) / 1e9)
        ha.append(s.Ha)
        hr.append(s.Hr)
    return coverage_figure(path, lab.region_polygon(), np.array(traj), _configuration(lab, first),
                           _configuration(lab, last), np.array(times), np.array(ha), np.array(hr),
                           title=f"covfleet loopback lab: {len(ids)} robots, {first.scheme}")


def up_command(args) -> int:
    if not args.sim:  # the loopback lab is the only lab one process can start; say so, then run it
        print("covfleet up: starting the loopback lab (--sim); a real lab's services run as the systemd "
              "units of deploy/ on their machines", file=sys.stderr)
    from services.cli import UsageError

    out = Path(args.out or time.strftime("runs/up-%Y%m%d-%H%M%S", time.gmtime()))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # before anything starts, not a traceback from the lab file writer
        raise UsageError(f"--out {out}: cannot make the output folder ({exc.strerror})") from None
    tty = sys.stderr.isatty()

    def progress(line: str) -> None:
        if tty:
            sys.stderr.write("\r" + line[:200].ljust(120))
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()

    def notice(line: str) -> None:  # a line of its own, kept on screen above the progress line
        sys.stderr.write(("\n" if tty else "") + "covfleet up: " + line + "\n")
        sys.stderr.flush()

    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(f"covfleet up: loopback lab with {args.robots} robots in {out} (Ctrl-C stops it)", file=sys.stderr)
        summary = run_lab(out, robots=args.robots, seconds=args.seconds, lab_name=args.lab, scheme=args.scheme,
                          mode=args.mode, progress=progress, notice=notice, stop_event=stop)
    except LabStartError as exc:
        if tty:
            sys.stderr.write("\n")
        print(f"covfleet up: {exc}", file=sys.stderr)
        return 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if tty:
        sys.stderr.write("\n")
    print(json.dumps(summary, indent=2))
    print(f"covfleet up: wrote {out / 'run.mcap'}, {out / 'summary.json'}, {out / 'figure.png'}", file=sys.stderr)
    return 0
