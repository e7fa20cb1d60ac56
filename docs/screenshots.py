"""Screenshots of the operator's view, live and recorded, as a person sees them: ``make screenshots-viewer``.

    .venv/bin/python docs/screenshots.py [--out docs/images] [--carts 8] [--keep DIR]

It runs ``fleet-demo`` with a live view (``--rerun-grpc``), then a short one with a recording (``--rrd``), opens
the rerun web viewer in headless Chromium (Debian's ``/usr/bin/chromium``, driven by playwright from the ``test``
extra, as the rider page's browser tests; playwright's own browser download is not used) and saves:

- ``live-view.png``: the viewer connected to the running dispatcher, a while after the fleet got busy (the
  software renderer draws the live data late: the viewer's top bar says how late);
- ``recording.png``: a recording of a second demo, opened after it was stopped, at a moment its fleet was busy
  (found in the recording: every cart online, two near the clubhouse, as many as can be at work; the viewer is
  paused and its time bar clicked there: at its very end the carts are grey, offline, as the demo stopped them);
- ``recording-zoomed.png``: the same moment, the Carts tab open and the course zoomed in on the carts near the
  clubhouse (their true outlines).

Everything stays on this machine: the viewer's servers and the recording's file server bind 127.0.0.1, rerun runs
with its analytics off (:mod:`dispatcher.viewer`), and the browser is refused every request to another host.
The machine is slow under a software renderer: the script waits for the picture to settle, which takes minutes.
"""

from __future__ import annotations

import argparse
import functools
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from dispatcher.launch import Process, free_port, wait_until  # noqa: E402
from dispatcher.viewer import config_home, disable_analytics, private_env, rerun_binary  # noqa: E402
from dispatcher.viz import COLUMNS, LEFT_ROWS, MODE_COLORS, OFFLINE  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-unsafe-swiftshader", "--use-angle=swiftshader"]
LIVE_VIEWPORT = {"width": 1280, "height": 720}  # a live view redraws all the time: fewer pixels for the software
RECORDING_VIEWPORT = {"width": 1600, "height": 900}  # renderer
BUSY_CARTS = 5  # take the live screenshot once this many carts have a job
LIVE_LAG_S = 150  # ... and this long after: a software renderer shows the live data minutes late


def log(text: str) -> None:
    print(f"[screenshots] {text}", flush=True)


class QuietFiles(SimpleHTTPRequestHandler):
    """Serves the recording to the web viewer (which fetches it from another port: CORS)."""

    def end_headers(self):
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args):
        pass


def only_local(route) -> None:
    host = urllib.parse.urlparse(route.request.url).hostname
    if host in ("127.0.0.1", "localhost"):
        route.continue_()
    else:
        route.abort()


def settle(page, path: Path, clip: dict, max_s: float, every_s: float = 20.0, same: int = 3) -> None:
    """Screenshot ``page`` into ``path`` once ``clip`` (the course view) has looked the same ``same`` times in a
    row (the viewer has taken the whole recording and shows its end)."""
    shots: list[bytes] = []
    deadline = time.monotonic() + max_s
    time.sleep(60)
    while time.monotonic() < deadline:
        time.sleep(every_s)
        shots.append(page.screenshot(clip=clip, timeout=1_200_000))
        if len(shots) >= same and len(set(shots[-same:])) == 1:
            break
    page.screenshot(path=str(path), timeout=600_000)


TOP_BAR, TIME_BAR, TITLE = 36, 32, 24  # pixels of the viewer's top panel, time panel and a view's title bar
TIME_BAR_X0, TIME_BAR_X1_FROM_RIGHT = 262, 228  # the time bar's first and last data on the page, pixels
CARTS_TAB_DX = 175  # the Carts tab's title, pixels right of the right column's left edge
CLUBHOUSE_PX = (557.0, 675.0)  # the default course's parking and chargers, map pixels (course (557, 45) m)
CLUBHOUSE_R_M = 35.0  # carts this close to it are "near the clubhouse" (map pixels are metres there)
ZOOM_STEPS = 4.5  # mouse wheel notches: the 1600 px viewer then shows about 50 x 35 m, a cart 2.4 x 1.2 m


def course_rect(viewport: dict) -> tuple[float, float, float, float]:
    """(x, y, width, height) of the course view's drawing area on the page, from the layout's shares
    (dispatcher.viz.COLUMNS and LEFT_ROWS)."""
    width = viewport["width"] * COLUMNS[0] / sum(COLUMNS)
    height = (viewport["height"] - TOP_BAR - TIME_BAR) * LEFT_ROWS[0] / sum(LEFT_ROWS) - TITLE
    return 0.0, TOP_BAR + TITLE, width, height


