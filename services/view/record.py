"""The recorder's view channels: each recorded covfleet message also goes through the
SceneBuilder, and what it gives is written beside the raw channels (services.view.scene), so a
recording opened in Foxglove shows the floor, the robots and the camera with no conversion.

ViewDeriver is called by the recorder's writer thread with the open writer of the current
segment; it never raises (a message it cannot use is counted and dropped).

The view channels need foxglove-sdk, imported only when they are made (view_deriver): an
install without it (an older recorder extra) still records the raw channels, the metadata and
the attachments, and says once in its log and in its status which extra brings the view."""
from __future__ import annotations

import logging

from common.wire.messages import DecodeError, decode, model_for_encoding
from services.view.codec import encode_view, schema_of

log = logging.getLogger("covfleet.recorder.view")

# ns: the view channels take at most one message per topic this often (100/s): a flood on a key
# (a rogue's 10 000 poses or e-stops a second) would otherwise cost a decode and a scene each on
# the recorder's writer thread, which then lags behind the bus and cannot finish its file within
# its stop time. The raw channels keep every message.
VIEW_MIN_INTERVAL_NS = 10_000_000


class ViewUnavailable(Exception):
    """foxglove-sdk is not installed: no view channels. The message names the extra to install."""


def view_deriver(info: dict, *, extra: str, min_interval_ns: int = 0) -> "ViewDeriver":
    """A ViewDeriver for the lab `info`; ViewUnavailable (naming `extra`, the caller's role's
    extra that brings foxglove-sdk) when foxglove-sdk cannot be imported."""
    from services.lab.extras import install_hint

    try:
        return ViewDeriver(info, min_interval_ns=min_interval_ns)
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] != "foxglove":
            raise
        raise ViewUnavailable(f"no Foxglove view channels: foxglove-sdk is not installed "
                              f"({install_hint('foxglove', extra)} brings them); the raw channels are "
                              "recorded all the same") from None


class ViewDeriver:
    def __init__(self, info: dict, *, min_interval_ns: int = 0) -> None:
        from services.view.scene import SceneBuilder, view_key  # foxglove-sdk: ModuleNotFoundError without it

        self.builder = SceneBuilder(info)
        self._view_key = view_key
        self._writer = None
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.written = 0
        self.errors = 0
        self.skipped = 0  # messages of a topic sooner than VIEW_MIN_INTERVAL_NS after its last one
        self._last: dict[str, int] = {}
        # (key, encoding) -> drawn or not: parsing the key and looking up the model once per
        # channel, not per message (the writer sees the same few dozen keys all run long)
        self._drawn: dict[tuple[str, str], bool] = {}
        self.min_interval_ns = min_interval_ns  # the recorder's VIEW_MIN_INTERVAL_NS; a simulated run's steps all count

    def _channel(self, writer, topic: str, message) -> int:
        if writer is not self._writer:  # a new segment: its own schemas and channels
            self._writer, self._channels, self._schemas, self._sequence = writer, {}, {}, {}
        cid = self._channels.get(topic)
        if cid is None:
            s = schema_of(message)
            sid = self._schemas.get(s.name)
            if sid is None:
                sid = self._schemas[s.name] = writer.register_schema(name=s.name, encoding=s.encoding, data=s.data)
            cid = self._channels[topic] = writer.register_channel(
                topic=topic, message_encoding=s.message_encoding, schema_id=sid, metadata={"source": "covfleet view"})
            self._sequence[cid] = 0
        return cid

    def __call__(self, writer, topic: str, encoding: str, payload: bytes, log_time: int) -> None:
        try:
            drawn = self._drawn.get((topic, encoding))
            if drawn is None:
                if len(self._drawn) >= 4096:  # a rogue's endless new keys: bounded, still right
                    self._drawn.clear()
                drawn = self._drawn[(topic, encoding)] = self._view_key(topic) and model_for_encoding(encoding) is not None
            if not drawn:
                return
            last = self._last.get(topic)
            if last is not None and 0 <= log_time - last < self.min_interval_ns:
                self.skipped += 1
                return
            self._last[topic] = log_time
            try:
                message = decode(encoding, payload)
            except DecodeError:
                return  # the raw channel has it; nothing to draw
            for out_topic, out in self.builder.feed(topic, message, log_time):
                cid = self._channel(writer, out_topic, out)
                self._sequence[cid] += 1
                writer.add_message(channel_id=cid, log_time=log_time, publish_time=log_time, data=encode_view(out),
                                   sequence=self._sequence[cid])
                self.written += 1
        except Exception:
            self.errors += 1
            if self.errors in (1, 10, 100) or self.errors % 1000 == 0:
                log.exception("view channels: cannot derive from %s (#%d)", topic, self.errors)


def describe_recording(recorder, lab, lab_path) -> str:
    """Make a Recorder's files self-describing: every segment gets the lab's `covfleet.lab`
    metadata and the lab file and calibration as attachments, and the view channels. Returns
    what became of the view channels, for the recorder's status: "on", or why they are off."""
    from services.view.labinfo import describe, lab_info, write_description

    metadata, attachments = describe(lab, lab_path)
    previous = recorder.settings.on_segment

    def on_segment(writer) -> None:
        if previous is not None:
            previous(writer)
        write_description(writer, metadata, attachments)

    recorder.settings.on_segment = on_segment
    info = lab_info(lab)
    if info is None:
        return "off: the lab has no region to draw"
    try:
        recorder.derive = view_deriver(info, extra="recorder", min_interval_ns=VIEW_MIN_INTERVAL_NS)
    except ViewUnavailable as exc:
        log.warning("%s", exc)
        return f"off: {exc}"
    return "on"
