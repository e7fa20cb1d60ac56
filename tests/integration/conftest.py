"""Fixtures for multi-process tests: processes in their own groups, logs dumped on failure, a Zenoh probe."""

from __future__ import annotations

import pytest

from .harness import Probe, Processes, free_port


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    setattr(item, f"rep_{report.when}", report)


@pytest.fixture
def procs(request, tmp_path):
    """Start processes with ``procs.start(name, exe, *args)``; all are stopped at the end, logs shown on failure."""
    p = Processes(tmp_path)
    yield p
    p.stop_all()
    rep = getattr(request.node, "rep_call", None)
    if rep is not None and rep.failed:
        print("\n" + p.dump())


@pytest.fixture
def port():
    return free_port()


@pytest.fixture
def probe_factory():
    made = []

    def make(port: int, site: str = "demo") -> Probe:
        probe = Probe(port, site)
        made.append(probe)
        return probe

    yield make
    for probe in made:
        probe.close()
