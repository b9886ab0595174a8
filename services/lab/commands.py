"""Commands of the lab area: `router`, `status`, `estop`, `up` and `demo` (what `make demo`
runs). Light: heavy imports happen inside the handlers."""
from __future__ import annotations

import argparse

from common.coverage.types import SCHEMES


def _router(args: argparse.Namespace) -> int:
    from common.bus import BusError, endpoints
    from common.errors import UsageError
    from services.lab.router import run_router
    from services.service import load_lab_for, setup_logging

    setup_logging(args.log_level)
    lab = load_lab_for(args.config)
    try:
        listen = endpoints(args.listen) if args.listen else None
        connect = endpoints(args.connect) if args.connect else None
        return run_router(lab, listen=listen, connect=connect, instance=args.id)
    except BusError as exc:
        raise UsageError(str(exc)) from None


def _status(args: argparse.Namespace) -> int:
    import json

    from common.bus import BusError
    from common.errors import UsageError
    from services.lab.console import clock_warnings, lab_status, print_status
    from services.service import load_lab_for, setup_logging

    setup_logging(args.log_level)
    lab = load_lab_for(args.config)
    offsets: dict[tuple[str, str], tuple[float, float]] = {}
    try:
        alive, statuses = lab_status(lab, timeout=args.timeout, offsets=offsets)
    except BusError as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        def with_clock(s):
            off = offsets.get((s.service, s.instance))
            extra = {"clock_offset_s": round(off[0], 6), "clock_offset_bound_s": round(off[1], 6)} if off else {}
            return {**s.model_dump(mode="json"), **extra}
        print(json.dumps({"lab": lab.name, "alive": alive, "status": [with_clock(s) for s in statuses],
                          "warnings": clock_warnings(offsets)}, indent=2))
    else:
        print_status(lab, alive, statuses, offsets=offsets)
    return 0 if alive else 1


def _estop(args: argparse.Namespace) -> int:
    import sys

    from common.bus import BusError
    from common.errors import UsageError
    from services.lab.console import EStopNotConfirmed, estop_answer, send_estop
    from services.service import load_lab_for, setup_logging

    setup_logging(args.log_level)
    lab = load_lab_for(args.config)
    engaged = not args.release
    try:
        msg, matched, alive, verdicts = send_estop(lab, engaged=engaged, reason=args.reason, wait=args.timeout)
    except BusError as exc:
        raise UsageError(str(exc)) from None
    if not alive and not any(verdicts.values()):
        verdicts = {}  # no bridge at all from here: said below, not per robot
    answers = {r: estop_answer(r, v, engaged=engaged, wait=args.timeout, alive=r in alive)
               for r, v in verdicts.items()}
    confirmed = [r for r, (ok, _) in answers.items() if ok]
    failed = [r for r, (ok, _) in answers.items() if not ok]
    done = "ENGAGED" if engaged else "released"
    print(f"e-stop {done if not failed else ('engage' if engaged else 'release') + ' sent'} on covfleet/{lab.name} "
          f"({msg.reason or 'no reason'})" + (f"; confirmed by {', '.join(confirmed)}" if confirmed else ""))
    for robot, (_, words) in answers.items():
        print(f"  {robot}: {words}")
    if failed:
        held = "they may still drive: stop them by hand" if engaged else "they stay stopped"
        raise EStopNotConfirmed(
            f"the {'engage' if engaged else 'release'} did not take on {', '.join(failed)} ({held}):\n"
            + "\n".join(f"  {r}: {answers[r][1]}" for r in failed))
    if not verdicts and matched:
        print("covfleet estop: note: no bridge is visible from here to confirm it (none running, or this "
              "machine's certificate may not see them): check the robots", file=sys.stderr)
    if not matched:
        print("covfleet estop: no subscriber matched: is any bridge running?", file=sys.stderr)
        return 1
    return 0


