"""The deployment kit: certificates from deploy/gen-certs.sh, configs from deploy/render.py, a TLS router.

A real ``fleet-router`` runs on the rendered ``router.json5`` (TLS, mutual TLS, user/password, access control,
default deny) on 127.0.0.1. Then one Zenoh session per rendered client config (the dispatcher, each cart, the
kiosk) checks that the protocol's traffic flows and that everything else is refused; finally the real
``fleet-dispatcher``, ``fleet-cart`` and ``fleet-ride`` run over the rendered configs and serve a ride.
tests/integration/test_identity.py attacks the same configs (squatting, other riders' rides, revocation).

Refused traffic is checked without sleeping: the forbidden message is sent *before* an allowed one from the same
session, and that later message (or a reply caused by it) is awaited. The router handles each link's messages
in order and Zenoh delivers them in order, so anything the forbidden message could have caused would have
arrived first. A refused query simply gets no answer before its timeout; only where a session has nothing it
may send at all (a wrong identity) is the absence of its messages awaited with a deadline.
"""

from __future__ import annotations

import contextlib
import importlib.util
import itertools
import json
import re
import shlex
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh

import schemas
from cart_agent.cli import load_settings as cart_settings
from dispatcher.cli import parser as dispatcher_parser
from dispatcher.launch import BIN, child_env

from .harness import free_port, wait_until

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
SITE = "ridge-test"
CARTS = ["cart-01", "cart-02", "cart-03"]  # cart-03 has credentials but never connects (spoof target)
KIOSKS = ["kiosk-1", "kiosk-2"]
OPERATORS = ["ops-1"]
BLOCK = zenoh.CongestionControl.BLOCK  # a dropped message must never pass for a refused one


