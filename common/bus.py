"""The bus: a Zenoh session configured from the lab file, with typed publish and subscribe.

- zenoh_config(network, ...) builds the session config: mode, explicit endpoints only,
  multicast scouting OFF unless the lab asks for it, gossip OFF, lease, TLS, user/password.
- open_bus(lab, ...) opens the session (retrying while the router comes up) as a Bus.
- Bus.publisher(key, Model).put(msg): model -> JSON with encoding `application/json;<Model>`.
- Bus.subscribe(key, Model, callback): callback(message, key) gets validated models only;
  malformed payloads are counted per kind, logged once per kind, and dropped. Nothing is
  ever raised into Zenoh's callback thread. With channel=N the samples wait in Zenoh until
  the service calls drain() (drained delivery, SampleChannel): no Python runs per message.
- Liveliness tokens and subscribers, a status queryable and a status query.

This module is the I/O shell around common/wire/messages.py and common/wire/keys.py.
"""
from __future__ import annotations

import functools
import json
import logging
import os
import re
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

from common.errors import CovfleetError
from common.wire.keys import KeyFormatError, parse_key
from common.files.lab import LabConfig, NetworkSection, check_endpoint
from common.trust.clock import SampleGate
from common.wire.messages import (MAX_PAYLOAD_BYTES, DecodeError, EStop, Message, RobotPose, ServiceStatus,
                                  Target, decode, encode, encoding_of)

log = logging.getLogger("covfleet.bus")
M = TypeVar("M", bound=Message)

_zenoh_log_initialised = False


def _init_zenoh_log() -> None:
    global _zenoh_log_initialised
    if not _zenoh_log_initialised:
        zenoh.init_log_from_env_or("error")  # RUST_LOG overrides
        _zenoh_log_initialised = True


# Zenoh's runtime threads in a router process ($ZENOH_RUNTIME, RON; Zenoh reads it once, when
# the process opens its first session; one set in the environment by an operator wins). Zenoh's
# default is six (rx-0, rx-1, tx, app, acc, net), and in the loopback lab the router woke ~50
# times per camera frame on acc, rx-0, rx-1 and tx: acc is the reactor of every socket the router
# accepted (tokio registers a socket with the runtime that creates it), so each read woke acc,
# which woke rx. Here acc is handed over to tx, the other thread that never waits: ~38 wake-ups.
# What must not go onto rx, from Zenoh's source (io/zenoh-transport: common/pipeline.rs
# push_network_message, unicast/universal/tx.rs handle_push_result): the routing runs on rx and
# pushes each message into the outgoing link's transmission pipeline; when the pipeline has no
# free batch (a 1 MiB message is 17 batches of 64 KiB, a lane holds 2; or the receiver is slow)
# it waits on that thread (a blocking wait, not an await) until the tx task has written one out,
# and for a CongestionControl.BLOCK message (e-stops, queries, replies) after wait_before_close
# (5 s) Zenoh closes the link. So neither tx (which frees the batch; on two rx workers neither:
# the tx task that a waiting worker wakes sits in that worker's LIFO slot, which tokio lets no
# other worker steal) nor the reactor (which tells tx that the socket drained) may be on rx, and
# rx keeps two workers: on one, a receiver that stops reading held every link's routing. app
# and net keep their threads (they do not wake per message, and their tasks push too).
# docs/benchmarks.md, "Tenth round: router runtimes".
ROUTER_RUNTIME = "(acc: (handover: tx))"
# Every other process (a client, a peer) hands app over to rx. A client's link socket belongs to
# app's reactor (zenoh.open runs there), so on Zenoh's default each message woke app-0, which woke
# an rx worker, which woke its sibling (tokio wakes another to search when work comes from outside
# the runtime): three wake-ups in series before the read, the longest part of a pose's hop to its
# bridge after the router. On rx the worker parked in the reactor reads it itself (a bridge ~14 ->
# ~7 wake-ups per camera frame, all processes ~188 -> ~120; the lab's "ours" lower in 9 of 12
# pairs, by ~0.1 ms: docs/benchmarks.md, "Twelfth round: the clients' reactor on rx"). The
# cost: only a parked rx worker polls the reactor, so while a callback on Zenoh's thread
# (TypedSubscriber direct=True) or a push into a full FifoChannel waits, no session of the
# process reads anything (bench/reactor_hold.py). The only direct callbacks are a bridge's own
# pose, target and neighbours' cmd records, and each waits only for what its e-stop waits for
# too before it can engage (the bridge's locks, the serial port's write, the GIL): the e-stop,
# read later, engages no later than it could have (tests/test_bus.py). Its own session still
# keeps a flood on the data keys out of its way (its own socket). A drained channel is sized for
# the worst flood between two drains (10 000/s for 0.4 s); a flood beyond it makes Zenoh's thread
# wait for the next drain (a bridge's tick, 0.1 s at most: docs/status.md, Known limits).
CLIENT_RUNTIME = "(app: (handover: rx))"
_runtime_chosen = False  # this process's first session has been opened (Zenoh has read its runtime)


