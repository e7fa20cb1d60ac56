"""The dispatcher's main loop (dispatcher.edge.DispatcherNode.run) over fake Zenoh sessions, on a scripted clock.

The loop's freeze check: when more wall time than CPU time went by (the process was stopped, SIGSTOP, or starved),
the core is told (``Dispatcher.resumed``) and re-learns the carts for a settle time before it acts. A stop that
happens while the loop waits for its queue must be noticed right after the wait, before the batch that ends it is
handled (chaos seed 11: a ride was assigned through a cart lost during a 6 s SIGSTOP, 2 s before the next check).
"""

from __future__ import annotations

import queue
import threading
import time as real_time

import pytest

import schemas
from dispatcher import edge
from dispatcher.core import Config
from dispatcher.edge import DispatcherNode
from dispatcher.journal import Journal

from .fleet_sim import Fleet

pytestmark = pytest.mark.unit


class Entity:
    def undeclare(self) -> None:
        pass


class FakeSession:
    """What the loop uses of a zenoh.Session (declarations, puts, info); it records the keys put."""

    def __init__(self):
        self.info = self
        self.puts: list[str] = []

    def zid(self) -> str:
        return "fake-session"

    def routers_zid(self) -> list[str]:
        return ["fake-router"]

    def liveliness(self):
        return self

    def declare_token(self, key):
        return Entity()

    def declare_subscriber(self, key, callback, history=False):
        return Entity()

    def declare_queryable(self, key, callback):
        return Entity()

    def put(self, key, payload, **kw) -> None:
        self.puts.append(str(key))


class FakePublisher(Entity):
    def put(self, payload, **kw) -> None:
        pass


class Payload:
    def __init__(self, data: bytes):
        self.data = data

    def __len__(self) -> int:
        return len(self.data)

    def to_bytes(self) -> bytes:
        return self.data


class FakeQuery:
    """A query on ``key_expr`` carrying ``msg``; the reply is kept decoded in :attr:`replies`."""

    def __init__(self, key_expr: str, msg):
        self.key_expr = key_expr
        self.payload = Payload(schemas.encode(msg))
        self.parameters: dict[str, str] = {}
        self.replies: list = []

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass

    def reply(self, key_expr, payload, encoding=None) -> None:
        self.replies.append(schemas.decode(bytes(payload)))

    def reply_err(self, payload, encoding=None) -> None:
        self.replies.append(schemas.decode(bytes(payload)))


class LoopClock:
    """The loop's ``time`` module: its wall clocks run with the process's CPU time (so a slow, shared machine never
    looks like a freeze) plus the stops :meth:`stop_for` adds, which pass no CPU time."""

    def __init__(self, t0: float):
        self.t0 = t0
        self.cpu0 = real_time.process_time()
        self.stopped = 0.0

    def stop_for(self, seconds: float) -> None:
        self.stopped += seconds

    def _elapsed(self) -> float:
        return real_time.process_time() - self.cpu0 + self.stopped

    def monotonic(self) -> float:
        return 1000.0 + self._elapsed()

    def time(self) -> float:
        return self.t0 + self._elapsed()

    def process_time(self) -> float:
        return real_time.process_time()

    def perf_counter(self) -> float:
        return real_time.perf_counter()

    def sleep(self, seconds: float) -> None:
        real_time.sleep(seconds)


class ScriptedQueue(queue.Queue):
    """The loop's event queue: each wait returns the next scripted item (one per batch), after the process was
    stopped for the scripted seconds during the wait; when the script is done the loop is told to stop."""

    def __init__(self, clock: LoopClock, stop: threading.Event, script: list[tuple[float, tuple]]):
        super().__init__()
        self.clock, self.stop, self.script = clock, stop, list(script)

    def get(self, block=True, timeout=None):
        if not self.script:
            self.stop.set()
            raise queue.Empty
        stopped_s, item = self.script.pop(0)
        self.clock.stop_for(stopped_s)  # the SIGSTOP, while the loop waited
        return item

    def get_nowait(self):
        raise queue.Empty


def request(request_id: str) -> FakeQuery:
    msg = schemas.RideRequest(request_id=request_id, pickup=schemas.Location(place="clubhouse"),
                              dropoff=schemas.Location(place="b"), passengers=1,
                              secret=f"secret-of-{request_id}".ljust(16, "x"))
    return FakeQuery("fairway/test/api/ride/request", msg)


def run_loop(monkeypatch, tmp_path, script: list[tuple[float, str]]) -> tuple[Fleet, dict[str, FakeQuery]]:
    """Two idle carts at the clubhouse, the dispatcher settled; then its loop runs over ``script``: (seconds the
    process is stopped during the wait, request id of the ride asked for that ends the wait)."""
    f = Fleet({"cart-01": "clubhouse", "cart-02": "clubhouse"},
              cfg=Config(site="test", speedup=10.0, settle_s=3.0, boarding_s=10.0, alighting_s=5.0, lost_skew_s=0.0,
                         traffic=False))  # (traffic is not what is tested: two carts side by side never wait)
    assert f.run_until(lambda: not f.core._settling(f.t) and not f.core._catching_up, max_s=10.0)
    clock = LoopClock(f.t)
    monkeypatch.setattr(edge, "time", clock)
    monkeypatch.setattr(edge.zext, "declare_advanced_publisher", lambda *a, **kw: FakePublisher())
    stop = threading.Event()
    queries = {rid: request(rid) for _, rid in script}
    node = DispatcherNode(FakeSession(), schemas.Keys("test"), f.core, Journal(tmp_path / "rides.sqlite"))
    node.events = ScriptedQueue(clock, stop, [(s, ("query", "request", queries[rid])) for s, rid in script])
    node.run(stop)
    return f, queries


def test_a_stop_during_the_queue_wait_makes_the_dispatcher_re_learn_the_carts_before_it_handles_the_batch(
        monkeypatch, tmp_path):
    f, queries = run_loop(monkeypatch, tmp_path, [(0.0, "r1"), (6.0, "r2")])
    first, second = queries["r1"].replies, queries["r2"].replies
    # No stop before the first request: it is assigned at once (a cart is free and the dispatcher settled).
    assert len(first) == 1 and isinstance(first[0], schemas.RideAccepted) and first[0].state == "assigned"
    # A 6 s stop while the loop waited, ended by the second request: the dispatcher re-learns the carts first, so
    # the ride is queued although the other cart looks free (it may have been lost during the stop).
    assert len(second) == 1 and isinstance(second[0], schemas.RideAccepted)
    assert second[0].state == "queued" and second[0].cart_id is None
    assert f.core.counters.get("loop_freezes") == 1
    assert any("did not run for 6" in text for _, _, text in f.core.notices)


def test_no_stop_no_freeze(monkeypatch, tmp_path):
    """The check does not fire on an ordinary wait: both rides are assigned at once, no freeze is counted."""
    f, queries = run_loop(monkeypatch, tmp_path, [(0.0, "r1"), (0.0, "r2")])
    assert [q.replies[0].state for q in queries.values()] == ["assigned", "assigned"]
    assert not f.core.counters.get("loop_freezes")
