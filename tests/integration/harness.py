"""Real processes talking real Zenoh over loopback: start, watch, stop.

Every process runs in its own process group (``start_new_session``), logs to a file that is dumped when a test
fails, and is ended by its pid/process group only. Waiting is always for an event with a deadline.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

import schemas
from dispatcher import launch
from dispatcher.launch import Process, free_port
from schemas.transport import session_settings

__all__ = ["Probe", "Process", "Processes", "free_port", "wait_until"]

ENCODING = "application/msgpack"


def wait_until(predicate: Callable[[], Any], timeout: float, what: str, interval: float = 0.05):
    """Poll ``predicate`` until truthy; fail the test naming ``what`` after ``timeout`` seconds."""
    try:
        return launch.wait_until(predicate, timeout, what, interval)
    except TimeoutError as exc:
        raise AssertionError(str(exc)) from None


class Processes:
    """Starts processes for one test and guarantees they are all ended."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.procs: list[Process] = []

    def start(self, name: str, *args: str, env: dict | None = None) -> Process:
        proc = Process(name, list(args), self.log_dir / f"{name}.log", env)
        self.procs.append(proc)
        return proc

    def router(self, port: int, name: str = "router") -> Process:
        proc = self.start(name, "fleet-router", "--listen", f"tcp/127.0.0.1:{port}")
        proc.wait_log("READY", 20)
        return proc

    def stop_all(self) -> None:
        for proc in reversed(self.procs):
            proc.stop()

    def dump(self) -> str:
        parts = []
        for proc in self.procs:
            parts.append(f"----- {proc.name} (pid {proc.pid}, rc {proc.popen.returncode}) -----\n{proc.log_text()[-6000:]}")
        return "\n".join(parts)


class Probe:
    """A test-side Zenoh client: records poses, states and events, publishes raw payloads, runs queries."""

    def __init__(self, port: int, site: str = "demo"):
        self.keys = schemas.Keys(site)
        cfg = zenoh.Config()
        for path, value in session_settings("client", connect=[f"tcp/127.0.0.1:{port}"], wait=True):
            cfg.insert_json5(path, json.dumps(value))
        self.session = zenoh.open(cfg)
        self.lock = threading.Lock()
        self.poses: dict[str, list[schemas.Pose]] = {}
        self.states: dict[str, list[schemas.CartState]] = {}
        self.events: dict[str, list[schemas.RideEvent]] = {}
        self.alive: dict[str, bool] = {}
        self.alive_log: list[tuple[float, str, bool]] = []
        self._subs = [
            self.session.declare_subscriber(self.keys.all_poses, self._on(self.poses)),
            self.session.declare_subscriber(self.keys.all_states, self._on(self.states)),
            self.session.declare_subscriber(self.keys.all_ride_events, self._on(self.events, ride=True)),
            self.session.liveliness().declare_subscriber(self.keys.all_carts_alive, self._on_alive, history=True),
        ]

    def _on(self, store: dict, ride: bool = False):
        def cb(sample: zenoh.Sample):
            try:
                msg = schemas.decode(sample.payload.to_bytes())
            except schemas.SchemaError:
                return
            key = msg.ride_id if ride else getattr(msg, "cart_id", "?")
            with self.lock:
                store.setdefault(key, []).append(msg)

        return cb

    def _on_alive(self, sample: zenoh.Sample) -> None:
        cart = self.keys.cart_of(str(sample.key_expr))
        up = sample.kind != zenoh.SampleKind.DELETE
        with self.lock:
            self.alive[cart] = up
            self.alive_log.append((time.monotonic(), cart, up))

    def last_state(self, cart: str) -> schemas.CartState | None:
        with self.lock:
            states = self.states.get(cart)
            return states[-1] if states else None

    def last_pose(self, cart: str) -> schemas.Pose | None:
        with self.lock:
            poses = self.poses.get(cart)
            return poses[-1] if poses else None

    def count_poses(self, cart: str) -> int:
        with self.lock:
            return len(self.poses.get(cart, ()))

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload, encoding=ENCODING, congestion_control=zenoh.CongestionControl.BLOCK)

    def query(self, key: str, payload: bytes | None, timeout: float = 5.0) -> list[tuple[bool, bytes]]:
        out = []
        for reply in self.session.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                out.append((True, reply.ok.payload.to_bytes()))
            else:
                out.append((False, reply.err.payload.to_bytes()))
        return out

    def close(self) -> None:
        self.session.close()


