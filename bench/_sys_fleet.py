"""Shared machinery of the system benchmarks (cart, dispatcher): real processes over loopback Zenoh.

Every process is started with :class:`dispatcher.launch.Process` (own process group, log file) on a free
127.0.0.1 port with multicast scouting off, and ended by its Process object only. CPU is read with psutil from
the process's own counters (user + system seconds of all its threads) over a window, next to the machine's
total busy time, so what other users of this shared machine ran meanwhile can be reported.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

import psutil
import zenoh

import schemas
from dispatcher.launch import Process, free_port, wait_until
from schemas.transport import session_settings

SITE = "demo"
ENCODING = "application/msgpack"

__all__ = ["LAST_LOGS", "CpuWindow", "Site", "pct", "wait_until"]

LAST_LOGS: dict[str, str] = {}  # process name -> its whole log, from the last Site closed


def pct(values, q: float) -> float:
    """The q-th percentile (nearest rank on the sorted values); nan for no values."""
    s = sorted(values)
    if not s:
        return float("nan")
    k = min(len(s) - 1, max(0, math.ceil(q / 100 * len(s)) - 1))
    return float(s[k])


def cpu_seconds(p: psutil.Process) -> float:
    t = p.cpu_times()
    return t.user + t.system


def machine_busy_s() -> float:
    """Core-seconds the whole machine has been busy (all cores, every process), from /proc/stat."""
    t = psutil.cpu_times()
    return sum(t) - t.idle - getattr(t, "iowait", 0.0) - getattr(t, "guest", 0.0) - getattr(t, "guest_nice", 0.0)


class CpuWindow:
    """CPU of named processes over a window, as % of one core; plus the rest of the machine's busy time."""

    def __init__(self, pids: dict[str, int]):
        self.procs = {name: psutil.Process(pid) for name, pid in pids.items()}
        self.procs.setdefault("bench", psutil.Process(os.getpid()))

    def __enter__(self):
        self.t0 = time.monotonic()
        self.c0 = {n: cpu_seconds(p) for n, p in self.procs.items()}
        self.busy0 = machine_busy_s()
        self.load0 = os.getloadavg()[0]
        return self

    def __exit__(self, *exc):
        self.stop()

    def stop(self) -> dict[str, float]:
        if hasattr(self, "result"):
            return self.result
        dt = time.monotonic() - self.t0
        self.wall_s = dt
        self.result = {n: 100.0 * (cpu_seconds(p) - self.c0[n]) / dt for n, p in self.procs.items()}
        self.machine = 100.0 * (machine_busy_s() - self.busy0) / dt
        self.others = max(0.0, self.machine - sum(self.result.values()))
        self.load1 = os.getloadavg()[0]
        return self.result

    def rss_mb(self, name: str) -> float:
        return self.procs[name].memory_info().rss / 2**20

    def note(self) -> str:
        return (f"machine busy {self.machine:.0f}% of one core in all ({psutil.cpu_count()} cores), of which "
                f"{self.others:.0f}% by other processes; load {self.load0:.2f} -> {self.load1:.2f}")


class Site:
    """A temporary site: processes on one free loopback port, client sessions, a work dir; all ended by close()."""

    def __init__(self, name: str):
        self.name = name
        self.dir = Path(tempfile.mkdtemp(prefix=f"fairway-bench-{name}-"))
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.keys = schemas.Keys(SITE)
        self.procs: list[Process] = []
        self.sessions: list[zenoh.Session] = []
        self.unclean: dict[str, int | None] = {}

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(keep=exc_type is not None)

    def start(self, name: str, *args: str) -> Process:
        proc = Process(name, list(args), self.dir / f"{name}.log")
        self.procs.append(proc)
        return proc

    def router(self) -> Process:
        proc = self.start("router", "fleet-router", "--listen", self.endpoint)
        proc.wait_log("READY", 30)
        return proc

    def dispatcher(self, *extra: str, connect: bool = False, timeout: float = 180) -> Process:
        where = ["--connect", self.endpoint] if connect else ["--listen", self.endpoint]
        proc = self.start("dispatcher", "fleet-dispatcher", "--site", SITE, *where, "--db",
                          str(self.dir / "rides.sqlite"), *extra)
        proc.wait_log("READY", timeout)
        proc.wait_log("planner ready", timeout)  # (it serves before: measure the dispatcher, not its warm-up)
        return proc

    def fleet(self, name: str, n: int, *extra: str, prefix: str = "cart", speedup: float = 1.0,
              start: str = "clubhouse") -> Process:
        """A ``fleet-cart`` process: ``n`` simulated carts (ids prefix-001..), or one plain cart ``prefix`` if n=0."""
        args = ["fleet-cart", "--id", prefix, "--site", SITE, "--connect", self.endpoint, "--speedup", f"{speedup:g}",
                "--start", start, "--wait"]
        if n:
            args += ["--fleet", str(n)]
        return self.start(name, *args, *extra)

    def session(self) -> zenoh.Session:
        cfg = zenoh.Config()
        for path, value in session_settings("client", connect=[self.endpoint], lease_ms=None, wait=True):
            cfg.insert_json5(path, json.dumps(value))
        s = zenoh.open(cfg)
        self.sessions.append(s)
        return s

    def stop(self, proc: Process) -> None:
        code = proc.stop()
        if code not in (0, None):
            self.unclean[proc.name] = code
        with contextlib.suppress(ValueError):
            self.procs.remove(proc)

    def close(self, keep: bool = False) -> None:
        """End every session and process (by its Process object) and remove the work dir; ``keep``: after a
        failure, print the end of every log first (all logs stay in LAST_LOGS)."""
        for s in reversed(self.sessions):
            with contextlib.suppress(Exception):
                s.close()
        self.sessions.clear()
        LAST_LOGS.clear()
        for proc in reversed(list(self.procs)):
            self.stop(proc)
            LAST_LOGS[proc.name] = proc.log_text()
            if keep:
                print(f"----- {proc.name} log (end) -----\n{LAST_LOGS[proc.name][-1200:]}", flush=True)
        if self.unclean:
            print(f"  {self.name}: processes that did not exit with 0: {self.unclean}", flush=True)
        shutil.rmtree(self.dir, ignore_errors=True)


class KeyCounter:
    """Counts samples per key on a key expression (no decoding: cheap enough for thousands per second)."""

    def __init__(self, session: zenoh.Session, key_expr: str):
        self.counts: dict[str, int] = {}
        self.sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        k = str(sample.key_expr)
        self.counts[k] = self.counts.get(k, 0) + 1  # one callback thread per subscriber: no race

    def snapshot(self) -> dict[str, int]:
        return dict(self.counts)


class LastMessage:
    """Keeps the newest decoded message per key (e.g. CartState per cart) and when it arrived."""

    def __init__(self, session: zenoh.Session, key_expr: str, expect, on_message=None):
        self.expect = expect
        self.lock = threading.Lock()
        self.last: dict[str, object] = {}
        self.on_message = on_message
        self.sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        t = time.monotonic()
        try:
            msg = schemas.decode(sample.payload.to_bytes(), expect=self.expect)
        except schemas.SchemaError:
            return
        with self.lock:
            self.last[str(sample.key_expr)] = msg
        if self.on_message is not None:
            self.on_message(msg, t)

    def values(self) -> list:
        with self.lock:
            return list(self.last.values())