def course_clip(viewport: dict) -> dict:
    x, y, w, h = course_rect(viewport)
    return {"x": x, "y": y, "width": w, "height": h}


def zoom_on(page, viewport: dict, spot: tuple[float, float], steps: float = 4) -> None:
    """Zoom the course view in around ``spot``, map pixel coordinates of the default course (1000 x 720): drag it
    to the middle of the view first (the viewer zooms about the mouse, which keeps the spot where it was)."""
    x0, y0, w, h = course_rect(viewport)
    scale = min(w / 1000.0, h / 720.0)  # the course is drawn centred in its view, fitted
    sx, sy = x0 + (w - 1000.0 * scale) / 2 + spot[0] * scale, y0 + (h - 720.0 * scale) / 2 + spot[1] * scale
    cx, cy = x0 + w / 2, y0 + h / 2
    page.mouse.move(sx, sy)
    page.mouse.down()
    page.mouse.move(cx, cy, steps=12)
    page.mouse.up()
    time.sleep(2.0)
    page.keyboard.down("Control")  # the viewer zooms on Ctrl + wheel (a plain wheel pans)
    try:
        whole, part = int(steps), steps - int(steps)
        for delta in [-120.0] * whole + ([-120.0 * part] if part else []):
            page.mouse.wheel(0, delta)  # one notch of a mouse wheel
            time.sleep(2.0)
    finally:
        page.keyboard.up("Control")
    page.mouse.move(viewport["width"] * 0.75, TOP_BAR / 2)  # off the map: no hover tooltip in the picture


