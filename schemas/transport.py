"""Zenoh session settings shared by every fairway process (no zenoh import here: plain (path, value) pairs).

An edge applies them to a ``zenoh.Config`` (from a deployment file, or the default) with
``config.insert_json5(path, json.dumps(value))``. Settings and why:
- multicast and gossip scouting off: a site lists its routers explicitly, and tests stay on loopback;
- ``transport/link/tx/lease``: how fast the *other* side notices this process has hung (a frozen cart is dropped
  after about 0.8 x lease); carts and the router use 2 s so a hung cart is offline within 3 s;
- clients retry the router every 250 ms (up to 1 s) and never give up, so they come back by themselves about a
  second after a router restart; ``wait`` also makes the first connection wait for the router.
A deployment config file (``deploy/*.json5``) holds TLS and credentials; the command line's endpoints win.
"""

from __future__ import annotations

import re
from typing import Any

DEFAULT_LEASE_MS = 2000
RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}

_ENDPOINT = re.compile(r"(tcp|tls|udp|quic|ws|unixsock-stream)/\S+\Z")


class TransportConfigError(ValueError):
    """An endpoint or session setting that cannot be used; the message says which and what to use."""


def check_endpoint(endpoint: str) -> str:
    """An endpoint like ``tcp/127.0.0.1:7447`` or ``tls/clubhouse.local:7447``."""
    if not isinstance(endpoint, str) or not _ENDPOINT.match(endpoint):
        raise TransportConfigError(f"{endpoint!r} is not a Zenoh endpoint; use e.g. tcp/127.0.0.1:7447")
    return endpoint


def session_settings(mode: str, *, listen: list[str] | tuple[str, ...] = (), connect: list[str] | tuple[str, ...] = (),
                     lease_ms: int | None = DEFAULT_LEASE_MS, wait: bool = False,
                     from_file: bool = False) -> list[tuple[str, Any]]:
    """The (config path, value) pairs for a ``router`` or ``client`` session of a fairway process.

    With ``from_file`` the endpoints may come from the deployment file instead of ``listen``/``connect``.
    """
    if mode not in ("router", "client"):
        raise TransportConfigError(f"mode must be router or client, got {mode!r}")
    out: list[tuple[str, Any]] = [
        ("mode", mode),
        ("scouting/multicast/enabled", False),
        ("scouting/gossip/enabled", False),
    ]
    if listen:
        out.append(("listen/endpoints", [check_endpoint(e) for e in listen]))
    if connect:
        out.append(("connect/endpoints", [check_endpoint(e) for e in connect]))
    if mode == "router":
        out.append(("scouting/delay", 0))
    else:
        if not connect and not from_file:
            raise TransportConfigError("a client needs at least one router endpoint (--connect tcp/HOST:PORT)")
        out.append(("connect/exit_on_failure", False))
        out.append(("connect/retry", dict(RETRY)))
        if wait:
            out.append(("connect/timeout_ms", -1))
    if lease_ms is not None:
        if not (500 <= int(lease_ms) <= 600_000):
            raise TransportConfigError(f"lease must be 500..600000 ms, got {lease_ms}")
        out.append(("transport/link/tx/lease", int(lease_ms)))
    return out
