"""Fixtures for multi-process tests: processes in their own groups, logs dumped on failure, a Zenoh probe."""

from __future__ import annotations

import pytest

from .harness import Probe, Processes, free_port


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Compile (or load) the planner's numba kernels once, in this process, before any child starts: on a clean
    clone the cache is empty, and a dispatcher compiling on its first ride would miss the clients' deadlines.
    The children then load the kernels from the same on-disk cache."""
    from dispatcher.core import Config, Dispatcher
    from dispatcher.routes import RoutePlanner
    from planner import load_course

    course = load_course("default")
    planner = RoutePlanner(course)
    core = Dispatcher(Config(settle_s=0.0), planner, now=0.0)
    grid = planner.grid
    planner.plan(grid.cell_of("clubhouse"), grid.cell_of("tee-7"))
    planner.travel_times_to(grid.cell_of("tee-1"), [grid.cell_of("parking")])
    core.traffic.plan("warm", planner.plan(grid.cell_of("tee-1"), grid.cell_of("green-1")).waypoints, [], 0.0)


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
