"""The dispatcher's Zenoh sessions: fresh unpredictable ids, noticing a lock-out, re-opening.

A Zenoh router accepts one session per session id (zid): a second session with an id already connected is closed
at once (the client logs ``close message (reason INVALID)``). Every reply carries its replier's id, so any client
that may query the dispatcher learns the id of the session that answers. After a router restart the first session
to reconnect with an id wins it: a client that copies the dispatcher's id and retries quickly can hold it, and the
real session is then refused for as long as the copy stays connected. Zenoh's access control cannot prevent this
(it grants rights per credential; it does not reserve an id for a credential).

So the dispatcher (docs/protocol.md §1, deploy/README.md):
- opens every session with a fresh random 127-bit id (:func:`fresh_zid`), never a configured one;
- in client mode uses two sessions: a *fleet* session for the carts (orders, telemetry, liveliness), whose id no
  rider ever sees, and a *rider* session for the queryables and ride events, whose id riders see in every reply;
- watches each client session (:class:`Link`): one that has had no router for ``lockout_s`` seconds is opened
  again, with a fresh id, in the background; the new session replaces the old one as soon as it is connected
  (when the router is down, opening fails and the old session keeps retrying by itself).
"""

from __future__ import annotations

import contextlib
import logging
import secrets
import threading
import time
from collections.abc import Callable

import zenoh

log = logging.getLogger(__name__)

DEFAULT_LOCKOUT_S = 3.0
RETRY_S = 1.0  # once locked out, a fresh session is tried this often (it fails at once while the router is down)


def fresh_zid() -> str:
    """A random Zenoh session id: 32 hex digits (127 random bits; the top bit set, since Zenoh refuses leading 0s)."""
    return f"{secrets.randbits(127) | (1 << 127):032x}"


def zid_of(session: zenoh.Session) -> str:
    return str(session.info.zid())


class Link:
    """One Zenoh client session of the dispatcher, re-opened with a fresh id when it is locked out.

    ``opener`` opens a new session (with a fresh id) or raises; None means this session is never re-opened (the
    dispatcher's own router session cannot be locked out). :meth:`watch`, called from the main loop, returns a new
    session to switch to (the caller declares its entities on it, then calls :meth:`adopt`), or None.
    """

    def __init__(self, name: str, session: zenoh.Session, opener: Callable[[], zenoh.Session] | None = None,
                 lockout_s: float = DEFAULT_LOCKOUT_S, clock: Callable[[], float] = time.monotonic):
        self.name = name
        self.session = session
        self.opener = opener
        self.lockout_s = lockout_s
        self.clock = clock
        self.reopened = 0
        self._down_since: float | None = None
        self._last_try = -1e18
        self._thread: threading.Thread | None = None
        self._result: tuple[zenoh.Session | None, str] | None = None
        self._failures = 0
        self._lock = threading.Lock()

    def connected(self) -> bool:
        try:
            return bool(self.session.info.routers_zid())
        except zenoh.ZError:
            return False

    def watch(self) -> zenoh.Session | None:
        if self.opener is None:
            return None
        now = self.clock()
        with self._lock:
            result, self._result = self._result, None
        if result is not None:
            self._thread = None
            new, why = result
            if new is not None:
                return new
            self._failures += 1
            (log.info if self._failures == 1 else log.debug)(
                "%s session: no router for %.0f s, and a fresh session could not connect either (%s): the router is "
                "probably down; trying again every %.0f s", self.name, self.down_for(), why, RETRY_S)
        if self.connected():
            self._down_since = None
            self._failures = 0
            return None
        if self._down_since is None:
            self._down_since = now
            return None
        if (now - self._down_since >= self.lockout_s and self._thread is None
                and now - self._last_try >= RETRY_S):
            self._last_try = now
            self._thread = threading.Thread(target=self._open, name=f"reopen-{self.name}", daemon=True)
            self._thread.start()
        return None

    def down_for(self) -> float:
        return 0.0 if self._down_since is None else self.clock() - self._down_since

    def _open(self) -> None:
        try:
            new = self.opener()
        except Exception as exc:  # the router is down or refuses us: try again later
            out: tuple[zenoh.Session | None, str] = (None, str(exc).split(" at /")[0][:200])
        else:
            if new.info.routers_zid():
                out = (new, "")
            else:
                with contextlib.suppress(zenoh.ZError):
                    new.close()
                out = (None, "no router")
        with self._lock:
            self._result = out

    def adopt(self, new: zenoh.Session) -> tuple[str, str, float]:
        """Switch to ``new`` and close the old session; return (old id, new id, seconds it had no router)."""
        old, self.session = self.session, new
        old_id, new_id, down = zid_of(old), zid_of(new), self.down_for()
        with contextlib.suppress(zenoh.ZError):
            old.close()
        self._down_since = None
        self._failures = 0
        self.reopened += 1
        return old_id, new_id, down

    def close(self) -> None:
        """Close the session, and one still being opened (waits for the opener, which times out by itself)."""
        thread = self._thread
        if thread is not None:
            thread.join(10.0)
        with self._lock:
            result, self._result = self._result, None
        if result is not None and result[0] is not None:
            with contextlib.suppress(zenoh.ZError):
                result[0].close()
        with contextlib.suppress(zenoh.ZError):
            self.session.close()
