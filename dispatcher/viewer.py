"""``fleet-view``: open the rerun viewer on a recording or on a running dispatcher, privately.

    fleet-view demo.rrd                       # a recording (fleet-demo, fleet-dispatcher --rrd)
    fleet-view 127.0.0.1:9876                 # a dispatcher started with --rerun-grpc 127.0.0.1:9876
    fleet-view --web demo.rrd                 # the web viewer instead, at http://127.0.0.1:PORT
    fleet-view --save live.rrd 127.0.0.1:9876 # no window: save what a viewer receives (until the stream ends)
    fleet-view --print demo.rrd               # only print the rerun command it would run

It runs the ``rerun`` viewer installed with fairway (the ``viz`` extra) with:
- usage analytics off: the viewer of rerun 0.41 sends usage data unless its config file says
  ``analytics_enabled: false`` (it does not read ``RERUN_ANALYTICS``); it skips analytics altogether when ``CI`` is
  set. So the viewer runs with ``CI=1``, without ``FORCE_RERUN_ANALYTICS``, and with ``XDG_CONFIG_HOME`` pointing
  at a directory whose ``rerun/analytics.json`` has analytics disabled (the caller's ``XDG_CONFIG_HOME`` if set,
  as ``make`` sets it to ``.venv/xdg``; else ``.venv/xdg`` of the venv fleet-view runs from; else
  ``~/.config/fairway``), written by ``rerun analytics disable`` on first use;
- its own servers bound to 127.0.0.1 (``--bind 127.0.0.1``; rerun's default is every interface) on a free port
  (``--port auto``, so it never takes over the port of a dispatcher's live view).
Exit status: the viewer's, or 2 when the target or the viewer cannot be found.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

LOOPBACK = "127.0.0.1"


def rerun_binary() -> str | None:
    """The ``rerun`` command installed beside this Python (the venv), else the one on PATH."""
    here = Path(sys.executable).parent / "rerun"
    return str(here) if here.exists() else shutil.which("rerun")


def config_home() -> Path:
    """Where the viewer's config (and so its analytics switch) lives for fairway."""
    if os.environ.get("XDG_CONFIG_HOME"):
        return Path(os.environ["XDG_CONFIG_HOME"])
    if sys.prefix != sys.base_prefix:
        return Path(sys.prefix) / "xdg"
    return Path.home() / ".config" / "fairway"


def private_env(base: dict | None = None, xdg: Path | None = None) -> dict:
    """An environment in which rerun programs send no usage data (see the module doc)."""
    env = dict(os.environ if base is None else base)
    env.pop("FORCE_RERUN_ANALYTICS", None)
    env["CI"] = "1"
    env["XDG_CONFIG_HOME"] = str(xdg or config_home())
    return env


def analytics_disabled(xdg: Path) -> bool:
    """True when ``xdg``'s rerun config says analytics are off."""
    try:
        return json.loads((xdg / "rerun" / "analytics.json").read_text()).get("analytics_enabled") is False
    except (OSError, ValueError, AttributeError):
        return False


def disable_analytics(binary: str, xdg: Path) -> None:
    """Write ``analytics_enabled: false`` into ``xdg``'s rerun config (``rerun analytics disable``, run with CI=1
    so that the command itself reports nothing)."""
    if analytics_disabled(xdg):
        return
    xdg.mkdir(parents=True, exist_ok=True)
    subprocess.run([binary, "analytics", "disable"], env=private_env(xdg=xdg), stdin=subprocess.DEVNULL,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=60, check=False)


def target_url(target: str) -> str:
    """A recording path as it is; ``HOST:PORT`` or ``PORT`` of a live view as its rerun URL."""
    if target.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        return target
    host, sep, port = target.rpartition(":")
    if port.isdigit() and (sep == "" or "/" not in host) and not Path(target).exists():
        return f"rerun+http://{host or LOOPBACK}:{port}/proxy"
    return target


def command(binary: str, targets: list[str], web: bool = False, save: str | None = None,
            extra: list[str] | None = None) -> list[str]:
    """The rerun command line: servers on 127.0.0.1, a free port, the targets."""
    args = [binary, "--bind", LOOPBACK, "--port", "auto"]
    if web:
        args += ["--web-viewer", "--web-viewer-port", "0"]
    if save:
        args += ["--save", save]
    return args + list(extra or []) + [target_url(t) for t in targets]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fleet-view", description="Open the rerun viewer on a fairway recording or a "
                                "live dispatcher, with usage analytics off and bound to 127.0.0.1.",
                                epilog="Other options are passed to rerun (e.g. --memory-limit 4GB).")
    p.add_argument("targets", nargs="+", metavar="RECORDING_OR_HOST:PORT",
                   help="a .rrd file, or the HOST:PORT of a dispatcher's --rerun-grpc live view")
    p.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 instead of a window")
    p.add_argument("--save", metavar="FILE", help="no window: save everything a viewer receives to FILE (.rrd), "
                   "until the live stream ends")
    p.add_argument("--print", dest="print_only", action="store_true", help="print the command, do not run it")
    args, extra = p.parse_known_args(argv)
    binary = rerun_binary()
    if binary is None:
        print("fleet-view: the rerun viewer is not installed: install fairway with its viz extra "
              "(pip install -e '.[viz]', or make venv)", file=sys.stderr)
        return 2
    for t in args.targets:
        url = target_url(t)
        if not url.startswith("rerun") and not Path(url).exists():
            print(f"fleet-view: {t}: no such recording; give a .rrd file or the HOST:PORT of a dispatcher started "
                  "with --rerun-grpc (e.g. 127.0.0.1:9876)", file=sys.stderr)
            return 2
    xdg = config_home()
    cmd = command(binary, args.targets, web=args.web, save=args.save, extra=extra)
    if args.print_only:
        print(f"CI=1 XDG_CONFIG_HOME={xdg} " + " ".join(cmd))
        return 0
    disable_analytics(binary, xdg)
    try:
        return subprocess.call(cmd, env=private_env(xdg=xdg))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