class Site:
    """A dispatcher (the router) and carts on one free port, plus a probe and a rider client."""

    def __init__(self, procs: Processes, port: int, tmp_path: Path, probe_factory, speedup: float = 20.0):
        self.procs = procs
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.tmp = tmp_path
        self.speedup = str(speedup)
        self.db = tmp_path / "rides.sqlite"
        self.probe_factory = probe_factory
        self.probe: Probe | None = None
        self.client = None
        self._status_cache: dict[str, tuple[float, list[str] | None]] = {}

    def dispatcher(self, name: str = "dispatcher", *extra: str) -> Process:
        proc = self.procs.start(name, "fleet-dispatcher", "--site", "demo", "--listen", self.endpoint, "--db",
                                str(self.db), "--speedup", self.speedup, "--no-warmup", "--settle-s", "1.5",
                                "--boarding-s", "10", "--alighting-s", "5", *extra)
        proc.wait_log("READY", 60)
        if self.probe is None:
            from dispatcher.ride_cli import Client

            self.probe = self.probe_factory(self.port)
            self.client = Client(self.probe.session, "demo", timeout=10.0, sender="test-rider")
        return proc

    def cart(self, cid: str, start: str, *extra: str) -> Process:
        return self.procs.start(cid, "fleet-cart", "--id", cid, "--site", "demo", "--connect", self.endpoint,
                                "--start", start, "--speedup", self.speedup, "--wait", *extra)

    def wait_online(self, n: int, timeout: float = 60.0) -> None:
        wait_until(lambda: sum(c.online and c.mode is not None for c in self.client.fleet().carts) >= n, timeout,
                   f"{n} carts online at the dispatcher")

    def request(self, pickup: str, dropoff: str, request_id: str):
        return self.client.request(schemas.Location(place=pickup), schemas.Location(place=dropoff),
                                   request_id=request_id)

    def states(self, ride_id: str) -> list[str]:
        """The ride's states in order: its events de-duplicated by event_index (across dispatcher restarts); if
        some were missed (a client cut off while the router restarts), the history from a status query."""
        with self.probe.lock:
            events = list(self.probe.events.get(ride_id, []))
        by_index = {}
        for e in events:
            by_index.setdefault(e.event_index, e)
        states = [by_index[i].state for i in sorted(by_index)]
        gap = sorted(by_index) != list(range(len(by_index)))
        if gap or not states or states[-1] not in schemas.TERMINAL_RIDE_STATES:
            history = self._history(ride_id)
            if history is not None and len(history) >= len(states) and (gap or history[-1:] != states[-1:]):
                return history
        return states

    def _history(self, ride_id: str) -> list[str] | None:
        """The ride's history from a status query, asked at most once a second per ride."""
        cached = self._status_cache.get(ride_id)
        if cached is not None and time.monotonic() - cached[0] < 1.0:
            return cached[1]
        try:
            history = [h.state for h in self.client.status(ride_id).history]
        except Exception:  # no dispatcher at the moment: the events are all there is
            history = None
        self._status_cache[ride_id] = (time.monotonic(), history)
        return history

    def events(self, ride_id: str) -> list[schemas.RideEvent]:
        with self.probe.lock:
            events = list(self.probe.events.get(ride_id, []))
        by_index = {}
        for e in events:
            by_index.setdefault(e.event_index, e)
        return [by_index[i] for i in sorted(by_index)]

    def ended(self, *ride_ids: str) -> bool:
        return all((s := self.states(r)) and s[-1] in schemas.TERMINAL_RIDE_STATES for r in ride_ids)
