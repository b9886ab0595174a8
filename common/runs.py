"""The run file (MCAP): writing a recording and reading it back as typed models, in log-time order.

Written by the recorder, `covfleet simulate` and recover (RunWriter: one channel per key and
encoding with the message model's JSON schema, per-channel sequences, the compression names);
read by `covfleet up` for its summary and figure, and by replay, analyze, compare and recover.

- A finished file (summary and footer present) is read with the mcap library's seeking reader.
- An unfinished file (the recorder's NAME.mcap.part after a crash, or a truncated copy) cannot be
  opened by `make_reader`; its records are salvaged with the StreamReader up to the torn tail:
  every chunk the writer flushed survives. `Salvage` says how much was read.
- A file that is not MCAP at all raises NotMcapError naming the file.
"""
from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from typing import BinaryIO

from common.errors import CovfleetError
from common.wire.messages import (CoverageSnapshot, DecodeError, Message, RobotPose, WheelCommand, decode, json_schema,
                                  model_for_encoding)

log = logging.getLogger("covfleet.runfile")


MCAP_MAGIC = b"\x89MCAP0\r\n"


_U32 = 1 << 32
_U64 = 1 << 64
COMPRESSIONS = ("zstd", "lz4", "none")  # chunk compression of a written run (the recorder's --compression)


def compression_type(name: str):
    """The mcap CompressionType of a name of COMPRESSIONS (ValueError naming the value otherwise)."""
    from mcap.writer import CompressionType

    kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    if name not in kinds:
        raise ValueError(f"compression {name!r}: use {', '.join(COMPRESSIONS)}")
    return kinds[name]


class RunWriter:
    """A run file being written: channels registered on first use (one per key and encoding,
    schema = the message model's JSON schema, as the bus carries it), sequences counted per channel.

        w = RunWriter(file, library="covfleet-simulate", compression="zstd")
        cid = w.channel("covfleet/sim/robot/r1/pose", encoding_of(RobotPose))
        w.write(cid, encode(pose), log_time=stamp, publish_time=stamp)
        w.finish()
    """

    def __init__(self, file: BinaryIO, *, library: str, compression: str = "zstd", chunk_size: int | None = None,
                 profile: str = "") -> None:
        from mcap.writer import Writer

        kw = {"chunk_size": chunk_size} if chunk_size is not None else {}
        self.writer = Writer(file, compression=compression_type(compression), **kw)
        self.writer.start(profile=profile, library=library)
        self.channels: dict[tuple[str, str], int] = {}
        self.sequences: dict[int, int] = {}
        self.schemas: dict[str, int] = {}

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self.writer.add_metadata(name, data)

    def channel(self, topic: str, encoding: str, extra: dict[str, str] | None = None) -> int:
        """The channel id of (key, Zenoh encoding), registered with its schema the first time."""
        cid = self.channels.get((topic, encoding))
        if cid is not None:
            return cid
        model = model_for_encoding(encoding)
        schema_id = 0
        if model is not None:
            schema_id = self.schemas.get(model.__name__, 0)
            if not schema_id:
                schema_id = self.writer.register_schema(
                    name=model.__name__, encoding="jsonschema", data=json.dumps(json_schema(model)).encode())
                self.schemas[model.__name__] = schema_id
        message_encoding = "json" if encoding.startswith("application/json") else encoding
        metadata = {"zenoh_key": topic, "zenoh_encoding": encoding, **(extra or {})}
        cid = self.writer.register_channel(topic=topic, message_encoding=message_encoding,
                                           schema_id=schema_id, metadata=metadata)
        self.channels[(topic, encoding)] = cid
        self.sequences[cid] = 0
        return cid

    def write(self, cid: int, payload: bytes, *, log_time: int, publish_time: int) -> None:
        """One message on channel `cid` (times in ns), with the channel's next sequence number
        (mod 2^32, MCAP's width). Every field is checked first: the MCAP writer counts a message
        in its statistics before packing it, so a packing error would leave the file's
        statistics and half a record in the chunk disagreeing with what can be read back."""
        if not isinstance(payload, (bytes, bytearray)):
            raise TypeError(f"payload is {type(payload).__name__}, not bytes")
        if not (0 <= log_time < _U64 and 0 <= publish_time < _U64):
            raise ValueError(f"log_time {log_time} / publish_time {publish_time} outside MCAP's 64 bits")
        seq = (self.sequences[cid] + 1) % _U32
        self.sequences[cid] = seq
        self.writer.add_message(channel_id=cid, log_time=log_time, data=bytes(payload), publish_time=publish_time,
                                sequence=seq)

    def flush(self) -> None:
        self.writer.flush()

    def finish(self) -> None:
        self.writer.finish()


class NotMcapError(CovfleetError, ValueError):
    """The file is missing, unreadable or not an MCAP file; the message names the file."""


