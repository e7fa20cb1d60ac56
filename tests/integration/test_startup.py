"""Start-up of a restarted dispatcher: it answers at once and plans once its planner tables are ready."""

from __future__ import annotations

import time

import schemas

from .harness import Site, wait_until


def test_a_dispatcher_restarted_on_its_journal_answers_within_the_riders_deadline(procs, port, tmp_path,
                                                                                  probe_factory):
    site = Site(procs, port, tmp_path, probe_factory)
    first = site.dispatcher()
    site.cart("cart-01", "clubhouse")
    site.wait_online(1)
    before = site.request("clubhouse", "tee-3", "restart-1").ride_id
    wait_until(lambda: site.states(before)[-1:] in (["to_pickup"], ["boarding"], ["to_dropoff"]), 60,
               "the first ride to be under way")
    first.kill()
    # The restart has everything to build: a full warm-up (8 landmarks, the block graph, travel times to every
    # place) and an empty table cache of its own. It must answer riders while it builds them.
    second = procs.start("dispatcher-2", "fleet-dispatcher", "--site", "demo", "--listen", site.endpoint, "--db",
                         str(site.db), "--speedup", site.speedup, "--settle-s", "1.5", "--boarding-s", "10",
                         "--alighting-s", "5", "--cache-dir", str(tmp_path / "empty-cache"))
    answers: list[tuple[float, str]] = []

    def answered() -> bool:  # a rider's query with the rider client's deadline (5 s), retried until answered
        try:
            site.client.fleet()
        except Exception:
            return False
        answers.append((time.monotonic(), second.log_text()))
        return True

    wait_until(answered, 60, "the restarted dispatcher to answer a query")
    assert "planner ready" not in answers[0][1], "it answered only once its planner was ready"
    ride = site.request("parking", "tee-5", "restart-2")  # asked for while the planner still gets ready
    assert isinstance(ride, schemas.RideAccepted)
    wait_until(lambda: "planner ready" in second.log_text(), 120, "the planner to be ready")
    log = second.log_text()
    # The port opened before the planner's code was loaded (it plans from then on), and that before its tables.
    assert log.index("serving site demo") < log.index("planning from") < log.index("planner ready")
    wait_until(lambda: site.ended(before, ride.ride_id), 300, "both rides to end")
    assert site.states(before)[-1] == "completed" and site.states(ride.ride_id)[-1] == "completed"
    assert [s for s in site.states(ride.ride_id) if s in ("queued", "assigned")] == ["queued", "assigned"]
