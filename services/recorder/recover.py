"""`covfleet recover BROKEN.mcap FIXED.mcap`: salvage a file whose writer died into a valid,
indexed MCAP file.

`make_reader` cannot open such a file (it reads whatever bytes end the file as a footer); the
StreamReader's record stream can, up to the torn tail, and every chunk the recorder flushed is
intact. The salvaged schemas, channels (same topics, encodings and metadata), messages (same
log/publish times, sequences and payload bytes), metadata and attachments are written again
through a new Writer, which adds the summary, the chunk indexes and the footer.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from common.errors import CovfleetError
from common.runs import Salvage, check_mcap, salvage_records


class RecoverError(CovfleetError, RuntimeError):
    """recover cannot write its output; the message names the path and why."""


@dataclass
class RecoverReport:
    source: Path
    output: Path
    salvage: Salvage
    messages: int
    channels: int
    schemas: int

    def line(self) -> str:
        s = self.salvage
        pct = 100.0 * s.bytes_read / s.bytes_total if s.bytes_total else 0.0
        state = "finished file (nothing was lost)" if s.complete else \
            f"unfinished file, read {s.bytes_read} of {s.bytes_total} bytes ({pct:.1f} %)"
        return (f"covfleet recover: {self.source} -> {self.output}: {self.messages} messages on "
                f"{self.channels} channels salvaged; {state}")


def recover(source: str | Path, output: str | Path, *, overwrite: bool = False,
            compression: str = "zstd") -> RecoverReport:
    """Rewrite every intact record of `source` into the finished, indexed file `output`.

    Messages keep their channel, sequence, log_time, publish_time and payload bytes and are
    written in log-time order. Raises NotMcapError (source not MCAP) or RecoverError."""
    from mcap.writer import Writer

    from common.runs import compression_type

    src = check_mcap(source)
    dst = Path(output)
    if dst.resolve() == src.resolve():
        raise RecoverError(f"{dst}: the output must be another file than the input")
    if dst.exists() and not overwrite:
        raise RecoverError(f"{dst} already exists (pass --force to overwrite it)")
    records = salvage_records(src)
    assert records.salvage is not None
    kind = compression_type(compression)
    # not NAME.mcap.part: recovering the recorder's run.mcap.part into run.mcap would write over its source
    tmp = dst.with_name(dst.name + ".recovering")
    try:
        f = open(tmp, "wb")
    except OSError as exc:
        raise RecoverError(f"{dst}: cannot write ({exc.strerror or exc})") from None
    try:
        writer = Writer(f, compression=kind)
        writer.start(profile=records.profile, library=records.library or "covfleet-recover")
        schema_ids: dict[int, int] = {0: 0}
        for sid, schema in sorted(records.schemas.items()):
            schema_ids[sid] = writer.register_schema(name=schema.name, encoding=schema.encoding, data=schema.data)
        channel_ids: dict[int, int] = {}
        for cid, ch in sorted(records.channels.items()):
            channel_ids[cid] = writer.register_channel(
                topic=ch.topic, message_encoding=ch.message_encoding,
                schema_id=schema_ids.get(ch.schema_id, 0), metadata=dict(ch.metadata))
        for md in records.metadata:
            writer.add_metadata(md.name, dict(md.metadata))
        writer.add_metadata("covfleet.recovered", {
            "source": str(src), "complete": str(records.salvage.complete).lower(),
            "bytes_read": str(records.salvage.bytes_read), "bytes_total": str(records.salvage.bytes_total),
            "error": records.salvage.error})
        for m in sorted(records.messages, key=lambda m: m.log_time):
            writer.add_message(channel_id=channel_ids[m.channel_id], log_time=m.log_time, data=m.data,
                               publish_time=m.publish_time, sequence=m.sequence)
        for att in records.attachments:
            writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
    except OSError as exc:
        f.close()
        tmp.unlink(missing_ok=True)
        raise RecoverError(f"{dst}: cannot write ({exc.strerror or exc})") from None
    f.close()
    os.replace(tmp, dst)
    return RecoverReport(src, dst, records.salvage, len(records.messages), len(records.channels),
                         len(records.schemas))


def recover_command(args) -> int:

    report = recover(args.broken, args.fixed, overwrite=args.force)
    print(report.line())
    return 0
