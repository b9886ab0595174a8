"""A small Foxglove WebSocket client (protocol foxglove.sdk.v1, over the `websockets` package) and
protobuf decoding of Foxglove's well-known messages from the schema the server advertises or the
MCAP file holds, as Foxglove itself does."""
from __future__ import annotations

import asyncio
import base64
import json
import struct
import time

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


def protobuf_class(name: str, descriptor_set: bytes):
    """The message class of `name` (e.g. foxglove.SceneUpdate) built from a FileDescriptorSet."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    pending = list(fds.file)
    while pending:  # add files after their dependencies
        progress = False
        for f in list(pending):
            try:
                pool.Add(f)
            except TypeError:
                continue
            pending.remove(f)
            progress = True
        if not progress:
            raise ValueError(f"cannot resolve the dependencies of {[f.name for f in pending]}")
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


async def collect(url: str, topics: list[str], *, want: dict[str, int], timeout: float = 30.0) -> dict:
    """Connect, read serverInfo and advertisements, subscribe to `topics` as soon as they are
    advertised, and gather decoded messages until each topic has want[topic] of them.

    Returns {"server_info", "channels" (topic -> advertised channel), "messages" (topic -> [decoded]),
    "raw" (topic -> [payload bytes])}."""
    import websockets

    out = {"server_info": None, "channels": {}, "messages": {t: [] for t in topics}, "raw": {t: [] for t in topics}}
    by_sub: dict[int, str] = {}
    classes: dict[str, object] = {}
    deadline = time.monotonic() + timeout
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        next_id = 1
        while time.monotonic() < deadline:
            if all(len(out["messages"][t]) >= want.get(t, 1) for t in topics):
                break
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
            except asyncio.TimeoutError:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "serverInfo":
                    out["server_info"] = msg
                elif msg["op"] == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        out["channels"][ch["topic"]] = ch
                        if ch["topic"] in topics and ch["topic"] not in by_sub.values():
                            by_sub[next_id] = ch["topic"]
                            subs.append({"id": next_id, "channelId": ch["id"]})
                            next_id += 1
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            assert frame[0] == 0x01, frame[:1]  # MessageData
            sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
            topic = by_sub[sub_id]
            payload = frame[13:]
            ch = out["channels"][topic]
            if ch["encoding"] == "protobuf":
                cls = classes.get(topic)
                if cls is None:
                    cls = classes[topic] = protobuf_class(ch["schemaName"], base64.b64decode(ch["schema"]))
                decoded = cls.FromString(payload)
            else:
                decoded = json.loads(payload)
            out["messages"][topic].append(decoded)
            out["raw"][topic].append(payload)
    return out
