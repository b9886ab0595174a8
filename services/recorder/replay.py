"""`covfleet replay RUN.mcap`: republish a recorded run on Zenoh.

Every message goes out on its recorded key with its recorded encoding and payload bytes, in
log-time order, spaced as the recorder received them (log_time) divided by --speed.

Safety: a replay must never drive a live lab's robots. --lab NAME rewrites the `covfleet/<lab>/`
prefix of every key (payloads are untouched), and unless --force the replay refuses to start
when any bridge of the target lab is alive on the bus (liveliness `covfleet/<lab>/alive/bridge/*`).

The recorder's own liveliness channel (`covfleet/<lab>/alive`, AliveChange messages made from
liveliness events, never published as data) is not replayed.

Pure parts (plan_replay, rename_lab) have no I/O; Replayer does the timing and the puts.
"""
from __future__ import annotations

import fnmatch
import math
import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

from common.errors import CovfleetError
from common.runs import RecordedMessage


class ReplayError(CovfleetError, RuntimeError):
    """The replay cannot start; the message says why (no router, live bridges, bad option)."""


@dataclass(frozen=True)
class ReplayItem:
    """One message to publish `offset` seconds (recorded time, before --speed) after the first."""

    offset: float      # s since the first replayed message, recorded clock
    key: str           # the Zenoh key it is published on (after any lab rename)
    encoding: str      # the recorded Zenoh encoding
    data: bytes        # the recorded payload bytes


def rename_lab(key: str, lab: str | None) -> str:
    """`covfleet/<old>/rest` -> `covfleet/<lab>/rest`; other keys (or lab None) unchanged."""
    if lab is None:
        return key
    parts = key.split("/", 2)
    if len(parts) >= 2 and parts[0] == "covfleet":
        return "/".join(["covfleet", lab] + parts[2:])
    return key


def is_liveliness_channel(topic: str) -> bool:
    """The recorder's synthetic AliveChange topic `covfleet/<lab>/alive`."""
    parts = topic.split("/")
    return len(parts) == 3 and parts[0] == "covfleet" and parts[2] == "alive"


def matches(topic: str, patterns: Sequence[str] | None) -> bool:
    """True when `topic` matches one of the shell-style globs (None or empty: everything).

    `*` matches across `/` too, so `*/pose` selects every robot's pose key."""
    return not patterns or any(fnmatch.fnmatchcase(topic, p) for p in patterns)


def plan_replay(records: Iterable[RecordedMessage], *, topics: Sequence[str] | None = None,
                start: float | None = None, end: float | None = None,
                lab: str | None = None) -> list[ReplayItem]:
    """The messages a replay publishes, with their offsets (s) and final keys.

    start/end are seconds from the first message of the file (recorded log time); topics
    globs are matched against the recorded keys; lab renames the key prefix."""
    recs = sorted(records, key=lambda r: r.log_time)
    if not recs:
        return []
    t0 = recs[0].log_time
    chosen = []
    for r in recs:
        t = (r.log_time - t0) / 1e9
        if start is not None and t < start:
            continue
        if end is not None and t > end:
            break
        # view channels (/floor, ...) are derived from the covfleet ones and no Zenoh key
        if is_liveliness_channel(r.topic) or r.topic.startswith("/") or not matches(r.topic, topics):
            continue
        chosen.append((t, r))
    if not chosen:
        return []
    first = chosen[0][0]
    return [ReplayItem(t - first, rename_lab(r.topic, lab), r.encoding, r.data) for t, r in chosen]


def progress_bar(done: int, total: int, t: float, duration: float, width: int = 30) -> str:
    """`[#####-----]  12.3/40.0 s   1234/5389 msgs` (t and duration in recorded seconds)."""
    frac = done / total if total else 1.0
    filled = int(round(frac * width))
    return f"[{'#' * filled}{'-' * (width - filled)}] {t:7.1f}/{duration:.1f} s {done:8d}/{total} msgs"


