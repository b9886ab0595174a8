"""Commands of the recorder area: `recorder`, `replay`, `analyze`, `compare`, `recover`.
Light: heavy imports happen inside the handlers."""
from __future__ import annotations

import argparse
import time

from services.arguments import add_service_arguments


def _recorder(args: argparse.Namespace) -> int:
    from pathlib import Path

    from common.bus import BusError
    from common.errors import UsageError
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

    _register_tools(subparsers)


def _replay(args: argparse.Namespace) -> int:
    from services.recorder.replay import replay_command

    return replay_command(args)


def _analyze(args: argparse.Namespace) -> int:
    from services.recorder.analyze import analyze_command

    return analyze_command(args)


def _compare(args: argparse.Namespace) -> int:
    from services.recorder.compare import compare_command

    return compare_command(args)


def _recover(args: argparse.Namespace) -> int:
    from services.recorder.recover import recover_command

    return recover_command(args)


def _register_tools(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replay", help="republish a recorded run on Zenoh with its original keys, encodings and timing",
        description="Publish every recorded message on its key with its encoding and payload bytes, spaced as "
                    "recorded divided by --speed. --lab NAME rewrites covfleet/<lab>/ so a replay never reaches "
                    "a live lab; replaying onto a lab whose bridges are alive is refused unless --force. Needs a "
                    "Zenoh router or listening peer (--connect, or the lab file's network.connect). Accepts an "
                    "unfinished (.mcap.part or truncated) file with a warning.")
    p.add_argument("run", metavar="RUN.mcap")
    p.add_argument("--speed", type=float, default=1.0, help="time scale: 2 = twice as fast, inf = no waiting (default 1)")
    p.add_argument("--loop", action="store_true", help="start again at the end (until Ctrl-C)")
    p.add_argument("--topics", action="append", metavar="GLOB",
                   help="only recorded keys matching this glob (before --lab renames them), e.g. 'covfleet/*/robot/*/pose'; repeatable or comma-separated")
    p.add_argument("--lab", metavar="NAME", help="publish under covfleet/NAME/ instead of the recorded lab name")
    p.add_argument("--start", type=float, metavar="T", help="skip the first T s of the recording")
    p.add_argument("--end", type=float, metavar="T", help="stop at T s from the start of the recording")
    p.add_argument("--force", action="store_true", help="replay even onto a lab whose bridges are alive")
    p.add_argument("--list-trials", action="store_true",
                   help="print the trials the recording holds (its covfleet.trial metadata) and exit")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="router or peer to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; default: the lab file's)")
    p.add_argument("--mode", choices=("client", "peer"), help="Zenoh mode (default: the lab file's, client)")
    add_service_arguments(p, log_default="WARNING")
    p.add_argument("--wait", type=float, default=3.0, help="s to retry reaching the router (default 3)")
    p.add_argument("--settle", type=float, default=0.5, help="s to wait after connecting before publishing, and after the last message before "
                        "closing (default 0.5)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--view", nargs="?", type=int, const=8765, default=None, metavar="PORT", dest="view_port",
                   help="also serve the replay to Foxglove (WebSocket on 127.0.0.1:PORT, default 8765)")
    p.add_argument("--view-host", default="127.0.0.1", help="address the view listens on (default 127.0.0.1)")
    p.set_defaults(func=_replay)

    p = subparsers.add_parser(
        "analyze", help="coverage over time recomputed from the recorded poses, per-robot and loop statistics, figures",
        description="Recompute H, H_r, H_a from the recorded poses with the core and flag where they disagree with "
                    "the planner's snapshots; per robot distance, time stopped and why, rates and gaps; planner "
                    "loop overruns; pose->command latency. The region and robots come from --config, else the file's "
                    "covfleet.lab metadata, else the lab.toml next to the file.")
    p.add_argument("run", metavar="RUN.mcap")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--out", metavar="DIR", help="write figure.png, final.png, coverage.png, trajectories.png and analysis.json here")
    p.add_argument("--config", metavar="LAB.toml", help="the run's lab file (default: metadata or DIR/lab.toml)")
    p.add_argument("--trial", metavar="NAME", help="analyse only this trial's span (covfleet trial start --name NAME)")
    p.add_argument("--tolerance", type=float, default=1.0,
                   help="percentage points of H_a/H_r beyond which recomputed and planner values disagree (default 1)")
    p.add_argument("--every", type=int, default=1, help="recompute at every N-th planner step (default 1)")
    p.set_defaults(func=_analyze)

    p = subparsers.add_parser(
        "compare", help="two runs side by side: trajectories, H_a curves, final-position error (%% of diam Ω)",
        description="The chapter's experiment-versus-simulation comparison: trajectories overlaid, H_a curves, and "
                    "the final-position error as a percentage of the region's diameter (the chapter: 9.27 %). "
                    "Works on a lab run and a `covfleet simulate` run.")
    p.add_argument("a", metavar="A.mcap")
    p.add_argument("b", metavar="B.mcap")
    p.add_argument("--out", metavar="DIR", help="write compare.png and compare.json here")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")
    p.add_argument("--config-a", metavar="LAB.toml", help="lab file of run A (default: metadata or lab.toml beside it)")
    p.add_argument("--config-b", metavar="LAB.toml", help="lab file of run B")
    p.add_argument("--every", type=int, default=1, help="recompute coverage at every N-th step (default 1)")
    p.set_defaults(func=_compare)

    p = subparsers.add_parser(
        "recover", help="salvage an MCAP file whose writer died into a valid, indexed file",
        description="Read every intact record of BROKEN (up to the last chunk the recorder flushed) and write them "
                    "to FIXED with a summary, chunk indexes and a footer.")
    p.add_argument("broken", metavar="BROKEN.mcap")
    p.add_argument("fixed", metavar="FIXED.mcap")
    p.add_argument("--force", action="store_true", help="overwrite FIXED if it exists")
    p.set_defaults(func=_recover)
