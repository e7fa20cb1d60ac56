"""fleet-web on a deployed site: its own credential (``[web]`` in the site file -> web.json5), a TLS router with
access control, and the real dispatcher, a cart and fleet-web serving a ride to a rider over HTTP.

What the web credential may do is exactly what fleet-web needs: the riders' queries and the full fleet status
(queue positions), ride events, the poses of the carts it follows and the dispatcher's presence; cart states, for
one, do not reach it, and the operators' keys are not its.
"""

from __future__ import annotations

import json
import shutil
import stat

import pytest
import zenoh

from dispatcher.web.cli import parser as web_parser
from dispatcher.web.rider import WebRider
from schemas import Keys, Location

from .harness import free_port, wait_until
from .test_deploy import exec_start, gen_certs, read_env, read_json5, render

SITE = "ridge-web"


@pytest.fixture(scope="module")
def site_files(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: deploy/gen-certs.sh needs it")
    tmp = tmp_path_factory.mktemp("web-deploy")
    gen_certs(tmp / "tls", "--san", "IP:127.0.0.1", "dispatcher", "kiosk", "web", "cart-01")
    port = free_port()
    site_file = tmp / "site.toml"
    site_file.write_text(f"""
[site]
name = "{SITE}"
[router]
listen = "127.0.0.1"
address = "127.0.0.1"
port = {port}
[carts]
ids = ["cart-01"]
[web]
[tls]
ca = "{tmp / 'tls' / 'ca.pem'}"
dir = "{tmp / 'tls'}"
[auth]
credentials = "{tmp / 'out' / 'credentials.txt'}"
""")
    assert render.main([str(site_file), "--out", str(tmp / "out")]) == 0
    return tmp, tmp / "out", port


def test_the_web_credential_and_unit_are_rendered(site_files):
    _, out, _ = site_files
    web = out / "web.json5"
    assert stat.S_IMODE(web.stat().st_mode) == 0o600
    cfg = read_json5(web)
    assert cfg["mode"] == "client" and cfg["transport"]["auth"]["usrpwd"]["user"] == "web"
    router = read_json5(out / "router.json5")["access_control"]
    mine = {rid for p in router["policies"] if "web" in p["subjects"] for rid in p["rules"]}  # its own and the riders'
    rules = {r["id"]: r for r in router["rules"] if r["id"] in mine}
    k = Keys(SITE)
    received = {key for r in rules.values() if r["flows"] == ["egress"] and "put" in r["messages"]
                for key in r["key_exprs"]}
    # ride events (with their history and heartbeats, protocol 1.2) and poses: no cart states, no orders
    assert received == {k.all_ride_events, k.all_ride_events_advanced, k.all_poses}, received
    assert not any("ingress" in r["flows"] and "put" in r["messages"] for r in rules.values())  # publishes nothing
    queried = {key for r in rules.values() if "ingress" in r["flows"] and "query" in r["messages"]
               for key in r["key_exprs"]}
    assert k.fleet_status in queried and k.ops not in queried  # queue positions, but no operators' commands
    assert "web:" in (out / "credentials.txt").read_text()
    env = read_env(out / "fairway.env")
    cmd = exec_start(out / "systemd" / "fleet-web.service", env)
    assert cmd[0] == "/opt/fairway/venv/bin/fleet-web"
    args = web_parser().parse_args(cmd[1:])
    assert (args.site, args.connect, args.zenoh_config, args.http) == (
        SITE, [env["FLEET_ROUTER"]], "/etc/fairway/web.json5", "127.0.0.1:8080")
    assert str(args.state) == "/var/lib/fairway-web/sessions.json"


def test_fleet_web_serves_a_ride_over_its_own_credential(procs, site_files):
    tmp, out, port = site_files
    endpoint = f"tls/127.0.0.1:{port}"
    procs.start("router", "fleet-router", "--zenoh-config", str(out / "router.json5")).wait_log("READY", 20)
    dispatcher = procs.start("dispatcher", "fleet-dispatcher", "--site", SITE, "--connect", endpoint,
                             "--zenoh-config", str(out / "dispatcher.json5"), "--db", str(tmp / "rides.sqlite"),
                             "--no-warmup", "--settle-s", "1", "--speedup", "20", "--boarding-s", "10",
                             "--alighting-s", "5")
    procs.start("cart-01", "fleet-cart", "--id", "cart-01", "--site", SITE, "--zenoh-config",
                str(out / "cart-cart-01.json5"), "--connect", endpoint, "--start", "halfway-hut", "--speedup", "20",
                "--wait")
    dispatcher.wait_log("READY", 60)
    http = free_port()
    web = procs.start("fleet-web", "fleet-web", "--site", SITE, "--connect", endpoint, "--zenoh-config",
                      str(out / "web.json5"), "--http", f"127.0.0.1:{http}", "--speedup", "20")
    web.wait_log("READY", 60)
    wait_until(lambda: "the dispatcher is present" in web.log_text(), 30, "fleet-web to see the dispatcher (its "
               "liveliness subscriber is allowed)")
    rider = WebRider(f"http://127.0.0.1:{http}")

    def ask():
        try:
            return rider.request(Location(place="clubhouse"), Location(place="tee-1"), request_id="deployed")
        except Exception:  # the cart may not be online yet: the ride would still be accepted, so retry is rare
            return None

    acc = wait_until(ask, 30, "the ride to be accepted through fleet-web", interval=0.5)
    views = []

    def pose_seen():
        views.append(rider.rides()[0])
        return views[-1]["pose"] is not None

    wait_until(pose_seen, 60, "the cart's pose to reach fleet-web (its pose subscriber is allowed)", interval=0.2)
    assert views[-1]["cart_id"] == "cart-01"
    wait_until(lambda: rider.rides()[0]["state"] == "completed", 120, "the ride to complete", interval=0.3)
    assert acc.ride_id == rider.rides()[0]["ride_id"]
    health = json.loads(rider.opener.open(f"http://127.0.0.1:{http}/healthz", timeout=10).read())
    assert health["counters"]["events"] >= 6 and health["counters"]["bad_messages"] == 0
    # the web credential does not receive cart states: 30 poses (3 s) come in, not one state (sent >= 1 Hz)
    cfg = read_json5(out / "web.json5")
    cfg["connect"]["endpoints"] = [endpoint]
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
    try:
        k = Keys(SITE)
        states, poses = [], []
        _s = session.declare_subscriber(k.all_states, lambda s: states.append(1))
        _p = session.declare_subscriber(k.pose("cart-01"), lambda s: poses.append(1))
        wait_until(lambda: len(poses) >= 30, 20, "30 poses of cart-01 on the web credential")
        assert states == [], "cart states reached the web credential"
    finally:
        session.close()
