"""`covfleet view`: a Foxglove WebSocket server (foxglove-sdk, subprotocol foxglove.sdk.v1) fed
by the lab's bus, or by a replay (`covfleet replay RUN.mcap --view`).

LiveView takes raw samples (key, encoding, payload, log time) from any thread, queues them
(bounded: the oldest are dropped when a client or the machine is slow), and one worker thread
logs them: every covfleet key as its JSON channel (the bytes as they were on the bus, with the
model's JSON schema), and what services.view.scene derives from them as Foxglove well-known
channels. It binds to 127.0.0.1 unless told otherwise.

The service's samples wait in Zenoh's channel (drained delivery, common/bus.py SampleChannel)
until the worker takes them, every TAKE_SECONDS; their log time is when they were taken. That
channel drops nothing: when it is full (SAMPLE_CHANNEL samples between two takes) Zenoh's
receiving thread of the view's own session waits until the worker takes them (counted
`bus_channel_full` and logged). A replay feeds the queue directly (feed).
"""
from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable

import foxglove

from common.errors import CovfleetError
from common.wire.messages import DecodeError, decode, json_schema, model_for_encoding
from services.view import scene
from services.view.codec import encode_view, schema_of_type

log = logging.getLogger("covfleet.view")

QUEUE_MAX = 20_000
# `covfleet view`: the bus's samples wait in Zenoh's channel (drained delivery, common/bus.py
# SampleChannel) and the worker takes them every TAKE_SECONDS (a view refreshed at 20 Hz), so
# no Python of the view's runs as a camera frame's poses arrive, when the bridges compute their
# commands. SAMPLE_CHANNEL: 2 s of a 10 000/s flood between two takes.
TAKE_SECONDS = 0.05
SAMPLE_CHANNEL = 20_000


class ViewError(CovfleetError, RuntimeError):
    """The view cannot start (port in use, bad host); the message says which and why."""


def _well_known(robots: list[str]) -> dict[str, type]:
    from foxglove import messages as fg

    topics: dict[str, type] = {
        scene.FLOOR_TOPIC: fg.SceneUpdate, scene.TF_TOPIC: fg.FrameTransforms, scene.COVERAGE_TOPIC: scene.CoverageView,
        scene.IMAGE_TOPIC: fg.CompressedImage, scene.MARKERS_TOPIC: fg.ImageAnnotations,
        scene.CALIBRATION_TOPIC: fg.CameraCalibration}
    topics.update({scene.pose_topic(r): fg.PoseInFrame for r in robots})
    return topics


