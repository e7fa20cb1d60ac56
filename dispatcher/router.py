"""``fleet-router``: a bare Zenoh router for a site with several dispatchers, viewers or kiosks.

    fleet-router --listen tcp/127.0.0.1:7447 [--zenoh-config deploy/router.json5]

By default ``fleet-dispatcher`` is itself the site's router; run this instead when the router must outlive
dispatcher restarts or serve several of them (then start the dispatcher with ``--connect``).

Zenoh logs nothing when it refuses a session because another one already holds its id. When the dispatcher had to
open a session again with a fresh id (:mod:`dispatcher.sessions`), it reports it on ``fairway/{site}/dispatcher/clash``;
the router then looks the old id up in its own admin space and logs, at warning, which credential holds it and
from which address (deploy/README.md, "Where the logs are").
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import queue
import signal
import sys
import threading

import zenoh

import schemas
from cart_agent.zenoh_session import SessionError, open_session
from schemas.transport import DEFAULT_LEASE_MS, TransportConfigError, session_settings

log = logging.getLogger("fleet-router")
CLASH_KEYS = "fairway/*/dispatcher/clash"


def links_of(session: zenoh.Session, zid: str) -> list[dict]:
    """The router's links to the client session ``zid`` (its admin space): ``auth_identifier`` (the user name or
    certificate name it logged in with), ``dst`` (its address), ..."""
    out = []
    for reply in session.get(f"@/{session.info.zid()}/session/transport/unicast/{zid}/link/*", timeout=2.0):
        if reply.ok is not None:
            try:
                out.append(json.loads(reply.ok.payload.to_string()))
            except (ValueError, UnicodeDecodeError):
                continue
    return out


def log_clash(session: zenoh.Session, key: str, payload: bytes) -> None:
    """Say who holds the session id a dispatcher had to give up (a SessionClash report)."""
    try:
        site = str(key).split("/")[1]
        msg = schemas.decode(payload, expect=schemas.SessionClash)
    except (schemas.SchemaError, IndexError) as exc:
        log.warning("ignored a malformed session clash report on %s: %s", key, exc)
        return
    held = links_of(session, msg.old_id)
    if not held:
        log.info("site %s: the dispatcher %s re-opened its %s session after %.1f s without a router (as %s); its old "
                 "id %s is not in use (a slow reconnect, not a clash)", site, msg.sender, msg.session, msg.locked_out_s,
                 msg.new_id, msg.old_id)
        return
    who = sorted({str(h.get("auth_identifier")) for h in held})
    where = sorted({str(h.get("dst")) for h in held})
    if who == [msg.sender]:
        log.warning("site %s: session id clash: the id %s the dispatcher %s used for its %s session is held by a "
                    "session with the dispatcher's own credential from %s: is a second dispatcher running with a "
                    "copied config? The dispatcher now serves as %s", site, msg.old_id, msg.sender, msg.session,
                    ", ".join(where), msg.new_id)
        return
    log.warning("site %s: session id clash: the id %s the dispatcher %s used for its %s session is held by %s "
                "(from %s), which is not the dispatcher's credential; the dispatcher was locked out for %.1f s and now "
                "serves as %s. A client reusing another's session id is an attack or a copied config: revoke %s "
                "(deploy/README.md, \"A lost or stolen cart or kiosk\") and restart the router", site, msg.old_id,
                msg.sender, msg.session, ", ".join(who), ", ".join(where), msg.locked_out_s, msg.new_id, ", ".join(who))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fleet-router", description="Run a bare Zenoh router for a fairway site.")
    p.add_argument("--listen", action="append", help="endpoint to listen on (repeatable); default tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 router config (TLS, auth, access control)")
    p.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS, help="lease announced to clients, ms")
    p.add_argument("--log-level", default="info")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    listen = args.listen or ([] if args.zenoh_config else ["tcp/127.0.0.1:7447"])
    try:
        settings = session_settings("router", listen=listen, lease_ms=args.lease_ms)
    except TransportConfigError as exc:
        print(f"fleet-router: {exc}", file=sys.stderr)
        return 2
    try:
        session = open_session(settings, args.zenoh_config, what="the router endpoint")
    except SessionError as exc:
        print(f"fleet-router: {exc}", file=sys.stderr)
        return 3
    stop = threading.Event()
    reports: queue.Queue = queue.Queue(100)
    try:
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        clash = session.declare_subscriber(CLASH_KEYS, lambda sample: _offer(reports, sample))
        log.info("router listening on %s", ", ".join(listen) or "the endpoints of " + str(args.zenoh_config))
        print("READY", flush=True)
        while not stop.is_set():
            try:
                key, payload = reports.get(timeout=0.5)
            except queue.Empty:
                continue
            log_clash(session, key, payload)
        clash.undeclare()
    finally:
        session.close()
    log.info("router stopped")
    return 0


def _offer(reports: queue.Queue, sample: zenoh.Sample) -> None:
    if len(sample.payload) <= schemas.MAX_PAYLOAD:
        with contextlib.suppress(queue.Full):  # a flood of reports: the first hundred say enough
            reports.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))


if __name__ == "__main__":
    raise SystemExit(main())