def time_range(rrd: Path) -> tuple[float, float]:
    """The first and last ``wall`` time in the recording (unix seconds)."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    lo, hi = float("inf"), float("-inf")
    for chunk in RrdReader(str(rrd)).stream():
        batch = chunk.to_record_batch()
        if "wall" in batch.schema.names and batch.num_rows:
            walls = batch.column("wall").cast(pa.int64()).to_numpy(zero_copy_only=False) / 1e9
            lo, hi = min(lo, walls.min()), max(hi, walls.max())
    return lo, hi


def seek(page, viewport: dict, fraction: float) -> None:
    """Pause the viewer and put its time cursor at ``fraction`` (0: the first data, 1: the last) of the time bar
    at the bottom of the window (the collapsed time panel; its ends found on the rerun 0.41 web viewer)."""
    y = viewport["height"] - TIME_BAR / 2
    page.mouse.click(26, y)  # the play/pause button: following -> paused
    time.sleep(5)
    x0, x1 = TIME_BAR_X0, viewport["width"] - TIME_BAR_X1_FROM_RIGHT
    page.mouse.click(x0 + (x1 - x0) * min(max(fraction, 0.0), 1.0), y)
    time.sleep(5)
    page.mouse.move(viewport["width"] * 0.75, TOP_BAR / 2)


def busy_moment(rrd: Path, t0: float, t1: float) -> tuple[float, tuple[float, float]]:
    """(unix time, map pixel) of the recording's moment between ``t0`` and ``t1`` with every cart online, two or
    more of them within CLUBHOUSE_R_M of the clubhouse's parking and chargers and not charging, and the most carts
    at work (not idle), and where the one of those nearest the chargers is (the recording's /fleet/carts rows:
    rims, then markers, coloured by mode)."""
    import numpy as np
    import pyarrow as pa
    from rerun.chunk import RrdReader

    offline = int.from_bytes(bytes([*OFFLINE, 255]), "big")  # colours are packed RGBA
    idle, charging = (int.from_bytes(bytes([*MODE_COLORS[m], 255]), "big") for m in ("idle", "charging"))
    best = None
    for chunk in RrdReader(str(rrd)).stream().filter(content="/fleet/carts"):
        batch = chunk.to_record_batch()
        if chunk.entity_path != "/fleet/carts" or "Points2D:positions" not in batch.schema.names:
            continue
        walls = batch.column("wall").cast(pa.int64())
        for i in range(batch.num_rows):
            ts = walls[i].as_py() / 1e9
            pts = np.array(batch.column("Points2D:positions")[i].as_py(), dtype=float).reshape(-1, 2)
            colors = batch.column("Points2D:colors")[i].as_py() or []
            n = len(pts) // 2
            if not t0 <= ts <= t1 or not n or len(colors) != 2 * n:
                continue
            online = sum(c != offline for c in colors[n:])
            working = sum(c not in (offline, idle) for c in colors[n:])
            d = np.hypot(*(pts[n:] - CLUBHOUSE_PX).T)
            # near the clubhouse and not charging (a yellow cart on a yellow charger shows no outline)
            near = [i for i in np.argsort(d) if d[i] <= CLUBHOUSE_R_M and colors[n + i] != charging]
            score = (online == n, min(len(near), 2), working, len(near))
            if best is None or score > best[0]:
                best = (score, ts, tuple(map(float, pts[n + near[0]])) if near else CLUBHOUSE_PX)
    if best is None:
        raise RuntimeError(f"{rrd} holds no carts between {iso(t0)} and {iso(t1)}")
    return best[1], best[2]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(ROOT / "docs" / "images"), help="where the PNGs go (default docs/images)")
    p.add_argument("--carts", type=int, default=8, help="carts in the demo (default 8)")
    p.add_argument("--keep", help="keep the demo's recording and logs in this directory")
    p.add_argument("--only", choices=("live", "recording"), help="make only the live or only the recording's pictures")
    args = p.parse_args(argv)
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        print("screenshots: playwright is missing: pip install -e '.[test]' (make venv does it)", file=sys.stderr)
        return 2
    if not Path(CHROMIUM).exists():
        print(f"screenshots: {CHROMIUM} is missing: apt-get install chromium", file=sys.stderr)
        return 2
    binary = rerun_binary()
    if binary is None:
        print("screenshots: the rerun viewer is missing: pip install -e '.[viz]'", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="fairway-shots-"))
    work.mkdir(parents=True, exist_ok=True)
    rrd = work / "fleet.rrd"
    grpc, web = free_port(), free_port()
    disable_analytics(binary, config_home())
    procs: list[Process] = []
    httpd = None
    try:
        viewer = Process("rerun-web", [binary, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web),
                                       f"rerun+http://127.0.0.1:{grpc}/proxy"], work / "viewer.log",
                         env=private_env())
        procs.append(viewer)
        viewer.wait_log("Hosting a web-viewer", 60)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS)
            try:
                if args.only in (None, "live"):
                    # 1. The live view: the viewer connects as soon as the dispatcher serves it (a short history to
                    # catch up with on a software renderer); the picture is taken once the fleet is busy.
                    live = demo(args, work / "live", ["--rerun-grpc", f"127.0.0.1:{grpc}", "--rrd", ""], procs,
                                until="live view:")
                    page = browser.new_page(viewport=LIVE_VIEWPORT)
                    page.route("**/*", only_local)
                    url = f"rerun+http://127.0.0.1:{grpc}/proxy"
                    page.goto(f"http://127.0.0.1:{web}/?persist=0&url={urllib.parse.quote(url, safe='')}")
                    log("live view: connected; waiting for a busy fleet")
                    busy(live)
                    operator_controls(live)
                    time.sleep(LIVE_LAG_S)
                    shoot(page)  # returns once the viewer draws frames again
                    time.sleep(20)
                    shoot(page, out / "live-view.png")
                    page.close()
                    stop(live)
                if args.only in (None, "recording"):
                    # 2. A recording: a short run stopped while its fleet is busy (it ends at that moment), opened after.
                    recorded = demo(args, work / "recorded", ["--rrd", str(rrd)], procs)
                    busy(recorded)
                    t_busy = time.time()
                    time.sleep(90)
                    t_stop = time.time()
                    stop(recorded)
                    log(f"recording {rrd} ({rrd.stat().st_size / 1e6:.1f} MB)")
                    # the moment shown: all carts up, as many of them as can be near the clubhouse (its end has them
                    # grey, offline, as the demo stopped them one by one)
                    moment, spot = busy_moment(rrd, t_busy, t_stop)
                    log(f"recording: shown at {iso(moment)}, zoomed on map pixel {spot[0]:.0f}, {spot[1]:.0f}")
                    httpd = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(QuietFiles, directory=str(work)))
                    threading.Thread(target=httpd.serve_forever, daemon=True).start()
                    url = f"http://127.0.0.1:{httpd.server_address[1]}/{rrd.name}"
                    page = browser.new_page(viewport=RECORDING_VIEWPORT)
                    page.route("**/*", only_local)
                    page.goto(f"http://127.0.0.1:{web}/?persist=0&url={urllib.parse.quote(url, safe='')}")
                    log("recording: loading, waiting for the picture to settle")
                    settle(page, work / "recording-end.png", course_clip(RECORDING_VIEWPORT), max_s=1800)
                    # the viewer follows the newest data (the layout's play state; a URL's #when=wall@TIME does not
                    # hold against it): pause it and click the time bar at the moment
                    t_first, t_last = time_range(rrd)
                    seek(page, RECORDING_VIEWPORT, (moment - t_first) / (t_last - t_first))
                    time.sleep(30)
                    shoot(page, out / "recording.png")
                    # the same moment, the Carts tab beside the log
                    x0 = RECORDING_VIEWPORT["width"] * COLUMNS[0] / sum(COLUMNS)
                    page.mouse.click(x0 + CARTS_TAB_DX, TOP_BAR + TITLE / 2)
                    time.sleep(20)
                    # ... and zoomed in on the carts near the clubhouse: their true outlines
                    zoom_on(page, RECORDING_VIEWPORT, spot, steps=ZOOM_STEPS)
                    time.sleep(30)
                    shoot(page, out / "recording-zoomed.png")
            finally:
                browser.close()
    finally:
        if httpd is not None:
            httpd.shutdown()
        for proc in reversed(procs):
            proc.stop(timeout=180.0 if proc.name == "fleet-demo" else 5.0)  # the demo stops its own processes
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


def demo(args, work: Path, extra: list[str], procs: list[Process], until: str = "carts online") -> Process:
    """A fleet-demo with a steady stream of rides, returned once its log says ``until``."""
    work.mkdir(parents=True, exist_ok=True)
    proc = Process("fleet-demo", ["fleet-demo", "--carts", str(args.carts), "--rides", "5000", "--speedup", "10",
                                  "--mean-gap-s", "20", "--seed", "11", "--timeout-s", "7200", "--web-port", str(free_port()), "--workdir",
                                  str(work / "demo"), *extra], work / "demo.log", env=private_env())
    procs.append(proc)
    log(f"demo started (log {proc.log_path})")
    proc.wait_log(until, 600)
    return proc


def operator_controls(proc: Process) -> None:
    """What a course manager does on a busy day, with ``fleet-ops`` against the demo's router: a stretch of cart path
    closed for repair (150 m from any place, so no ride is left without its pickup or drop-off: a closure round
    the halfway hut was refused while a rider was on the way there) and a slow zone round the clubhouse (default
    course, course metres), so the view shows both."""
    m = re.search(r"site router on (tcp/127\.0\.0\.1:\d+)", proc.log_text())
    if m is None:
        log("operator controls: no router endpoint in the demo's log; the view shows none")
        return
    exe = str(Path(sys.executable).parent / "fleet-ops")
    for args in (["close-area", "300,435", "360,435", "360,490", "300,490", "--name", "path repair"],
                 ["slow-zone", "440,20", "560,20", "560,140", "440,140", "--max-speed", "9km/h", "--name",
                  "clubhouse"]):
        out = subprocess.run([exe, "--connect", m.group(1), *args], capture_output=True, text=True, timeout=60,
                             stdin=subprocess.DEVNULL, env=private_env())
        log(f"fleet-ops {args[0]}: exit {out.returncode}: {(out.stdout + out.stderr).strip()[:200]}")


def iso(ts: float) -> str:
    """Unix seconds in ISO 8601, UTC (``2026-12-15T13:58:17.250Z``)."""
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ts)) + f".{int(ts % 1 * 1000):03d}Z"


def busy(proc: Process) -> None:
    """Wait until the demo's fleet has BUSY_CARTS carts with a job."""
    wait_until(lambda: busy_carts(proc.log_text()) >= BUSY_CARTS or not proc.alive(), 900, "a busy fleet", 1.0)
    if not proc.alive():
        raise RuntimeError(f"the demo stopped: {proc.log_text()[-2000:]}")


