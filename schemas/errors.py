"""The one exception tree of the wire protocol: everything that is not a valid message is a SchemaError."""

from __future__ import annotations


class SchemaError(ValueError):
    """Data that is not a valid fairway message. ``field`` names the offending field path when known."""

    def __init__(self, message: str, field: str | None = None):
        self.field = field
        super().__init__(f"{field}: {message}" if field else message)


class PayloadTooLargeError(SchemaError):
    """The payload exceeds the protocol's size limit (1 MiB)."""


class NotMsgpackError(SchemaError):
    """The payload is not decodable msgpack, or not a msgpack map."""


class UnknownTypeError(SchemaError):
    """The envelope names a message type this version does not know."""


class VersionError(SchemaError):
    """The envelope's major version is not supported (or the version is malformed)."""


class InvalidIdError(SchemaError):
    """An id that cannot be used as a key-expression chunk."""
