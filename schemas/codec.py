"""``encode(msg) -> bytes`` and ``decode(data) -> message``: msgpack with strict validation.

Decoding rules (``docs/protocol.md`` has the full text):
- the payload is at most 1 MiB and is one msgpack map (no extension types);
- ``v`` is "MAJOR.MINOR" (ASCII decimal numbers without leading zeros); a different MAJOR is rejected, any MINOR
  is accepted;
- no map (at any depth) has the same key twice;
- ``type`` names a known message; every required field is present and well-typed, numbers are finite and in
  range, ids are valid key chunks, arrays are within their limits;
- keys the message does not define are ignored (forward compatibility).
Anything else raises :class:`SchemaError`; no other exception escapes :func:`decode`.
"""

from __future__ import annotations

import re
from typing import Any

import msgpack

from .errors import NotMsgpackError, PayloadTooLargeError, SchemaError, UnknownTypeError, VersionError
from .fields import ID_RE
from .messages import PROTOCOL_MAJOR, REGISTRY, Message, from_map

MAX_PAYLOAD = 1 << 20  # 1 MiB
_VERSION = re.compile(r"(0|[1-9][0-9]*)\.(0|[1-9][0-9]*)\Z", re.ASCII)


def _no_ext(code, data):
    raise NotMsgpackError(f"msgpack extension type {code} is not allowed")


def _unique_keys(pairs: list) -> dict:
    """A msgpack map as a dict; the same key twice is refused (a decoder that kept the first and one that kept
    the last would read different messages)."""
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set = set()
        dup = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise NotMsgpackError(f"a map has the key {str(dup)[:40]!r} more than once")
    return out


def _unpack(data) -> Any:
    # Length limits are derived from len(data) by msgpack itself, so nothing can claim more than it holds.
    return msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_no_ext, object_pairs_hook=_unique_keys)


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
    m = _VERSION.match(v) if len(v) <= 16 else None
    if m is None:
        raise VersionError(f"must look like \"1.2\" (ASCII digits, no leading zeros), got {v!r}"[:100], "v")
    return int(m.group(1))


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
            obj = _unpack(data)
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


def readable_ids(data: Any) -> dict[str, str]:
    """The ``request_id`` and ``ride_id`` of a payload that :func:`decode` refused, where they can still be read
    (a msgpack map whose value there is a valid id): so that a rejection can echo them. Never raises."""
    try:
        if type(data) not in (bytes, bytearray) or len(data) > MAX_PAYLOAD:
            return {}
        obj = _unpack(data)
    except Exception:
        return {}
    if type(obj) is not dict:
        return {}
    return {k: v for k in ("request_id", "ride_id") if type(v := obj.get(k)) is str and ID_RE.match(v)}
