"""``encode(msg) -> bytes`` and ``decode(data) -> message``: msgpack with strict validation.

Decoding rules (``docs/protocol.md`` has the full text):
- the payload is at most 1 MiB and is one msgpack map (no extension types);
- ``v`` is "MAJOR.MINOR"; a different MAJOR is rejected, any MINOR is accepted;
- ``type`` names a known message; every required field is present and well-typed, numbers are finite and in
  range, ids are valid key chunks, arrays are within their limits;
- keys the message does not define are ignored (forward compatibility).
Anything else raises :class:`SchemaError`; no other exception escapes :func:`decode`.
"""

from __future__ import annotations

from typing import Any

import msgpack

from .errors import NotMsgpackError, PayloadTooLargeError, SchemaError, UnknownTypeError, VersionError
from .messages import PROTOCOL_MAJOR, REGISTRY, Message, from_map

MAX_PAYLOAD = 1 << 20  # 1 MiB


def _no_ext(code, data):
    raise NotMsgpackError(f"msgpack extension type {code} is not allowed")


def encode(msg: Message) -> bytes:
    """Serialise a message (its envelope included) to msgpack bytes. Raises SchemaError if it is not valid."""
    if not isinstance(msg, Message):
        raise SchemaError(f"cannot encode {type(msg).__name__}: not a fairway message")
    data = msgpack.packb(msg.to_wire(), use_bin_type=True)
    if len(data) > MAX_PAYLOAD:
        raise PayloadTooLargeError(f"{msg.TYPE} encodes to {len(data)} bytes; the limit is {MAX_PAYLOAD}")
    return data


def _parse_major(v: Any) -> int:
    if type(v) is not str:
        raise VersionError(f"must be a \"MAJOR.MINOR\" string, got {type(v).__name__}", "v")
    major, dot, minor = v.partition(".")
    if not (dot and major.isdigit() and minor.isdigit() and len(v) <= 16):
        raise VersionError(f"must look like \"1.0\", got {v!r}"[:100], "v")
    return int(major)


def decode(data: Any, expect: type[Message] | tuple[type[Message], ...] | None = None) -> Message:
    """Parse and validate one message. ``expect`` restricts the accepted message class(es).

    Raises SchemaError (or a subclass) for anything that is not a valid message, and nothing else.
    """
    try:
        if isinstance(data, memoryview):
            data = data.tobytes()
        if type(data) is not bytes and type(data) is not bytearray:
            raise NotMsgpackError(f"payload must be bytes, got {type(data).__name__}")
        if len(data) > MAX_PAYLOAD:
            raise PayloadTooLargeError(f"payload is {len(data)} bytes; the limit is {MAX_PAYLOAD}")
        try:
            # Length limits are derived from len(data) by msgpack itself, so nothing can claim more than it holds.
            obj = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_no_ext)
        except SchemaError:
            raise
        except Exception as exc:  # msgpack raises several unrelated types (ExtraData, ValueError, StackError, ...)
            raise NotMsgpackError(f"not a msgpack payload ({type(exc).__name__}: {str(exc)[:80]})") from None
        if type(obj) is not dict:
            raise NotMsgpackError(f"payload must be a msgpack map, got {type(obj).__name__}")
        if _parse_major(obj.get("v")) != PROTOCOL_MAJOR:
            raise VersionError(f"major version {obj['v']!r} is not supported (this is {PROTOCOL_MAJOR}.x)", "v")
        type_name = obj.get("type")
        cls = REGISTRY.get(type_name) if type(type_name) is str else None
        if cls is None:
            raise UnknownTypeError(f"unknown message type {type_name!r}"[:120], "type")
        if expect is not None and not issubclass(cls, expect):
            names = ", ".join(c.TYPE for c in (expect if isinstance(expect, tuple) else (expect,)))
            raise UnknownTypeError(f"expected {names}, got {type_name}", "type")
        return from_map(cls, obj, "")
    except SchemaError:
        raise
    except Exception as exc:  # a bug in a validator must still surface as a rejection, never as a crash
        raise SchemaError(f"invalid message ({type(exc).__name__}: {str(exc)[:80]})") from None
