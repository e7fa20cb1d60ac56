"""``fleet-router``: a bare Zenoh router for a site with several dispatchers, viewers or kiosks.

    fleet-router --listen tcp/127.0.0.1:7447 [--zenoh-config deploy/router.json5]

By default ``fleet-dispatcher`` is itself the site's router; run this instead when the router must outlive
dispatcher restarts or serve several of them (then start the dispatcher with ``--connect``).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from cart_agent.zenoh_session import SessionError, open_session
from schemas.transport import DEFAULT_LEASE_MS, TransportConfigError, session_settings

log = logging.getLogger("fleet-router")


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
    try:
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        log.info("router listening on %s", ", ".join(listen) or "the endpoints of " + str(args.zenoh_config))
        print("READY", flush=True)
        while not stop.wait(1.0):
            pass
    finally:
        session.close()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