def _open_with_runtime(conf: zenoh.Config, runtime: str | None) -> zenoh.Session:
    """zenoh.open(conf), with ZENOH_RUNTIME=`runtime` in the environment while the process's first
    session opens (later opens cannot change it) and taken out again, so that a process this one
    starts picks its own; an operator's ZENOH_RUNTIME is left as it is and wins."""
    global _runtime_chosen
    if _runtime_chosen or runtime is None or "ZENOH_RUNTIME" in os.environ:
        session = zenoh.open(conf)
    else:
        os.environ["ZENOH_RUNTIME"] = runtime
        try:
            session = zenoh.open(conf)
        finally:
            os.environ.pop("ZENOH_RUNTIME", None)
    _runtime_chosen = True
    return session


_CONFIG_PATH_KEYS = (
    "transport/auth/usrpwd/dictionary_file",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/connect_certificate",
    "transport/link/tls/connect_private_key",
)


class BusError(CovfleetError, RuntimeError):
    """The bus cannot be opened or used; the message says which endpoint and why."""

    exit_status = 1  # an operational condition (cannot reach it), not bad input


ROLE_PLACEHOLDER = "{role}"


def tls_role(role: str | None = None) -> str:
    """The certificate role for `{role}` in the lab file's paths (one lab file for every machine:
    `certificate = "certs/{role}.pem"`): `role` (a Service passes its own: planner, bridge-r1, ...),
    else $COVFLEET_ROLE (a console command run on another role's machine), else `operator`."""
    return role or os.environ.get("COVFLEET_ROLE") or "operator"


def lab_path(path: str, base_dir: str | Path, role: str | None = None) -> Path:
    """A path from the lab file, relative to the lab file's folder `base_dir`; `{role}` -> tls_role(role)."""
    p = Path(str(path).replace(ROLE_PLACEHOLDER, tls_role(role))).expanduser()
    return p if p.is_absolute() else Path(base_dir) / p


_resolve = lab_path


def _zenoh_reason(exc: Exception) -> str:
    """Zenoh's error text without the Rust source locations it appends (` at /root/.cargo/...rs:86.`)."""
    return re.sub(r" at \S+\.rs:\d+\.?", "", str(exc)).strip()


