"""Commands of the lab area: `router` (and later `up`, `demo`). Light: heavy imports happen
inside the handlers."""
from __future__ import annotations

import argparse


def _router(args: argparse.Namespace) -> int:
    from common.bus import BusError, endpoints
    from services.cli import UsageError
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


def _service_arguments(p: argparse.ArgumentParser) -> None:
    # Same as services.service.add_service_arguments, repeated to keep this module light.
    p.add_argument("--config", metavar="LAB.toml", help="lab file (default: the loopback lab's defaults)")
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR (default INFO)")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("router", help="run a Zenoh router for the lab (until SIGTERM)",
                              description="A Zenoh router in a Python process: listens on the lab "
                                          "file's network.router_listen (or --listen), scouting off.")
    _service_arguments(p)
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="another router to connect to (repeatable)")
    p.add_argument("--id", default="main", help="instance id of this router (default main)")
    p.set_defaults(func=_router)
