"""`covfleet sim`: the loopback lab's emulated robots and their true poses."""
from __future__ import annotations

from services.arguments import log_level


def register(sub) -> None:
    p = sub.add_parser("sim", help="emulate the lab's AmigoBots on ptys and publish their true poses")
    p.add_argument("--config", metavar="LAB.toml", required=True, help="lab file (robots' ports are the pty paths)")
    p.add_argument("--log-level", type=log_level, default="INFO", help="DEBUG, INFO, WARNING, ERROR (default INFO)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from services.sim.service import run
    return run(args)