def zenoh_config(network: NetworkSection, *, mode: str | None = None,
                 connect: list[str] | None = None, listen: list[str] | None = None,
                 base_dir: str | Path = ".", role: str | None = None) -> zenoh.Config:
    """A zenoh.Config from the lab file's [network] section.

    mode/connect/listen override the file. A router listens on `router_listen` and connects
    to nothing unless `connect` is given; clients never listen; a peer listens only where
    `listen` says (never on zenoh's default of every interface). Paths of TLS files and of
    `config_file` (a Zenoh JSON5 file used as the base, e.g. with access_control) are
    relative to `base_dir` (the lab file's folder).
    """
    mode = mode or network.mode
    if mode not in ("peer", "client", "router"):
        raise BusError(f"network.mode {mode!r} is not one of peer, client, router")

    def resolve(p: str) -> str:
        return str(_resolve(p, base_dir, role))

    config_file, field = network.config_file, "config_file"
    if mode == "router" and network.router_config_file:
        # the router's own base (access control) is never loaded by the clients
        config_file, field = network.router_config_file, "router_config_file"
    if config_file:
        try:
            conf = zenoh.Config.from_file(resolve(config_file))
        except Exception as exc:  # zenoh raises ZError with the parser's reason
            raise BusError(f"network.{field} {config_file!r}: {_zenoh_reason(exc)}") from None
        # File paths inside the base config are relative to the lab file too.
        for path_key in _CONFIG_PATH_KEYS:
            try:
                value = json.loads(conf.get_json(path_key))
            except Exception:
                continue
            if isinstance(value, str) and value and not Path(value).is_absolute():
                conf.insert_json5(path_key, json.dumps(resolve(value)))
    else:
        conf = zenoh.Config()

    if mode == "router":
        endpoints_listen = list(listen if listen is not None else network.router_listen)
        endpoints_connect = list(connect) if connect is not None else []
    else:
        endpoints_connect = list(connect if connect is not None else network.connect)
        endpoints_listen = [] if mode == "client" else list(listen if listen is not None else network.listen)

    def put(path: str, value: Any) -> None:
        try:
            conf.insert_json5(path, json.dumps(value))
        except Exception as exc:
            raise BusError(f"zenoh config {path} = {value!r}: {_zenoh_reason(exc)}") from None

    put("mode", mode)
    put("connect/endpoints", endpoints_connect)
    put("listen/endpoints", endpoints_listen)
    put("scouting/multicast/enabled", bool(network.multicast_scouting))
    put("scouting/gossip/enabled", False)  # lab traffic goes through explicit links only
    put("transport/link/tx/lease", int(network.lease_ms))
    # Lab messages are small JSON; shared memory only adds watchdog threads that log
    # "timer overrun" errors on a busy machine.
    put("transport/shared_memory/enabled", False)
    if mode != "router":
        # Fail fast instead of hanging when the router is down; open_bus retries.
        put("connect/exit_on_failure", True)
        put("connect/timeout_ms", 2000)
    if network.tls is not None:
        tls = network.tls
        put("transport/link/tls/root_ca_certificate", resolve(tls.root_ca_certificate))
        put("transport/link/tls/enable_mtls", True)
        put("transport/link/tls/connect_certificate", resolve(tls.certificate))
        put("transport/link/tls/connect_private_key", resolve(tls.private_key))
        if endpoints_listen:
            put("transport/link/tls/listen_certificate", resolve(tls.certificate))
            put("transport/link/tls/listen_private_key", resolve(tls.private_key))
    if network.user is not None:  # the lab file gives user and password together
        put("transport/auth/usrpwd/user", network.user)
        put("transport/auth/usrpwd/password", network.password)
    return conf


class DropCounter:
    """Counts dropped inputs per kind and logs the first of each kind (then every 1000th)."""

    def __init__(self, logger: logging.Logger, what: str) -> None:
        self.counts: Counter[str] = Counter()
        self._logger = logger
        self._what = what
        self._lock = threading.Lock()

    def drop(self, kind: str, key: str, detail: str) -> None:
        with self._lock:
            self.counts[kind] += 1
            n = self.counts[kind]
        if n == 1 or n % 1000 == 0:
            self._logger.warning("%s: dropped %s message #%d on %s: %s", self._what, kind, n, key, detail)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


# The control path's messages get their own Zenoh priority lanes, above everything else on a
# link (camera frames, cells, states and command records are DATA): a camera frame being sent
# or forwarded never holds a pose, a target or an e-stop behind it. The e-stop is alone above
# the poses and targets (REAL_TIME), and BLOCK: a full queue waits, it never drops an e-stop.
# Poses and targets DROP rather than stall their sender: a late one is replaced by the next,
# and one that never comes turns into a stop by the stale rules. None is express: in the
# loopback lab express poses (each its own batch, so a frame's poses wake every receiver once
# each) made pose put -> command slower than batched in 3 of 3 paired runs, and lost poses in
# bursts with Zenoh's 2 batches per lane (docs/benchmarks.md, "Control-path latency").
_CONTROL_QOS: dict[type[Message], tuple[zenoh.Priority, zenoh.CongestionControl]] = {
    EStop: (zenoh.Priority.REAL_TIME, zenoh.CongestionControl.BLOCK),
    RobotPose: (zenoh.Priority.INTERACTIVE_HIGH, zenoh.CongestionControl.DROP),
    Target: (zenoh.Priority.INTERACTIVE_HIGH, zenoh.CongestionControl.DROP),
}


def _qos(model: type[Message], priority: zenoh.Priority | None,
         congestion_control: zenoh.CongestionControl | None) -> dict[str, Any]:
    """The put options of `model`'s messages: what the caller gives, else _CONTROL_QOS's, else
    Zenoh's defaults (DATA, DROP)."""
    control = _CONTROL_QOS.get(model)
    if control is not None:
        priority = priority or control[0]
        congestion_control = congestion_control or control[1]
    out: dict[str, Any] = {}
    if priority is not None:
        out["priority"] = priority
    if congestion_control is not None:
        out["congestion_control"] = congestion_control
    return out


