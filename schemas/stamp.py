"""Filling in a message's envelope: who sends it, when, and its place in the sender's sequence."""

from __future__ import annotations

import dataclasses
import itertools
import threading
import time

from .fields import check_id
from .messages import Message


class Stamper:
    """Stamps outgoing messages with ``sender``, wall-clock ``ts`` (unix seconds) and a per-sender ``seq``."""

    def __init__(self, sender: str, clock=time.time):
        self.sender = check_id(sender, "sender")
        self._clock = clock
        self._seq = itertools.count()
        self._lock = threading.Lock()

    def __call__(self, msg: Message, ts: float | None = None) -> Message:
        """A copy of ``msg`` with this sender, the next seq, and ``ts`` (default: the clock now)."""
        with self._lock:
            seq = next(self._seq)
        return dataclasses.replace(msg, sender=self.sender, ts=self._clock() if ts is None else ts, seq=seq)
