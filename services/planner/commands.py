"""`covfleet planner`: the 0.1 s coverage loop as a service."""
from __future__ import annotations

from common.coverage.types import SCHEMES
from services.arguments import add_service_arguments


def register(sub) -> None:
    p = sub.add_parser("planner", help="run the coverage planner (0.1 s loop) on the lab's bus")
    add_service_arguments(p)
    p.add_argument("--scheme", choices=SCHEMES, help="override planner.scheme")
    p.add_argument("--mode", choices=["experiment", "continuous"], help="override planner.mode")
    p.add_argument("--no-bridges", action="store_true",
                   help="plan for robots even when no bridge is alive (tracker-only tests)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from services.planner.service import run
    return run(args)
