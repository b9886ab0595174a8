"""The MCAP recorder: everything under `covfleet/<lab>/**` into MCAP files.

Mapping (one MCAP channel per Zenoh key and encoding):
- topic = the Zenoh key; channel metadata = {"zenoh_key", "zenoh_encoding"};
- schema = the JSON schema of the model the encoding names (`application/json;<Model>`),
  schema encoding "jsonschema", message encoding "json"; an unknown encoding is recorded
  schemaless (schema id 0);
- message data = the payload bytes exactly as received;
- log_time = receive time (time.time_ns()), publish_time = the message's `stamp` when the
  payload has one within the wire's stamp window (years 2000..2200, common.wire.messages), else
  log_time; sequence = per-channel counter (mod 2^32, MCAP's width);
- no payload can stop the recording: a stamp outside the window (10^20, which MCAP's 64-bit
  field cannot hold) is recorded with publish_time = log_time and counted (`bad_stamps`); a
  sample that cannot be written at all is counted as `refused` and the next one is written.
  Every field of a record is checked before the MCAP writer sees it, so a refusal never leaves
  half a record in a chunk;
- liveliness changes under `covfleet/<lab>/alive/**` become AliveChange messages on the
  topic `covfleet/<lab>/alive`;
- one `covfleet.trial` metadata record per trial, when it closes or when the recording ends
  with it open (services/recorder/trial_meta.py), beside the trial's markers.

Files: NAME.mcap.part while open, renamed to NAME.mcap when finished (SIGTERM finishes it).
Rotation starts NAME-2.mcap, NAME-3.mcap, ... when a segment reaches `rotate_bytes` of
message payload or `rotate_seconds` of age, or on SIGHUP (logrotate). Chunks (zstd) are flushed at least every
`flush_seconds`, so a crash loses at most that window (see `covfleet recover`).

The samples wait in Zenoh's channel for the recorder's subscription (drained delivery,
common/bus.py SampleChannel: no Python runs as they arrive, so a camera frame's burst of poses
wakes no recorder thread while the bridges compute their commands); the writer thread takes
them every IDLE_POLL_SECONDS and between every WRITE_BATCH writes of a backlog into a bounded
deque, and it alone owns the files. When the deque is full, messages are dropped and counted.
log_time is when the writer took the sample from the channel: at most IDLE_POLL_SECONDS after
it arrived when the writer is idle, later behind a backlog (VIEW_MAX_LAG_NS still applies).

The view channels (services/view/record.py) are derived only from messages the writer reaches
within VIEW_MAX_LAG_NS of their arrival; older ones get their raw channel only (counted as
`view_lagged`). Deriving is most of the writer's work (a lab of eight robots: ~11 s of CPU per
74 s recorded, the raw channels 0.4 s), so on a starved machine the writer fell ~9 s behind the
bus: a crash lost that backlog, not `flush_seconds`, and on SIGTERM draining it outlasted the
supervisor's 10 s stop time, so the file was killed as NAME.mcap.part.
"""
from __future__ import annotations

import collections
import logging
import os
import re
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Callable

import zenoh

from common.errors import CovfleetError
from common.files.lab import LabConfig
from common.runs import COMPRESSIONS, RunWriter
from common.wire.keys import KeyFormatError, parse_key
from common.wire.messages import STAMP_MAX, STAMP_MIN, AliveChange, encode, encoding_of
from services.recorder.trial_meta import TRIAL_METADATA, TrialRecords

log = logging.getLogger("covfleet.recorder")

LIBRARY = "covfleet-recorder"
# Our models put `stamp` first, so the first match is the top-level stamp.
_STAMP = re.compile(rb'^\{\s*"stamp"\s*:\s*(-?\d+)\s*[,}]')
_PUT = zenoh.SampleKind.PUT
_NAME = re.compile(r"^[A-Za-z0-9_.+-]{1,128}$")
# ns: a message the writer reaches later than this after its arrival gets no view channels
# (raw only, so the writer catches up; see the module docstring)
VIEW_MAX_LAG_NS = 1_000_000_000
# s the writer sleeps when the queue is empty, and so at most how long a sample waits in Zenoh's
# channel before it is taken (its log_time). Each poll is a wake-up of a Python thread on a
# machine the control path shares: at 5 ms that was ~13 of the recorder's ~50 wake-ups per
# camera frame in bench/latency.py. A backlog is written without sleeping in between.
IDLE_POLL_SECONDS = 0.02
# writes of a backlog between two takes from Zenoh's channel (~100-200 µs each: a few ms)
WRITE_BATCH = 32
# samples Zenoh's channel holds for the recorder between two takes: a full channel makes the
# session's receiving thread wait (nothing lost, but the recorder's status then stalls too);
# 20 000 is 2 s of a 10 000/s pose flood, far above the writer's longest step
SAMPLE_CHANNEL = 20_000


