"""Regenerate the web page's screenshots in docs/ with the same headless Chromium as the tests.

    .venv/bin/python scripts/screenshots.py            # writes docs/figures/web/*.png, docs/screenshot.png

Starts router, netem (0.25 s), master, slave (real-time clock) and ``teleop web`` on a fresh
loopback port (tests/harness/web.py, with the operator's sine of paper-2dof-sine), opens the page
at 1280×720 and takes:

- ``initial.png``: the page once both robots move;
- ``delay.png``: after typing 400 ms into *Delay* and **Apply network** (the proxy confirmed it);
- ``reset.png``: a few seconds after **Reset run**;
- ``replay.png``: ``teleop replay --loop`` of a record made from the page's record button, on the
  page that command serves.

docs/screenshot.png (the README's) is a copy of ``initial.png`` at 1920×1080. A few minutes on
a 2-core machine (software WebGL).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.harness.net import free_port  # noqa: E402 - after the path is set
from tests.harness.web import CHROMIUM, FLAGS, WebStack, step, wait_for  # noqa: E402

OUT = ROOT / "docs" / "figures" / "web"
# The tests' scenario has the operator off; the screenshots show the paper's sine input.
SCENARIO = 'base = "paper-2dof-sine"\nduration = 600.0\n'


def _settle(page) -> None:  # noqa: ANN001 - a playwright Page
    """Give the software renderer a moment after a change (viser renders on demand)."""
    page.wait_for_timeout(2500)


def _shot(page, name: str) -> Path:  # noqa: ANN001
    _settle(page)
    path = OUT / name
    page.screenshot(path=str(path), timeout=120_000)
    step(f"wrote {path.relative_to(ROOT)}")
    return path


def _open(browser, url: str, width: int = 1280, height: int = 720):  # noqa: ANN001, ANN202
    page = browser.new_page(viewport={"width": width, "height": height})
    page.set_default_timeout(300_000)
    page.goto(url)
    page.wait_for_function("() => !document.body.innerText.includes('Connecting')")
    page.wait_for_function("() => { const m = window.__viserMutable; return m && m.camera"
                           " && m.nodeRefFromName['/master/arm/j1'] && m.nodeRefFromName['/slave/arm/j1']; }")
    # viser's "Software WebGL rendering detected" notice covers part of the view: close it.
    page.wait_for_timeout(1500)
    for button in page.locator(".mantine-Notification-closeButton").all():
        button.click(force=True)
    return page


def _says(page, text: str) -> bool:  # noqa: ANN001
    return page.evaluate("(t) => document.body.innerText.includes(t)", text)


def main() -> int:
    from playwright.sync_api import sync_playwright

    import tests.harness.web as harness

    OUT.mkdir(parents=True, exist_ok=True)
    harness.SCENARIO = SCENARIO
    tmp = Path(tempfile.mkdtemp(prefix="teleop-shots-"))
    # Real time: a record of a lockstep run mixes simulated send times with the stats' wall
    # times, and its replay's time axis spans from 0 to today (see the report of issue 18).
    stack = WebStack(tmp, clock="realtime")
    replay: subprocess.Popen | None = None
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
            page = _open(browser, stack.url)
            wait_for(lambda: _says(page, "tracking error (q_ref − q)"), 240.0, "the slave's states", step=0.5)
            page.wait_for_timeout(6000)  # a few seconds of plots
            _shot(page, "initial.png")
            big = _open(browser, stack.url, 1920, 1080)
            big.wait_for_timeout(6000)
            shutil.copy(_shot(big, "initial-1920x1080.png"), ROOT / "docs" / "screenshot.png")
            big.close()

            page.get_by_role("button", name="Start recording").click(force=True)
            page.get_by_label("Delay master → slave (ms)").fill("400")
            page.get_by_label("Delay slave → master (ms)").fill("400")
            page.wait_for_timeout(300)
            page.get_by_role("button", name="Apply network").click(force=True)
            wait_for(lambda: _says(page, "netem now: delay 400 ms"), 120.0, "the proxy to confirm 400 ms", step=0.5)
            page.wait_for_timeout(5000)
            _shot(page, "delay.png")

            page.get_by_role("button", name="Reset run").click(force=True)
            page.wait_for_timeout(4000)
            _shot(page, "reset.png")
            page.get_by_role("button", name="Stop recording").click(force=True)
            wait_for(lambda: _says(page, "Record: saved"), 60.0, "the record", step=0.5)
            record = next((tmp / "rec").glob("*.mcap"))
            page.close()

            log = (tmp / "replay.log").open("w")
            replay = subprocess.Popen(
                [sys.executable, "-m", "teleop_lab.shared.cli", "replay", str(record), "--loop",
                 "-e", stack.endpoint, "-m", "client", "--prefix", "replay", "--port", str(free_port()),
                 "--rate", "15", "--lighting", "simple"], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
            url = wait_for(lambda: (m := re.search(r"serving (http://\S+)", (tmp / "replay.log").read_text()))
                           and m.group(1), 120.0, "teleop replay's page", step=0.5)
            page = _open(browser, str(url))
            wait_for(lambda: _says(page, "REPLAY"), 120.0, "the replay banner", step=0.5)
            page.wait_for_timeout(6000)
            _shot(page, "replay.png")
            browser.close()
    finally:
        if replay is not None:
            replay.terminate()
            replay.wait(timeout=10)
        stack.stop()
        time.sleep(0.5)
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