class TypedPublisher(Generic[M]):
    """Publishes one model on one key; put(msg) sends its JSON with the model's encoding.

    express=False by default: with express every message is its own batch and a burst
    overflows Zenoh's small per-priority queues (measured: 36 of 100 dropped through a
    router); batching costs about 8 us. The control path's models (EStop, RobotPose, Target)
    default to their own priority lanes (_CONTROL_QOS), every other model to Zenoh's DATA, DROP.
    """

    def __init__(self, session: zenoh.Session, key: str, model: type[M], *, express: bool = False,
                 priority: zenoh.Priority | None = None,
                 congestion_control: zenoh.CongestionControl | None = None) -> None:
        self.key = key
        self.model = model
        self.encoding = zenoh.Encoding(encoding_of(model))
        kwargs: dict[str, Any] = {"encoding": self.encoding, "express": express,
                                  **_qos(model, priority, congestion_control)}
        self._pub = session.declare_publisher(key, **kwargs)
        self.sent = 0

    def put(self, message: M) -> None:
        if not isinstance(message, self.model):
            raise TypeError(f"publisher on {self.key} sends {self.model.__name__}, got {type(message).__name__}")
        self._pub.put(encode(message))
        self.sent += 1

    def put_raw(self, payload: bytes, encoding: str | None = None) -> None:
        """Send bytes as they are (tests of bad input, replay)."""
        self._pub.put(payload, encoding=encoding if encoding is not None else self.encoding)

    @property
    def matching(self) -> bool:
        """True when at least one subscriber (anywhere on the bus) matches this key."""
        return bool(self._pub.matching_status.matching)

    def undeclare(self) -> None:
        self._pub.undeclare()


class SampleChannel:
    """Samples Zenoh holds for one subscriber until its service takes them (drained delivery).

    A subscriber declared with a callback wakes a Python thread of zenoh-python's for every
    sample (Zenoh's receiving thread hands it over through a channel of 256, which blocks when
    full); in the loopback lab a camera frame's burst of poses then wakes every receiver's
    Python at once, and the bridges, whose command is the control path, wait for a core behind
    them. Declared with a FifoChannel instead, Zenoh queues the samples in Rust without the GIL
    and the service takes them in its own loop (take), when it needs them. Nothing is dropped
    here: a full channel makes Zenoh's receiving thread wait, like the callback's channel does,
    so `capacity` must hold what arrives between two takes at the worst rate the service's
    gates admit (a take that finds it full is counted, `channel_full`, and logged)."""

    def __init__(self, sub: zenoh.Subscriber, capacity: int, what: str, logger: logging.Logger,
                 newest: bool = False) -> None:
        # the Handler outlives undeclare(): what was queued before can still be taken
        self._handler = sub.handler
        self.capacity = capacity
        self.newest = newest  # a RingChannel: full means the oldest were dropped, nobody waited
        self.high_water = 0  # most samples one take found
        self.full = 0        # takes that found `capacity` samples: Zenoh's thread may have waited
        self._what = what
        self._logger = logger
        # two threads may take (a bridge: its pose thread and its tick); one at a time keeps
        # the samples in order and the subscriber's counters exact
        self._lock = threading.Lock()

    def take(self, handle: Callable[[zenoh.Sample], None]) -> int:
        """handle(sample) for each queued sample, oldest first, at most `capacity` of them (a
        flood cannot keep the caller here); returns how many. handle must not raise."""
        recv = self._handler.try_recv
        n = 0
        with self._lock:
            while n < self.capacity:
                try:
                    sample = recv()
                except Exception:  # undeclared and empty: Zenoh's side of the channel is gone
                    break
                if sample is None:
                    break
                handle(sample)
                n += 1
        if n > self.high_water:
            self.high_water = n
        if n >= self.capacity:
            self.full += 1
            # a ring that was full dropped its oldest, what it is for; a FIFO made Zenoh wait
            if not self.newest and (self.full == 1 or self.full % 1000 == 0):
                self._logger.warning("%s: %d samples queued at one take (its channel's capacity, #%d): "
                                     "Zenoh's receiving thread may have waited", self._what, n, self.full)
        return n

    def counters(self) -> dict[str, int]:
        return {"queued_max": self.high_water, "channel_full": self.full}


