"""How a view message goes on the wire and into MCAP: Foxglove's well-known types as protobuf
(the schema is the type's FileDescriptorSet, as foxglove-sdk logs them), CoverageView as JSON
with its JSON schema. The live server and the recorder use the same bytes."""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

from pydantic import BaseModel


@dataclass(frozen=True)
class ViewSchema:
    name: str              # e.g. foxglove.SceneUpdate, covfleet.CoverageView
    encoding: str          # schema encoding: protobuf | jsonschema
    data: bytes
    message_encoding: str  # protobuf | json


@lru_cache(maxsize=64)
def _schema_of_type(cls: type) -> ViewSchema:
    if issubclass(cls, BaseModel):
        schema = cls.model_json_schema()
        return ViewSchema(str(schema.get("title", cls.__name__)), "jsonschema", json.dumps(schema).encode(), "json")
    s = cls.get_schema()
    return ViewSchema(s.name, s.encoding, bytes(s.data), "protobuf")


def schema_of(message: Any) -> ViewSchema:
    """The schema of a view message (a foxglove.messages object or a pydantic model)."""
    return _schema_of_type(type(message))


def schema_of_type(cls: type) -> ViewSchema:
    return _schema_of_type(cls)


def encode_view(message: Any) -> bytes:
    """Protobuf bytes of a Foxglove message, JSON bytes of a pydantic one."""
    if isinstance(message, BaseModel):
        return message.model_dump_json().encode()
    return message.encode()