@dataclass
class RecordedMessage:
    topic: str
    log_time: int        # ns, recorder receive time
    publish_time: int    # ns, the message's stamp
    encoding: str
    data: bytes


@dataclass
class Salvage:
    """How a file was read. complete=True: finished file read in full through its index."""

    path: Path
    complete: bool
    messages: int = 0
    bytes_read: int = 0      # bytes up to the end of the last intact record
    bytes_total: int = 0     # size of the file
    error: str = ""          # what stopped the record stream (torn tail), "" when none

    def warning(self) -> str | None:
        """The line to tell a user about an unfinished file, None for a finished one."""
        if self.complete:
            return None
        pct = 100.0 * self.bytes_read / self.bytes_total if self.bytes_total else 0.0
        return (f"{self.path}: unfinished MCAP file (no summary/footer; the writer did not finish it): "
                f"salvaged {self.messages} messages from the first {self.bytes_read} of {self.bytes_total} "
                f"bytes ({pct:.1f} %); the rest is lost" + (f" [{self.error}]" if self.error else ""))


def check_mcap(path: str | Path) -> Path:
    """`path` as a Path if it exists and starts with the MCAP magic; NotMcapError otherwise."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except FileNotFoundError:
        raise NotMcapError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise NotMcapError(f"{p}: is a folder, not an MCAP file") from None
    except OSError as exc:
        raise NotMcapError(f"{p}: cannot read ({exc.strerror or exc})") from None
    if head != MCAP_MAGIC:
        shown = head[:8]
        raise NotMcapError(f"{p}: not an MCAP file (it starts with {shown!r}, an MCAP file starts with "
                           f"{MCAP_MAGIC!r})" if head else f"{p}: not an MCAP file (it is empty)")
    return p


def is_finished(path: str | Path) -> bool:
    """True when the file ends with a readable footer and summary (the writer called finish())."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            return summary is not None
    except Exception:
        return False


def _encoding_of(schema, channel) -> str:
    return channel.metadata.get("zenoh_encoding") or channel.metadata.get("encoding") or (
        f"application/json;{schema.name}" if schema is not None and schema.name else "application/json")


@dataclass
class SalvagedRecords:
    """The records the StreamReader could read from an unfinished file, in file order."""

    schemas: dict = field(default_factory=dict)      # id -> mcap.records.Schema
    channels: dict = field(default_factory=dict)     # id -> mcap.records.Channel
    messages: list = field(default_factory=list)     # mcap.records.Message, file order
    metadata: list = field(default_factory=list)     # mcap.records.Metadata
    attachments: list = field(default_factory=list)  # mcap.records.Attachment
    profile: str = ""
    library: str = ""
    salvage: Salvage | None = None


def salvage_records(path: str | Path) -> SalvagedRecords:
    """Every intact record of a (possibly torn) MCAP file, stopping at the first broken one.

    The StreamReader yields the records of a chunk only once the whole chunk was read, so what
    is kept ends at the last chunk the writer flushed."""
    from mcap.records import Attachment, Channel, Footer, Header, Message as McapMessage, Metadata, Schema
    from mcap.stream_reader import StreamReader

    p = check_mcap(path)
    out = SalvagedRecords()
    total = os.path.getsize(p)
    good = len(MCAP_MAGIC)
    error = ""
    complete = False
    with open(p, "rb") as f:
        reader = StreamReader(f, record_size_limit=max(total, 1 << 16))
        try:
            for rec in reader.records:
                if isinstance(rec, Header):
                    out.profile, out.library = rec.profile, rec.library
                elif isinstance(rec, Schema):
                    out.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    out.channels[rec.id] = rec
                elif isinstance(rec, McapMessage):
                    out.messages.append(rec)
                elif isinstance(rec, Metadata):
                    out.metadata.append(rec)
                elif isinstance(rec, Attachment):
                    out.attachments.append(rec)
                elif isinstance(rec, Footer):
                    complete = True
                good = f.tell()
        except Exception as exc:  # the torn tail: EndOfFile, RecordLengthLimitExceeded, bad zstd frame
            error = f"{type(exc).__name__}: {exc}"[:200]
    # Messages whose channel record was lost cannot be used (their topic is unknown).
    out.messages = [m for m in out.messages if m.channel_id in out.channels]
    out.salvage = Salvage(p, complete=complete and not error, messages=len(out.messages),
                          bytes_read=min(good, total), bytes_total=total, error=error)
    return out


