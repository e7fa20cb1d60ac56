"""The ride journal: SQLite in WAL mode, written before anything is published or replied.

Tables hold JSON records keyed by id: ``rides``, ``orders`` (waypoints dropped once an order has ended),
``incidents`` and ``meta`` (id counters). Every batch of :class:`dispatcher.core.Persist` commands is one
transaction with ``synchronous=FULL``: when :meth:`Journal.apply` returns, the batch survives a crash of the
process and a power cut. :meth:`Journal.load` gives back what a restarted dispatcher needs.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sqlite3
import time
from pathlib import Path

from .core import Persist, Recovered
from .errors import JournalError
from .model import Incident, OrderRecord, Ride

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
TABLES = ("rides", "orders", "incidents", "meta")


class Journal:
    """One SQLite file. Use from one thread (the dispatcher's main loop)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=FULL")
            self.db.execute("PRAGMA busy_timeout=5000")
            for table in TABLES:
                self.db.execute(f"CREATE TABLE IF NOT EXISTS {table} (key TEXT PRIMARY KEY, data TEXT NOT NULL)")
            row = self.db.execute("SELECT data FROM meta WHERE key='schema_version'").fetchone()
            if row is None:
                self.db.execute("INSERT INTO meta VALUES ('schema_version', ?)", (json.dumps(SCHEMA_VERSION),))
            elif json.loads(row[0]) != SCHEMA_VERSION:
                raise JournalError(f"{self.path}: journal schema {row[0]} is not {SCHEMA_VERSION}; use a new --db file")
        except sqlite3.Error as exc:
            raise JournalError(f"{self.path}: cannot open the ride journal: {exc}") from None
        self.writes = 0
        self.batches = 0
        self.commit_ms = 0.0

    def apply(self, persists: list[Persist]) -> None:
        """Write a batch in one transaction (all or nothing). Raises JournalError if the disk refuses."""
        if not persists:
            return
        t0 = time.perf_counter()
        try:
            self.db.execute("BEGIN IMMEDIATE")
            for p in persists:
                data = p.data
                if p.table == "orders" or p.table == "order":
                    data = dict(data)
                    if data.get("status") != "active":
                        data["waypoints"] = []
                        data["schedule"] = []
                self.db.execute(f"INSERT OR REPLACE INTO {_table(p.table)} (key, data) VALUES (?, ?)",
                                (p.key, json.dumps(data, separators=(",", ":"))))
            self.db.execute("COMMIT")
        except sqlite3.Error as exc:
            with contextlib.suppress(sqlite3.Error):
                self.db.execute("ROLLBACK")
            raise JournalError(f"{self.path}: cannot write the ride journal: {exc}") from None
        self.writes += len(persists)
        self.batches += 1
        self.commit_ms += (time.perf_counter() - t0) * 1000.0

    def load(self) -> Recovered:
        """Everything a restarted dispatcher needs: open and finished rides, orders, incidents, counters."""
        try:
            rides = [Ride.from_json(json.loads(d)) for (d,) in self.db.execute("SELECT data FROM rides")]
            orders = [OrderRecord.from_json(json.loads(d)) for (d,) in self.db.execute("SELECT data FROM orders")]
            incidents = [Incident.from_json(json.loads(d)) for (d,) in self.db.execute("SELECT data FROM incidents")]
            meta = {k: json.loads(d) for k, d in self.db.execute("SELECT key, data FROM meta")}
        except (sqlite3.Error, ValueError, KeyError, TypeError) as exc:
            raise JournalError(f"{self.path}: the ride journal is unreadable: {exc}") from None
        meta.pop("schema_version", None)
        return Recovered(rides=rides, orders=orders, incidents=incidents, meta=meta)

    def close(self) -> None:
        with contextlib.suppress(sqlite3.Error):
            self.db.close()


def _table(name: str) -> str:
    table = {"ride": "rides", "order": "orders", "incident": "incidents", "meta": "meta"}.get(name, name)
    if table not in TABLES:
        raise JournalError(f"unknown journal table {name!r}")
    return table
