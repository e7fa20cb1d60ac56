"""Shared helpers for benchmarks: machine facts, timing, and markdown sections."""

from __future__ import annotations

import contextlib
import os
import platform
import statistics
import subprocess
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"


@dataclass
class Section:
    """One part of docs/benchmarks.md: a title, markdown body and the images it references (under docs/)."""

    title: str
    body: list[str] = field(default_factory=list)

    def add(self, text: str = "") -> None:
        self.body.append(text)

    def table(self, header: list[str], rows: list[list]) -> None:
        self.body.append("| " + " | ".join(header) + " |")
        self.body.append("|" + "|".join("---" for _ in header) + "|")
        for row in rows:
            self.body.append("| " + " | ".join(fmt(v) for v in row) + " |")
        self.body.append("")

    def markdown(self) -> str:
        return f"## {self.title}\n\n" + "\n".join(self.body).rstrip() + "\n"


def fmt(v) -> str:
    if isinstance(v, float):
        if v != v:
            return "n/a"
        if abs(v) >= 100:
            return f"{v:,.0f}"
        if abs(v) >= 10:
            return f"{v:.1f}"
        return f"{v:.2f}" if abs(v) >= 0.1 else f"{v:.3g}"
    return str(v)


def timeit(fn, repeat: int = 5, number: int = 1) -> list[float]:
    """Wall seconds per call over ``repeat`` rounds (each of ``number`` calls)."""
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        out.append((time.perf_counter() - t0) / number)
    return out


def median(xs) -> float:
    return float(statistics.median(xs))


def machine() -> list[str]:
    """Facts about this machine and the versions benchmarked."""
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else (0, 0, 0)
    versions = []
    for pkg in ("numpy", "numba", "scipy", "eclipse-zenoh", "msgpack", "rerun-sdk", "starlette", "uvicorn",
                "pyastar2d", "pathfinding", "networkx"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            versions.append(f"{pkg} {metadata.version(pkg)}")
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=ROOT).stdout.strip()
    except OSError:
        commit = "?"
    return [
        f"- machine: {platform.machine()}, {os.cpu_count()} cores ({cpu}), Linux {platform.release()}",
        f"- python {platform.python_version()}; " + ", ".join(versions),
        f"- load average at start: {load[0]:.2f}, {load[1]:.2f}, {load[2]:.2f} (the machine is shared: compare the "
        "ratios, which are measured side by side in one run, more than the absolute times)",
        f"- commit {commit}, run {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
    ]
