"""Starting and stopping fairway processes (used by ``fleet-demo`` and the integration tests).

Each child runs in its own process group with its output in a log file; it is ended by its pid/process group
only (SIGTERM, then SIGKILL after a deadline), never by name. Nothing here sleeps blindly: waits poll a condition
until a deadline.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

BIN = Path(sys.executable).parent


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_free(port: int) -> bool:
    """Whether nothing listens on 127.0.0.1:``port`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def wait_until(predicate: Callable[[], Any], timeout: float, what: str, interval: float = 0.05):
    """Poll ``predicate`` until it returns something truthy; raise TimeoutError naming ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(interval)


def child_env(extra: dict | None = None) -> dict:
    """Environment for children: unbuffered output, rerun's usage analytics off (see :mod:`dispatcher.viewer`:
    CI=1, no FORCE_RERUN_ANALYTICS, a config dir whose analytics switch is off), and whatever the caller adds."""
    from .viewer import private_env

    env = private_env(dict(os.environ, PYTHONUNBUFFERED="1"))
    env.update(extra or {})
    return env


class Process:
    """One child process in its own process group, logging to ``log_path``."""

    def __init__(self, name: str, args: list[str], log_path: Path, env: dict | None = None):
        self.name = name
        exe = BIN / args[0]
        self.args = [str(exe) if exe.exists() else args[0], *args[1:]]
        self.log_path = Path(log_path)
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
        self.popen = subprocess.Popen(self.args, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      start_new_session=True, env=child_env(env))
        self.pid = self.popen.pid

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def alive(self) -> bool:
        return self.popen.poll() is None

    def wait_log(self, text: str, timeout: float) -> None:
        """Wait until the log contains ``text``; fail early if the process exits first."""
        wait_until(lambda: text in self.log_text() or not self.alive(), timeout, f"{self.name} to log {text!r}")
        if text not in self.log_text():
            raise RuntimeError(f"{self.name} exited with {self.popen.returncode} before logging {text!r}:\n"
                               f"{self.log_text()[-3000:]}")

    def signal(self, sig: int) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.pid, sig)

    def stop(self, timeout: float = 5.0) -> int | None:
        """SIGTERM, wait up to ``timeout`` s, then SIGKILL the process group. Returns the exit code."""
        if self.alive():
            self.signal(signal.SIGCONT)
            self.signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.signal(signal.SIGKILL)
                self.popen.wait(5)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.pid, signal.SIGKILL)  # anything the child left behind in its group
        if not self._log.closed:
            self._log.close()
        return self.popen.returncode

    def kill(self) -> None:
        self.signal(signal.SIGKILL)
        self.popen.wait(5)