def _origin(remote_only: bool) -> dict[str, Any]:
    # Zenoh delivers a session's own puts to its own matching subscribers too, on the caller's
    # thread into the subscriber's channel (a callback's Python thread then wakes for it)
    return {"allowed_origin": zenoh.Locality.REMOTE} if remote_only else {}


def _drained_subscriber(session: zenoh.Session, key: str, capacity: int, logger: logging.Logger,
                        remote_only: bool = False, newest: bool = False) -> tuple[zenoh.Subscriber, SampleChannel]:
    """A subscriber on a Zenoh FifoChannel of `capacity` samples and its SampleChannel (the one
    construction of drained delivery, typed or raw). newest=True: a RingChannel instead, which
    never makes Zenoh's thread wait but drops the oldest sample when full (for a reader that
    wants only the newest few, e.g. a progress display)."""
    if not capacity > 0:
        raise ValueError(f"subscriber {key}: channel capacity {capacity!r} must be > 0")
    handler = (zenoh.handlers.RingChannel if newest else zenoh.handlers.FifoChannel)(capacity)
    sub = session.declare_subscriber(key, handler, **_origin(remote_only))
    return sub, SampleChannel(sub, capacity, f"subscriber {key}", logger, newest)


class TypedSubscriber(Generic[M]):
    """Delivers validated models to callback(message, key); counts what it received and dropped.

    channel=None: callback runs on zenoh-python's callback thread as each sample arrives.
    channel=N: drained delivery (SampleChannel): Zenoh queues up to N samples and callback runs
    for each on the thread that calls drain(), through the same gate and decoding; newest=True:
    only the newest N wait (a RingChannel drops the oldest, Zenoh's thread never waits).
    remote_only=True: not the samples this subscriber's own session puts (Zenoh's
    Locality.REMOTE): a bridge's wildcard on the robots' commands never wakes for its own.
    direct=True: callback runs on Zenoh's receiving thread itself (zenoh-python's
    Callback(indirect=False)): no Python thread to wake per sample, but while it runs nothing
    else received on that thread is handled, so it must be short and never wait on the bus."""

    def __init__(self, session: zenoh.Session, key: str, model: type[M] | None,
                 callback: Callable[[M, str], None], *, logger: logging.Logger | None = None,
                 max_bytes: int = MAX_PAYLOAD_BYTES, gate: SampleGate | None = None,
                 skip_keys: Iterable[str] = (), channel: int | None = None, remote_only: bool = False,
                 newest: bool = False, direct: bool = False) -> None:
        self.key = key
        # skip_keys: keys under `key` whose samples another subscriber of this session takes (a
        # bridge's own pose under its guard's robot/*/pose): left alone before anything is
        # decoded, and not counted; Zenoh runs a session's matching callbacks in no fixed order,
        # so the second decode would otherwise delay the command half of the time
        self._skip = frozenset(skip_keys)
        # gate.admit_sample(key, payload, monotonic s): the one admission hook, before decoding;
        # False drops the sample (counted as `rate`): a flood on the key then costs its receiver
        # next to nothing, and Zenoh's thread never backs up (common.trust.clock: RateGate,
        # KeyedRateGate per robot key, EStopGate from the e-stop's bytes)
        self._gate = gate
        self.model = model
        self.received = 0
        self.handler_errors = 0
        self.drops = DropCounter(logger or log, f"subscriber {key}")
        self._callback = callback
        self._max_bytes = max_bytes
        self.channel: SampleChannel | None = None
        if channel is None:
            # direct: on Zenoh's receiving thread itself (zenoh-python's Callback(indirect=False)),
            # not on a Python thread of zenoh-python's woken for every sample
            handler = zenoh.handlers.Callback(self._on_sample, indirect=False) if direct else self._on_sample
            self._sub = session.declare_subscriber(key, handler, **_origin(remote_only))
        else:
            self._sub, self.channel = _drained_subscriber(session, key, channel, logger or log, remote_only, newest)

    def drain(self) -> int:
        """Drained delivery: the callback for every sample queued now (see SampleChannel.take);
        returns how many samples were taken (admitted or dropped)."""
        if self.channel is None:
            raise TypeError(f"subscriber {self.key} delivers by callback: it has nothing to drain")
        return self.channel.take(self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on Zenoh's callback thread (or drain()'s caller): nothing may escape from here.
        key = "?"
        try:
            key = str(sample.key_expr)
            if key in self._skip:
                return
            payload = sample.payload.to_bytes()
            if self._gate is not None and not self._gate.admit_sample(key, payload, time.monotonic()):
                self.drops.drop("rate", key, "more than this subscriber takes per second")
                return
            if sample.kind != zenoh.SampleKind.PUT:
                self.drops.drop("delete", key, "DELETE sample ignored")
                return
            encoding = str(sample.encoding)
            try:
                message = decode(encoding, payload, self.model, max_bytes=self._max_bytes)
                _check_robot_matches_key(message, key)
            except DecodeError as exc:
                self.drops.drop(exc.kind, key, exc.detail)
                return
            self.received += 1
            try:
                self._callback(message, key)
            except Exception:
                self.handler_errors += 1
                if self.handler_errors == 1 or self.handler_errors % 1000 == 0:
                    log.exception("subscriber %s: handler failed on %s (#%d)", self.key, key, self.handler_errors)
        except Exception as exc:  # pragma: no cover - last line of defence
            self.drops.drop("internal", key, repr(exc))

    def counters(self) -> dict[str, int]:
        out = {"received": self.received, "handler_errors": self.handler_errors}
        out.update({f"dropped_{k}": v for k, v in self.drops.counts.items()})
        if self.channel is not None:
            out.update(self.channel.counters())
        return out

    def undeclare(self) -> None:
        self._sub.undeclare()