def _check(args: argparse.Namespace) -> int:
    """Validate a lab file the way every service loads it, plus what the services need of it;
    print a JSON summary. Exit 0, or 2 with the field and the value. Opens no network."""
    import json

    from common.errors import UsageError
    from common.files.lab import load_lab

    lab = load_lab(args.config)
    region = lab.region_polygon()  # planner, bridges, sim and analyze need it
    if not lab.robots:
        raise UsageError(f"{args.config}: robots: the lab needs at least one [[robots]] entry")
    print(json.dumps({"lab": lab.name, "robots": [r.id for r in lab.robots], "scheme": lab.planner.scheme,
                      "region_area_m2": round(region.area, 6), "region_diameter_m": round(region.diameter, 6),
                      "endpoints": lab.network.connect}, indent=2))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    from services.arguments import add_service_arguments

    p = subparsers.add_parser("router", help="run a Zenoh router for the lab (until SIGTERM)",
                              description="A Zenoh router in a Python process: listens on the lab "
                                          "file's network.router_listen (or --listen), scouting off.")
    add_service_arguments(p)
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="another router to connect to (repeatable)")
    p.add_argument("--id", default="main", help="instance id of this router (default main)")
    p.set_defaults(func=_router)

    p = subparsers.add_parser("status", help="list the lab's running services and their counters",
                              description="Ask every service of the lab for its status (liveliness "
                                          "tokens and status queryables). Exit 1 when none is alive.")
    add_service_arguments(p)
    p.add_argument("--timeout", type=float, default=1.0, help="seconds to wait for replies (default 1)")
    p.add_argument("--json", action="store_true", help="print the full statuses as JSON")
    p.set_defaults(func=_status)

    p = subparsers.add_parser("estop", help="engage (or --release) the fleet e-stop",
                              description="Publish an EStop on covfleet/<lab>/fleet/estop: every bridge "
                                          "commands zero velocity until it is released. Each live bridge's "
                                          "answer is printed per robot (engaged / released / refused, with "
                                          "the bridge's reason / no answer). Exit 2 when any live bridge "
                                          "did not take it, 1 when no subscriber matched.")
    add_service_arguments(p)
    p.add_argument("--release", action="store_true", help="release the e-stop instead of engaging it")
    p.add_argument("--reason", default="operator", help="why (recorded with the message)")
    p.add_argument("--timeout", type=float, default=1.0,
                   help="seconds to wait for every live bridge's answer (default 1)")
    p.set_defaults(func=_estop)

    p = subparsers.add_parser("check", help="validate a lab file (no network): exit 0, or 2 naming the field",
                              description="Load LAB.toml as every service does, check that it has what the "
                                          "services need ([region], [[robots]]) and print a JSON summary.")
    p.add_argument("--config", metavar="LAB.toml", required=True, help="lab file to check")
    p.set_defaults(func=_check)

    _register_up(subparsers)


def _register_up(sub) -> None:
    p = sub.add_parser("up", help="start the whole lab as separate processes (loopback lab with --sim)")
    p.add_argument("--sim", action="store_true",
                   help="emulated robots and a synthetic camera on 127.0.0.1 (the only kind `up` starts; "
                        "with no options: the chapter's experiment, 3 robots, R = 0.3 m, r = 0.032 m)")
    p.add_argument("--robots", type=int, default=3, help="number of robots (default 3, the chapter's experiment)")
    p.add_argument("--seconds", type=float, default=60.0, help="stop after this long (default 60 s) or on convergence")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/up-<UTC time>)")
    p.add_argument("--lab", default="sim", help="lab name: key prefix covfleet/<lab> (default sim)")
    p.add_argument("--scheme", choices=SCHEMES, default="awgv")
    p.add_argument("--mode", choices=["experiment", "continuous"], default="experiment")
    p.add_argument("--view", nargs="?", type=int, const=8765, default=None, metavar="PORT", dest="view_port",
                   help="also start `covfleet view` (Foxglove WebSocket on 127.0.0.1:PORT, default 8765); the lab then "
                        "runs until --seconds or Ctrl-C, not only until convergence")
    p.add_argument("--no-figure", action="store_false", dest="figure",
                   help="write summary.json but not figure.png (drawing it costs a few CPU seconds of matplotlib)")
    p.set_defaults(func=_up)
    d = sub.add_parser("demo", help="the main job: the chapter's experiment in the loopback lab")
    d.add_argument("--out", metavar="DIR", default="runs/demo", help="output folder (default runs/demo)")
    d.add_argument("--seconds", type=float, default=60.0)
    d.set_defaults(func=_demo)


def _check_seconds(seconds: float) -> None:
    from common.errors import UsageError
    if not seconds > 0:  # also refuses nan; before anything starts, not after an empty run
        raise UsageError(f"--seconds {seconds}: must be more than 0")


def _up(args) -> int:
    from common.files.lab import parse_lab
    from common.errors import UsageError
    from common.files.specs import MAX_AGENTS
    if not 1 <= args.robots <= MAX_AGENTS:
        raise UsageError(f"--robots {args.robots}: need 1..{MAX_AGENTS} (what the planner's snapshot carries)")
    from services.lab.labfile import start_poses
    try:  # bodies: the floor must hold that many robots without contact
        start_poses(args.robots)
    except ValueError as exc:
        raise UsageError(f"--robots {args.robots}: {exc}") from None
    _check_seconds(args.seconds)
    parse_lab({"name": args.lab}, source="--lab")
    return _up_command(args)


def _demo(args) -> int:
    _check_seconds(args.seconds)
    return _up_command(argparse.Namespace(sim=True, robots=3, seconds=args.seconds, out=args.out, lab="sim",
                                         scheme="awgv", mode="experiment", figure=True))


def _up_command(args) -> int:
    """Run the loopback lab for `covfleet up` / `covfleet demo`: progress on stderr, summary on stdout."""
    import json
    import signal
    import sys
    import threading
    import time
    from pathlib import Path

    from services.lab.supervisor import LabStartError
    from services.lab.up import run_lab

    if not args.sim:  # the loopback lab is the only lab one process can start; say so, then run it
        print("covfleet up: starting the loopback lab (--sim); a real lab's services run as the systemd "
              "units of deploy/ on their machines", file=sys.stderr)
    from common.errors import UsageError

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
                          mode=args.mode, progress=progress, notice=notice, stop_event=stop,
                          view_port=getattr(args, "view_port", None), figure=args.figure)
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
    wrote = [out / "run.mcap", out / "summary.json"] + ([out / "figure.png"] if args.figure else [])
    print(f"covfleet up: wrote {', '.join(map(str, wrote))}", file=sys.stderr)
    return 0
