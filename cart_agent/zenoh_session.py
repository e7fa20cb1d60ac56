"""Opening a Zenoh session for a fairway process (shared by the cart agent and the dispatcher edges).

See :mod:`schemas.transport` and docs/architecture.md: sessions must always be closed (a process with callback
threads still declared otherwise hangs at exit), so callers close them in ``finally`` or use ``with``.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Any

import zenoh

log = logging.getLogger(__name__)
_log_ready = False


class SessionError(RuntimeError):
    """The session could not be opened; the message says what to check."""


_RUST_SOURCE = re.compile(r"\s*\bat\s+\S+\.rs:\d+\.?")
_SINGLE = re.compile(r"Single\(([^()]*)\)")


def zenoh_reason(exc: BaseException) -> str:
    """zenoh's error text for a person: without the Rust source paths it appends (``at /root/.cargo/...rs:447``)."""
    text = _SINGLE.sub(r"\1", _RUST_SOURCE.sub("", str(exc)))
    return " ".join(text.split()).rstrip(".! ") or type(exc).__name__


def init_zenoh_logging() -> None:
    """Route zenoh's own log to stderr at 'error' unless RUST_LOG says otherwise (once per process)."""
    global _log_ready
    if not _log_ready:
        zenoh.init_log_from_env_or("error")
        _log_ready = True


def build_config(settings: list[tuple[str, Any]], config_file: str | Path | None = None) -> zenoh.Config:
    """A zenoh.Config from a deployment file (optional) with fairway's settings applied on top."""
    try:
        cfg = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    except Exception as exc:  # zenoh raises ZError with the parser's message
        raise SessionError(f"{config_file}: not a Zenoh config zenoh can read: {zenoh_reason(exc)}") from None
    for path, value in settings:
        try:
            cfg.insert_json5(path, json.dumps(value))
        except Exception as exc:
            raise SessionError(f"cannot set Zenoh option {path}={value!r}: {zenoh_reason(exc)}") from None
    return cfg


def open_session(settings: list[tuple[str, Any]], config_file: str | Path | None = None,
                 what: str = "the Zenoh router", retry: str = "Start it first, or pass --wait to wait for it") -> zenoh.Session:
    """Open a session, turning zenoh's terse errors into ones that say what to do (``retry``: what to do when the
    router cannot be reached, in the words of the calling command)."""
    init_zenoh_logging()
    cfg = build_config(settings, config_file)
    endpoints = [v for p, v in settings if p in ("connect/endpoints", "listen/endpoints")]
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        where = ", ".join(endpoints[0]) if endpoints else "the configured endpoints"
        text = zenoh_reason(exc)
        if "connect" in text.lower():
            raise SessionError(f"cannot reach {what} at {where}: is it running? {retry}. With TLS or passwords "
                               f"(--zenoh-config), also check the certificates and credentials: the router refuses "
                               f"those silently (zenoh: {text})") from None
        if "bind" in text.lower() or "address" in text.lower():
            raise SessionError(f"cannot listen on {where}: is another process using that port? (zenoh: {text})") from None
        raise SessionError(f"cannot open a Zenoh session on {where}: {text}") from None
