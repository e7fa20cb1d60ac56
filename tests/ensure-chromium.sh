#!/bin/sh
# Browser tests need Debian's chromium (/usr/bin/chromium); Playwright drives it (no `playwright install`).
# Installs it with apt-get where it can (root on Debian/Ubuntu); elsewhere says why the browser tests will be
# skipped. With FAIRWAY_REQUIRE_BROWSER=1 (.ci/run) a browser that cannot be had is an error.
set -u
if command -v chromium >/dev/null 2>&1 || [ -x /usr/bin/chromium ] || [ -n "${FAIRWAY_CHROMIUM:-}" ]; then
    exit 0
fi
why=""
if [ "$(id -u)" != 0 ]; then
    why="not root (run 'apt-get install -y chromium' as root)"
elif ! command -v apt-get >/dev/null 2>&1; then
    why="no apt-get on this machine (install chromium and set FAIRWAY_CHROMIUM=/path/to/chromium)"
else
    echo "installing Debian's chromium for the browser tests (apt-get install -y chromium)"
    if (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/tmp/fairway-chromium.log 2>&1; then
        exit 0
    fi
    why="apt-get install chromium failed (see /tmp/fairway-chromium.log)"
fi
if [ "${FAIRWAY_REQUIRE_BROWSER:-}" = 1 ]; then
    echo "ensure-chromium: no chromium for the browser tests: $why" >&2
    exit 1
fi
echo "ensure-chromium: browser tests will be skipped: $why"
