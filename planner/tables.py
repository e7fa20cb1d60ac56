"""Precomputed planner tables kept on disk, so that a restarted dispatcher plans within a second or two.

A course's planning grid (the footprint-inflated costs and their connected regions), its landmark distances and
its block graph take seconds to build (on the default course about 0.2 s, 2 s and 0.5 s; far more on a large
course or a loaded machine) and depend only on the course's content, the cart footprint, a few parameters and
the code that builds them. :class:`TableCache` stores each table as one ``.npz`` file named by a key made of
exactly those (see :func:`course_digest`, :func:`grid_digest` and :data:`VERSION`), so a changed course or a
changed planner never reads a stale table.

Safe against a corrupt or partial file: a table is written to a temporary file in the same directory, flushed
and renamed into place (a reader sees the old file, the new one, or none); on load the zip member CRCs, the key,
the version and every array's shape and dtype are checked, and anything wrong is logged and treated as a
miss (the table is rebuilt and written again). A cache directory that cannot be written only costs the speed.

The directory is ``$FAIRWAY_CACHE`` if set, else ``$XDG_CACHE_HOME/fairway`` (``~/.cache/fairway``).
Pure: numpy and the standard library (no msgpack, no zenoh).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import tempfile
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

FORMAT = 1  # bump when a table's layout changes without a change to the code that builds it


def _source_digest() -> str:
    """Digest of the planner modules whose code decides what the tables hold."""
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for name in ("blockgraph.py", "footprint.py", "grid.py", "landmarks.py", "search.py", "_kernels.py",
                 "tables.py"):
        with contextlib.suppress(OSError):
            h.update((here / name).read_bytes())
    return h.hexdigest()[:12]


VERSION = f"{FORMAT}-{_source_digest()}"


def default_cache_dir() -> Path:
    """``$FAIRWAY_CACHE``, else ``$XDG_CACHE_HOME/fairway``, else ``~/.cache/fairway``."""
    if os.environ.get("FAIRWAY_CACHE"):
        return Path(os.environ["FAIRWAY_CACHE"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "fairway"


def course_digest(course) -> str:
    """Digest of everything of a course that planning depends on: the terrain grid, each class's cost, the
    resolution and the places (as loaded from its PNG and TOML)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(course.terrain).tobytes())
    h.update(json.dumps({"shape": list(course.terrain.shape), "res": course.resolution_m,
                         "terrains": sorted((t.id, repr(t.cost_per_m)) for t in course.terrains),
                         "places": sorted((p.name, list(p.cell)) for p in course.places.values())}).encode())
    return h.hexdigest()[:24]


def grid_digest(cost: np.ndarray) -> str:
    """Digest of a cost grid's shape and values."""
    h = hashlib.sha256(repr(cost.shape).encode())
    h.update(np.ascontiguousarray(cost, dtype=np.float64).tobytes())
    return h.hexdigest()[:24]


class TableCache:
    """Tables on disk under ``directory`` (default :func:`default_cache_dir`); ``name`` says which table (e.g.
    ``landmarks``), ``key`` what it was built from."""

    def __init__(self, directory: str | Path | None = None):
        self.directory = Path(directory).expanduser() if directory else default_cache_dir()
        self.hits = 0
        self.misses = 0

    def path(self, name: str, key: str) -> Path:
        return self.directory / f"{name}-{hashlib.sha256(f'{VERSION}/{key}'.encode()).hexdigest()[:32]}.npz"

    def load(self, name: str, key: str) -> dict[str, np.ndarray] | None:
        """The arrays stored for (name, key), or None when there are none or the file is not sound."""
        path = self.path(name, key)
        if not path.exists():
            self.misses += 1
            return None
        try:
            with open(path, "rb") as f, np.load(f, allow_pickle=False) as npz:
                meta = json.loads(bytes(npz["__meta__"]).decode())
                if meta.get("name") != name or meta.get("key") != key or meta.get("version") != VERSION:
                    raise ValueError("it was written for another table, key or planner version")
                arrays = {}
                for k, (shape, dtype) in meta["arrays"].items():
                    a = npz[k]  # reading a member checks its CRC
                    if list(a.shape) != shape or str(a.dtype) != dtype:
                        raise ValueError(f"array {k!r} is {a.shape} {a.dtype}, not {tuple(shape)} {dtype}")
                    arrays[k] = a
        except Exception as exc:  # whatever is wrong with the file (bad zip, CRC, truncation, key): a miss
            log.warning("ignoring the cached %s table %s (%s); it is rebuilt", name, path, exc)
            self.misses += 1
            return None
        self.hits += 1
        return arrays

    def _remove_stale(self, age_s: float = 3600.0) -> None:
        """Remove temporary files of writes that never finished (a process killed while writing)."""
        now = time.time()
        for tmp in self.directory.glob(".*.tmp"):
            with contextlib.suppress(OSError):
                if now - tmp.stat().st_mtime > age_s:
                    tmp.unlink()

    def store(self, name: str, key: str, arrays: dict[str, np.ndarray]) -> Path | None:
        """Write the arrays for (name, key): to a temporary file first, then renamed into place. Returns the path,
        or None when the directory cannot be written (logged; the tables still work, only not cached)."""
        path = self.path(name, key)
        meta = {"name": name, "key": key, "version": VERSION,
                "arrays": {k: [list(a.shape), str(a.dtype)] for k, a in arrays.items()}}
        tmp = None
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._remove_stale()
            fd, tmp = tempfile.mkstemp(prefix=f".{name}-", suffix=".tmp", dir=self.directory)
            umask = os.umask(0)
            os.umask(umask)
            os.fchmod(fd, 0o666 & ~umask)  # (mkstemp makes it private; a cache is as readable as any file)
            with os.fdopen(fd, "wb") as f:
                np.savez(f, __meta__=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
            tmp = None
        except OSError as exc:
            log.warning("could not cache the %s table in %s (%s); it will be rebuilt next time", name,
                        self.directory, exc)
            return None
        finally:
            if tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
        return path
