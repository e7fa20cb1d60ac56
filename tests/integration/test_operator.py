"""What the operator sees and reads, through the real commands: the live view as a viewer receives it, and a
clear message and exit status for every bad input found by trying the commands as a newcomer would.

The live view is read the way a viewer reads it: ``fleet-view --save`` connects to the dispatcher's gRPC server
(after the carts came online: a late viewer), and what it received is read back with rerun's own reader.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from .harness import Processes, Site, free_port, wait_until

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]


def run(*args: str, timeout: float = 60.0, env: dict | None = None) -> subprocess.CompletedProcess:
    """A fairway command as a person types it (stdin closed), its output and exit status."""
    exe = BIN / args[0]
    return subprocess.run([str(exe), *args[1:]], capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL, env=env or dict(os.environ, CI="1"))


def says(out: subprocess.CompletedProcess, *parts: str) -> str:
    """The command's stderr+stdout; fails unless it contains every part and no traceback or Rust source path."""
    text = out.stdout + out.stderr
    for part in parts:
        assert part in text, (part, text)
    assert "Traceback" not in text, text
    assert not re.search(r"\.rs:\d+", text), f"a Rust source path in the message: {text}"
    return text


# --- without a dispatcher ------------------------------------------------------------------------------------
@pytest.mark.parametrize(("args", "status", "parts"), [
    (("fleet-ride", "--timeout", "-1", "fleet"), 2, ("--timeout", "must be a number of seconds above 0")),
    (("fleet-ride", "--timeout", "nan", "fleet"), 2, ("--timeout", "must be a number of seconds above 0")),
    (("fleet-ride", "request", "--from", "geo:abc", "--to", "tee-1"), 2, ("--from", "geo:LAT,LON", "degrees")),
    (("fleet-ride", "request", "--from", "geo:51.5", "--to", "tee-1"), 2, ("--from", "two numbers", "geo:LAT,LON")),
    (("fleet-ride", "request", "--from", "clubhouse", "--to", "1,2,3"), 2, ("--to", "has 3 numbers", "x,y")),
    (("fleet-ride", "request", "--from", "geo:95,6", "--to", "tee-1"), 2, ("latitude 95", "-90..90")),
    (("fleet-ride", "request", "--from", "a", "--to", "b", "--passengers", "12"), 2, ("1 to 8 passengers",)),
], ids=["timeout-negative", "timeout-nan", "geo-not-a-number", "geo-one-number", "three-numbers", "latitude",
        "passengers"])
def test_bad_rider_input_is_refused_before_anything_is_sent(args, status, parts):
    out = run(*args)
    says(out, *parts)
    assert out.returncode == status, out.stderr


def test_no_dispatcher_says_what_to_start_without_a_wait_option_or_rust_paths():
    port = free_port()
    out = run("fleet-ride", "--connect", f"tcp/127.0.0.1:{port}", "fleet")
    text = says(out, f"tcp/127.0.0.1:{port}", "Start fleet-dispatcher", "--connect")
    assert "--wait" not in text  # fleet-ride has no such option (request --wait means something else)
    assert out.returncode == 3


def test_a_cart_that_cannot_reach_its_router_shows_no_rust_paths():
    out = run("fleet-cart", "--id", "cart-01", "--connect", f"tcp/127.0.0.1:{free_port()}", "--start", "clubhouse")
    says(out, "cannot reach the site router", "--wait")
    assert out.returncode == 3


def test_an_unreadable_zenoh_config_is_named_without_rust_paths(tmp_path):
    bad = tmp_path / "kiosk.json5"
    bad.write_text("{ mode: 'client', connect: { endpoints: [ }")
    out = run("fleet-ride", "--zenoh-config", str(bad), "fleet")
    says(out, str(bad), "not a Zenoh config")
    assert out.returncode == 3


def test_an_unknown_start_place_lists_the_places_instead_of_suggesting_chargers():
    out = run("fleet-cart", "--id", "cart-01", "--start", "nowhere")
    text = says(out, "no place 'nowhere'", "clubhouse", "tee-1 … tee-9")
    assert "did you mean" not in text
    assert out.returncode == 2
    out = run("fleet-cart", "--id", "cart-01", "--start", "clubhous")
    says(out, "did you mean clubhouse")
    assert out.returncode == 2


def test_a_negative_start_point_is_read_as_a_point_not_an_option():
    out = run("fleet-cart", "--id", "cart-01", "--start", "-10,-10")
    says(out, "'-10,-10' is outside the course")
    assert out.returncode == 2


