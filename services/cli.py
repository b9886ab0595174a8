"""The `covfleet` command. Each area registers its own subcommands in a light `commands`
module (heavy imports such as cv2 or zenoh happen inside the handlers), so `covfleet --help`
stays fast and one area cannot break another's commands."""
from __future__ import annotations

import argparse
import importlib
import sys

# Each module exposes register(subparsers) and sets `func` on its parsers (func(args) -> int).
COMMAND_MODULES = (
    "services.coverage_commands",     # evaluate, simulate, studies
    "services.robot_bridge.commands",  # robot info|drive|emulate
    "services.robot_bridge.bridge_command",  # bridge --robot ID
    "services.tracker.commands",       # tracker (service) and tracker detect|calibrate-camera|check|render
    "services.planner.commands",       # planner
    "services.sim.commands",           # sim
    "services.recorder.commands",      # recorder, replay, analyze, compare, recover
    "services.lab.commands",           # router
    "services.lab.up_command",         # up, demo
    "services.ops.commands",           # topics, echo, hz, trial, teleop
)


def package_version() -> str:
    """The installed covfleet's version (what every service's status reports too)."""
    try:
        from importlib.metadata import version
        return version("covfleet")
    except Exception:  # running from a source tree without installation
        return "0.0.0+source"


class UsageError(Exception):
    """Bad command-line input or input file; printed without a traceback, exit status 2."""


LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def log_level(value: str) -> str:
    """argparse type of --log-level: one of LOG_LEVELS, any case (a typo is refused, not ignored)."""
    if value.upper() not in LOG_LEVELS:
        raise argparse.ArgumentTypeError(f"{value!r} is not one of {', '.join(LOG_LEVELS)}")
    return value.upper()


def add_service_arguments(parser: argparse.ArgumentParser, *, log_default: str = "INFO") -> None:
    """--config and --log-level, shared by every command that joins the lab's bus."""
    parser.add_argument("--config", metavar="LAB.toml", help="lab file (default: the loopback lab's defaults)")
    parser.add_argument("--log-level", type=log_level, default=log_default,
                        help=f"{', '.join(LOG_LEVELS)} (default {log_default})")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="covfleet", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"covfleet {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"covfleet {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `covfleet ... | head`: the reader left; not an error of ours
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except Exception as exc:
        # a router that cannot be reached is an operational condition, not a bug: say so
        # plainly and exit non-zero (systemd's Restart=on-failure tries again)
        from common.bus import BusError
        from common.lab import LabConfigError
        from common.scenario import ScenarioError
        if isinstance(exc, (LabConfigError, ScenarioError)):  # a file a command needed more of (e.g. [region])
            print(f"covfleet {args.command}: {exc}", file=sys.stderr)
            return 2
        if not isinstance(exc, BusError):
            raise
        print(f"covfleet {args.command}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    # `python -m services.cli`: run the imported module's main so the command modules'
    # `services.cli.UsageError` is the class caught (this file runs as __main__ here).
    from services.cli import main as _main

    sys.exit(_main())
