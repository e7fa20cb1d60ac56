"""Screenshots of the operator's view, live and recorded, as a person sees them: ``make screenshots-viewer``.

    .venv/bin/python docs/screenshots.py [--out docs/images] [--carts 8] [--keep DIR]

It runs ``fleet-demo`` with a live view (``--rerun-grpc``), then a short one with a recording (``--rrd``), opens
the rerun web viewer in headless Chromium (Debian's ``/usr/bin/chromium``, driven by playwright from the ``test``
extra, as the rider page's browser tests; playwright's own browser download is not used) and saves:

- ``live-view.png``: the viewer connected to the running dispatcher, once the fleet is busy;
- ``live-view-zoomed.png``: the same, zoomed in on the clubhouse (the carts' true outlines);
- ``recording.png``: the recording, opened after that demo was stopped while busy (it ends at that moment).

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

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-unsafe-swiftshader", "--use-angle=swiftshader"]
LIVE_VIEWPORT = {"width": 1280, "height": 720}  # a live view redraws all the time: fewer pixels for the software
RECORDING_VIEWPORT = {"width": 1600, "height": 900}  # renderer
BUSY_CARTS = 5  # take the live screenshot once this many carts have a job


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


def course_rect(viewport: dict) -> tuple[float, float, float, float]:
    """(x, y, width, height) of the course view's drawing area on the page, from the layout's shares
    (dispatcher.viz.blueprint: left column 1.9 of 2.9, course 5.2 of 6.2 of it)."""
    width = viewport["width"] * 1.9 / 2.9
    height = (viewport["height"] - TOP_BAR - TIME_BAR) * 5.2 / 6.2 - TITLE
    return 0.0, TOP_BAR + TITLE, width, height


def course_clip(viewport: dict) -> dict:
    x, y, w, h = course_rect(viewport)
    return {"x": x, "y": y, "width": w, "height": h}


def zoom_on(page, viewport: dict, x_frac: float, y_frac: float, steps: int = 4) -> None:
    """Zoom the course view in around a point given as fractions of the map (0, 0 = top left)."""
    x0, y0, w, h = course_rect(viewport)
    scale = min(w / 1000.0, h / 720.0)  # the default course is 1000 x 720 m, drawn centred
    x = x0 + (w - 1000.0 * scale) / 2 + 1000.0 * scale * x_frac
    y = y0 + (h - 720.0 * scale) / 2 + 720.0 * scale * y_frac
    page.mouse.move(x, y)
    page.keyboard.down("Control")  # the viewer zooms on Ctrl + wheel (a plain wheel pans)
    try:
        for _ in range(steps):
            page.mouse.wheel(0, -120)  # one notch of a mouse wheel
            time.sleep(2.0)
    finally:
        page.keyboard.up("Control")
    page.mouse.move(viewport["width"] * 0.75, TOP_BAR / 2)  # off the map: no hover tooltip in the picture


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
                    time.sleep(30)
                    shoot(page)  # returns once the viewer draws frames again
                    time.sleep(20)
                    shoot(page, out / "live-view.png")
                    zoom_on(page, LIVE_VIEWPORT, 0.5, 0.93, steps=3)  # the clubhouse, its parking and chargers
                    time.sleep(20)
                    shoot(page, out / "live-view-zoomed.png")
                    page.close()
                    stop(live)
                if args.only in (None, "recording"):
                    # 2. A recording: a short run stopped while its fleet is busy (it ends at that moment), opened after.
                    recorded = demo(args, work / "recorded", ["--rrd", str(rrd)], procs)
                    busy(recorded)
                    time.sleep(60)
                    stop(recorded)
                    log(f"recording {rrd} ({rrd.stat().st_size / 1e6:.1f} MB)")
                    httpd = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(QuietFiles, directory=str(work)))
                    threading.Thread(target=httpd.serve_forever, daemon=True).start()
                    url = f"http://127.0.0.1:{httpd.server_address[1]}/{rrd.name}"
                    page = browser.new_page(viewport=RECORDING_VIEWPORT)
                    page.route("**/*", only_local)
                    page.goto(f"http://127.0.0.1:{web}/?persist=0&url={urllib.parse.quote(url, safe='')}")
                    log("recording: loading, waiting for the picture to settle")
                    settle(page, out / "recording.png", course_clip(RECORDING_VIEWPORT), max_s=1800)
                    log(f"wrote {out / 'recording.png'}")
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
                                  "--mean-gap-s", "20", "--seed", "11", "--timeout-s", "7200", "--web-port", "0", "--workdir",
                                  str(work / "demo"), *extra], work / "demo.log", env=private_env())
    procs.append(proc)
    log(f"demo started (log {proc.log_path})")
    proc.wait_log(until, 600)
    return proc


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
