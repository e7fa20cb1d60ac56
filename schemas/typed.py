"""Locations as people type them on a command line (shared by fleet-ride, fleet-cart and the demo; pure).

``parse_location`` turns ``tee-7``, ``120.5,300`` (course metres) or ``geo:46.5170,6.6305`` (WGS84 degrees) into a
:class:`Location`, with a message that says how to write it when it cannot; ``location_argv`` lets a value that
starts with a minus sign follow its option (``--from -10,-10``), which argparse would take for an option.
"""

from __future__ import annotations

import math
import re

from .errors import SchemaError
from .fields import ID_MAX
from .messages import Location, check_location

LOCATION_FORMS = ("a place name (e.g. clubhouse, tee-7), x,y in course metres (e.g. 120.5,300) or geo:LAT,LON in "
                  "degrees (e.g. geo:46.5170,6.6305)")
_NUMBERS = re.compile(r"-[0-9.]")


def parse_location(typed: str) -> Location:
    """A Location from what a person types. Raises SchemaError saying what was wrong and how to write it."""
    s = str(typed).strip()
    if not s:
        raise SchemaError(f"empty location: give {LOCATION_FORMS}")
    if s.lower().startswith("geo:"):
        parts = s[4:].split(",")
        if len(parts) != 2:
            raise SchemaError(f"{typed!r}: write geo:LAT,LON with two numbers in degrees, e.g. geo:46.5170,6.6305")
        lat, lon = (_number(v, typed, "geo:LAT,LON in degrees") for v in parts)
        if not -90.0 <= lat <= 90.0:
            raise SchemaError(f"{typed!r}: latitude {lat:g} is not within -90..90 degrees (geo:LAT,LON: latitude first)")
        if not -180.0 <= lon <= 180.0:
            raise SchemaError(f"{typed!r}: longitude {lon:g} is not within -180..180 degrees")
        return Location(lat=lat, lon=lon)
    if "," in s:
        parts = s.split(",")
        if len(parts) != 2:
            raise SchemaError(f"{typed!r} has {len(parts)} numbers: write x,y (two numbers, course metres), "
                              "geo:LAT,LON, or a place name")
        x, y = (_number(v, typed, "x,y in course metres") for v in parts)
        return check_location({"x": x, "y": y}, "location")
    if len(s) > ID_MAX:
        raise SchemaError(f"a place name of {len(s)} characters: the limit is {ID_MAX}")
    return Location(place=s)


def location_argv(argv: list[str], options: tuple[str, ...]) -> list[str]:
    """``argv`` with ``OPTION -10,-10`` joined into ``OPTION=-10,-10`` for the given location options, so that
    argparse does not take a negative coordinate for an option."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg in options and i + 1 < len(argv) and _NUMBERS.match(argv[i + 1]):
            out.append(f"{arg}={argv[i + 1]}")
            i += 2
            continue
        out.append(arg)
        i += 1
    return out


def _number(value: str, typed: str, form: str) -> float:
    try:
        v = float(value.strip())
    except ValueError:
        raise SchemaError(f"{typed!r}: {value.strip()!r} is not a number; write {form}") from None
    if not math.isfinite(v):
        raise SchemaError(f"{typed!r}: {value.strip()!r} is not a finite number; write {form}")
    return v
