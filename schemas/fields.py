"""Field validators: each takes a decoded msgpack value and a field path, returns the checked (and normalised)
value, or raises :class:`SchemaError`. They are plain closures so that validating a Pose costs microseconds."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Any

from .errors import InvalidIdError, SchemaError

Check = Callable[[Any, str], Any]

ID_MAX = 64
ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._:~+=,-]{0,63}\Z")
TEXT_MAX = 1000
COORD_MAX = 1.0e7  # metres; anything larger is not on a golf course
_isfinite = math.isfinite


def check_id(value: Any, path: str = "id") -> str:
    """An id usable as one key-expression chunk: 1-64 characters of ``A-Z a-z 0-9 . _ : ~ + = , -``, starting
    with a letter or digit (so never ``/ * $ ? #``, never empty, never a verbatim ``@`` chunk)."""
    if type(value) is not str:
        raise InvalidIdError(f"must be a string id, got {type(value).__name__}", path)
    if ID_RE.match(value) is None:
        if not value:
            raise InvalidIdError("must not be empty", path)
        if len(value) > ID_MAX:
            raise InvalidIdError(f"is {len(value)} characters long; the limit is {ID_MAX}", path)
        bad = sorted({ch for ch in value if not (ch.isascii() and (ch.isalnum() or ch in "._:~+=,-"))})
        if bad:
            raise InvalidIdError(f"{value!r} contains {''.join(bad)!r}; ids use A-Z a-z 0-9 . _ : ~ + = , -", path)
        raise InvalidIdError(f"{value!r} must start with a letter or digit", path)
    return value


def opt(check: Check) -> Check:
    """Allow nil (None) in addition to what ``check`` accepts."""

    def c(value, path):
        return None if value is None else check(value, path)

    return c


def real(lo: float = -math.inf, hi: float = math.inf, what: str = "a number") -> Check:
    """A finite int or float in [lo, hi], returned as float."""

    def c(value, path):
        t = type(value)
        if t is float:
            if not (_isfinite(value) and lo <= value <= hi):
                _real_error(value, lo, hi, path)
            return value
        if t is int:
            if not (lo <= value <= hi):
                _real_error(value, lo, hi, path)
            return float(value)
        raise SchemaError(f"must be {what}, got {t.__name__}", path)

    return c


def _real_error(value, lo, hi, path):
    if isinstance(value, float) and not _isfinite(value):
        raise SchemaError(f"must be finite, got {value}", path)
    raise SchemaError(f"{value} is outside [{lo}, {hi}]", path)


def integer(lo: int = 0, hi: int = 2**63 - 1) -> Check:
    """An int (not bool) in [lo, hi]."""

    def c(value, path):
        if type(value) is not int:
            raise SchemaError(f"must be an integer, got {type(value).__name__}", path)
        if not (lo <= value <= hi):
            raise SchemaError(f"{value} is outside [{lo}, {hi}]", path)
        return value

    return c


def boolean(value: Any, path: str) -> bool:
    if type(value) is not bool:
        raise SchemaError(f"must be true or false, got {type(value).__name__}", path)
    return value


def text(max_len: int = TEXT_MAX) -> Check:
    def c(value, path):
        if type(value) is not str:
            raise SchemaError(f"must be a string, got {type(value).__name__}", path)
        if len(value) > max_len:
            raise SchemaError(f"is {len(value)} characters long; the limit is {max_len}", path)
        return value

    return c


SECRET_MIN, SECRET_MAX = 16, 128


def secret(value: Any, path: str = "secret") -> str:
    """A rider's ride secret: 16-128 printable ASCII characters without spaces (a random token the client makes,
    e.g. 22 characters of base64url for 128 bits)."""
    if type(value) is not str:
        raise SchemaError(f"must be a string, got {type(value).__name__}", path)
    if not SECRET_MIN <= len(value) <= SECRET_MAX:
        raise SchemaError(f"must be {SECRET_MIN}-{SECRET_MAX} characters, got {len(value)}", path)
    if not all("!" <= ch <= "~" for ch in value):
        raise SchemaError("must be printable ASCII without spaces", path)
    return value


ZID_RE = re.compile(r"[0-9a-f]{1,32}\Z")


def zenoh_id(value: Any, path: str = "id") -> str:
    """A Zenoh session id as Zenoh prints it: 1-32 lower-case hexadecimal digits."""
    if type(value) is not str or ZID_RE.match(value) is None:
        raise SchemaError(f"must be a Zenoh id (1-32 lower-case hex digits), got {str(value)[:40]!r}", path)
    return value


def choice(*options: str) -> Check:
    allowed = frozenset(options)

    def c(value, path):
        if type(value) is not str or value not in allowed:
            raise SchemaError(f"must be one of {', '.join(options)}; got {value!r}", path)
        return value

    return c


def array(item: Check, max_len: int, min_len: int = 0) -> Check:
    """A msgpack array of at most ``max_len`` items, returned as a tuple."""

    def c(value, path):
        if type(value) is not list and type(value) is not tuple:
            raise SchemaError(f"must be an array, got {type(value).__name__}", path)
        n = len(value)
        if n > max_len:
            raise SchemaError(f"has {n} items; the limit is {max_len}", path)
        if n < min_len:
            raise SchemaError(f"has {n} items; at least {min_len} needed", path)
        return tuple([item(v, f"{path}[{i}]") for i, v in enumerate(value)])

    return c


def point2(value: Any, path: str) -> tuple[float, float]:
    """A pair [x, y] of finite numbers (course metres)."""
    if (type(value) is list or type(value) is tuple) and len(value) == 2:
        x, y = value
        tx, ty = type(x), type(y)
        if (tx is float or tx is int) and (ty is float or ty is int):
            x = float(x)
            y = float(y)
            if _isfinite(x) and _isfinite(y) and -COORD_MAX <= x <= COORD_MAX and -COORD_MAX <= y <= COORD_MAX:
                return (x, y)
    raise SchemaError(f"must be [x, y] with finite x and y within +-{COORD_MAX:g} m, got {value!r}"[:200], path)


def points2(max_len: int) -> Check:
    """An array of [x, y] pairs; the hot path for waypoints (no per-item path strings unless an item fails)."""

    def c(value, path):
        if type(value) is not list and type(value) is not tuple:
            raise SchemaError(f"must be an array of [x, y], got {type(value).__name__}", path)
        if len(value) > max_len:
            raise SchemaError(f"has {len(value)} points; the limit is {max_len}", path)
        out = []
        append = out.append
        for p in value:
            if (type(p) is list or type(p) is tuple) and len(p) == 2:
                x, y = p
                if type(x) is float and type(y) is float and _isfinite(x) and _isfinite(y) \
                        and -COORD_MAX <= x <= COORD_MAX and -COORD_MAX <= y <= COORD_MAX:
                    append((x, y))
                    continue
            append(point2(p, f"{path}[{len(out)}]"))
        return tuple(out)

    return c


def floats(max_len: int, lo: float = -math.inf, hi: float = math.inf) -> Check:
    one = real(lo, hi)

    def c(value, path):
        if type(value) is not list and type(value) is not tuple:
            raise SchemaError(f"must be an array of numbers, got {type(value).__name__}", path)
        if len(value) > max_len:
            raise SchemaError(f"has {len(value)} items; the limit is {max_len}", path)
        return tuple([one(v, f"{path}[{i}]") for i, v in enumerate(value)])

    return c


def str_map(value_check: Check, max_len: int = 100) -> Check:
    """A map of short string keys to checked values, returned as a tuple of sorted (key, value) pairs."""

    def c(value, path):
        if type(value) is not dict:
            raise SchemaError(f"must be a map, got {type(value).__name__}", path)
        if len(value) > max_len:
            raise SchemaError(f"has {len(value)} entries; the limit is {max_len}", path)
        out = []
        for k, v in value.items():
            if type(k) is not str or not k or len(k) > ID_MAX:
                raise SchemaError(f"keys must be strings of 1-{ID_MAX} characters, got {k!r}"[:200], path)
            out.append((k, value_check(v, f"{path}.{k}")))
        return tuple(sorted(out))

    return c