@pytest.mark.parametrize("command", ["fleet-demo", "fleet-ride", "fleet-cart", "fleet-dispatcher", "fleet-view"])
def test_every_option_has_help_text(command):
    out = run(command, "--help")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    checked = 0
    for i, line in enumerate(lines):
        m = re.match(r"^\s{2}(--?[\w-]+)", line)
        if not m:
            continue
        # the help follows on the same line (after two spaces) or on the next, more indented line
        same = re.search(r"\S\s{2,}\S", line.strip())
        nxt = lines[i + 1] if i + 1 < len(lines) else ""
        checked += 1
        assert same or (nxt.startswith(" " * 8) and nxt.strip()), f"{command} {m.group(1)} has no help: {line!r}"
    assert checked >= 3, out.stdout


def test_the_live_view_refuses_a_port_in_use_and_any_address_but_loopback(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        out = run("fleet-dispatcher", "--listen", f"tcp/127.0.0.1:{free_port()}", "--db", str(tmp_path / "r.sqlite"),
                  "--no-warmup", "--rerun-grpc", f"127.0.0.1:{taken}")
        says(out, f"port {taken}", "already in use", "pick another port")
        assert out.returncode == 2
    out = run("fleet-dispatcher", "--db", str(tmp_path / "r.sqlite"), "--no-warmup", "--rerun-grpc", "[::]:9876")
    says(out, "127.0.0.1:PORT", "SSH")
    assert out.returncode == 2


# --- with a dispatcher ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A dispatcher with its live view on, one cart at the clubhouse; shared by the tests below."""
    from .harness import Probe

    tmp = tmp_path_factory.mktemp("operator")
    procs = Processes(tmp)
    probes = []

    def probe_factory(port):
        probes.append(Probe(port))
        return probes[-1]

    s = Site(procs, free_port(), tmp, probe_factory)
    s.grpc = free_port()
    try:
        s.disp = s.dispatcher("dispatcher", "--rerun-grpc", f"127.0.0.1:{s.grpc}")
        s.cart("cart-01", "clubhouse")
        s.wait_online(1)
        yield s
    finally:
        procs.stop_all()
        for p in probes:
            p.close()


def ride(site, *args: str) -> subprocess.CompletedProcess:
    return run("fleet-ride", "--connect", site.endpoint, "--timeout", "10", *args)


def test_place_names_are_matched_without_regard_to_case_or_spaces(site):
    for i, name in enumerate(("Tee 7", "TEE-7", "tee_7")):
        out = ride(site, "request", "--from", name, "--to", "clubhouse", "--request-id", f"case-{i}")
        says(out, "accepted")
        assert out.returncode == 0


def test_points_outside_or_off_the_course_are_refused_saying_where_a_cart_can_go(site):
    out = ride(site, "request", "--from", "-10,-10", "--to", "tee-1")
    says(out, "(-10.0, -10.0) m is outside the course", "(0, 0)", "(1000, 720)")
    assert out.returncode == 1
    out = ride(site, "request", "--from", "0,0", "--to", "tee-1")
    says(out, "(0.0, 0.0) m is out of bounds", "the nearest point a cart can reach is (5.5, 5.5) m")
    assert out.returncode == 1


def test_a_point_on_a_green_is_moved_and_the_rider_is_told_where(site):
    from planner import load_course

    course = load_course("default")
    grid = course.planning_grid()
    green = next(t.id for t in course.terrains if t.name == "green")
    for r, c in zip(*(course.terrain == green).nonzero(), strict=True):
        x, y = course.cell_to_xy(r, c)
        sx, sy = course.cell_to_xy(*grid.snap_xy(x, y))
        if 4.0 < ((sx - x) ** 2 + (sy - y) ** 2) ** 0.5 < 20.0:
            break
    out = ride(site, "request", "--from", f"{x},{y}", "--to", "clubhouse", "--rider", "Moreau")
    says(out, "accepted", "not on ground a cart can reach", f"the cart stops at ({sx:.1f}, {sy:.1f}) m")
    assert out.returncode == 0


def test_the_rider_is_shown_wherever_the_ride_is_and_the_fleet_says_where_carts_are(site):
    out = ride(site, "request", "--from", "parking", "--to", "tee-1", "--rider", "Nakamura")
    text = says(out, "Nakamura", "parking → tee-1")
    ride_id = re.search(r"(ride-\d+) Nakamura parking → tee-1: accepted", text).group(1)
    says(ride(site, "status", ride_id), "Nakamura", "parking → tee-1")
    wait_until(lambda: "Nakamura" in ride(site, "status").stdout, 30, "the open rides to list the rider")
    fleet = ride(site, "fleet", "--operator")  # the table of carts (a rider sees counts only)
    says(fleet, "cart-01")
    assert re.search(r"(at|m from) [a-z]+(-\d)?", fleet.stdout), fleet.stdout
    assert "counters (docs/protocol.md" in fleet.stdout


def test_a_second_cart_process_with_an_id_already_online_is_refused(site):
    out = run("fleet-cart", "--id", "cart-01", "--site", "demo", "--connect", site.endpoint, "--start", "parking",
              "--speedup", site.speedup, timeout=120)
    says(out, "cart-01 is already online on site demo", "Stop the other one first, or give this cart another --id")
    assert out.returncode == 4
    assert next(c for c in site.client.fleet().carts if c.cart_id == "cart-01").online


def test_a_second_holder_of_a_carts_token_going_away_does_not_lose_the_cart(site):
    """Two processes holding one cart's token (started at the same moment, both past the start-up check): when
    the second withdraws it, the cart, whose agent still holds it, stays online."""
    twin = site.probe.session.liveliness().declare_token(site.probe.keys.cart_alive("cart-01"))
    time.sleep(1.0)
    twin.undeclare()
    time.sleep(3.0)  # a lost cart is handled one second after its token goes
    assert next(c for c in site.client.fleet().carts if c.cart_id == "cart-01").online
    assert "cart-01 went offline" not in site.disp.log_text()


def test_a_viewer_connecting_live_gets_the_layout_and_sees_the_carts_without_analytics(site, tmp_path):
    """The README's viewer command, run as a person would (no CI variable): it saves what it receives; the
    dispatcher has been up a while (a late viewer). Its layout is the dispatcher's, its course view holds the carts,
    and rerun's analytics stay off: switched off in the config it reads, nothing queued, no welcome text."""
    xdg, data = tmp_path / "xdg", tmp_path / "data"
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "FORCE_RERUN_ANALYTICS")}
    env.update(XDG_CONFIG_HOME=str(xdg), XDG_DATA_HOME=str(data), HOME=str(tmp_path))
    seen = tmp_path / "seen.rrd"
    viewer = subprocess.Popen([str(BIN / "fleet-view"), "--save", str(seen), f"127.0.0.1:{site.grpc}"], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True,
                              start_new_session=True)
    try:
        wait_until(lambda: seen.exists() and seen.stat().st_size > 200_000, 60, "the viewer to receive the course")
        time.sleep(2.0)
    finally:
        viewer.send_signal(2)  # Ctrl-C: the viewer writes what it has and exits
        try:
            output, _ = viewer.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(viewer.pid, 9)
            output, _ = viewer.communicate()
    assert "Welcome to Rerun" not in output, output
    assert json.loads((xdg / "rerun" / "analytics.json").read_text())["analytics_enabled"] is False
    queued = [p for p in (data / "rerun" / "analytics").rglob("*") if p.is_file()]
    assert not queued, f"analytics events were queued: {queued}"
    assert re.search(r"(0\.0\.0\.0|\[::\]):\d+", output) is None, f"the viewer listens on every interface: {output}"

    from rerun.error_utils import RerunWarning

    from tests.unit.test_viz import course_view, matches, rows

    warnings.simplefilter("ignore", RerunWarning)  # a stream saved on Ctrl-C has no footer (a valid .rrd still)
    exprs = course_view(seen)
    assert any(matches(e, "/fleet/carts") for e in exprs) and any(matches(e, "/map") for e in exprs)
    labels = [label for r in rows(seen, "/fleet/carts") for label in r.get("Points2D:labels") or []]
    assert any("cart-01" in label for label in labels), labels[:5]
    assert rows(seen, "/map") or rows(seen, "/legend"), "the static map and legend reach a late viewer"


def test_the_readme_and_make_demo_print_the_private_viewer_command():
    readme = (ROOT / "README.md").read_text()
    makefile = (ROOT / "Makefile").read_text()
    for text in (readme, makefile):
        assert "fleet-view" in text
    assert "rerun demo.rrd" not in readme and "bin/rerun demo.rrd" not in makefile
    for line in re.findall(r"^.*\brerun (?:--|rerun\+|\S+\.rrd).*$", readme, flags=re.M):
        assert "--bind 127.0.0.1" in line and "CI=1" in line, line
