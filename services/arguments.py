"""Argument definitions shared by the command modules: --config and --log-level.

Light (argparse only), so a `commands.py` can import it at the top without loading Zenoh."""
from __future__ import annotations

import argparse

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