class Replayer:
    """Publishes a plan on an open zenoh.Session with the recorded timing scaled by `speed`."""

    def __init__(self, session, items: Sequence[ReplayItem], *, speed: float = 1.0,
                 stop: threading.Event | None = None,
                 progress: Callable[[str], None] | None = None) -> None:
        if not (speed > 0):
            raise ReplayError(f"--speed {speed!r}: must be > 0 (inf replays as fast as possible)")
        self.session = session
        self.items = list(items)
        self.speed = float(speed)
        self.stop = stop or threading.Event()
        self.progress = progress
        self.published = 0
        self.late_max = 0.0          # s: the largest lag behind schedule
        self.on_publish: Callable[[ReplayItem], None] | None = None  # e.g. the view's feed
        self._publishers: dict[tuple[str, str], object] = {}

    def _publisher(self, key: str, encoding: str):
        import zenoh

        pub = self._publishers.get((key, encoding))
        if pub is None:
            # BLOCK: a fast replay must not lose messages in Zenoh's queues.
            pub = self.session.declare_publisher(key, encoding=zenoh.Encoding(encoding),
                                                 congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers[(key, encoding)] = pub
        return pub

    def run_once(self) -> int:
        """One pass over the plan; returns the number published (stops early on `stop`)."""
        total = len(self.items)
        duration = self.items[-1].offset if self.items else 0.0
        t_start = time.monotonic()
        last_progress = -1.0
        sent = 0
        for k, item in enumerate(self.items):
            if self.stop.is_set():
                break
            if math.isfinite(self.speed):
                due = t_start + item.offset / self.speed
                wait = due - time.monotonic()
                if wait > 0:
                    if self.stop.wait(wait):
                        break
                else:
                    self.late_max = max(self.late_max, -wait)
            self._publisher(item.key, item.encoding).put(item.data)
            if self.on_publish is not None:
                self.on_publish(item)
            sent += 1
            self.published += 1
            now = time.monotonic()
            if self.progress is not None and (now - last_progress >= 0.2 or k == total - 1):
                self.progress(progress_bar(k + 1, total, item.offset, duration))
                last_progress = now
        return sent

    def run(self, loop: bool = False) -> int:
        """run_once, again and again with loop=True until `stop` is set; total published."""
        while True:
            self.run_once()
            if not loop or self.stop.is_set() or not self.items:
                return self.published

    def close(self) -> None:
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._publishers.clear()


def live_bridges(bus, lab: str, timeout: float = 1.0) -> list[str]:
    """Liveliness keys of the bridges of `lab` alive on the bus now."""
    from common.wire.keys import alive_all

    return bus.alive_keys(alive_all(lab, "bridge"), timeout=timeout)


def recorded_lab(records: Sequence[RecordedMessage]) -> str | None:
    """The lab name of the first `covfleet/<lab>/...` key in the recording."""
    for r in records:
        parts = r.topic.split("/")
        if len(parts) >= 2 and parts[0] == "covfleet":
            return parts[1]
    return None


def replay_command(args) -> int:
    import signal

    from common.bus import BusError, endpoints, open_bus
    from common.wire.keys import check_id
    from common.errors import UsageError
    from common.runs import RunFile
    from services.service import load_lab_for, setup_logging

    setup_logging(args.log_level)
    run = RunFile.open(args.run)
    warning = run.salvage.warning()
    if warning:
        print(f"covfleet replay: warning: {warning}", file=sys.stderr)
    from services.recorder.trial_meta import trials_from_metadata, trials_text
    trial_lines = trials_text(trials_from_metadata(run.metadata_records()))  # its covfleet.trial records
    if getattr(args, "list_trials", False):
        print("\n".join(trial_lines) if trial_lines else f"{args.run}: no trial recorded")
        return 0
    for line in trial_lines:
        print(f"covfleet replay: {line}", file=sys.stderr)
    if not (args.speed > 0):
        raise UsageError(f"--speed {args.speed}: must be > 0 (inf replays as fast as possible)")
    if args.start is not None and args.end is not None and args.end < args.start:
        raise UsageError(f"--end {args.end} is before --start {args.start}")
    if args.lab is not None:
        check_id(args.lab, "--lab")
    records = list(run.messages())
    source_lab = recorded_lab(records)
    target_lab = args.lab or source_lab
    topics = [t for spec in (args.topics or []) for t in spec.split(",") if t]
    items = plan_replay(records, topics=topics, start=args.start, end=args.end, lab=args.lab)
    if not items:
        raise UsageError(f"{args.run}: nothing to replay (messages: {len(records)}; check --topics/--start/--end)")

    lab = load_lab_for(args.config)
    try:
        connect = endpoints(args.connect) if args.connect else None
    except BusError as exc:
        raise UsageError(str(exc)) from None
    where = ", ".join(connect or lab.network.connect)
    try:
        bus = open_bus(lab, mode=args.mode, connect=connect, retry_for=args.wait)
    except BusError as exc:
        raise UsageError(f"no Zenoh router or listening peer reachable at {where} ({exc}); start "
                         f"`covfleet router` (or the lab) there, or pass --connect tcp/HOST:PORT") from None
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    replayer = view = None
    try:
        if target_lab is not None and not args.force:
            alive = live_bridges(bus, target_lab)
            if alive:
                raise UsageError(f"lab {target_lab!r} has live bridges ({', '.join(alive)}): a replay onto it "
                                 f"could drive real robots. Use --lab OTHER_NAME, or --force if you mean it")
        tty = sys.stderr.isatty() and not args.quiet

        def progress(line: str) -> None:
            sys.stderr.write("\r" + line)
            sys.stderr.flush()

        replayer = Replayer(bus.session, items, speed=args.speed, stop=stop, progress=progress if tty else None)
        if getattr(args, "view_port", None) is not None:
            from services.view.replay import start_replay_view
            view = start_replay_view(args, run, lab, replayer)
        print(f"covfleet replay: {len(items)} messages from {args.run} onto covfleet/{target_lab}/ via {where}"
              f" at x{args.speed:g}{' (looping)' if args.loop else ''}", file=sys.stderr, flush=True)
        time.sleep(args.settle)  # let the router learn our publishers' routes before the first put
        total = replayer.run(loop=args.loop)
        # closing the session drops what is still queued: give a burst (--speed inf) time to leave
        time.sleep(args.settle)
        if tty:
            sys.stderr.write("\n")
        print(f"covfleet replay: published {total} messages (max lag {replayer.late_max * 1e3:.1f} ms)",
              file=sys.stderr, flush=True)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if replayer is not None:
            replayer.close()
        if view is not None:
            view.close()
        bus.close()
    return 0
