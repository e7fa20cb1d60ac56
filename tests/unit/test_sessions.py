"""The dispatcher's sessions: fresh ids, and a locked-out session opened again (fake sessions, a fake clock)."""

from __future__ import annotations

import logging
import re

import pytest

from dispatcher import sessions
from dispatcher.sessions import Link, fresh_zid


class FakeSession:
    def __init__(self, zid: str, routers: list[str] | None = None):
        self.name = zid
        self.routers = routers if routers is not None else ["router-zid"]
        self.closed = False
        self.info = self

    def routers_zid(self):
        return list(self.routers)

    def zid(self):
        return self.name

    def close(self):
        self.closed = True


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def settle(link: Link) -> None:
    """Let the background opener finish (it runs on its own thread)."""
    if link._thread is not None:
        link._thread.join(5)


def test_fresh_ids_are_random_full_length_and_acceptable_to_zenoh():
    ids = {fresh_zid() for _ in range(200)}
    assert len(ids) == 200
    assert all(re.fullmatch(r"[89a-f][0-9a-f]{31}", i) for i in ids)  # 32 digits, no leading 0 (Zenoh refuses it)


def test_a_locked_out_session_is_opened_again_with_a_fresh_one():
    clock = Clock()
    opened: list[FakeSession] = []

    def opener():
        s = FakeSession(f"new{len(opened)}")
        opened.append(s)
        return s

    old = FakeSession("old")
    link = Link("rider", old, opener, lockout_s=3.0, clock=clock)
    assert link.watch() is None and not opened  # connected: nothing to do
    old.routers = []  # the router restarted and someone else holds our id
    assert link.watch() is None  # noticed
    clock.t += 2.9
    assert link.watch() is None and not opened  # not yet: a plain reconnect takes about a second
    clock.t += 0.2
    assert link.watch() is None  # the opener starts in the background
    settle(link)
    new = link.watch()
    assert new is opened[0] and new.zid() == "new0"
    old_id, new_id, down = link.adopt(new)
    assert (old_id, new_id) == ("old", "new0") and down == pytest.approx(3.1)
    assert old.closed and link.session is new and link.reopened == 1
    assert link.watch() is None  # the new one is connected


def test_while_the_router_is_down_the_old_session_is_kept_and_fresh_ones_are_tried_every_second(caplog):
    caplog.set_level(logging.DEBUG, logger="dispatcher.sessions")
    clock = Clock()
    tries = []

    def opener():
        tries.append(clock.t)
        raise RuntimeError("Unable to connect to any of [tls/127.0.0.1:7447]")

    old = FakeSession("old", routers=[])
    link = Link("fleet", old, opener, lockout_s=3.0, clock=clock)
    for _ in range(60):  # 6 s, checked every 0.1 s
        assert link.watch() is None
        settle(link)
        clock.t += 0.1
    assert link.session is old and not old.closed
    assert len(tries) == 3  # at 3, 4 and 5 s
    assert tries[1] - tries[0] == pytest.approx(sessions.RETRY_S, abs=0.11)
    assert sum("could not connect either" in r.message for r in caplog.records if r.levelname == "INFO") == 1


def test_a_fresh_session_without_a_router_is_not_adopted():
    clock = Clock()
    stray = FakeSession("stray", routers=[])
    link = Link("fleet", FakeSession("old", routers=[]), lambda: stray, lockout_s=1.0, clock=clock)
    link.watch()
    clock.t += 1.0
    link.watch()
    settle(link)
    assert link.watch() is None and stray.closed


def test_the_routers_own_session_is_never_reopened():
    link = Link("fleet", FakeSession("router", routers=[]), None)
    assert link.watch() is None and link.down_for() == 0.0
