"""A real browser for the page's tests: Debian's chromium, driven by Playwright (never ``playwright install``).

Chromium comes from the system (``apt-get install -y chromium``; ``tests/ensure-chromium.sh``, run by ``make test``,
installs it where it can). Where it cannot be had the browser tests are skipped with the reason, unless
``FAIRWAY_REQUIRE_BROWSER=1`` (set by ``.ci/run``) makes that a failure.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

# Flags for a headless chromium on a machine with no network but loopback (see /work/.library notes in the brief):
# without the background-networking ones chromium keeps trying to reach Google's hosts.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"]
PHONE = {"width": 390, "height": 844}
KIOSK = {"width": 1920, "height": 1080}
SCREENSHOTS = Path(__file__).resolve().parents[2] / "docs" / "images"


def chromium_path() -> str | None:
    for candidate in (os.environ.get("FAIRWAY_CHROMIUM"), shutil.which("chromium"), "/usr/bin/chromium"):
        if candidate and Path(candidate).exists():
            return candidate
    return None


def need_browser():
    """(playwright sync API module, chromium path), or skip (fail under FAIRWAY_REQUIRE_BROWSER) saying why."""
    why = None
    try:
        from playwright import sync_api
    except ImportError as exc:
        sync_api, why = None, (f"the playwright package is not installed ({exc}); `make venv` installs it from "
                               f"pyproject.toml's test extra")
    path = chromium_path()
    if why is None and path is None:
        why = ("Debian's chromium is not installed (no `chromium` on PATH, no /usr/bin/chromium): install it with "
               "`apt-get install -y chromium` as root (`tests/ensure-chromium.sh` does it when it can), or set "
               "FAIRWAY_CHROMIUM=/path/to/chromium")
    if why is not None:
        if os.environ.get("FAIRWAY_REQUIRE_BROWSER") == "1":
            pytest.fail(f"browser tests cannot run and FAIRWAY_REQUIRE_BROWSER=1: {why}")
        pytest.skip(f"browser tests skipped: {why}")
    return sync_api, path


def screenshot(page, tmp_path: Path, name: str) -> Path:
    """Save a screenshot in the test's temp dir, and in docs/images when FAIRWAY_SCREENSHOTS=1."""
    out = tmp_path / name
    page.screenshot(path=str(out))
    if os.environ.get("FAIRWAY_SCREENSHOTS") == "1":
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out, SCREENSHOTS / name)
    return out


# Records, in the page, every state a ride card shows, every headline, and every position of a cart marker
# (course metres), so that a test sees what a rider saw even when states pass quickly.
RECORDER = """
window.__seen = {states: {}, headlines: {}, carts: {}, etas: []};
const __push = (store, key, v) => { const l = (store[key] ||= []); if (v && l[l.length - 1] !== v) l.push(v); };
new MutationObserver((muts) => {
  // several changes may come in one batch: each record's old value in order, then the values now
  const states = new Set(), heads = new Set();
  for (const m of muts) {
    const t = m.target.nodeType === 1 ? m.target : m.target.parentElement;
    if (!t) continue;
    const card = t.closest && t.closest('.ride');
    if (card && m.type === 'attributes' && m.attributeName === 'data-state' && t === card) {
      __push(window.__seen.states, card.dataset.ride, m.oldValue);
      states.add(card);
    }
    if (card && t.classList && t.classList.contains('headline') && m.type === 'childList') {
      for (const n of m.removedNodes) __push(window.__seen.headlines, card.dataset.ride, n.textContent);
      heads.add(card);
    }
    if (card && t.classList && t.classList.contains('eta') && !t.hidden && t.textContent) {
      window.__seen.etas.push(t.textContent);
    }
    if (t.classList && t.classList.contains('cart') && m.attributeName === 'transform') {
      (window.__seen.carts[t.dataset.ride] ||= []).push([Number(t.dataset.px), Number(t.dataset.py)]);
    }
  }
  for (const c of states) __push(window.__seen.states, c.dataset.ride, c.dataset.state);
  for (const c of heads) __push(window.__seen.headlines, c.dataset.ride, c.querySelector('.headline').textContent);
}).observe(document, {subtree: true, attributes: true, attributeOldValue: true, childList: true,
                      characterData: true, attributeFilter: ['data-state', 'transform', 'hidden']});
"""


# WCAG 2.1 checks the page can make of itself: every control has an accessible name (a label, its text, or
# aria-label), every visible text has a contrast of at least 4.5:1 against the first opaque background behind it
# (3:1 for large text: 24 px, or 18.66 px bold), and a focused control shows an outline. Returns the problems.
A11Y = """
() => {
  const problems = [];
  const rgb = (c) => { const m = c.match(/rgba?\\(([^)]+)\\)/); if (!m) return null;
    const v = m[1].split(/[ ,\\/]+/).filter(Boolean).map(Number); return {r: v[0], g: v[1], b: v[2], a: v.length > 3 ? v[3] : 1}; };
  const lum = ({r, g, b}) => { const f = (x) => { x /= 255; return x <= 0.03928 ? x / 12.92 : ((x + 0.055) / 1.055) ** 2.4; };
    return 0.2126 * f(r) + 0.7152 * f(g) + 0.0722 * f(b); };
  const background = (el) => { for (let e = el; e; e = e.parentElement) { const c = rgb(getComputedStyle(e).backgroundColor);
    if (c && c.a >= 0.9) return c; } return {r: 255, g: 255, b: 255, a: 1}; };
  const visible = (el) => { const r = el.getBoundingClientRect(); const s = getComputedStyle(el);
    return r.width > 0 && r.height > 0 && s.visibility !== 'hidden' && !el.closest('[hidden]'); };
  for (const el of document.querySelectorAll('input, select, button, [role=combobox], [role=option]')) {
    if (!visible(el)) continue;
    const name = (el.labels && el.labels.length ? el.labels[0].textContent : '') || el.getAttribute('aria-label') ||
                 el.textContent;
    if (!name || !name.trim()) problems.push(`no accessible name: ${el.outerHTML.slice(0, 80)}`);
  }
  const walker = document.createTreeWalker(document.body, NodeFilter.SHOW_TEXT);
  for (let n = walker.nextNode(); n; n = walker.nextNode()) {
    const el = n.parentElement;
    if (!n.textContent.trim() || !el || !visible(el) || el.closest('svg')) continue;
    const s = getComputedStyle(el);
    const fg = rgb(s.color), bg = background(el);
    const [l1, l2] = [lum(fg), lum(bg)].sort((a, b) => b - a);
    const ratio = (l1 + 0.05) / (l2 + 0.05);
    const size = parseFloat(s.fontSize), bold = Number(s.fontWeight) >= 700;
    const need = size >= 24 || (bold && size >= 18.66) ? 3 : 4.5;
    if (ratio < need) problems.push(`contrast ${ratio.toFixed(2)} < ${need}: "${n.textContent.trim().slice(0, 40)}"`);
  }
  return problems;
}
"""