class LiveView:
    """The server, its channels and the worker that feeds them. close() stops all three."""

    def __init__(self, info: dict, *, host: str = "127.0.0.1", port: int = 8765, name: str = "covfleet") -> None:
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        except Exception as exc:  # FoxgloveError: Failed to bind port: Address already in use (os error 98)
            reason = str(exc).removeprefix("FoxgloveError: ")
            raise ViewError(f"cannot serve the view on {host}:{port}: {reason}"
                            + (" (is another `covfleet view` running? pick another --port)"
                               if "in use" in reason else "")) from None
        self.host, self.port = host, self.server.port
        self.builder = scene.SceneBuilder(info)
        self._channels: dict[str, foxglove.Channel] = {}
        # declared up front so a client sees them in the first advertisement
        for topic, cls in _well_known([str(r["id"]) for r in info.get("robots", [])]).items():
            self._declare(topic, cls)
        self._queue: collections.deque = collections.deque(maxlen=QUEUE_MAX)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.counters = {"received": 0, "logged": 0, "derived": 0, "undecodable": 0, "errors": 0}
        # take() -> samples taken from the bus subscription (each through on_sample), on the
        # worker every TAKE_SECONDS; None: fed by feed() from any thread (a replay)
        self.take: Callable[[], int] | None = None
        self.take_failures = 0   # takes that raised (each also one of `errors`)
        self._thread = threading.Thread(target=self._run, name="view-worker", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _declare(self, topic: str, cls: type) -> foxglove.Channel:
        s = schema_of_type(cls)
        ch = foxglove.Channel(topic, schema=foxglove.Schema(name=s.name, encoding=s.encoding, data=s.data),
                              message_encoding=s.message_encoding, context=self.context)
        self._channels[topic] = ch
        return ch

    def _raw_channel(self, key: str, encoding: str):
        ch = self._channels.get(key)
        if ch is None:
            model = model_for_encoding(encoding)
            if model is None:
                return None
            ch = self._channels[key] = foxglove.Channel(key, schema=json_schema(model), context=self.context,
                                                        metadata={"zenoh_encoding": encoding})
        return ch

    # -- input (any thread) --------------------------------------------------------------------
    def feed(self, key: str, encoding: str, payload: bytes, log_time: int | None = None) -> None:
        """Queue one raw message; never blocks (a full queue drops its oldest entry)."""
        self.counters["received"] += 1
        self._queue.append((key, encoding, bytes(payload), log_time or time.time_ns()))
        self._wake.set()

    def on_sample(self, sample) -> None:
        """A Zenoh subscriber callback."""
        try:
            self.feed(str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes())
        except Exception:
            self.counters["errors"] += 1

    # -- worker --------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            take = self.take
            self._wake.wait(0.5 if take is None else TAKE_SECONDS)
            self._wake.clear()
            if take is not None:
                try:
                    take()
                except Exception:
                    self.counters["errors"] += 1
                    self.take_failures += 1
                    # every TAKE_SECONDS while it lasts: the first and every 1000th, as common/bus.py logs
                    if self.take_failures == 1 or self.take_failures % 1000 == 0:
                        log.exception("view: taking the bus's samples failed (#%d; counted in errors)",
                                      self.take_failures)
            while self._queue and not self._stop.is_set():
                try:
                    self._process(*self._queue.popleft())
                except Exception:
                    self.counters["errors"] += 1
                    if self.counters["errors"] in (1, 10, 100):
                        log.exception("view: message dropped (#%d)", self.counters["errors"])

    def _process(self, key: str, encoding: str, payload: bytes, log_time: int) -> None:
        if scene.is_view_topic(key):  # a replayed recording's own view channels: derived afresh
            return
        ch = self._raw_channel(key, encoding)
        if ch is not None:
            ch.log(payload, log_time=log_time)
            self.counters["logged"] += 1
        if not scene.view_key(key):
            return
        try:
            message = decode(encoding, payload)
        except DecodeError:
            self.counters["undecodable"] += 1
            return
        for topic, out in self.builder.feed(key, message, log_time):
            ch = self._channels.get(topic) or self._declare(topic, type(out))
            ch.log(encode_view(out), log_time=log_time)
            self.counters["derived"] += 1

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        try:
            self.server.stop()
        except Exception:
            pass


def serve(lab, *, lab_path: str | None, host: str, port: int, duration: float | None = None) -> int:
    """The `covfleet view` service: a LiveView fed by everything under covfleet/<lab>/**."""
    from common.wire.keys import lab_all
    from services.service import Service
    from services.view.labinfo import lab_info

    info = lab_info(lab) or {"robots": [{"id": r.id, "sensing_radius": r.sensing_radius,
                                         "uncertainty": r.uncertainty} for r in lab.robots]}
    view = LiveView(info, host=host, port=port, name=f"covfleet {lab.name}")
    try:
        with Service("view", "main", lab, config={"host": host, "port": view.port}) as svc:
            svc.add_counters(lambda: dict(view.counters))
            samples = svc.bus.subscribe_drained(lab_all(lab.name), view.on_sample, SAMPLE_CHANNEL)
            view.take = samples.drain
            svc.add_counters(lambda: {f"bus_{k}": v for k, v in samples.channel.counters().items()})
            print(f"covfleet view: Foxglove WebSocket at {view.url} (in Foxglove: Open connection -> "
                  f"Foxglove WebSocket -> {view.url}; layout deploy/foxglove/covfleet-layout.json)", flush=True)
            svc.wait(duration)
    finally:
        view.close()
    return 0
