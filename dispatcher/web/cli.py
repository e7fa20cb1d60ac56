"""``fleet-web``: the riders' web page of a site (a phone, or the clubhouse kiosk).

    fleet-web --site demo --course default --connect tcp/127.0.0.1:7447 [--http 127.0.0.1:8080]
              [--zenoh-config web.json5] [--speedup K] [--state sessions.json]

It serves the page on ``--http`` (127.0.0.1 unless told otherwise: put it behind a TLS reverse proxy to reach
phones, deploy/README.md) and talks to the site as one Zenoh client with its own credential. It logs
``READY http://HOST:PORT/`` once it serves. Exit status: 0 after a clean stop, 2 bad settings.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import uvicorn

import schemas
from cart_agent.zenoh_session import SessionError, build_config
from planner import CourseError, load_course
from schemas.transport import TransportConfigError, session_settings

from .app import Web, WebConfig, build_app
from .course_map import CourseMap
from .rides import Book
from .site import SiteLink

log = logging.getLogger("fleet-web")


def parse_http(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--http {text!r}: use HOST:PORT, e.g. 127.0.0.1:8080")
    return host.strip("[]"), int(port)


class Server(uvicorn.Server):
    """uvicorn, telling fleet-web's streams to end as soon as a stop is asked for (they would hold it up), and
    exiting with status 0 after SIGTERM/SIGINT (uvicorn would raise the signal again once stopped)."""

    def __init__(self, config: uvicorn.Config, web: Web):
        super().__init__(config)
        self.web = web

    def handle_exit(self, sig, frame) -> None:
        if self.web.hub is not None and self.web.loop is not None:  # (a signal handler: go through the loop)
            self.web.loop.call_soon_threadsafe(self.web.hub.close)
        super().handle_exit(sig, frame)
        self._captured_signals.clear()

    async def startup(self, sockets=None) -> None:
        await super().startup(sockets)
        if self.started:
            host, port = self.config.host, self.config.port
            if self.servers and self.servers[0].sockets:
                port = self.servers[0].sockets[0].getsockname()[1]
            shown = f"[{host}]" if ":" in host else host
            print(f"READY http://{shown}:{port}/", flush=True)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet-web", description="Serve the riders' web page of a fairway site.")
    p.add_argument("--site", default="demo")
    p.add_argument("--course", default="default", help="built-in course name or path to a course TOML (the "
                   "dispatcher's)")
    p.add_argument("--connect", action="append", help="site router endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 client config (TLS, the web server's credentials)")
    p.add_argument("--http", default="127.0.0.1:8080", help="serve the page on HOST:PORT (default 127.0.0.1:8080; "
                   "anything but loopback only behind a TLS proxy, deploy/README.md)")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second (as the site)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the dispatcher's answers")
    p.add_argument("--state", type=Path, help="keep the browsers' sessions and their rides' secrets in this file "
                   "(so a restart does not take riders' rides from them)")
    p.add_argument("--pose-hz", type=float, default=4.0, help="cart positions sent to a page per second (default 4)")
    p.add_argument("--max-rides", type=int, default=20, help="open rides one browser may have (default 20)")
    p.add_argument("--trusted-proxy", action="append", default=[], help="address of a reverse proxy whose "
                   "X-Forwarded-For/-Proto headers are believed (repeatable; default 127.0.0.1)")
    p.add_argument("--log-level", default="info")
    return p


def main(argv: list[str] | None = None) -> int:
    p = parser()
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stdout, format="%(asctime)s %(name)s %(message)s",
                        datefmt="%H:%M:%S")
    try:
        schemas.check_id(args.site, "site")
        host, port = parse_http(args.http)
        if not (0.1 <= args.speedup <= 1000 and 0.5 <= args.pose_hz <= 20 and 1 <= args.max_rides <= 1000
                and 0.5 <= args.timeout <= 60):
            raise ValueError("use a speed-up of 0.1-1000, --pose-hz 0.5-20, --max-rides 1-1000, --timeout 0.5-60")
        connect = args.connect or ([] if args.zenoh_config else ["tcp/127.0.0.1:7447"])
        settings = session_settings("client", connect=connect, lease_ms=None, wait=True,
                                    from_file=bool(args.zenoh_config))
        build_config(settings, args.zenoh_config)  # fail now on a config zenoh cannot read
        course_map = CourseMap(load_course(args.course))
    except (ValueError, TransportConfigError, schemas.SchemaError, SessionError, CourseError) as exc:
        print(f"fleet-web: {exc}", file=sys.stderr)
        return 2
    cfg = WebConfig(site=args.site, pose_hz=args.pose_hz, state_path=args.state)
    book = Book(course_map, speedup=args.speedup, max_open_per_session=args.max_rides)

    def site_factory(loop, on_event, on_presence):
        return SiteLink(settings, args.zenoh_config, args.site, loop, on_event, on_presence, timeout=args.timeout)

    web = Web(cfg, course_map, book, site_factory)
    config = uvicorn.Config(build_app(web), host=host, port=port, log_level="warning", ws="none",
                            proxy_headers=True, forwarded_allow_ips=args.trusted_proxy or ["127.0.0.1"],
                            timeout_graceful_shutdown=3, access_log=False)
    if host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("serving on %s: riders' cookies and rides travel unencrypted unless a TLS proxy is in front "
                    "(deploy/README.md)", host)
    log.info("course %s: %d places; connecting to %s", course_map.course.name, len(course_map.places),
             ", ".join(connect) or "the routers of " + args.zenoh_config)
    server = Server(config, web)
    try:
        server.run()
    except SystemExit:  # uvicorn's way of saying it could not start (it logged why)
        print(f"fleet-web: cannot serve on {args.http}: is another process using that port?", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

