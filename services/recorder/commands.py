"""Commands of the recorder area: `recorder` here, and `replay`, `analyze`, `compare`, `recover`
from tool_commands.py. Light: heavy imports happen inside the handlers."""
from __future__ import annotations

import argparse
import time


def _recorder(args: argparse.Namespace) -> int:
    from pathlib import Path

    from common.bus import BusError
    from services.cli import UsageError
    from services.recorder.recorder import RecorderError, RecorderSettings, record
    from services.service import load_lab_for, setup_logging

    setup_logging(args.log_level)
    lab = load_lab_for(args.config)
    rec = lab.recorder
    out = Path(args.out) if args.out else lab.resolve(rec.directory)
    name = args.name or time.strftime("run-%Y%m%d-%H%M%S", time.gmtime())
    try:
        settings = RecorderSettings(
            out_dir=out, name=name,
            rotate_bytes=args.rotate_bytes if args.rotate_bytes is not None else rec.rotate_bytes,
            rotate_seconds=args.rotate_seconds if args.rotate_seconds is not None else rec.rotate_seconds,
            flush_seconds=args.flush_seconds if args.flush_seconds is not None else rec.flush_seconds,
            compression=args.compression, fsync=args.fsync,
            queue_max=args.queue_max)
        recorder = record(lab, settings, instance=args.id, duration=args.seconds, lab_path=args.config)
    except (RecorderError, BusError) as exc:
        raise UsageError(str(exc)) from None
    return 1 if recorder.write_errors else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    from services.cli import add_service_arguments

    p = subparsers.add_parser(
        "recorder", help="record everything on the lab's bus to MCAP (until SIGTERM)",
        description="Subscribe to covfleet/<lab>/** and write OUT/NAME.mcap (NAME.mcap.part while "
                    "recording; rotated segments NAME-2.mcap, ...). SIGTERM or Ctrl-C finishes the file.")
    add_service_arguments(p)
    p.add_argument("--out", metavar="DIR", help="output folder (default: the lab file's recorder.directory)")
    p.add_argument("--name", help="file name without .mcap (default run-<UTC time>)")
    p.add_argument("--id", default="main", help="instance id (liveliness and status keys; default main)")
    p.add_argument("--flush-seconds", type=float, help="flush chunks at least this often (default: lab file, 1 s)")
    p.add_argument("--rotate-bytes", type=int, help="start a new segment after this many payload bytes")
    p.add_argument("--rotate-seconds", type=float, help="start a new segment after this many seconds")
    p.add_argument("--compression", default="zstd", choices=("zstd", "lz4", "none"))
    p.add_argument("--fsync", action="store_true", help="fsync after every flush (power-loss safety)")
    p.add_argument("--queue-max", type=int, default=200_000, help="messages buffered before drops (default 200000)")
    p.add_argument("--seconds", type=float, help="stop after this many seconds (default: until SIGTERM)")
    p.set_defaults(func=_recorder)

    # replay, analyze, compare, recover (issue 6): parsers live in their own light module
    from services.recorder.tool_commands import register_tools

    register_tools(subparsers)