class RawDrain:
    """A plain subscriber whose samples wait in a SampleChannel until drain() (Bus.subscribe_drained)."""

    def __init__(self, session: zenoh.Session, key: str, handle: Callable[[zenoh.Sample], None],
                 capacity: int, logger: logging.Logger) -> None:
        self.key = key
        self._handle = handle
        self._sub, self.channel = _drained_subscriber(session, key, capacity, logger)

    def drain(self) -> int:
        """handle(sample) for every sample queued now; how many (SampleChannel.take)."""
        return self.channel.take(self._handle)

    def undeclare(self) -> None:
        self._sub.undeclare()  # what was queued before stays drainable


@functools.lru_cache(maxsize=1024)
def _robot_of_key(key: str) -> str | None:
    """The robot id a key names (robot/<id>/...), None for other keys. Cached: a subscriber sees
    the same few keys at every message, and this runs on Zenoh's callback thread."""
    try:
        return parse_key(key).robot
    except KeyFormatError:
        return None


def _check_robot_matches_key(message: Message, key: str) -> None:
    robot = getattr(message, "robot", None)
    if robot is None:
        return
    key_robot = _robot_of_key(key)
    if key_robot is not None and key_robot != robot:
        raise DecodeError("schema", f"robot {robot!r} in the message does not match robot {key_robot!r} of the key")