class RecorderError(CovfleetError, RuntimeError):
    """The recorder cannot start or write: the message names the path or setting and why."""


@dataclass
class RecorderSettings:
    """Where and how to record. Sizes in bytes, times in seconds."""

    out_dir: Path
    name: str
    rotate_bytes: int = 512 * 1024 * 1024  # message payload bytes per segment
    rotate_seconds: float = 3600.0
    flush_seconds: float = 1.0             # chunk flush period: bounds loss on a crash
    chunk_size: int = 1024 * 1024
    queue_max: int = 200_000               # messages waiting for the writer before drops
    compression: str = "zstd"              # zstd | lz4 | none
    fsync: bool = False                    # fsync after each flush (power-loss safety)
    metadata: dict[str, str] = field(default_factory=dict)
    # called with each new segment's writer: the lab's metadata and attachments (services.view.record)
    on_segment: Callable[[Any], None] | None = None  # gets the mcap Writer

    def __post_init__(self) -> None:
        self.out_dir = Path(self.out_dir)
        if not _NAME.match(self.name):
            raise RecorderError(f"name {self.name!r}: use 1-128 characters of A-Z a-z 0-9 _ . + -")
        if self.name.endswith(".mcap"):
            self.name = self.name[: -len(".mcap")]
        for fname in ("rotate_bytes", "rotate_seconds", "flush_seconds", "chunk_size", "queue_max"):
            value = getattr(self, fname)
            if not value > 0:
                option = "" if fname == "chunk_size" else f" (option --{fname.replace('_', '-')})"
                raise RecorderError(f"{fname} = {value!r}: must be > 0{option}")
        if self.compression not in COMPRESSIONS:
            raise RecorderError(f"compression {self.compression!r}: use {', '.join(COMPRESSIONS)}")

    def segment_path(self, index: int) -> Path:
        """Finished path of segment `index` (1-based): NAME.mcap, NAME-2.mcap, ..."""
        stem = self.name if index == 1 else f"{self.name}-{index}"
        return self.out_dir / f"{stem}.mcap"


def segment_paths(directory: str | Path, name: str) -> list[Path]:
    """The finished segments of one recording, in order (NAME.mcap, NAME-2.mcap, ...)."""
    directory = Path(directory)
    out = []
    first = directory / f"{name}.mcap"
    if first.exists():
        out.append(first)
    rest = []
    for p in directory.glob(f"{name}-*.mcap"):
        tail = p.name[len(name) + 1: -len(".mcap")]
        if tail.isdigit():
            rest.append((int(tail), p))
    return out + [p for _, p in sorted(rest)]


def stamp_of(payload: bytes, default: int) -> int:
    """The top-level `stamp` (ns) of a covfleet JSON payload, or `default` (also when the
    stamp is outside the wire's window STAMP_MIN..STAMP_MAX: see checked_stamp)."""
    stamp, _bad = checked_stamp(payload)
    return default if stamp is None else stamp


def checked_stamp(payload: bytes) -> tuple[int | None, bool]:
    """(the payload's leading `stamp` in ns or None, True when it has one outside the wire's
    window: years 2000..2200, so a usable stamp always fits MCAP's unsigned 64 bits)."""
    m = _STAMP.match(payload)
    if not m:
        return None, False
    digits = m.group(1)
    if len(digits) > 20:  # far outside; and int() of thousands of digits is slow or refused
        return None, True
    stamp = int(digits)
    return (stamp, False) if STAMP_MIN <= stamp <= STAMP_MAX else (None, True)




