"""`covfleet bridge --robot ID`: one robot's bridge service (target + pose -> ARCOS commands)."""
from __future__ import annotations

from services.cli import log_level


def register(sub) -> None:
    p = sub.add_parser("bridge", help="drive one robot: target + pose -> feedback law -> ARCOS serial commands")
    p.add_argument("--robot", required=True, metavar="ID", help="robot id from the lab file's [[robots]]")
    p.add_argument("--config", metavar="LAB.toml", required=True, help="lab file")
    p.add_argument("--log-level", type=log_level, default="INFO", help="DEBUG, INFO, WARNING, ERROR (default INFO)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from services.robot_bridge.service import run
    return run(args)
