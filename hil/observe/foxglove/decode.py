"""Reading view messages back with their channel's schema (tests, ``hil view`` clients)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


class ViewDecodeError(ValueError):
    """A view message does not decode with its channel's schema."""


def _check_json(doc: Any, schema: Mapping[str, Any], where: str) -> None:
    if not isinstance(doc, dict):
        raise ViewDecodeError(f"{where}: not a JSON object")
    kinds: dict[str, tuple[type, ...]] = {
        "number": (int, float),
        "integer": (int,),
        "string": (str,),
        "boolean": (bool,),
        "array": (list,),
    }
    for key in schema.get("required", ()):
        if key not in doc:
            raise ViewDecodeError(f"{where}: missing {key!r}")
    for key, prop in schema.get("properties", {}).items():
        v = doc.get(key)
        if v is None:
            continue  # a non-finite number is written as null
        want = kinds.get(prop.get("type", ""), (object,))
        if not isinstance(v, want) or (isinstance(v, bool) and bool not in want):
            raise ViewDecodeError(f"{where}: {key}={v!r} is not {prop.get('type')}")


def decode_view(
    schema_name: str, schema_encoding: str, schema_data: bytes, message_encoding: str, data: bytes
) -> Any:
    """Decode one view message with its schema: a protobuf message, or a checked JSON dict.

    Raises :class:`ViewDecodeError` naming the schema when it does not decode.
    """
    if schema_encoding == "protobuf" and message_encoding == "protobuf":
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
        pool = descriptor_pool.DescriptorPool()
        for fdp in fds.file:
            pool.Add(fdp)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
        try:
            return cls.FromString(data)
        except Exception as exc:  # protobuf's DecodeError and friends
            raise ViewDecodeError(f"{schema_name}: {exc}") from exc
    if schema_encoding == "jsonschema" and message_encoding == "json":
        try:
            doc = json.loads(data)
        except ValueError as exc:
            raise ViewDecodeError(f"{schema_name}: {exc}") from exc
        _check_json(doc, json.loads(schema_data), schema_name)
        return doc
    raise ViewDecodeError(f"{schema_name}: unknown encoding {schema_encoding}/{message_encoding}")