class Bus:
    """An open Zenoh session of one lab plus everything declared on it; close() undeclares all."""

    def __init__(self, session: zenoh.Session, lab: str, *, logger: logging.Logger | None = None) -> None:
        self.session = session
        self.lab = lab
        self.log = logger or log
        self._declared: list[Any] = []
        self._closed = False

    # -- data ------------------------------------------------------------------
    def publisher(self, key: str, model: type[M], **kwargs: Any) -> TypedPublisher[M]:
        pub = TypedPublisher(self.session, key, model, **kwargs)
        self._declared.append(pub)
        return pub

    def subscribe(self, key: str, model: type[M] | None, callback: Callable[[M, str], None],
                  **kwargs: Any) -> TypedSubscriber[M]:
        sub = TypedSubscriber(self.session, key, model, callback, logger=self.log, **kwargs)
        self._declared.append(sub)
        return sub

    def subscribe_raw(self, key: str, callback: Callable[[zenoh.Sample], None]) -> zenoh.Subscriber:
        """A plain Zenoh subscriber (the recorder); exceptions in callback are logged, never raised."""
        sub = self.session.declare_subscriber(key, self._raw_handler(key, callback))
        self._declared.append(sub)
        return sub

    def _raw_handler(self, key: str, callback: Callable[[zenoh.Sample], None]) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(sample)
            except Exception:
                self.log.exception("raw subscriber %s failed on %s", key, sample.key_expr)
        return on_sample

    def subscribe_drained(self, key: str, callback: Callable[[zenoh.Sample], None], capacity: int) -> "RawDrain":
        """A plain Zenoh subscriber with drained delivery (SampleChannel): callback(sample) runs
        for each queued sample when the service calls drain() (the recorder's writer); exceptions
        in callback are logged, never raised."""
        drained = RawDrain(self.session, key, self._raw_handler(key, callback), capacity, self.log)
        self._declared.append(drained)
        return drained

    def put(self, key: str, message: Message) -> None:
        """One-off publication (use publisher() for a key written repeatedly)."""
        self.session.put(key, encode(message), encoding=encoding_of(message),
                         **_qos(type(message), None, None))

    def counters(self) -> dict[str, int]:
        """Traffic counters of every typed publisher and subscriber on this bus, for a status:
        `published`, `received`, `dropped` (totals) and, per subscribed key (lab prefix
        stripped), `<key> received` and `<key> dropped_<kind>`."""
        prefix = f"covfleet/{self.lab}/"
        out: dict[str, int] = {"published": 0, "received": 0, "dropped": 0}
        for entity in self._declared:
            if isinstance(entity, TypedPublisher):
                out["published"] += entity.sent
            elif isinstance(entity, TypedSubscriber):
                short = entity.key.removeprefix(prefix)[:40]
                out["received"] += entity.received
                out["dropped"] += entity.drops.total
                for name, value in entity.counters().items():
                    if value or name == "received":
                        out[f"{short} {name}"] = out.get(f"{short} {name}", 0) + value
        return out

    # -- liveliness ------------------------------------------------------------
    def declare_token(self, key: str) -> zenoh.LivelinessToken:
        token = self.session.liveliness().declare_token(key)
        self._declared.append(token)
        return token

    def subscribe_alive(self, key_expr: str, callback: Callable[[str, bool], None], *,
                        history: bool = True) -> zenoh.Subscriber:
        """callback(key, alive) for every token that appears (True) or goes (False) under key_expr."""

        def on_change(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                self.log.exception("liveliness handler failed on %s", sample.key_expr)

        sub = self.session.liveliness().declare_subscriber(key_expr, on_change, history=history)
        self._declared.append(sub)
        return sub

    def alive_keys(self, key_expr: str, timeout: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens alive now under key_expr."""
        return sorted(str(r.ok.key_expr) for r in self.session.liveliness().get(key_expr, timeout=timeout)
                      if r.ok is not None)

    # -- status ----------------------------------------------------------------
    def declare_queryable(self, key: str, handler: Callable[[zenoh.Query], None]) -> zenoh.Queryable:
        """A plain queryable (e.g. a control endpoint); a failing handler is logged, never raised."""

        def on_query(query: zenoh.Query) -> None:
            try:
                handler(query)
            except Exception:
                self.log.exception("query handler on %s failed", key)

        qbl = self.session.declare_queryable(key, on_query)
        self._declared.append(qbl)
        return qbl

    def declare_status(self, key: str, provider: Callable[[], ServiceStatus]) -> zenoh.Queryable:
        """A queryable on `key` answering provider()'s ServiceStatus."""
        encoding = zenoh.Encoding(encoding_of(ServiceStatus))

        def on_query(query: zenoh.Query) -> None:
            try:
                query.reply(key, encode(provider()), encoding=encoding)
            except Exception as exc:
                self.log.exception("status query on %s failed", key)
                try:
                    query.reply_err(f"status failed: {exc!r}")
                except Exception:
                    pass

        qbl = self.session.declare_queryable(key, on_query)
        self._declared.append(qbl)
        return qbl

    def query_status(self, selector: str, timeout: float = 2.0) -> list[ServiceStatus]:
        """Ask every status queryable matching selector; malformed replies are logged and skipped."""
        return [status for status, _arrived in self.status_replies(selector, timeout)]

    def status_replies(self, selector: str, timeout: float = 2.0) -> list[tuple[ServiceStatus, int]]:
        """(status, its arrival time by this clock, ns) of every status queryable matching
        selector, each reply taken as it comes: Zenoh's default consolidation holds every reply
        of a wildcard query until the last, so the slowest service's round trip would be every
        reply's arrival (an offset's bound, `covfleet status`). A second reply of one key (two
        routes) is dropped; malformed replies are logged and skipped."""
        out: list[tuple[ServiceStatus, int]] = []
        seen: set[str] = set()
        for reply in self.session.get(selector, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE):
            arrived = time.time_ns()
            if reply.ok is None:
                self.log.warning("status query %s: error reply %s", selector, reply.err.payload.to_string())
                continue
            key = str(reply.ok.key_expr)
            if key in seen:
                continue
            try:
                msg = decode(str(reply.ok.encoding), reply.ok.payload.to_bytes(), ServiceStatus)
            except DecodeError as exc:
                self.log.warning("status query %s: bad reply from %s: %s", selector, key, exc)
                continue
            seen.add(key)
            out.append((msg, arrived))  # type: ignore[arg-type]
        return out

    # -- lifecycle -------------------------------------------------------------
    def close(self) -> None:
        """Undeclare everything (newest first) and close the session; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:
                pass
        self._declared.clear()
        try:
            self.session.close()
        except Exception:
            pass

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_session(conf: zenoh.Config, *, retry_for: float = 5.0, what: str = "") -> zenoh.Session:
    """zenoh.open with retries for `retry_for` s (a client fails at once while its router is down);
    the process's first session chooses its runtime threads (ROUTER_RUNTIME for a router, else
    CLIENT_RUNTIME)."""
    try:
        mode = json.loads(conf.get_json("mode"))
    except Exception:
        mode = "peer"  # Zenoh's default
    runtime = ROUTER_RUNTIME if mode == "router" else CLIENT_RUNTIME
    _init_zenoh_log()
    deadline = time.monotonic() + retry_for
    attempt = 0
    while True:
        attempt += 1
        try:
            return _open_with_runtime(conf, runtime)
        except Exception as exc:
            if time.monotonic() >= deadline:
                raise BusError(f"cannot open the Zenoh session{what}: {_zenoh_reason(exc)}") from None
            if attempt == 1:
                log.info("waiting for the router%s: %s", what, _zenoh_reason(exc))
            time.sleep(0.2)


def check_tls_files(network: NetworkSection, *, mode: str, endpoints: list[str],
                    base_dir: str | Path = ".", role: str | None = None) -> None:
    """BusError naming the field when [network.tls] names a file that is missing or unreadable,
    or when a tls/ endpoint is used with no certificate configured (Zenoh itself would only
    time out, or name no field)."""
    tls = network.tls
    if tls is not None:
        for field in ("root_ca_certificate", "certificate", "private_key"):
            value = getattr(tls, field)
            path = _resolve(value, base_dir, role)
            if not path.is_file():
                raise BusError(f"network.tls.{field} = {value!r}: no such file ({path})")
            if not os.access(path, os.R_OK):
                raise BusError(f"network.tls.{field} = {value!r}: not readable by this user ({path})")
    elif any(e.startswith("tls/") for e in endpoints) and not (network.config_file or
                                                               (mode == "router" and network.router_config_file)):
        tls_ep = next(e for e in endpoints if e.startswith("tls/"))
        raise BusError(f"network: endpoint {tls_ep!r} is TLS but the lab file has no [network.tls] "
                       "(root_ca_certificate, certificate, private_key of this machine)")


def open_bus(lab: LabConfig, *, mode: str | None = None, connect: list[str] | None = None,
             listen: list[str] | None = None, retry_for: float = 5.0,
             logger: logging.Logger | None = None, role: str | None = None) -> Bus:
    """Open the lab's bus as configured in its [network] section (overrides as in zenoh_config);
    `role` is this process's certificate role for `{role}` in the TLS paths (tls_role)."""
    mode = mode or lab.network.mode
    if mode == "router":
        where = list(listen if listen is not None else lab.network.router_listen)  # it listens there
        used = where + list(connect or [])
    else:
        where = used = list(connect if connect is not None else lab.network.connect)
    check_tls_files(lab.network, mode=mode, endpoints=used, base_dir=lab.base_dir, role=role)
    conf = zenoh_config(lab.network, mode=mode, connect=connect, listen=listen, base_dir=lab.base_dir, role=role)
    session = open_session(conf, retry_for=retry_for, what=f" ({mode} -> {', '.join(where) or 'none'})")
    return Bus(session, lab.name, logger=logger)


def endpoints(values: Iterable[str]) -> list[str]:
    """Validate endpoint strings (`proto/host:port`, as the lab file's), e.g. from the command line."""
    try:
        return [check_endpoint(v) for v in values]
    except ValueError as exc:
        raise BusError(str(exc)) from None