class _Segment:
    """One open MCAP file: its writer, channels and schemas. Used only by the writer thread."""

    def __init__(self, settings: RecorderSettings, index: int, base_metadata: dict[str, str]) -> None:
        self.final_path = settings.segment_path(index)
        self.part_path = self.final_path.with_name(self.final_path.name + ".part")
        if self.final_path.exists():
            raise RecorderError(f"{self.final_path} already exists: choose another --name or --out")
        self.index = index
        self.file: BinaryIO = open(self.part_path, "wb")
        self.run = RunWriter(self.file, library=LIBRARY, compression=settings.compression,
                             chunk_size=settings.chunk_size)
        self.writer = self.run.writer
        self.run.add_metadata("covfleet.recording", {**base_metadata, "segment": str(index),
                                                     "segment_started_ns": str(time.time_ns())})
        if settings.on_segment is not None:
            settings.on_segment(self.writer)
        self.opened = time.monotonic()
        self.payload_bytes = 0
        self.messages = 0

    def channel(self, topic: str, encoding: str, extra: dict[str, str] | None = None) -> int:
        return self.run.channel(topic, encoding, extra)

    def write(self, cid: int, payload: bytes, log_time: int, publish_time: int) -> None:
        """Append one message (RunWriter checks every field before the MCAP writer counts it)."""
        if not self.messages:
            self.opened = time.monotonic()  # a segment's age counts from its first message
        self.run.write(cid, payload, log_time=log_time, publish_time=publish_time)
        self.payload_bytes += len(payload)
        self.messages += 1

    def flush(self, fsync: bool) -> None:
        self.writer.flush()
        if fsync:
            os.fsync(self.file.fileno())

    def finish(self) -> Path:
        try:
            self.writer.finish()
            self.file.flush()
            os.fsync(self.file.fileno())
        finally:
            self.file.close()
        os.replace(self.part_path, self.final_path)
        return self.final_path


# A queued item: (topic, encoding, payload, log_time_ns, extra channel metadata or None)
_Item = tuple[str, str, bytes, int, "dict[str, str] | None"]


