"""fleet-web: riders' pages connected at once, live updates streaming; the server's CPU and the update latency.

Real processes on loopback: `fleet-dispatcher --no-traffic` (the site router; traffic planning is not what is
measured here and would take the machine's cores), one `fleet-cart --fleet 200` process (200 simulated carts,
poses at 10 Hz, speed-up 1) and `fleet-web` (cart positions to each page at 4 Hz, its default). Each rider is
one browser session without the browser: it asks for a ride through the page's API (far from the clubhouse,
where the carts start, so every cart drives for minutes), then keeps the page's event stream open (server-sent
events over HTTP/1.1, read by an asyncio client in this process).

Measured side by side in one run, with N riders (N = 20, then 200) each with a ride, a cart on its way and a
page connected: fleet-web's CPU (user + system of the process, % of one core) over a window; the latency of
position updates (the cart's Pose timestamp to the page receiving it, both on this machine's clock: it includes
fleet-web's batching, at most 1/4 s); updates per page per second. Then, with every page still streaming, the
latency of ride state updates (the dispatcher's RideEvent timestamp to the page) as every ride is cancelled. Every process is ended by its Process object.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import random
import statistics
import threading
import time
import urllib.request

from dispatcher.launch import free_port
from dispatcher.ride_cli import Client

from ._sys_fleet import CpuWindow, Site, pct, wait_until
from .report import Section

PLACES = ["tee-3", "tee-4", "tee-5", "tee-6", "tee-7", "tee-8", "green-2", "green-3", "green-4", "green-5",
          "green-6", "green-7", "green-8"]


class Page:
    """One rider's page: a session cookie, a ride, and an open event stream."""

    def __init__(self, i: int):
        self.i = i
        self.cookie: str | None = None
        self.ride_id: str | None = None
        self.state: str | None = None
        self.index = -1
        self.pose_lat: list[float] = []
        self.event_lat: list[float] = []
        self.messages = 0
        self.connected = False
        self.error: str | None = None


async def http(port: int, method: str, path: str, body: dict | None = None, cookie: str | None = None):
    """One HTTP/1.1 request on a fresh connection: (status, headers, parsed JSON body)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    data = b"" if body is None else json.dumps(body).encode()
    head = [f"{method} {path} HTTP/1.1", f"Host: 127.0.0.1:{port}", "Connection: close",
            f"Content-Length: {len(data)}", "Content-Type: application/json"]
    if cookie:
        head.append(f"Cookie: fairway_rider={cookie}")
    writer.write(("\r\n".join(head) + "\r\n\r\n").encode() + data)
    await writer.drain()
    raw = await reader.read()
    writer.close()
    header, _, payload = raw.partition(b"\r\n\r\n")
    lines = header.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = [tuple(x.split(": ", 1)) for x in lines[1:] if ": " in x]
    return status, headers, json.loads(payload or b"{}")


def cookie_of(headers) -> str | None:
    for k, v in headers:
        if k.lower() == "set-cookie" and v.startswith("fairway_rider="):
            return v.split(";", 1)[0].split("=", 1)[1]
    return None


async def ask(port: int, page: Page, rng: random.Random) -> None:
    pickup, dropoff = rng.sample(PLACES, 2)
    status, headers, body = await http(port, "POST", "/api/rides", {"pickup": pickup, "dropoff": dropoff,
                                                                     "request_id": f"bench-{page.i}"})
    if status != 200:
        raise RuntimeError(f"page {page.i}: the ride was refused ({status}): {body}")
    page.cookie = cookie_of(headers)
    page.ride_id = body["ride"]["ride_id"]
    page.state = body["ride"]["state"]


async def stream(port: int, page: Page, stop: asyncio.Event) -> None:
    """Read the page's event stream (chunked transfer encoding) until ``stop``; record latencies."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write((f"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAccept: text/event-stream\r\n"
                  f"Cookie: fairway_rider={page.cookie}\r\n\r\n").encode())
    await writer.drain()
    await reader.readuntil(b"\r\n\r\n")
    page.connected = True
    buf = b""
    try:
        while not stop.is_set():
            size_line = await reader.readline()
            size = int(size_line.strip() or b"0", 16)
            if size == 0:
                break
            buf += await reader.readexactly(size + 2)
            buf = buf[:-2] if buf.endswith(b"\r\n") else buf
            while b"\n\n" in buf:
                event, buf = buf.split(b"\n\n", 1)
                on_event(page, event.decode())
    except (asyncio.IncompleteReadError, ConnectionError) as exc:
        page.error = str(exc)
    finally:
        writer.close()