def load_render():
    spec = importlib.util.spec_from_file_location("fairway_deploy_render", DEPLOY / "render.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


render = load_render()


def gen_certs(directory: Path, *args: str) -> None:
    run = subprocess.run(["bash", str(DEPLOY / "gen-certs.sh"), str(directory), *args], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    """The site's certificates, and a rogue CA's certificate for cart-01."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: deploy/gen-certs.sh needs it")
    base = tmp_path_factory.mktemp("certs")
    gen_certs(base / "tls", "--site", SITE, "--san", "IP:127.0.0.1", "--san", "DNS:localhost", "dispatcher", *KIOSKS,
              "kiosk-3", *OPERATORS, *CARTS)
    gen_certs(base / "rogue", "--site", SITE, "--san", "IP:127.0.0.1", "cart-01")
    return base


def render_site(tmp: Path, certs: Path, port: int, kiosks=KIOSKS, operators=OPERATORS, carts=CARTS) -> Path:
    """Write a site file for ``port`` and render it into ``tmp/out`` (again: the passwords are kept)."""
    tmp.mkdir(parents=True, exist_ok=True)
    site_file = tmp / "site.toml"
    site_file.write_text(f"""
[site]
name = "{SITE}"
[router]
listen = "127.0.0.1"
address = "127.0.0.1"
port = {port}
[dispatcher]
id = "dispatcher"
[carts]
ids = {json.dumps(list(carts))}
[kiosks]
ids = {json.dumps(list(kiosks))}
[operators]
ids = {json.dumps(list(operators))}
[tls]
ca = "{certs / 'tls' / 'ca.pem'}"
dir = "{certs / 'tls'}"
[auth]
credentials = "{tmp / 'out' / 'credentials.txt'}"
""")
    assert render.main([str(site_file), "--out", str(tmp / "out")]) == 0
    return tmp / "out"


def read_json5(path: Path) -> dict:
    """The rendered files are JSON after their // header lines."""
    return json.loads("\n".join(ln for ln in path.read_text().splitlines() if not ln.startswith("//")))


def open_with(cfg: dict) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


class Rec:
    """Records (key, kind, payload) of samples, thread-safe."""

    def __init__(self):
        self.lock = threading.Lock()
        self.items: list[tuple[str, str, str]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        kind = "DELETE" if sample.kind == zenoh.SampleKind.DELETE else "PUT"
        with self.lock:
            self.items.append((str(sample.key_expr), kind, sample.payload.to_bytes().decode(errors="replace")))

    def payloads(self) -> list[str]:
        with self.lock:
            return [p for _, _, p in self.items]

    def seen(self, kind: str = "PUT") -> list[str]:
        with self.lock:
            return [k for k, kd, _ in self.items if kd == kind]

    def has(self, *texts: str) -> bool:
        """Whether any payload is one of ``texts`` (or ``text#n``, as ``deliver`` sends them)."""
        return any(p.split("#")[0] in texts for p in self.payloads())


def test_rendered_configs_match_the_protocol(certs, tmp_path):
    """Static: keys as schemas/keys.py builds them, default deny, TLS only, subjects by user AND certificate."""
    port = free_port()
    out = render_site(tmp_path, certs, port)
    mine, theirs = render.Keys(SITE), schemas.Keys(SITE)
    for name in ("ride_request", "ride_cancel", "ride_status", "fleet_status", "fleet_summary", "ops",
                 "all_ride_events", "all_ride_events_advanced", "all_orders", "all_poses", "all_states",
                 "all_carts_alive", "dispatcher_alive", "dispatcher_clash"):
        assert getattr(mine, name) == getattr(theirs, name), name
    for fn in ("order", "pose", "state", "cart_alive"):
        assert getattr(mine, fn)("cart-01") == getattr(theirs, fn)("cart-01"), fn
    router = read_json5(out / "router.json5")
    assert router["listen"]["endpoints"] == [f"tls/127.0.0.1:{port}"]
    assert router["transport"]["link"]["protocols"] == ["tls"]
    assert router["transport"]["link"]["tls"]["enable_mtls"] is True
    acl = router["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    everyone = ["dispatcher", *CARTS, *KIOSKS, *OPERATORS]
    assert {s["id"]: (s["usernames"], s["cert_common_names"]) for s in acl["subjects"]} == {
        i: ([i], [i]) for i in everyone}
    assert all(r["permission"] == "allow" for r in acl["rules"])
    keys = {k for r in acl["rules"] for k in r["key_exprs"]}
    # wildcards only where a whole family of keys is meant: the operators' keys, and Zenoh's @adv suffix
    assert all(k.startswith(f"fairway/{SITE}/") and ("**" not in k or k.endswith(("/api/ops/**", "/event/@adv/**")))
               for k in keys), sorted(keys)
    rules = {r["id"]: r for r in acl["rules"]}
    policy = {p["id"]: p for p in acl["policies"]}
    assert policy["policy-riders"]["subjects"] == [*KIOSKS, *OPERATORS]
    rider_queries = {k for rid in policy["policy-riders"]["rules"] for k in rules[rid]["key_exprs"]
                     if "query" in rules[rid]["messages"]}
    assert schemas.Keys(SITE).fleet_status not in rider_queries and not any("/api/ops/" in k for k in rider_queries)
    assert policy["policy-operators"]["subjects"] == OPERATORS
    users = dict(line.split(":", 1) for line in (out / "credentials.txt").read_text().splitlines())
    assert sorted(users) == sorted(everyone)
    for name, ident in [("dispatcher.json5", "dispatcher"), *((f"kiosk-{i}.json5", i) for i in KIOSKS),
                        *((f"operator-{i}.json5", i) for i in OPERATORS), *((f"cart-{c}.json5", c) for c in CARTS)]:
        cfg = read_json5(out / name)
        assert cfg["transport"]["auth"]["usrpwd"] == {"user": ident, "password": users[ident]}
        assert cfg["transport"]["link"]["tls"]["connect_certificate"].endswith(f"/{ident}.pem")
        assert (out / name).stat().st_mode & 0o077 == 0, f"{name} holds a password: mode 600"
    # rendering again keeps the passwords; --new-password replaces one
    assert render.main([str(tmp_path / "site.toml"), "--out", str(out), "--new-password", "cart-02"]) == 0
    again = dict(line.split(":", 1) for line in (out / "credentials.txt").read_text().splitlines())
    assert again["cart-01"] == users["cart-01"] and again["cart-02"] != users["cart-02"]
    # a kiosk removed from the site loses its file and its password; the other kiosk's file is left as it was
    kept = (out / "kiosk-kiosk-1.json5").read_bytes()
    render_site(tmp_path, certs, port, kiosks=["kiosk-1"])
    assert not (out / "kiosk-kiosk-2.json5").exists() and (out / "kiosk-kiosk-1.json5").read_bytes() == kept
    assert "kiosk-2" not in dict(line.split(":", 1) for line in (out / "credentials.txt").read_text().splitlines())
    # the example site file renders to configs Zenoh accepts
    assert render.main([str(DEPLOY / "site.example.toml"), "--out", str(tmp_path / "example")]) == 0
    for f in sorted((tmp_path / "example").glob("*.json5")):
        zenoh.Config.from_file(str(f))
    assert (tmp_path / "example" / "systemd" / "fleet-cart@.service").is_file()


def read_env(path: Path) -> dict[str, str]:
    """A systemd EnvironmentFile (KEY=VALUE, optionally double-quoted)."""
    env = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            key, _, value = line.partition("=")
            env[key] = json.loads(value) if value.startswith('"') else value
    return env


def exec_start(unit: Path, env: dict[str, str], instance: str = "") -> list[str]:
    """The unit's ExecStart as systemd expands it: %i %S %C, ${VAR} inside a word, $VAR split into words."""
    text = unit.read_text().replace("\\\n", " ")
    line = next(ln for ln in text.splitlines() if ln.startswith("ExecStart="))[len("ExecStart="):]
    line = line.replace("%i", instance).replace("%S", "/var/lib").replace("%C", "/var/cache")
    words: list[str] = []
    for word in shlex.split(line):
        if re.fullmatch(r"\$[A-Za-z_]+", word):
            words += env.get(word[1:], "").split()
        else:
            words.append(re.sub(r"\$\{([A-Za-z_]+)\}", lambda m: env[m.group(1)], word))
    return words


def test_systemd_units_run_the_clis_on_the_rendered_files(certs, tmp_path):
    """The units' command lines (with fairway.env) are accepted by the CLIs and name the files render.py writes."""
    out = render_site(tmp_path, certs, free_port())
    env = read_env(out / "fairway.env")
    assert env["FLEET_SITE"] == SITE and env["FLEET_ROUTER"].startswith("tls/127.0.0.1:")
    units = out / "systemd"
    conf = "/etc/fairway"  # the site file in render_site keeps the default install paths
    router = exec_start(units / "fleet-router.service", env)
    assert router == ["/opt/fairway/venv/bin/fleet-router", "--zenoh-config", f"{conf}/router.json5"]
    disp = exec_start(units / "fleet-dispatcher.service", env)
    assert disp[0] == "/opt/fairway/venv/bin/fleet-dispatcher"
    args = dispatcher_parser().parse_args(disp[1:])
    assert (args.site, args.id, args.connect) == (SITE, "dispatcher", [env["FLEET_ROUTER"]])
    assert args.zenoh_config == f"{conf}/dispatcher.json5" and args.db == "/var/lib/fairway/rides.sqlite"
    cart = exec_start(units / "fleet-cart@.service", env, instance="cart-02")
    assert cart[0] == "/opt/fairway/venv/bin/fleet-cart"
    settings = cart_settings(cart[1:])
    assert (settings["id"], settings["site"], settings["connect"], settings["wait"]) == (
        "cart-02", SITE, [env["FLEET_ROUTER"]], True)
    assert settings["zenoh_config"] == f"{conf}/cart-cart-02.json5" and (out / "cart-cart-02.json5").is_file()
    for unit in units.glob("*.service"):
        text = unit.read_text()
        for line in ("Restart=always", "User=fairway", "NoNewPrivileges=yes", "ProtectSystem=strict",
                     "EnvironmentFile=/etc/fairway/fairway.env"):
            assert line in text.splitlines(), (unit.name, line)
        assert re.search(r"^StartLimitBurst=\d+$", text, re.M) and re.search(r"^RestartSec=\d+$", text, re.M)
    assert "StateDirectory=fairway" in (units / "fleet-dispatcher.service").read_text()


def test_access_control_lets_only_the_protocol_through(procs, certs, tmp_path):
    port = free_port()
    out = render_site(tmp_path, certs, port)
    router = procs.start("router", "fleet-router", "--zenoh-config", str(out / "router.json5"))
    router.wait_log("READY", 20)
    k = schemas.Keys(SITE)
    names = ("dispatcher", "kiosk-kiosk-1", "operator-ops-1", *(f"cart-{c}" for c in CARTS))
    cfg = {name: read_json5(out / f"{name}.json5") for name in names}
    with contextlib.ExitStack() as stack:
        def session(name: str) -> zenoh.Session:
            c = json.loads(json.dumps(cfg[name]))
            c["connect"]["timeout_ms"] = 10_000  # a config the router refuses fails the test instead of hanging
            s = open_with(c)
            stack.callback(s.close)
            return s

        disp, kiosk, kiosk_rx = session("dispatcher"), session("kiosk-kiosk-1"), session("kiosk-kiosk-1")
        ops = session("operator-ops-1")
        c1, c1rx, c2 = session("cart-cart-01"), session("cart-cart-01"), session("cart-cart-02")

        # receivers, each in its own session (a session hands what it receives to all its matching subscribers)
        poses, states, alive = Rec(), Rec(), Rec()
        c1_orders, c1_peek, c1_dispatcher = Rec(), Rec(), Rec()
        c2_orders, c2_wild, c2_spy, events, kiosk_poses = Rec(), Rec(), Rec(), Rec(), Rec()
        held = [  # every declared entity is kept referenced until the sessions close
            disp.declare_subscriber(k.all_poses, poses),
            disp.declare_subscriber(k.all_states, states),
            disp.liveliness().declare_subscriber(k.all_carts_alive, alive, history=True),
            c1rx.declare_subscriber(k.order("cart-01"), c1_orders),
            c1rx.declare_subscriber(k.order("cart-02"), c1_peek),  # another cart's orders: must be refused
            c1rx.liveliness().declare_subscriber(k.dispatcher_alive, c1_dispatcher),
            c2.declare_subscriber(k.order("cart-02"), c2_orders),
            c2.declare_subscriber(k.all_orders, c2_wild),  # wider than allowed: gets nothing beyond cart-02's own
            c2.declare_subscriber(k.pose("cart-01"), c2_spy),  # another cart's telemetry: refused
            kiosk_rx.declare_subscriber(k.all_poses, kiosk_poses),  # telemetry is not for kiosks
            kiosk_rx.declare_subscriber(k.all_ride_events, events),
        ]

        def deliver(sender: zenoh.Session, key: str, rec: Rec, tag: str) -> None:
            """Put on ``key`` (again each poll, until the route exists) until ``rec`` got it."""
            n = itertools.count()
            wait_until(lambda: (sender.put(key, f"{tag}#{next(n)}", congestion_control=BLOCK), rec.has(tag))[1],
                       10, f"{tag!r} on {key}", interval=0.1)

        # --- allowed: each cart's own telemetry reaches the dispatcher, its orders reach it -----------------
        deliver(c1, k.pose("cart-01"), poses, "c1-pose")
        deliver(c1, k.state("cart-01"), states, "c1-state")
        deliver(c2, k.pose("cart-02"), poses, "c2-pose")
        deliver(disp, k.order("cart-01"), c1_orders, "order-1")
        deliver(disp, k.order("cart-02"), c2_orders, "order-2")

        # --- cart-01 may not speak for cart-02, nor give orders, nor publish ride events ------------------------
        for key, text in ((k.pose("cart-02"), "spoof-pose"), (k.state("cart-02"), "spoof-state"),
                          (k.order("cart-01"), "forged-order"), (k.order("cart-02"), "forged-order"),
                          (k.ride_event("r-1"), "forged-event")):
            c1.put(key, text, congestion_control=BLOCK)
        deliver(c1, k.pose("cart-01"), poses, "c1-after-spoof")  # sent after them on the same link
        assert not poses.has("spoof-pose") and not states.has("spoof-state"), (poses.items, states.items)
        # the dispatcher saw c1-after-spoof, so cart-01's forged messages were routed (or refused) before these
        disp.put(k.order("cart-02"), "order-2-after", congestion_control=BLOCK)
        disp.put(k.order("cart-01"), "order-1-after", congestion_control=BLOCK)
        disp.put(k.order("cart-02"), "order-2-final", congestion_control=BLOCK)
        disp.put(k.ride_event("r-1"), "event-after", congestion_control=BLOCK)
        wait_until(lambda: c1_orders.has("order-1-after") and c2_orders.has("order-2-final")
                   and events.has("event-after"), 10, "the dispatcher's later orders and event")
        assert not c1_orders.has("forged-order"), c1_orders.items
        assert not c2_orders.has("forged-order"), c2_orders.items
        assert not events.has("forged-event"), events.items
        assert c1_peek.items == [], "cart-01 could read cart-02's orders"
        assert all(key == k.order("cart-02") for key in c2_wild.seen()), "cart-02 received cart-01's orders"
        assert not c2_orders.has("order-1", "order-1-after"), c2_orders.items
        assert c2_spy.items == [] and kiosk_poses.items == [], "cart telemetry reached another cart or the kiosk"

        # --- queries: only the dispatcher answers; the kiosk may ask the riders' keys, the operator every key ------
        def answer(text: str):
            def cb(query: zenoh.Query) -> None:
                with query:
                    query.reply(query.key_expr, text)
            return cb

        held += [disp.declare_queryable(k.fleet_summary, answer("fleet-from-dispatcher")),
                 disp.declare_queryable(k.fleet_status, answer("status-from-dispatcher")),
                 disp.declare_queryable(k.ops_ride_cancel, answer("ops-from-dispatcher")),
                 disp.declare_queryable(k.ops_command, answer("command-from-dispatcher")),
                 disp.declare_queryable(k.ride_request, answer("ride-from-dispatcher")),
                 c1.declare_queryable(k.ride_request, answer("ride-from-cart"))]  # a cart posing as the dispatcher
        deliver(c1, k.pose("cart-01"), poses, "c1-after-queryable")  # its declaration was handled before this

        def ask(s: zenoh.Session, key: str, timeout: float = 5.0, **kw) -> list[str]:
            """Every answer (no consolidation: it would keep only one reply per key)."""
            return [r.ok.payload.to_bytes().decode() for r in s.get(key, timeout=timeout, **kw,
                                                                     consolidation=zenoh.ConsolidationMode.NONE)
                    if r.ok is not None]

        wait_until(lambda: ask(kiosk, k.fleet_summary, 2.0) == ["fleet-from-dispatcher"], 10, "the kiosk's query")
        wait_until(lambda: ask(ops, k.fleet_status, 2.0) == ["status-from-dispatcher"], 10, "the operator's query")
        assert ask(ops, k.ops_ride_cancel) == ["ops-from-dispatcher"] and ask(ops, k.fleet_summary)
        assert ask(ops, k.ops_command) == ["command-from-dispatcher"]  # fleet-ops: out of service, recall, areas
        # a kiosk may not see every cart nor use the operators' keys (the dispatcher answers the operator above)
        assert ask(kiosk, k.fleet_status, 1.0) == [] and ask(kiosk, k.ops_ride_cancel, 1.0) == []
        assert ask(kiosk, k.ops_command, 1.0) == [], "a kiosk could give the operators' commands"
        assert ask(kiosk, k.ride_request, target=zenoh.QueryTarget.ALL) == ["ride-from-dispatcher"], \
            "a cart could answer api queries"
        # the kiosk may not publish anything: its puts come before its query on its link, the query's reply
        # comes after the dispatcher session handled it
        kiosk.put(k.pose("cart-01"), "kiosk-pose", congestion_control=BLOCK)
        kiosk.put(k.order("cart-01"), "kiosk-order", congestion_control=BLOCK)
        kiosk.put(k.ride_event("r-1"), "kiosk-event", congestion_control=BLOCK)
        held.append(kiosk.declare_queryable(k.fleet_summary, answer("fleet-from-kiosk")))
        assert ask(kiosk, k.fleet_summary, allowed_destination=zenoh.Locality.REMOTE) == ["fleet-from-dispatcher"]
        assert ask(kiosk_rx, k.fleet_summary, target=zenoh.QueryTarget.ALL) == ["fleet-from-dispatcher"], \
            "a kiosk could answer api queries"
        assert not poses.has("kiosk-pose"), poses.items
        disp.put(k.order("cart-01"), "order-1-after-kiosk", congestion_control=BLOCK)
        disp.put(k.ride_event("r-1"), "event-after-kiosk", congestion_control=BLOCK)
        wait_until(lambda: c1_orders.has("order-1-after-kiosk") and events.has("event-after-kiosk"), 10,
                   "the dispatcher's order and event after the kiosk's puts")
        assert not c1_orders.has("kiosk-order") and not events.has("kiosk-event"), (c1_orders.items, events.items)
        assert ask(c1rx, k.fleet_summary, timeout=1.0) == [], "a cart could query the dispatcher's api"

        # --- liveliness: each cart only its own token; only the dispatcher announces dispatcher/alive ----------
        held += [c1.liveliness().declare_token(k.cart_alive("cart-03")),  # spoof: cart-03 is not connected
                 c1.liveliness().declare_token(k.cart_alive("cart-01")),
                 c2.liveliness().declare_token(k.dispatcher_alive),  # spoof
                 c2.liveliness().declare_token(k.cart_alive("cart-02"))]  # a dropped token is undeclared
        wait_until(lambda: {k.cart_alive("cart-01"), k.cart_alive("cart-02")} <= set(alive.seen()), 10,
                   "both carts' tokens at the dispatcher")

        def tokens(s: zenoh.Session, key: str, timeout: float = 5.0) -> list[str]:
            return sorted(str(r.ok.key_expr) for r in s.liveliness().get(key, timeout=timeout) if r.ok is not None)

        both = [k.cart_alive("cart-01"), k.cart_alive("cart-02")]  # and not cart-03's, a spoof by cart-01
        wait_until(lambda: tokens(disp, k.all_carts_alive) == both, 5, f"the dispatcher to list exactly {both}")
        assert k.cart_alive("cart-03") not in alive.seen(), "cart-01 could announce another cart"
        assert tokens(c1rx, k.dispatcher_alive) == [], "a cart could announce dispatcher/alive"  # c2's spoof
        assert c1_dispatcher.items == []
        disp_token = disp.liveliness().declare_token(k.dispatcher_alive)
        wait_until(lambda: k.dispatcher_alive in c1_dispatcher.seen(), 10, "cart-01 to see the dispatcher")
        assert tokens(c1rx, k.dispatcher_alive) == [k.dispatcher_alive]
        assert tokens(kiosk, k.all_carts_alive, timeout=1.0) == [], "the kiosk could list the carts"
        # a cart may ask for its own token (is another agent running as me?), not for another cart's
        assert tokens(c1rx, k.cart_alive("cart-01")) == [k.cart_alive("cart-01")]
        assert tokens(c1rx, k.cart_alive("cart-02"), timeout=1.0) == [], "a cart could see another cart's token"
        disp_token.undeclare()
        wait_until(lambda: k.dispatcher_alive in c1_dispatcher.seen("DELETE"), 10, "the dispatcher's token to go")

        # --- who may connect at all ----------------------------------------------------------------------------
        def variant(name: str, tls: dict | None = None, usrpwd: dict | None = None) -> dict:
            c = json.loads(json.dumps(cfg[name]))
            c["connect"]["timeout_ms"] = 0  # fail at once instead of waiting for the router
            c["transport"]["link"]["tls"].update(tls or {})
            c["transport"]["link"]["tls"] = {a: b for a, b in c["transport"]["link"]["tls"].items() if b is not None}
            c["transport"]["auth"]["usrpwd"].update(usrpwd or {})
            return c

        refused = {
            "no client certificate": variant("cart-cart-01", {"enable_mtls": None, "connect_certificate": None,
                                                              "connect_private_key": None}),
            "a wrong password": variant("cart-cart-01", usrpwd={"password": "not-the-password"}),
            "another cart's password": variant("cart-cart-01", usrpwd={"password": cfg["cart-cart-02"]["transport"][
                "auth"]["usrpwd"]["password"]}),
            "a certificate of another CA": variant("cart-cart-01", {
                "connect_certificate": str(certs / "rogue" / "cart-01.pem"),
                "connect_private_key": str(certs / "rogue" / "cart-01.key")}),
        }
        for what, c in refused.items():
            try:
                open_with(c).close()
            except zenoh.ZError:
                continue
            pytest.fail(f"a session with {what} connected")
        # user cart-01 (right password) showing cart-02's certificate connects, but matches no subject
        mixed = open_with(variant("cart-cart-01", {"connect_certificate": str(certs / "tls" / "cart-02.pem"),
                                                   "connect_private_key": str(certs / "tls" / "cart-02.key")}))
        stack.callback(mixed.close)
        with pytest.raises(AssertionError, match="timed out"):
            wait_until(lambda: (mixed.put(k.pose("cart-01"), "mixed", congestion_control=BLOCK),
                                mixed.put(k.pose("cart-02"), "mixed", congestion_control=BLOCK),
                                poses.has("mixed"))[2], 1.5, "a pose from the mixed identity", interval=0.1)
        assert router.alive()


def fleet_ride(port: int, out: Path, *args: str, timeout: float = 30.0, config: str = "kiosk-kiosk-1.json5",
               secrets: Path | None = None) -> subprocess.CompletedProcess:
    extra = ["--secrets", str(secrets)] if secrets else ["--secrets", str(out / f"{config}.secrets.json")]
    return subprocess.run([str(BIN / "fleet-ride"), "--site", SITE, "--connect", f"tls/127.0.0.1:{port}",
                           "--zenoh-config", str(out / config), *extra, *args], capture_output=True, text=True,
                          timeout=timeout, env=child_env(), stdin=subprocess.DEVNULL)


def test_real_processes_serve_a_ride_over_the_rendered_configs(procs, certs, tmp_path):
    port = free_port()
    out = render_site(tmp_path, certs, port)
    endpoint = f"tls/127.0.0.1:{port}"
    procs.start("router", "fleet-router", "--zenoh-config", str(out / "router.json5")).wait_log("READY", 20)
    dispatcher = procs.start("dispatcher", "fleet-dispatcher", "--site", SITE, "--connect", endpoint,
                             "--zenoh-config", str(out / "dispatcher.json5"), "--db", str(tmp_path / "rides.sqlite"),
                             "--no-warmup", "--settle-s", "1", "--speedup", "20", "--boarding-s", "10",
                             "--alighting-s", "5")
    cart = procs.start("cart-01", "fleet-cart", "--id", "cart-01", "--site", SITE, "--zenoh-config",
                       str(out / "cart-cart-01.json5"), "--connect", endpoint, "--start", "clubhouse",
                       "--speedup", "20", "--wait")
    dispatcher.wait_log("READY", 60)

    def cart_online():
        run = fleet_ride(port, out, "--json", "fleet")  # the kiosk's view: counts
        return run.returncode == 0 and json.loads(run.stdout)["carts_available"] == 1

    wait_until(cart_online, 40, "cart-01 free in `fleet-ride fleet` over a kiosk's config", interval=0.2)
    table = fleet_ride(port, out, "fleet", "--operator", config="operator-ops-1.json5")
    assert table.returncode == 0 and "cart-01" in table.stdout, table.stdout + table.stderr
    ride = fleet_ride(port, out, "--timeout", "10", "request", "--from", "clubhouse", "--to", "tee-1", "--wait",
                      timeout=60)
    assert ride.returncode == 0, ride.stdout + ride.stderr
    assert "accepted" in ride.stdout and "completed" in ride.stdout, ride.stdout
    assert "history" not in ride.stdout, "events were missed: " + ride.stdout  # all came as events
    assert dispatcher.alive() and cart.alive()
