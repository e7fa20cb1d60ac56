#!/usr/bin/env python3
"""Render the Zenoh configs of one fairway site from its site file (Python 3.11+ standard library only).

    python3 deploy/render.py SITE.toml --out DIR [--credentials FILE] [--new-password ID]...

Writes into DIR:
    router.json5          the site router: TLS listener, mutual TLS, user/password, access control (default deny)
    dispatcher.json5      the dispatcher's client config
    cart-<id>.json5       one client config per cart
    kiosk-<id>.json5      one per rider terminal (fleet-ride): may ask for, follow and cancel its rides and see the
                          fleet summary, nothing else; each kiosk has its own password and certificate
    operator-<id>.json5   one per operator (fleet-ride --operator): a kiosk's rights plus the full fleet status and
                          every operators' key (api/ops/**)
    web.json5             the riders' web page (fleet-web), with [web] in the site file: a rider's rights, the full
                          fleet status (queue positions), the carts' poses and the dispatcher's presence, nothing else
    credentials.txt       the router's user:password file
    fairway.env           the EnvironmentFile of the systemd units
    systemd/*.service     the units of deploy/systemd with this site's install paths and user

Passwords: kept from ``--credentials FILE`` (default: DIR/credentials.txt when it exists), so rendering again
does not change them; new identities get a random one; ``--new-password ID`` replaces one (rotation or
revocation). Identities removed from the site file are dropped from credentials.txt, so they can no longer log in
(revoking one kiosk leaves every other kiosk's files as they are).
Files holding secrets are written with mode 600.

Key expressions are those of ``schemas/keys.py`` (``fairway/{site}/...``); ``tests/integration/test_deploy.py``
checks that the two agree and that the rendered access control lets exactly the protocol's traffic through.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import re
import secrets
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ROOT = "fairway"
# Protocol ids (schemas/fields.py) that are also DNS labels: each id is a certificate CN and DNS name.
ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9.-]{0,63}\Z")
RESERVED = {"router", "ca"}
RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}  # as schemas/transport.py
HERE = Path(__file__).resolve().parent
# The defaults written in deploy/systemd/*.service; replaced by the site's [install] values.
UNIT_DEFAULTS = {"venv": "/opt/fairway/venv", "config_dir": "/etc/fairway", "user": "fairway"}


class SiteError(ValueError):
    """The site file cannot be used; the message says what to change."""


class Keys:
    """The key expressions of ``schemas.keys.Keys`` (kept in step by tests/integration/test_deploy.py)."""

    def __init__(self, site: str):
        p = f"{ROOT}/{site}"
        self.prefix = p
        self.ride_request = f"{p}/api/ride/request"
        self.ride_cancel = f"{p}/api/ride/cancel"
        self.ride_status = f"{p}/api/ride/status"
        self.fleet_status = f"{p}/api/fleet/status"
        self.fleet_summary = f"{p}/api/fleet/summary"
        self.ops = f"{p}/api/ops/**"
        self.rider_api = [self.ride_request, self.ride_cancel, self.ride_status, self.fleet_summary]
        self.operator_api = [self.fleet_status, self.ops]
        self.api = self.rider_api + self.operator_api  # every queryable of the dispatcher
        self.all_ride_events = f"{p}/ride/*/event"
        self.all_ride_events_advanced = f"{p}/ride/*/event/@adv/**"  # history, heartbeats (zenoh.ext)
        self.dispatcher_clash = f"{p}/dispatcher/clash"
        self.all_orders = f"{p}/cart/*/order"
        self.all_poses = f"{p}/cart/*/pose"
        self.all_states = f"{p}/cart/*/state"
        self.all_carts_alive = f"{p}/cart/*/alive"
        self.dispatcher_alive = f"{p}/dispatcher/alive"

    def order(self, cart_id: str) -> str:
        return f"{self.prefix}/cart/{cart_id}/order"

    def pose(self, cart_id: str) -> str:
        return f"{self.prefix}/cart/{cart_id}/pose"

    def state(self, cart_id: str) -> str:
        return f"{self.prefix}/cart/{cart_id}/state"

    def cart_alive(self, cart_id: str) -> str:
        return f"{self.prefix}/cart/{cart_id}/alive"


@dataclass
class Site:
    name: str
    course: str
    listen: str
    address: str
    port: int
    dispatcher: str
    carts: list[str]
    kiosks: list[str]
    ca: str
    cert_dir: str
    credentials: str
    venv: str = UNIT_DEFAULTS["venv"]
    config_dir: str = UNIT_DEFAULTS["config_dir"]
    user: str = UNIT_DEFAULTS["user"]
    log: str = "warn"
    dispatcher_args: list[str] = field(default_factory=list)
    cart_args: list[str] = field(default_factory=list)
    operators: list[str] = field(default_factory=list)
    web: str | None = None  # fleet-web's id, when the site serves the riders' page

    @property
    def keys(self) -> Keys:
        return Keys(self.name)

    @property
    def identities(self) -> list[str]:
        return [self.dispatcher, *self.carts, *self.kiosks, *self.operators, *([self.web] if self.web else [])]

    @property
    def listen_endpoint(self) -> str:
        return endpoint(self.listen, self.port)

    @property
    def connect_endpoint(self) -> str:
        return endpoint(self.address, self.port)

    def cert(self, ident: str) -> str:
        return str(Path(self.cert_dir) / f"{ident}.pem")

    def key(self, ident: str) -> str:
        return str(Path(self.cert_dir) / f"{ident}.key")



def _unspecified(host: str) -> bool:
    """Whether ``host`` is the any-address (every interface, IPv4 or IPv6), not an address one can dial."""
    try:
        return ipaddress.ip_address(host.strip("[]")).is_unspecified
    except ValueError:
        return False

def endpoint(host: str, port: int) -> str:
    return f"tls/[{host}]:{port}" if ":" in host else f"tls/{host}:{port}"


# --- reading the site file -------------------------------------------------------------------------------------
TABLES = {
    "site": {"name", "course"},
    "router": {"listen", "address", "port"},
    "dispatcher": {"id", "args"},
    "carts": {"ids", "args"},
    "kiosk": {"id"},  # one kiosk (older site files); [kiosks] ids lists several
    "kiosks": {"ids"},
    "operators": {"ids"},
    "web": {"id"},
    "tls": {"ca", "dir"},
    "auth": {"credentials"},
    "install": {"venv", "config_dir", "user", "log"},
}
REQUIRED = {"site": {"name"}, "router": {"listen", "address"}, "carts": {"ids"}, "tls": {"ca", "dir"},
            "auth": {"credentials"}}


def check_id(value, what: str) -> str:
    if not isinstance(value, str) or not ID_RE.match(value):
        raise SiteError(f"{what} {value!r} is not a usable id: 1-64 characters of A-Z a-z 0-9 . - , starting with "
                        f"a letter or digit")
    return value


def _str(table: dict, name: str, where: str, default: str | None = None) -> str:
    value = table.get(name, default)
    if not isinstance(value, str) or not value.strip():
        raise SiteError(f"[{where}] {name} must be a non-empty string, got {value!r}")
    return value


def _strlist(table: dict, name: str, where: str) -> list[str]:
    value = table.get(name, [])
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise SiteError(f"[{where}] {name} must be a list of strings, got {value!r}")
    return list(value)


def _path(value: str, base: Path) -> str:
    """Absolute paths as given; relative ones relative to the site file (the services start in /)."""
    p = Path(value)
    return str(p if p.is_absolute() else (base / p).resolve())


def kiosk_ids(data: dict) -> list[str]:
    """``[kiosks] ids`` (one credential per kiosk), or the single ``[kiosk] id`` of older site files."""
    if data["kiosks"] and data["kiosk"]:
        raise SiteError("use [kiosks] ids = [...] (one id per kiosk) or the older [kiosk] id, not both")
    if data["kiosks"]:
        ids = data["kiosks"].get("ids")
        if not isinstance(ids, list) or not ids:
            raise SiteError('[kiosks] ids must list at least one kiosk id, e.g. ids = ["kiosk-1", "kiosk-2"]')
        return [check_id(k, "kiosk id") for k in ids]
    return [check_id(data["kiosk"].get("id", "kiosk"), "[kiosk] id")]


def load_site(path: str | Path) -> Site:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SiteError(f"{path}: cannot read the site file: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SiteError(f"{path}: not valid TOML: {exc}") from None
    has_web = "web" in data  # a [web] table, even empty: the site serves the riders' page
    unknown = set(data) - set(TABLES)
    if unknown:
        raise SiteError(f"{path}: unknown tables {', '.join(sorted(unknown))}; known: {', '.join(TABLES)}")
    for name, known in TABLES.items():
        table = data.setdefault(name, {})
        if not isinstance(table, dict):
            raise SiteError(f"{path}: {name} must be a table [{name}]")
        if set(table) - known:
            raise SiteError(f"{path}: unknown settings in [{name}]: {', '.join(sorted(set(table) - known))}; "
                            f"known: {', '.join(sorted(known))}")
        missing = REQUIRED.get(name, set()) - set(table)
        if missing:
            raise SiteError(f"{path}: [{name}] needs {', '.join(sorted(missing))} (see deploy/site.example.toml)")
    base = path.resolve().parent
    port = data["router"].get("port", 7447)
    if type(port) is not int or not 1 <= port <= 65535:
        raise SiteError(f"[router] port must be a number 1..65535, got {port!r}")
    carts = data["carts"]["ids"]
    if not isinstance(carts, list) or not carts:
        raise SiteError("[carts] ids must list at least one cart id, e.g. ids = [\"cart-01\"]")
    inst = data["install"]
    site = Site(
        name=check_id(data["site"]["name"], "[site] name"),
        course=_str(data["site"], "course", "site", "default"),
        listen=_str(data["router"], "listen", "router"),
        address=_str(data["router"], "address", "router"),
        port=port,
        dispatcher=check_id(data["dispatcher"].get("id", "dispatcher"), "[dispatcher] id"),
        carts=[check_id(c, "cart id") for c in carts],
        kiosks=kiosk_ids(data),
        operators=[check_id(o, "operator id") for o in _strlist(data["operators"], "ids", "operators")],
        ca=_path(_str(data["tls"], "ca", "tls"), base),
        cert_dir=_path(_str(data["tls"], "dir", "tls"), base),
        credentials=_path(_str(data["auth"], "credentials", "auth"), base),
        venv=_path(_str(inst, "venv", "install", UNIT_DEFAULTS["venv"]), base),
        config_dir=_path(_str(inst, "config_dir", "install", UNIT_DEFAULTS["config_dir"]), base),
        user=check_id(inst.get("user", UNIT_DEFAULTS["user"]), "[install] user"),
        log=_str(inst, "log", "install", "warn"),
        dispatcher_args=_strlist(data["dispatcher"], "args", "dispatcher"),
        cart_args=_strlist(data["carts"], "args", "carts"),
        web=check_id(data["web"].get("id", "web"), "[web] id") if has_web else None,
    )
    seen: set[str] = set()
    for ident in site.identities:
        if ident in RESERVED:
            raise SiteError(f"the id {ident!r} is reserved (the router's and the CA's file names); pick another")
        if ident in seen:
            raise SiteError(f"the id {ident!r} is used twice: the dispatcher, every cart, kiosk and operator each need "
                            f"their own id (it is their user name and certificate name)")
        seen.add(ident)
    for host, what in ((site.listen, "listen"), (site.address, "address")):
        if not re.fullmatch(r"[A-Za-z0-9.:-]+", host):
            raise SiteError(f"[router] {what} {host!r} must be a host name or an IP address")
    if _unspecified(site.address):
        raise SiteError("[router] address is what clients dial: use the router's LAN name or address")
    return site


# --- the configs ------------------------------------------------------------------------------------------------
def rule(rid: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs}


def access_control(site: Site) -> dict:
    """Default deny; one subject per identity (user name AND certificate CN); allow rules per role and identity.

    Flows are seen from the router: ingress = what the client sends in, egress = what the router sends to it.
    Receiving a publication needs ``declare_subscriber`` ingress and ``put`` egress; a token needs
    ``liveliness_token`` ingress at its owner and egress at its watchers; a query needs ``declare_queryable``
    ingress, ``query`` egress and ``reply`` ingress at the queryable and ``query`` ingress and ``reply`` egress at
    the querier. A *declared* publisher (``declare_publisher``, and every advanced publisher) also needs
    ``declare_subscriber`` egress on the subscribers' key expressions: the router tells it who subscribes, and a
    publisher that was never told sends nothing after its first sample. A declaration on a wider key than a rule's
    is refused, so the keys below are the exact ones the programs use; ``@adv/**`` is the suffix under which
    Zenoh's advanced publishers keep their history and send heartbeats (``*`` and ``**`` never match an ``@``
    chunk). Roles: the dispatcher; every cart (and each cart its own keys); riders (every kiosk); operators (a
    rider's rights, plus the full fleet status and every operators' key ``api/ops/**``); fleet-web (a rider's rights,
    plus the full fleet status for queue positions, the carts' poses and the dispatcher's presence).
    """
    k = site.keys
    d = site.dispatcher
    adv = k.all_ride_events_advanced
    dispatcher = [
        rule(f"{d}-publish", "ingress", ["put"], [k.all_orders, k.all_ride_events, adv, k.dispatcher_clash]),
        rule(f"{d}-publishers-learn", "egress", ["declare_subscriber"], [k.all_ride_events, adv]),
        rule(f"{d}-alive", "ingress", ["liveliness_token"], [k.dispatcher_alive]),
        rule(f"{d}-api-declare", "ingress", ["declare_queryable"], [*k.api, adv]),
        rule(f"{d}-api-queries", "egress", ["query"], [*k.api, adv]),
        # a history reply carries the event's own key (ride/ID/event), not the @adv key it was asked on
        rule(f"{d}-api-replies", "ingress", ["reply"], [*k.api, adv, k.all_ride_events]),
        rule(f"{d}-telemetry-subscribe", "ingress", ["declare_subscriber"], [k.all_poses, k.all_states]),
        rule(f"{d}-telemetry-receive", "egress", ["put"], [k.all_poses, k.all_states]),
        rule(f"{d}-carts-alive-watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
             [k.all_carts_alive]),
        rule(f"{d}-carts-alive-receive", "egress", ["liveliness_token"], [k.all_carts_alive]),
    ]
    every_cart = [
        rule("carts-dispatcher-alive-watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
             [k.dispatcher_alive]),
        rule("carts-dispatcher-alive-receive", "egress", ["liveliness_token"], [k.dispatcher_alive]),
        # a cart that declares publishers on its pose and state keys must be told of the dispatcher's subscribers
        rule("carts-publishers-learn", "egress", ["declare_subscriber"], [k.all_poses, k.all_states]),
    ]
    riders = [
        rule("riders-api-query", "ingress", ["query"], k.rider_api),
        rule("riders-api-replies", "egress", ["reply"], k.rider_api),
        rule("riders-events-subscribe", "ingress", ["declare_subscriber"], [k.all_ride_events, adv]),
        rule("riders-events-receive", "egress", ["put"], [k.all_ride_events, adv]),
        rule("riders-history-query", "ingress", ["query"], [adv]),
        rule("riders-history-replies", "egress", ["reply"], [adv, k.all_ride_events]),
    ]
    operators = [
        rule("operators-api-query", "ingress", ["query"], k.operator_api),
        rule("operators-api-replies", "egress", ["reply"], k.operator_api),
    ]
    rules = dispatcher + every_cart + riders
    policies = [
        {"id": f"policy-{d}", "subjects": [d], "rules": [r["id"] for r in dispatcher]},
        {"id": "policy-every-cart", "subjects": list(site.carts), "rules": [r["id"] for r in every_cart]},
        {"id": "policy-riders", "subjects": [*site.kiosks, *site.operators, *([site.web] if site.web else [])],
         "rules": [r["id"] for r in riders]},
    ]
    if site.operators:
        rules += operators
        policies.append({"id": "policy-operators", "subjects": list(site.operators),
                         "rules": [r["id"] for r in operators]})
    if site.web:  # fleet-web: a rider's rights, the full fleet status, each followed cart's pose, the dispatcher's presence
        w = site.web
        web = [
            rule(f"{w}-fleet-query", "ingress", ["query"], [k.fleet_status]),  # queue positions of waiting rides
            rule(f"{w}-fleet-replies", "egress", ["reply"], [k.fleet_status]),
            rule(f"{w}-poses-subscribe", "ingress", ["declare_subscriber"], [k.all_poses]),
            rule(f"{w}-poses-receive", "egress", ["put"], [k.all_poses]),
            rule(f"{w}-dispatcher-alive-watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                 [k.dispatcher_alive]),
            rule(f"{w}-dispatcher-alive-receive", "egress", ["liveliness_token"], [k.dispatcher_alive]),
        ]
        rules += web
        policies.append({"id": f"policy-{w}", "subjects": [w], "rules": [r["id"] for r in web]})
    for c in site.carts:
        own = [
            rule(f"{c}-publish", "ingress", ["put"], [k.pose(c), k.state(c)]),
            rule(f"{c}-alive", "ingress", ["liveliness_token"], [k.cart_alive(c)]),
            # before it declares its token the agent asks whether another process already holds it (duplicate id)
            rule(f"{c}-alive-check", "ingress", ["liveliness_query"], [k.cart_alive(c)]),
            rule(f"{c}-alive-check-reply", "egress", ["liveliness_token"], [k.cart_alive(c)]),
            rule(f"{c}-orders-subscribe", "ingress", ["declare_subscriber"], [k.order(c)]),
            rule(f"{c}-orders-receive", "egress", ["put"], [k.order(c)]),
        ]
        rules += own
        policies.append({"id": f"policy-{c}", "subjects": [c], "rules": [r["id"] for r in own]})
    ids = [r["id"] for r in rules]
    pids = [p["id"] for p in policies]
    if len(ids) != len(set(ids)) or len(pids) != len(set(pids)):  # zenoh would refuse to start
        raise SiteError("two access-control rules or policies got the same id (an id like 'every-cart', 'riders' or "
                        "'dispatcher-publish'); rename the dispatcher or that cart")
    subjects = [{"id": i, "usernames": [i], "cert_common_names": [i]} for i in site.identities]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


NO_SCOUTING = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def router_config(site: Site) -> dict:
    return {
        "mode": "router",
        "listen": {"endpoints": [site.listen_endpoint]},
        "scouting": {"delay": 0, **NO_SCOUTING},
        "transport": {
            "link": {
                "protocols": ["tls"],  # refuse any link that is not TLS
                "tls": {
                    "root_ca_certificate": site.ca,  # checks the clients' certificates
                    "listen_certificate": site.cert("router"),
                    "listen_private_key": site.key("router"),
                    "enable_mtls": True,
                    "close_link_on_expiration": True,
                },
            },
            "auth": {"usrpwd": {"dictionary_file": site.credentials}},
            "shared_memory": {"enabled": False},  # every byte goes through TLS, even between local processes
        },
        # fleet-router reads its own admin space (who holds a session id); the access control keeps clients out
        "adminspace": {"enabled": True, "permissions": {"read": True, "write": False}},
        "access_control": access_control(site),
    }


def client_config(site: Site, ident: str, password: str, wait: bool) -> dict:
    connect: dict = {"endpoints": [site.connect_endpoint], "exit_on_failure": False, "retry": dict(RETRY)}
    if wait:
        connect["timeout_ms"] = -1  # zenoh.open() waits for the router instead of failing
    return {
        "mode": "client",
        "connect": connect,
        "scouting": NO_SCOUTING,
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": site.ca,  # checks the router's certificate
                    "enable_mtls": True,  # without it no client certificate is sent
                    "connect_certificate": site.cert(ident),
                    "connect_private_key": site.key(ident),
                    "verify_name_on_connect": True,
                },
            },
            "auth": {"usrpwd": {"user": ident, "password": password}},
            "shared_memory": {"enabled": False},
        },
    }


def pretty(value, indent: str = "") -> str:
    """JSON (valid JSON5) with anything short on one line, so a rule reads as one line."""
    flat = json.dumps(value)
    if not isinstance(value, (dict, list)) or len(indent) + len(flat) <= 110:
        return flat
    inner = indent + "  "
    if isinstance(value, dict):
        items = [f"{inner}{json.dumps(k)}: {pretty(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}"
    return "[\n" + ",\n".join(inner + pretty(v, inner) for v in value) + f"\n{indent}]"


def json5(obj: dict, what: str, site_file: str) -> str:
    return (f"// {what}\n// Written by deploy/render.py from {site_file}; edit the site file and render again "
            f"instead of editing this file.\n{pretty(obj)}\n")


def env_quote(value: str) -> str:
    return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'


def environment(site: Site, site_file: str) -> str:
    for arg in site.dispatcher_args + site.cart_args:
        if not arg or any(ch.isspace() or ch in "\"'\\$%" for ch in arg):
            raise SiteError(f"extra argument {arg!r}: no spaces, quotes, backslashes, $ or % (systemd splits on "
                            f"spaces)")
    lines = [
        f"# Read by the fleet-* systemd units. Written by deploy/render.py from {site_file}.",
        f"FLEET_SITE={site.name}",
        f"FLEET_ROUTER={site.connect_endpoint}",
        f"FLEET_COURSE={env_quote(site.course)}",
        f"FLEET_DISPATCHER_ID={site.dispatcher}",
        f"FLEET_DISPATCHER_ARGS={env_quote(' '.join(site.dispatcher_args))}",
        f"FLEET_CART_ARGS={env_quote(' '.join(site.cart_args))}",
        "# Zenoh's own log (to the journal). For every access-control decision use",
        "# RUST_LOG=warn,zenoh::net::routing::interceptor::access_control=trace (router only; very verbose).",
        f"RUST_LOG={site.log}",
        "# rerun (the dispatcher's --rrd/--rerun-grpc) sends no usage data with CI set; it ignores RERUN_ANALYTICS.",
        "CI=1",
    ]
    return "\n".join(lines) + "\n"


def unit(template: str, site: Site) -> str:
    text = template
    text = text.replace(UNIT_DEFAULTS["venv"] + "/", site.venv.rstrip("/") + "/")
    text = text.replace(UNIT_DEFAULTS["config_dir"] + "/", site.config_dir.rstrip("/") + "/")
    text = re.sub(r"^(User|Group)=fairway$", lambda m: f"{m.group(1)}={site.user}", text, flags=re.M)
    return text


# --- passwords --------------------------------------------------------------------------------------------------
def read_credentials(path: Path) -> dict[str, str]:
    out = {}
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise SiteError(f"{path}:{n}: expected user:password")
        out[user] = password
    return out


def passwords_for(site: Site, known: dict[str, str], renew: set[str]) -> dict[str, str]:
    unknown = renew - set(site.identities)
    if unknown:
        raise SiteError(f"--new-password {', '.join(sorted(unknown))}: not an id of this site "
                        f"({', '.join(site.identities)})")
    return {i: known[i] if i in known and i not in renew else secrets.token_urlsafe(24) for i in site.identities}


# --- writing ----------------------------------------------------------------------------------------------------
def write(path: Path, text: str, secret: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if secret else 0o644)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.chmod(tmp, 0o600 if secret else 0o644)
    os.replace(tmp, path)


def render(site: Site, out: Path, passwords: dict[str, str], site_file: str = "the site file") -> list[Path]:
    """Write every file into ``out``; return their paths."""
    files: dict[str, tuple[str, bool]] = {
        "router.json5": (json5(router_config(site), f"fairway site {site.name}: the router (fleet-router)", site_file),
                         False),
        "dispatcher.json5": (json5(client_config(site, site.dispatcher, passwords[site.dispatcher], wait=True),
                                   f"fairway site {site.name}: the dispatcher {site.dispatcher}", site_file), True),
        "credentials.txt": ("".join(f"{i}:{passwords[i]}\n" for i in site.identities), True),
        **({"web.json5": (json5(client_config(site, site.web, passwords[site.web], wait=True),
                                f"fairway site {site.name}: the riders' web page {site.web} (fleet-web)", site_file),
                          True)} if site.web else {}),
        "fairway.env": (environment(site, site_file), False),
    }
    for c in site.carts:
        files[f"cart-{c}.json5"] = (json5(client_config(site, c, passwords[c], wait=True),
                                          f"fairway site {site.name}: cart {c} (fleet-cart)", site_file), True)
    for kiosk in site.kiosks:
        files[f"kiosk-{kiosk}.json5"] = (json5(client_config(site, kiosk, passwords[kiosk], wait=False),
                                               f"fairway site {site.name}: kiosk {kiosk} (fleet-ride)", site_file), True)
    for op in site.operators:
        files[f"operator-{op}.json5"] = (json5(client_config(site, op, passwords[op], wait=False),
                                               f"fairway site {site.name}: operator {op} (fleet-ride --operator)",
                                               site_file), True)
    for template in sorted((HERE / "systemd").glob("*.service")):
        files[f"systemd/{template.name}"] = (unit(template.read_text(encoding="utf-8"), site), False)
    written = []
    for name, (text, secret) in files.items():
        write(out / name, text, secret)
        written.append(out / name)
    stale = [*out.glob("cart-*.json5"), *out.glob("kiosk-*.json5"), *out.glob("operator-*.json5"), out / "kiosk.json5"]
    for path in sorted(stale):  # carts, kiosks and operators removed from the site file (kiosk.json5: before 1.2)
        if path.exists() and path.name not in files:
            path.unlink()
            print(f"removed {path} (not an id of this site any more)")
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="render.py", description="Render a fairway site's Zenoh configs.")
    p.add_argument("site", help="the site file (see deploy/site.example.toml)")
    p.add_argument("--out", required=True, help="directory for the rendered files (created)")
    p.add_argument("--credentials", help="an existing user:password file whose passwords are kept "
                   "(default: OUT/credentials.txt if it exists)")
    p.add_argument("--new-password", action="append", default=[], metavar="ID",
                   help="give this id a new random password (repeatable)")
    args = p.parse_args(argv)
    out = Path(args.out)
    try:
        site = load_site(args.site)
        cred = Path(args.credentials) if args.credentials else out / "credentials.txt"
        if args.credentials and not cred.is_file():
            raise SiteError(f"--credentials {cred}: no such file")
        known = read_credentials(cred) if cred.is_file() else {}
        passwords = passwords_for(site, known, set(args.new_password))
        written = render(site, out, passwords, site_file=str(args.site))
    except (SiteError, OSError) as exc:
        print(f"render.py: {exc}", file=sys.stderr)
        return 2
    fresh = sorted(i for i in site.identities if i not in known or i in args.new_password)
    dropped = sorted(set(known) - set(site.identities))
    print(f"site {site.name}: router on {site.listen_endpoint}, clients connect to {site.connect_endpoint}")
    print(f"wrote {len(written)} files to {out}/")
    if fresh:
        print(f"new passwords for: {', '.join(fresh)}")
    if dropped:
        print(f"removed from credentials.txt (can no longer log in): {', '.join(dropped)}")
    if _unspecified(site.listen):
        print("warning: the router listens on every interface; prefer the LAN address", file=sys.stderr)
    print("install: router.json5 credentials.txt dispatcher.json5 fairway.env -> the router/dispatcher host; "
          "cart-<id>.json5 fairway.env -> each cart; kiosk-<id>.json5 -> that kiosk; operator-<id>.json5 -> that "
          "operator; web.json5 -> the host of fleet-web (see deploy/README.md)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
