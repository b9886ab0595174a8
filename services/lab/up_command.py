"""`covfleet up` (the loopback lab) and `covfleet demo` (what `make demo` runs)."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("up", help="start the whole lab as separate processes (loopback lab with --sim)")
    p.add_argument("--sim", action="store_true",
                   help="emulated robots and a synthetic camera on 127.0.0.1 (the only kind `up` starts; "
                        "with no options: the chapter's experiment, 3 robots, R = 0.3 m, r = 0.032 m)")
    p.add_argument("--robots", type=int, default=3, help="number of robots (default 3, the chapter's experiment)")
    p.add_argument("--seconds", type=float, default=60.0, help="stop after this long (default 60 s) or on convergence")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/up-<UTC time>)")
    p.add_argument("--lab", default="sim", help="lab name: key prefix covfleet/<lab> (default sim)")
    p.add_argument("--scheme", choices=["awgv", "power", "anisotropic"], default="awgv")
    p.add_argument("--mode", choices=["experiment", "continuous"], default="experiment")
    p.set_defaults(func=_up)
    d = sub.add_parser("demo", help="the main job: the chapter's experiment in the loopback lab")
    d.add_argument("--out", metavar="DIR", default="runs/demo", help="output folder (default runs/demo)")
    d.add_argument("--seconds", type=float, default=60.0)
    d.set_defaults(func=_demo)


def _check_seconds(seconds: float) -> None:
    from services.cli import UsageError
    if not seconds > 0:  # also refuses nan; before anything starts, not after an empty run
        raise UsageError(f"--seconds {seconds}: must be more than 0")


def _up(args) -> int:
    from common.lab import LabConfigError, parse_lab
    from services.cli import UsageError
    from services.lab.up import up_command
    from common.specs import MAX_AGENTS
    if not 1 <= args.robots <= MAX_AGENTS:
        raise UsageError(f"--robots {args.robots}: need 1..{MAX_AGENTS} (what the planner's snapshot carries)")
    _check_seconds(args.seconds)
    try:  # the lab file's own rule for names, before a lab is written and started
        parse_lab({"name": args.lab}, source="--lab")
    except LabConfigError as exc:
        raise UsageError(str(exc)) from None
    return up_command(args)


def _demo(args) -> int:
    import argparse

    from services.lab.up import up_command
    _check_seconds(args.seconds)
    return up_command(argparse.Namespace(sim=True, robots=3, seconds=args.seconds, out=args.out, lab="sim",
                                         scheme="awgv", mode="experiment"))