class RunFile:
    """One recorded file opened for reading: finished (indexed) or salvaged.

        run = RunFile.open("run.mcap")     # NotMcapError if it is not MCAP
        if run.salvage.warning(): print(run.salvage.warning())
        for rec in run.messages(): ...
    """

    def __init__(self, path: Path, salvage: Salvage, records: SalvagedRecords | None) -> None:
        self.path = path
        self.salvage = salvage
        self._records = records

    @classmethod
    def open(cls, path: str | Path) -> "RunFile":
        p = check_mcap(path)
        if is_finished(p):
            return cls(p, Salvage(p, complete=True, bytes_read=os.path.getsize(p),
                                  bytes_total=os.path.getsize(p)), None)
        records = salvage_records(p)
        assert records.salvage is not None
        return cls(p, records.salvage, records)

    @property
    def complete(self) -> bool:
        return self.salvage.complete

    def messages(self) -> Iterator[RecordedMessage]:
        """Every message in log-time order (salvaged ones: sorted by log time, stable)."""
        if self._records is None:
            from mcap.reader import make_reader

            with open(self.path, "rb") as f:
                reader = make_reader(f)
                for schema, channel, message in reader.iter_messages(log_time_order=True):
                    yield RecordedMessage(channel.topic, message.log_time, message.publish_time,
                                          _encoding_of(schema, channel), bytes(message.data))
            return
        recs = self._records
        for m in sorted(recs.messages, key=lambda m: m.log_time):
            ch = recs.channels[m.channel_id]
            yield RecordedMessage(ch.topic, m.log_time, m.publish_time,
                                  _encoding_of(recs.schemas.get(ch.schema_id), ch), bytes(m.data))

    def metadata(self) -> dict[str, dict[str, str]]:
        """The file's metadata records by name (a later record of the same name wins)."""
        return dict(self.metadata_records())

    def metadata_records(self) -> list[tuple[str, dict[str, str]]]:
        """Every metadata record as (name, map), in file order: several may share a name (one
        `covfleet.trial` record per trial)."""
        if self._records is None:
            from mcap.reader import make_reader

            with open(self.path, "rb") as f:
                return [(md.name, dict(md.metadata)) for md in make_reader(f).iter_metadata()]
        return [(md.name, dict(md.metadata)) for md in self._records.metadata]


@dataclass
class RunRecord:
    """The parts of a run the lab's summary and figure need (plus what analysis needs)."""

    snapshots: list[CoverageSnapshot] = field(default_factory=list)
    poses: dict[str, list[RobotPose]] = field(default_factory=dict)
    commands: dict[str, list[WheelCommand]] = field(default_factory=dict)
    topics: set[str] = field(default_factory=set)
    messages: int = 0
    # log time (ns, recorder receive time) of each entry above, same order
    snapshot_log_times: list[int] = field(default_factory=list)
    pose_log_times: dict[str, list[int]] = field(default_factory=dict)
    command_log_times: dict[str, list[int]] = field(default_factory=dict)
    other: list[tuple[RecordedMessage, Message]] = field(default_factory=list)  # targets, states, ...
    undecodable: int = 0
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    metadata_records: list[tuple[str, dict[str, str]]] = field(default_factory=list)  # all, in file order
    salvage: Salvage | None = None


def load_run(path: str | Path, *, log_salvage: bool = True) -> RunRecord:
    """The decoded run of a recorded file (finished or salvaged; NotMcapError if not MCAP).

    An unfinished file's salvage warning is logged, unless log_salvage=False: a command that
    prints `run.salvage.warning()` itself then says it once."""
    run_file = RunFile.open(path)
    warning = run_file.salvage.warning()
    if warning and log_salvage:
        log.warning("%s", warning)
    records = run_file.metadata_records()
    run = RunRecord(metadata=dict(records), metadata_records=records, salvage=run_file.salvage)
    for rec in run_file.messages():
        if rec.topic.startswith("/"):  # the Foxglove view channels derived from these (services.view)
            continue
        try:
            msg = decode(rec.encoding, rec.data)
        except DecodeError:
            run.undecodable += 1
            continue
        run.messages += 1
        run.topics.add(rec.topic)
        if isinstance(msg, CoverageSnapshot):
            run.snapshots.append(msg)
            run.snapshot_log_times.append(rec.log_time)
        elif isinstance(msg, RobotPose):
            run.poses.setdefault(msg.robot, []).append(msg)
            run.pose_log_times.setdefault(msg.robot, []).append(rec.log_time)
        elif isinstance(msg, WheelCommand):
            run.commands.setdefault(msg.robot, []).append(msg)
            run.command_log_times.setdefault(msg.robot, []).append(rec.log_time)
        else:
            run.other.append((rec, msg))
    return run


def lab_info_metadata(run: RunRecord) -> dict | None:
    """The `covfleet.lab` metadata record (JSON in its "json" field), if the file carries one."""
    md = run.metadata.get("covfleet.lab")
    if not md or "json" not in md:
        return None
    try:
        return json.loads(md["json"])
    except ValueError:
        return None
