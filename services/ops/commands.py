"""Commands for running lab sessions: `topics`, `echo`, `hz` (looking at the bus), `trial`
(start, stop, home, state) and `teleop`. Light: heavy imports happen inside the handlers.

Every one is a short-lived client of the lab's bus; a router that cannot be reached is a
clear error with exit status 2."""
from __future__ import annotations

import argparse


def _lab_and_bus_errors(args):
    from services.service import load_lab_for, setup_logging

    setup_logging(args.log_level)
    return load_lab_for(args.config)


def _bus_call(fn):
    """Run fn(); the bus's and the key's errors become UsageError (message, exit 2)."""
    from common.bus import BusError
    from common.errors import UsageError
    from services.ops.introspect import IntrospectError

    try:
        return fn()
    except (BusError, IntrospectError) as exc:
        raise UsageError(str(exc)) from None


def _positive(value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not a number") from None
    if not v > 0:  # also refuses nan
        raise argparse.ArgumentTypeError(f"{value!r}: must be more than 0")
    return v


def _topics(args) -> int:
    import json

    from services.ops.introspect import print_topics, topics

    lab = _lab_and_bus_errors(args)
    rows = _bus_call(lambda: topics(lab, seconds=args.seconds))
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print_topics(rows, args.seconds)
    return 0 if rows else 1


def _echo(args) -> int:
    import sys

    from services.ops.introspect import echo, resolve_key

    lab = _lab_and_bus_errors(args)
    key = _bus_call(lambda: resolve_key(lab.name, args.key))
    try:
        n = _bus_call(lambda: echo(lab, key, once=args.once, as_json=args.json, seconds=args.seconds,
                                   count=args.count))
    except KeyboardInterrupt:
        return 0
    if args.once and n == 0:
        print(f"covfleet echo: no message on {key} within {args.seconds:g} s", file=sys.stderr)
        return 1
    return 0


def _hz(args) -> int:
    from services.ops.introspect import hz, resolve_key

    lab = _lab_and_bus_errors(args)
    key = _bus_call(lambda: resolve_key(lab.name, args.key))
    rows = _bus_call(lambda: hz(lab, key, seconds=args.seconds, as_json=args.json))
    return 0 if rows else 1


def _trial(args) -> int:
    import sys

    from services.ops.trial_client import NoPlannerError, describe, request
    from services.planner.trial import who_am_i

    from pydantic import ValidationError

    from common.wire.messages import TrialRequest, now_ns
    from common.errors import UsageError

    lab = _lab_and_bus_errors(args)
    action = args.action
    name = getattr(args, "name", None)
    try:
        TrialRequest(stamp=now_ns(), action=action, name=name)
    except ValidationError:
        raise UsageError(f"--name {name!r}: use 1-64 characters of A-Z a-z 0-9 _ . + -") from None
    try:
        reply = _bus_call(lambda: request(lab, action, name=name, who=who_am_i(),
                                          allow_missing=getattr(args, "allow_missing", False),
                                          timeout=args.timeout))
    except NoPlannerError as exc:
        print(f"covfleet trial {action}: {exc}", file=sys.stderr)
        return 1
    if not reply.ok:
        print(f"covfleet trial {action}: refused: {reply.reason}", file=sys.stderr)
        print(describe(reply))
        return 1
    print(describe(reply))
    return 0


def _teleop(args) -> int:
    from common.files.lab import LabConfigError
    from common.errors import UsageError
    from services.ops.teleop import run_teleop
    from services.ops.trial_client import NoPlannerError, request

    lab = _lab_and_bus_errors(args)
    try:
        lab.robot(args.robot)
    except LabConfigError as exc:
        raise UsageError(str(exc)) from None
    try:
        state = _bus_call(lambda: request(lab, "state", timeout=1.0))
        if state.state == "running" and args.robot in state.robots and not args.take:
            raise UsageError(f"trial {state.trial!r} is running with {args.robot}: stop it first (covfleet trial "
                             f"stop), or --take to take {args.robot} out of the trial (the planner holds it)")
    except NoPlannerError:
        pass  # no planner: no trial can be running
    return _bus_call(lambda: run_teleop(lab, args.robot))


def register(sub) -> None:
    from services.arguments import add_service_arguments

    p = sub.add_parser("topics", help="every key seen on the lab's bus: type, rate, last stamp age",
                       description="Listen to covfleet/<lab>/** for --seconds and list every key seen "
                                   "(and the liveliness tokens alive now). Exit 1 when nothing was seen.")
    add_service_arguments(p, log_default="WARNING")
    p.add_argument("--seconds", type=_positive, default=2.0, help="how long to listen (default 2 s)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=_topics)

    p = sub.add_parser("echo", help="print the messages on a key as they arrive",
                       description="KEY: a key expression (globs * and ** allowed), full "
                                   "(covfleet/sim/robot/r1/pose) or relative to covfleet/<lab>/ (robot/r1/pose).")
    p.add_argument("key", metavar="KEY")
    add_service_arguments(p, log_default="WARNING")
    p.add_argument("--once", action="store_true", help="print one message as JSON and exit (1 if none came)")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--count", type=int, help="stop after this many messages")
    p.add_argument("--seconds", type=_positive, default=None,
                   help="stop after this long (default: until Ctrl-C; with --once 10 s)")
    p.set_defaults(func=_echo_defaults)

    p = sub.add_parser("hz", help="the rate of the messages on a key and its spread",
                       description="Per key under KEY (as for echo): average rate over the messages "
                                   "received, min/max/std dev of the intervals, printed every second.")
    p.add_argument("key", metavar="KEY")
    add_service_arguments(p, log_default="WARNING")
    p.add_argument("--seconds", type=_positive, default=None, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--json", action="store_true", help="print the last rows as JSON at the end")
    p.set_defaults(func=_hz)

    p = sub.add_parser("trial", help="start, stop or home a trial (the planner moves no robot without one)",
                       description="Ask the planner: start arms the fleet and opens a named trial (refused "
                                   "while the e-stop is engaged, a pose is stale or a bridge is missing); "
                                   "stop makes every robot hold where it is and closes the trial; home "
                                   "drives every robot back to the last trial's start poses; state says "
                                   "where the fleet is. Exit 1 when refused.")
    tsub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    for action, text in (("start", "arm the fleet and open a trial"), ("stop", "hold every robot, close the trial"),
                         ("home", "drive every robot back to the start poses"), ("state", "show the trial state")):
        a = tsub.add_parser(action, help=text)
        add_service_arguments(a, log_default="WARNING")
        a.add_argument("--timeout", type=_positive, default=3.0, help="seconds to wait for the planner (default 3)")
        if action == "start":
            a.add_argument("--name", help="trial name (default trial-<UTC time>); also `analyze --trial NAME`")
        if action in ("start", "home"):
            a.add_argument("--allow-missing", action="store_true",
                           help="leave out robots without a bridge or a fresh pose instead of refusing")
        a.set_defaults(func=_trial)

    p = sub.add_parser("teleop", help="drive one robot from the terminal (dead-man 0.3 s)",
                       description="Arrows/WASD drive, +/- speed, space stops, q quits. No key for 0.3 s: "
                                   "the bridge commands zero. Every safety rule applies. Refused while a "
                                   "trial runs with that robot, unless --take.")
    add_service_arguments(p, log_default="WARNING")
    p.add_argument("--robot", required=True, help="robot id from the lab file")
    p.add_argument("--take", action="store_true",
                   help="during a trial: take the robot out of it (the planner holds it until you quit)")
    p.set_defaults(func=_teleop)


def _echo_defaults(args) -> int:
    if args.once and args.seconds is None:
        args.seconds = 10.0
    return _echo(args)
