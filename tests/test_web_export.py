"""Data out of the page, in a real headless Chromium: the recording and the plots' data as downloads.

Router, netem (0.25 s), master, slave (lockstep) and ``teleop web`` run as processes
(tests/harness/web.py). Through the page, with real mouse clicks, the test records a few seconds
of the run and downloads the file into the browser (viser's file transfer, as through an SSH
tunnel), then pauses the plots and exports them as CSV. It checks:

- the downloaded recording is byte for byte the file the page wrote, reads as a finished MCAP with
  the project's reader, and holds the run's messages (every 1 kHz stream, consecutive sequence
  numbers, the same counts as the file on the server);
- the CSV holds exactly what the plots draw: its columns are the plots' series (titles, units,
  labels) and its values those of the uPlot data a second viser client receives;
- pausing freezes the plots' data, resuming moves it again;
- the live readout shows the tracking error and the delay each way (the proxy's 250 ms).
"""

from __future__ import annotations

import csv
import io
import time
from pathlib import Path

import numpy as np

from teleop_lab.shared.record.mcap_reader import read_record
from tests.harness.web import FLAGS, WebStack, chromium_or_skip, step, wait_for

STREAMS = ("/master/state", "/slave/state", "/link/master/state", "/link/slave/state")


def _uplots(client) -> list[dict]:  # noqa: ANN001 - a ViserClient
    """The uPlot components as the websocket client holds them, in page order."""
    with client._lock:
        items = [dict(e) for e in client.gui.values() if e["type"] == "GuiUplotMessage"]
    return sorted(items, key=lambda e: e.get("order", 0.0))


def _array(a: object) -> np.ndarray:
    # tests/harness/viser_client.py resolves viser's binary placeholders into numpy arrays.
    assert isinstance(a, np.ndarray), type(a)
    return a


def test_page_downloads_the_recording_and_exports_the_plots(tmp_path: Path) -> None:
    executable = chromium_or_skip()
    from playwright.sync_api import sync_playwright

    from tests.harness.viser_client import ViserClient

    stack = WebStack(tmp_path)
    client = None
    try:
        step(f"stack up at {stack.url}")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=executable, args=FLAGS, headless=True)
            page = browser.new_page(viewport={"width": 1280, "height": 720}, accept_downloads=True)
            page.set_default_timeout(300_000)  # generous: the machine is shared
            page.goto(stack.url)
            page.wait_for_function("() => !document.body.innerText.includes('Connecting')")
            client = ViserClient(stack.url)

            def says(text: str) -> bool:
                return page.evaluate("(t) => document.body.innerText.includes(t)", text)

            # The live readout: the delay each way as the proxy measures it (lockstep: exactly 250 ms).
            wait_for(lambda: says("delay master → slave 250 ms, slave → master 250 ms") and says("tracking error"),
                     240.0, "the live readout", step=0.5)
            # Record a few seconds of the run, from the page.
            page.get_by_role("button", name="Start recording").click(force=True)
            wait_for(lambda: says("recording to"), 60.0, "the record to start", step=0.3)
            wait_for(lambda: any(" messages," in md and int(md.split(" messages,")[0].split()[-1]) >= 8000
                                 for md in client.markdown() if "recording to" in md),
                     240.0, "8000 messages in the record", step=0.5)
            page.get_by_role("button", name="Stop recording").click(force=True)
            wait_for(lambda: says("Record: saved"), 60.0, "the record to be saved", step=0.3)
            with page.expect_download(timeout=120_000) as info:
                page.get_by_role("button", name="Download recording").click(force=True)
            download = info.value
            got = tmp_path / "downloaded.mcap"
            download.save_as(got)
            on_disk = sorted((tmp_path / "rec").glob("*.mcap"))
            assert len(on_disk) == 1, on_disk
            assert download.suggested_filename == on_disk[0].name
            assert got.read_bytes() == on_disk[0].read_bytes()
            rec, disk = read_record(got), read_record(on_disk[0])
            assert rec.finalized and not rec.error, rec.error
            counts = {t: len(rec.messages.get(t, [])) for t in STREAMS}
            assert counts == {t: len(disk.messages.get(t, [])) for t in STREAMS}
            assert min(counts.values()) >= 1000, counts  # seconds of every 1 kHz stream
            for topic in ("/master/state", "/slave/state"):
                seqs = [m.sequence for m in rec.messages[topic]]
                assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), f"{topic}: a gap or a repeat"
            step(f"recording downloaded: {got.stat().st_size} bytes, {counts}")

            # A wall applied from the page: sent, then confirmed from the slave's stats, in words.
            page.get_by_label("Wall position (m)").fill("0.3")
            page.wait_for_timeout(300)
            page.get_by_role("button", name="Apply wall").click(force=True)
            wait_for(lambda: says("wall off at 0.3 m") and says("applied by the slave"), 60.0,
                     "the slave to confirm the wall", step=0.3)
            # The status panel judges its figures, thresholds shown.
            page.get_by_role("tab", name="Status").click(force=True)
            wait_for(lambda: says("%, fine") and says("Verdicts:") and says("fine ≤ 0.1 %"), 60.0,
                     "the status verdicts", step=0.5)
            page.get_by_role("tab", name="Plots").click(force=True)

            # Pause the plots: their data stop changing (as the second client receives them).
            page.get_by_role("button", name="Pause plots").click(force=True)
            wait_for(lambda: says("Resume plots"), 60.0, "the pause button to read Resume")
            time.sleep(1.0)  # whatever redraw was under way has reached the client
            before = [_array(x).copy() for x in _uplots(client)[0]["data"]]
            time.sleep(2.0)  # 30 UI ticks at 15 Hz: a running plot would have moved
            plots = _uplots(client)
            assert all(np.array_equal(a, _array(b)) for a, b in zip(before, plots[0]["data"], strict=True))

            with page.expect_download(timeout=120_000) as info:
                page.get_by_role("button", name="Export plots (CSV)").click(force=True)
            text = Path(info.value.path()).read_text()
            rows = list(csv.reader(io.StringIO(text)))
            header, body = rows[0], np.array([[float(v) if v else np.nan for v in r] for r in rows[1:]])
            expected = ["t_s"]
            for p in plots:
                expected += [f"{p['title']}: {s['label']}" for s in p["series"][1:]]
            assert header == expected
            assert len(plots) == 6 and len(header) == 1 + 2 * 3 + 2 * 3 + 2 * 2  # 2-DOF: 3 per joint, 2 per axis
            column = 1
            for p in plots:
                x, *ys = (_array(a) for a in p["data"])
                assert np.array_equal(body[:, 0], x)
                for y in ys:
                    assert np.array_equal(body[:, column], y, equal_nan=True), header[column]
                    column += 1
            assert len(body) >= 20 and np.isfinite(body[:, 1:7]).all()  # positions: always finite
            step(f"CSV: {len(body)} rows x {len(header)} columns, equal to the plots' data")

            page.get_by_role("button", name="Resume plots").click(force=True)
            wait_for(lambda: not np.array_equal(_array(_uplots(client)[0]["data"][0]), before[0]), 60.0,
                     "the plots to move again", step=0.3)
            browser.close()
    finally:
        if client is not None:
            client.close()
        stack.stop()