def shoot(page, path: Path | None = None, tries: int = 4) -> None:
    """A screenshot, waiting as long as it takes the viewer to draw a frame (a busy software renderer may not for
    many minutes)."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    for attempt in range(tries):
        try:
            page.screenshot(path=str(path) if path else None, timeout=900_000)
            if path:
                log(f"wrote {path}")
            return
        except PlaywrightTimeout:
            log(f"no frame drawn in 15 minutes (attempt {attempt + 1} of {tries})")
    raise RuntimeError("the viewer drew no frame: the machine is too busy for a software renderer")


def stop(proc: Process) -> None:
    """SIGTERM, the demo's clean stop: it ends every process it started (a recording ends at that moment). Not
    SIGINT: a shell that starts this script in the background makes it and its children ignore SIGINT."""
    proc.signal(signal.SIGTERM)
    wait_until(lambda: not proc.alive(), 600, "the demo to stop", 0.5)  # it ends its processes one by one


def busy_carts(text: str) -> int:
    """Carts with a job in the demo's latest fleet line ("carts: 3 driving, 1 dwelling, 2 idle")."""
    lines = re.findall(r"\| carts: (.*)", text)
    if not lines:
        return 0
    return sum(int(n) for n, mode in re.findall(r"(\d+) (\w+)", lines[-1]) if mode in ("driving", "dwelling",
                                                                                        "waiting", "charging"))


if __name__ == "__main__":
    raise SystemExit(main())