class Recorder:
    """Queue + writer thread + segments. on_sample/on_alive are safe to call from Zenoh's thread."""

    def __init__(self, settings: RecorderSettings, *, lab: str, key_expr: str) -> None:
        self.settings = settings
        self.lab = lab
        self.key_expr = key_expr
        self.alive_topic = f"covfleet/{lab}/alive"
        self._queue: collections.deque[_Item] = collections.deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._segment: _Segment | None = None
        self._segment_index = 0
        self.finished: list[Path] = []
        self.error: str | None = None
        self._rotate_requested = False
        # Counters: `received`/`dropped`/`deletes` are bumped on Zenoh's callback threads,
        # the rest on the writer thread only. No lock: a rare lost increment between the data
        # and the liveliness callback is acceptable; `messages` (what is in the file) is exact.
        self.received = 0
        self.dropped = 0
        self.deletes = 0
        self.messages = 0
        self.bytes = 0
        self.flushes = 0
        self.write_errors = 0
        self.bad_stamps = 0   # recorded, but with publish_time = log_time: stamp outside the window
        self.refused = 0      # not recorded: the sample could not be written (counted, logged)
        self.view_lagged = 0  # recorded raw, but reached too late for the view channels (VIEW_MAX_LAG_NS)
        self.queue_high_water = 0
        self._base_metadata = {"lab": lab, "key_expr": key_expr, "started_ns": str(time.time_ns()),
                               **settings.metadata}
        self._alive_encoding = encoding_of(AliveChange)
        # derive(writer, topic, encoding, payload, log_time): the view channels (services.view.record); never raises
        self.derive: Callable[[Any, str, str, bytes, int], None] | None = None
        # one `covfleet.trial` metadata record per trial (services/recorder/trial_meta.py)
        self.trials = TrialRecords(lab)
        # take() -> samples taken from the bus subscription's channel (drained delivery, each
        # through on_sample); None: samples come by callback (on_sample from Zenoh's thread)
        self.take: Callable[[], int] | None = None

    # -- producer side (Zenoh threads) -----------------------------------------
    def on_sample(self, sample: Any) -> None:
        """One sample taken from the bus (the writer's take, or a Zenoh callback): enqueue its
        payload bytes as received, log_time now."""
        log_time = time.time_ns()
        try:
            if sample.kind != _PUT:  # DELETEs carry no message
                self.deletes += 1
                return
            self.enqueue(str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes(), log_time)
        except Exception:  # never raise into Zenoh's thread
            self.dropped += 1

    def on_alive(self, key: str, alive: bool) -> None:
        """Liveliness callback: record the change as an AliveChange message."""
        try:
            info = parse_key(key)  # covfleet/<lab>/alive/<service>/<instance>
            service, instance = info.service, info.instance
        except KeyFormatError:
            service = instance = None
        try:
            msg = AliveChange(stamp=time.time_ns(), key=key, service=service, instance=instance, alive=alive)
        except Exception:
            msg = AliveChange(stamp=time.time_ns(), key=key[:512], alive=alive)
        self.enqueue(self.alive_topic, self._alive_encoding, encode(msg), msg.stamp,
                     {"zenoh_key": f"covfleet/{self.lab}/alive/**", "source": "liveliness"})

    def enqueue(self, topic: str, encoding: str, payload: bytes, log_time: int,
                extra: dict[str, str] | None = None) -> bool:
        self.received += 1
        depth = len(self._queue)
        # after stop() only the writer's own takes still enqueue: it writes them before it ends
        if depth >= self.settings.queue_max or (self._stop.is_set() and threading.current_thread() is not self._thread):
            self.dropped += 1
            return False
        if depth > self.queue_high_water:
            self.queue_high_water = depth
        self._queue.append((topic, encoding, payload, log_time, extra))
        return True

    # -- writer thread -----------------------------------------------------------
    def check(self) -> None:
        """Refuse early (before any bus is opened): the folder cannot be made or the file exists."""
        try:
            self.settings.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecorderError(f"--out {self.settings.out_dir}: cannot create ({exc.strerror})") from None
        first = self.settings.segment_path(1)
        if first.exists():
            raise RecorderError(f"{first} already exists: choose another --name or --out")

    def start(self) -> Path:
        """Create the output folder, open the first segment and start the writer thread."""
        self.check()
        self._open_next()
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        assert self._segment is not None
        return self._segment.part_path

    @property
    def current_path(self) -> Path | None:
        seg = self._segment
        return seg.part_path if seg is not None else None

    def _open_next(self) -> None:
        self._segment_index += 1
        try:
            self._segment = _Segment(self.settings, self._segment_index, self._base_metadata)
        except OSError as exc:
            raise RecorderError(f"cannot open {self.settings.segment_path(self._segment_index)}.part: "
                                f"{exc.strerror}") from None

    def _rotate(self) -> None:
        assert self._segment is not None
        path = self._segment.finish()
        self.finished.append(path)
        log.info("finished segment %s (%d messages); rotating", path, self._segment.messages)
        self._open_next()

    def _write(self, item: _Item) -> None:
        seg = self._segment
        assert seg is not None
        topic, encoding, payload, log_time, extra = item
        try:
            stamp, bad = checked_stamp(payload)
            if bad:
                self.bad_stamps += 1
                if self.bad_stamps in (1, 10, 100) or self.bad_stamps % 1000 == 0:
                    log.warning("%s: stamp outside %d..%d ns; recorded with the receive time (#%d)",
                                topic, STAMP_MIN, STAMP_MAX, self.bad_stamps)
            publish_time = log_time if stamp is None else stamp
            cid = seg.channel(topic, encoding, extra)
            seg.write(cid, payload, log_time, publish_time)
        except (TypeError, ValueError, OverflowError, UnicodeError) as exc:
            # one sample's own fault (checked before the writer saw it): refuse it, keep going
            self.refused += 1
            if self.refused in (1, 10, 100) or self.refused % 1000 == 0:
                log.warning("%s: sample refused (%s: %s) (#%d)", topic[:200], type(exc).__name__, exc, self.refused)
            return
        self.messages += 1
        self.bytes += len(payload)
        if self.derive is not None:
            if time.time_ns() - log_time <= VIEW_MAX_LAG_NS:
                self.derive(seg.writer, topic, encoding, payload, log_time)
            else:  # the writer is behind the bus: catch up on the raw channels first
                self.view_lagged += 1
        for record in self.trials.feed(topic, encoding, payload):
            seg.run.add_metadata(TRIAL_METADATA, record)

    def _take(self) -> None:
        take = self.take
        if take is not None:
            try:
                take()
            except Exception:  # never leave the writer thread: counted like a write error
                self.write_errors += 1
                if self.write_errors in (1, 10, 100) or self.write_errors % 1000 == 0:
                    log.exception("taking samples from the bus failed (#%d)", self.write_errors)

    def _run(self) -> None:
        s = self.settings
        queue = self._queue
        last_flush = time.monotonic()
        while True:
            stopping = self._stop.is_set()
            try:
                self._take()
                n = 0
                while queue and n < 4096:
                    self._write(queue.popleft())
                    n += 1
                    if n % WRITE_BATCH == 0:
                        self._take()  # a backlog never keeps the channel waiting long
                seg = self._segment
                assert seg is not None
                now = time.monotonic()
                # never rotate an empty segment: an idle bus would leave a trail of empty files
                if not seg.messages:
                    self._rotate_requested = False
                elif (seg.payload_bytes >= s.rotate_bytes or now - seg.opened >= s.rotate_seconds
                      or self._rotate_requested):
                    self._rotate_requested = False
                    self._rotate()
                    last_flush = now
                elif now - last_flush >= s.flush_seconds:
                    seg.flush(s.fsync)
                    self.flushes += 1
                    last_flush = now
            except Exception as exc:
                self.write_errors += 1
                self.error = f"{type(exc).__name__}: {exc}"
                if self.write_errors in (1, 10, 100) or self.write_errors % 1000 == 0:
                    log.exception("writing failed (#%d)", self.write_errors)
                if self._segment is None:
                    return
            if stopping and not queue:
                self._take()  # what the channel still held when the bus closed
                if not queue:
                    return
                continue
            if not queue:
                time.sleep(IDLE_POLL_SECONDS)

    def request_rotation(self) -> None:
        """Finish the current segment and start the next one soon (SIGHUP, for logrotate)."""
        self._rotate_requested = True

    def stop(self) -> list[Path]:
        """Drain the queue, finish the open segment (rename .part -> .mcap); returns all finished files."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._segment is not None:
            seg, self._segment = self._segment, None
            try:
                open_trials = self.trials.unfinished()  # trials still open as the recording ends
                for record in open_trials:
                    seg.run.add_metadata(TRIAL_METADATA, record)
                if seg.messages == 0 and self.finished and not open_trials:
                    # opened by a rotation just before the end: nothing in it
                    seg.file.close()
                    seg.part_path.unlink()
                    return list(self.finished)
                path = seg.finish()
                self.finished.append(path)
            except Exception as exc:
                self.write_errors += 1
                self.error = f"finishing {seg.part_path}: {exc}"
                log.exception("cannot finish %s", seg.part_path)
        return list(self.finished)

    def counters(self) -> dict[str, int]:
        seg = self._segment
        return {
            "received": self.received, "messages": self.messages, "bytes": self.bytes,
            "dropped": self.dropped, "deletes": self.deletes, "queue_depth": len(self._queue),
            "queue_high_water": self.queue_high_water, "flushes": self.flushes,
            "write_errors": self.write_errors, "bad_stamps": self.bad_stamps, "refused": self.refused,
            "segments": self._segment_index,
            # the view channels (services/view/record.py): written, and skipped by its per-topic rate
            **({"view_written": d.written, "view_skipped": d.skipped, "view_errors": d.errors,
                "view_lagged": self.view_lagged}
               if (d := self.derive) is not None and hasattr(d, "skipped") else {}),
            "channels": len(seg.run.channels) if seg is not None else 0,
            "segment_messages": seg.messages if seg is not None else 0,
        }


def record(lab: LabConfig, settings: RecorderSettings, *, instance: str = "main",
           duration: float | None = None, lab_path: str | None = None) -> Recorder:
    """Run the recorder service on the lab's bus until SIGTERM/SIGINT (or `duration` s)."""
    from common.wire.keys import alive_all, lab_all
    from services.service import Service

    key_expr = lab_all(lab.name)
    recorder = Recorder(settings, lab=lab.name, key_expr=key_expr)
    recorder.check()
    from services.view.record import describe_recording
    view = describe_recording(recorder, lab, lab_path)  # metadata, attachments, view channels
    recorder.trials.scheme, recorder.trials.lab_file = lab.planner.scheme, str(lab_path or "")
    config = {"out_dir": str(settings.out_dir), "name": settings.name, "key_expr": key_expr, "view_channels": view,
              "rotate_bytes": settings.rotate_bytes, "rotate_seconds": settings.rotate_seconds,
              "flush_seconds": settings.flush_seconds, "compression": settings.compression}
    with Service("recorder", instance, lab, config=config) as svc:
        svc.add_counters(recorder.counters)
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGHUP, lambda *_: recorder.request_rotation())
        part = recorder.start()
        try:
            samples = svc.bus.subscribe_drained(key_expr, recorder.on_sample, SAMPLE_CHANNEL)
            recorder.take = samples.drain
            svc.add_counters(lambda: {f"bus_{k}": v for k, v in samples.channel.counters().items()})
            svc.bus.subscribe_alive(alive_all(lab.name), recorder.on_alive, history=True)
            print(f"covfleet recorder: recording {key_expr} to {part}", flush=True)
            svc.wait(duration)
        finally:
            svc.bus.close()  # no more samples: then drain and finish
            files = recorder.stop()
    for p in files:
        print(f"covfleet recorder: wrote {p}", flush=True)
    print(f"covfleet recorder: {recorder.messages} messages, {recorder.bytes} bytes, "
          f"{recorder.dropped} dropped", flush=True)
    return recorder
