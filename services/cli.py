"""The `covfleet` command. Each area registers its own subcommands in the `commands.py` of
its folder (heavy imports such as cv2 or zenoh happen inside the handlers), so `covfleet
--help` stays fast and one area cannot break another's commands. This module only
dispatches, and turns a CovfleetError into its message and exit status, in one place."""
from __future__ import annotations

import argparse
import importlib
import sys

from common.errors import CovfleetError
from services.version import package_version

# Each module exposes register(subparsers) and sets `func` on its parsers (func(args) -> int).
COMMAND_MODULES = (
    "services.coverage.commands",      # evaluate, simulate, studies
    "services.robot_bridge.commands",  # robot info|drive|emulate, bridge --robot ID
    "services.tracker.commands",       # tracker (service) and tracker detect|calibrate-camera|check|render
    "services.planner.commands",       # planner
    "services.sim.commands",           # sim
    "services.recorder.commands",      # recorder, replay, analyze, compare, recover
    "services.lab.commands",           # router, status, estop, up, demo
    "services.lab.deploy_commands",    # acl, certs, doctor (deploy/)
    "services.view.commands",          # view (Foxglove live view)
    "services.ops.commands",           # topics, echo, hz, trial, teleop
)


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
    except CovfleetError as exc:
        # bad input: 2; an unreachable router or robot is an operational condition, not a bug:
        # said plainly with status 1 (systemd's Restart=on-failure tries again)
        print(f"covfleet {args.command}: {exc}", file=sys.stderr)
        return exc.exit_status
    except ModuleNotFoundError as exc:  # an optional extra this machine's role did not install
        from services.lab.extras import missing_extra_message
        if (message := missing_extra_message(exc)) is None:
            raise
        print(f"covfleet {args.command}: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `covfleet ... | head`: the reader left; not an error of ours
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