def on_event(page: Page, text: str) -> None:
    kind, data = None, None
    for line in text.split("\n"):
        if line.startswith("event: "):
            kind = line[7:]
        elif line.startswith("data: "):
            data = line[6:]
    if data is None:
        return
    now = time.time()
    msg = json.loads(data)
    page.messages += 1
    if kind == "pose":
        page.pose_lat.append(now - msg["ts"])
    elif kind == "ride":
        if msg["event_index"] > page.index and msg["via"] == "event" and msg["event_ts"]:
            page.event_lat.append(now - msg["event_ts"])
        page.index = max(page.index, msg["event_index"])
        page.state = msg["state"]
        if msg.get("pose"):
            page.pose_lat.append(now - msg["pose"]["ts"])


async def connect(port: int, pages: list[Page], stop: asyncio.Event, rng: random.Random) -> list[asyncio.Task]:
    for i in range(0, len(pages), 20):  # 20 requests at a time, as riders arrive
        await asyncio.gather(*(ask(port, p, rng) for p in pages[i:i + 20]))
    tasks = [asyncio.create_task(stream(port, p, stop)) for p in pages]
    t0 = time.monotonic()
    while not all(p.connected for p in pages):
        if time.monotonic() - t0 > 60:
            raise RuntimeError(f"only {sum(p.connected for p in pages)} of {len(pages)} event streams opened")
        await asyncio.sleep(0.05)
    return tasks


async def cancel_all(port: int, pages: list[Page]) -> int:
    """Cancel every page's ride through the page's API, 20 at a time; the number cancelled."""
    done = 0
    for i in range(0, len(pages), 20):
        replies = await asyncio.gather(*(http(port, "POST", f"/api/rides/{p.ride_id}/cancel", cookie=p.cookie)
                                         for p in pages[i:i + 20]))
        done += sum(1 for status, _, _ in replies if status == 200)
    return done


def window(pages: list[Page], procs: dict[str, int], seconds: float) -> dict:
    """Clear the pages' records, wait ``seconds``, and return what happened meanwhile."""
    for p in pages:
        p.pose_lat.clear()
        p.event_lat.clear()
        p.messages = 0
    with CpuWindow(procs) as win:
        time.sleep(seconds)
    poses = [x for p in pages for x in p.pose_lat]
    return {"pages": len(pages), "cpu": win.result, "note": win.note(), "wall": win.wall_s,
            "rss": win.rss_mb("fleet-web"), "poses": poses,
            "per_page": statistics.mean(p.messages for p in pages) / win.wall_s,
            "silent": sum(1 for p in pages if not p.pose_lat), "moving": sum(1 for p in pages
                                                                              if p.state in ("assigned", "to_pickup"))}


def run(quick: bool) -> list[Section]:
    steps = (10, 50) if quick else (20, 200)
    seconds = 10.0 if quick else 20.0
    n_carts = steps[-1]
    results = []
    with Site("web") as site:
        disp = site.dispatcher("--settle-s", "1", "--no-traffic", "--boarding-s", "5")
        fleet = site.fleet(f"fleet-{n_carts}", n_carts)
        client = Client(site.session(), "demo", timeout=10.0, sender="bench-web")
        wait_until(lambda: sum(c.online and c.mode is not None for c in client.fleet().carts) >= n_carts, 180,
                   f"{n_carts} carts online", interval=0.5)
        port = free_port()
        web = site.start("fleet-web", "fleet-web", "--site", "demo", "--connect", site.endpoint,
                         "--http", f"127.0.0.1:{port}", "--max-rides", "5")
        web.wait_log("READY", 60)
        wait_until(lambda: "the dispatcher is present" in web.log_text(), 30, "fleet-web to see the dispatcher")
        procs = {"fleet-web": web.pid, "dispatcher": disp.pid, "carts": fleet.pid}
        rng = random.Random(3)
        loop = asyncio.new_event_loop()  # the pages live on their own thread; the windows are timed here
        stop = asyncio.Event()
        pages: list[Page] = []
        tasks: list[asyncio.Task] = []
        threading.Thread(target=loop.run_forever, name="bench-pages", daemon=True).start()
        try:
            for n in steps:
                new = [Page(i) for i in range(len(pages), n)]
                tasks += asyncio.run_coroutine_threadsafe(connect(port, new, stop, rng), loop).result(180)
                pages += new
                wait_until(lambda pages=pages: sum(p.state in ("to_pickup",) for p in pages) >= 0.9 * len(pages),
                           60, f"the carts of {len(pages)} rides to be on their way", interval=0.2)
                time.sleep(2.0)
                res = window(pages, procs, seconds)
                results.append(res)
                print(f"  web: {n} pages: fleet-web {res['cpu']['fleet-web']:.0f}% CPU, pose latency p50 "
                      f"{pct(res['poses'], 50) * 1e3:.0f} ms p95 {pct(res['poses'], 95) * 1e3:.0f} ms, "
                      f"{res['per_page']:.1f} updates/s per page; {res['note']}", flush=True)
            for p in pages:
                p.event_lat.clear()
            cancels = asyncio.run_coroutine_threadsafe(cancel_all(port, pages), loop).result(180)
            wait_until(lambda: sum(p.state == "cancelled" for p in pages) >= cancels, 30, "the pages to show the "
                       "cancels", interval=0.2)
            results[-1]["cancel_events"] = [x for p in pages for x in p.event_lat]
            results[-1]["cancels"] = cancels
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as resp:
                health = json.loads(resp.read())
        finally:
            loop.call_soon_threadsafe(stop.set)
            for t in tasks:
                loop.call_soon_threadsafe(t.cancel)
            with contextlib.suppress(Exception):
                asyncio.run_coroutine_threadsafe(asyncio.sleep(0.2), loop).result(5)
            loop.call_soon_threadsafe(loop.stop)
    return report(results, health, quick)


