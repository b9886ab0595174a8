"""What a recording says about its lab, so a file moved anywhere still analyses and renders:

- metadata `covfleet.lab`: {"json": the region, robots (R, r, pattern), scheme, period and
  pose timeout (services.recorder.context.RunContext.to_json), "scheme", "robots", "region"};
- attachments: the lab file (`lab.toml`) and the camera calibration (`tracker.camera`'s file
  name), byte for byte.

lab_info() builds the document from a LabConfig; run_lab_info() reads it back from a file
(metadata, else the attached lab file)."""
from __future__ import annotations

import json
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

LAB_METADATA = "covfleet.lab"
LAB_ATTACHMENT = "lab.toml"


@dataclass(frozen=True)
class Attachment:
    name: str
    media_type: str
    data: bytes


def lab_info(lab) -> dict | None:
    """The `covfleet.lab` document of a LabConfig (None when it has no [region])."""
    if lab.region is None:
        return None
    from services.recorder.context import context_from_lab

    return context_from_lab(lab).to_json()


def describe(lab, lab_path: str | Path | None) -> tuple[dict[str, dict[str, str]], list[Attachment]]:
    """(metadata records, attachments) every recording of this lab carries."""
    metadata: dict[str, dict[str, str]] = {}
    info = lab_info(lab)
    if info is not None:
        metadata[LAB_METADATA] = {"json": json.dumps(info), "scheme": str(info["scheme"]),
                                  "robots": ",".join(r["id"] for r in info["robots"]),
                                  "region": json.dumps(info["region"]), "lab": lab.name}
    attachments = []
    if lab_path is not None and Path(lab_path).is_file():
        attachments.append(Attachment(LAB_ATTACHMENT, "application/toml", Path(lab_path).read_bytes()))
    if lab.tracker.camera:
        cal = lab.resolve(lab.tracker.camera)
        if cal.is_file():
            attachments.append(Attachment(cal.name, "application/x-yaml", cal.read_bytes()))
    return metadata, attachments


def write_description(writer, metadata: dict[str, dict[str, str]], attachments: list[Attachment]) -> None:
    """Add the records to an open mcap.writer.Writer."""
    now = time.time_ns()
    for name, record in metadata.items():
        writer.add_metadata(name, record)
    for a in attachments:
        writer.add_attachment(create_time=now, log_time=now, name=a.name, media_type=a.media_type, data=a.data)


def read_attachments(path: str | Path) -> dict[str, bytes]:
    """name -> bytes of a recording's attachments (finished or salvaged file)."""
    from common.runs import is_finished, salvage_records

    if is_finished(path):
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            return {a.name: bytes(a.data) for a in make_reader(f).iter_attachments()}
    return {a.name: bytes(a.data) for a in salvage_records(path).attachments}


def run_lab_info(path: str | Path, metadata: dict[str, dict[str, str]]) -> dict | None:
    """The lab document of a recording: its covfleet.lab metadata, else its attached lab file."""
    md = metadata.get(LAB_METADATA)
    if md and "json" in md:
        try:
            return json.loads(md["json"])
        except ValueError:
            pass
    lab = attached_lab(path)
    return lab_info(lab) if lab is not None else None


def attached_lab(path: str | Path):
    """The LabConfig of the recording's attached lab file, or None (base_dir: the file's folder)."""
    from common.files.lab import LabConfigError, parse_lab

    data = read_attachments(path).get(LAB_ATTACHMENT)
    if data is None:
        return None
    try:
        return parse_lab(tomllib.loads(data.decode("utf-8")), source=f"{path} (attached {LAB_ATTACHMENT})",
                         base_dir=Path(path).resolve().parent)
    except (LabConfigError, tomllib.TOMLDecodeError, UnicodeDecodeError):
        return None