def report(results: list[dict], health: dict, quick: bool) -> list[Section]:
    s = Section("fleet-web: riders' pages connected at once")
    s.add(" ".join(__doc__.split("\n\n", 1)[1].split()))
    s.add()
    rows = []
    for r in results:
        rows.append([r["pages"], r["moving"], r["cpu"]["fleet-web"], r["rss"], r["per_page"],
                     pct(r["poses"], 50) * 1e3, pct(r["poses"], 95) * 1e3, pct(r["poses"], 99) * 1e3,
                     max(r["poses"] or [float("nan")]) * 1e3, r["silent"]])
    s.table(["pages", "carts on their way", "fleet-web CPU %", "RSS MB", "updates/s per page", "pose p50 ms",
             "pose p95 ms", "pose p99 ms", "pose max ms", "pages without a pose"], rows)
    a, b = results[0], results[-1]
    ratio = b["cpu"]["fleet-web"] / a["cpu"]["fleet-web"] if a["cpu"]["fleet-web"] else float("nan")
    s.add(f"- {b['pages']} pages cost fleet-web {ratio:.1f} times the CPU of {a['pages']} "
          f"({b['pages'] / a['pages']:.0f} times the pages and carts): "
          f"{b['cpu']['fleet-web'] / b['pages']:.2f}% of a core per page at {b['pages']}, "
          f"{a['cpu']['fleet-web'] / a['pages']:.2f}% at {a['pages']}.")
    for r in results:
        s.add(f"- {r['pages']} pages, {r['wall']:.0f} s window: dispatcher {r['cpu']['dispatcher']:.0f}%, the cart "
              f"process {r['cpu']['carts']:.0f}%, this benchmark's pages {r['cpu']['bench']:.0f}%; {r['note']}.")
    ev = b.get("cancel_events", [])
    s.add(f"- Ride state updates with {b['pages']} pages streaming: every ride then cancelled through the page's API "
          f"(20 at a time; {b.get('cancels', 0)} cancelled): the `cancelled` RideEvent's timestamp (dispatcher) to "
          f"the page receiving it, {len(ev)} measured: p50 {pct(ev, 50) * 1e3:.0f} ms, p95 {pct(ev, 95) * 1e3:.0f} ms, "
          f"max {max(ev or [float('nan')]) * 1e3:.0f} ms.")
    c = health.get("counters", {})
    s.add(f"- fleet-web at the end: {health.get('streams')} streams, {health.get('rides_followed')} rides and "
          f"{health.get('carts_followed')} carts followed; {c.get('poses', 0)} poses and {c.get('events', 0)} ride "
          f"events taken in, {c.get('stream_messages', 0)} messages sent to pages, {c.get('status_queries', 0)} "
          f"status queries, malformed messages {c.get('bad_messages', 0)}.")
    if quick:
        s.add("- Quick run (fewer pages, shorter windows).")
    return [s]
