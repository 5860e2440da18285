"""The 3-D view frames both robots, both labels and the wall, in a real headless Chromium.

The page runs in process (a viser server and a real Zenoh session; the test publishes the sites'
stats and states on a second session, so the labels carry their longest texts). For each browser
viewport, Chromium loads the page, reports its canvas with its camera as any browser does, and the
page frames the scene for it (web.framing). The test then reads, in the page:

- the robots' and the wall's meshes, projected with the page's own camera to screen pixels;
- each label's pixels: labels are WebGL text, not DOM, so the test screenshots the canvas with the
  label shown and hidden (from the server, as the page itself would) and takes the pixels that
  differ. A label cut by the canvas edge has pixels on that edge; a label out of view, none.

Each must lie inside the canvas (the part of the window between the two panels), not on its edge.
Then *Save view (PNG)*, clicked in the page, must download the view the canvas shows: the same
size and pixels (but for the page's notifications and orientation widget), the labels' text in it.
"""

from __future__ import annotations

import io
import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import viser
from PIL import Image

from teleop_lab.shared.codec import encode
from teleop_lab.shared.messages import MasterState, SlaveState
from teleop_lab.shared.scenario import load
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.web.app import LABEL_HEIGHT_PX, WebApp
from teleop_lab.web.bus import Bus
from tests.harness.net import free_port
from tests.harness.web import FLAGS, chromium_or_skip, step, wait_for

VIEWPORTS = [(1280, 720), (1920, 1080)]

# Each mesh under a node, its bounding box's corners projected with the page's camera: the node's
# screen box (left, top, right, bottom), or null if nothing of it is drawn.
JS_BOX = """
(name) => {
  const m = window.__viserMutable, root = m.nodeRefFromName[name];
  if (!root || !m.camera || !m.canvas) return null;
  root.updateWorldMatrix(true, true);
  const V = root.position.constructor, rect = m.canvas.getBoundingClientRect();
  let b = null;
  root.traverse((o) => {
    if (!o.isMesh || !o.geometry) return;
    for (let p = o; p; p = p.parent) if (!p.visible) return;
    o.geometry.computeBoundingBox();
    const bb = o.geometry.boundingBox;
    for (const x of [bb.min.x, bb.max.x]) for (const y of [bb.min.y, bb.max.y]) for (const z of [bb.min.z, bb.max.z]) {
      const n = new V(x, y, z).applyMatrix4(o.matrixWorld).project(m.camera);
      const sx = rect.left + (n.x * 0.5 + 0.5) * rect.width, sy = rect.top + (-n.y * 0.5 + 0.5) * rect.height;
      b = b ? [Math.min(b[0], sx), Math.min(b[1], sy), Math.max(b[2], sx), Math.max(b[3], sy)] : [sx, sy, sx, sy];
    }
  });
  return b;
}
"""
# The page's notifications (e.g. "Software WebGL rendering detected"): HTML laid over the canvas.
JS_OVERLAYS = """() => [...document.querySelectorAll('[class*="Notification-root"]')].map((e) => {
  const r = e.getBoundingClientRect(); return [r.left, r.top, r.right, r.bottom]; })"""
# The orientation widget viser draws in the canvas's bottom-left corner (not part of a render).
ORIENTATION_PX = 90
JS_CANVAS = """() => { const r = window.__viserMutable.canvas.getBoundingClientRect();
  return [r.left, r.top, r.right, r.bottom]; }"""


@pytest.fixture
def page_app(web_sessions, tmp_path: Path) -> Iterator[tuple[str, WebApp]]:  # noqa: ANN001
    """The page for paper-2dof-contact (its wall on), labels at their longest: sites report ismc-fd."""
    page_s, test_s = web_sessions
    keys = Keys("viewtest")
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    bus = Bus(page_s, keys, 2, query_timeout=0.5)
    try:
        app = WebApp(server, bus, load("paper-2dof-contact"), rate_hz=5.0, record_dir=tmp_path, lighting="simple")
        for site in ("master", "slave"):
            test_s.put(keys.stats(site), json.dumps({"loop": {}, "drops": {}, "counters": {},
                                                     "info": {"controller": "ismc-fd"}}))
        z2 = [0.0, 0.0]
        test_s.put(keys.master_state, encode(MasterState(seq=1, t_send=time.time(), q=z2, dq=z2, ddq=z2, tau_h=z2,
                                                         tau_f=z2, f_h=z2, f_e_echo=z2)))
        test_s.put(keys.slave_state, encode(SlaveState(seq=1, t_send=time.time(), q=z2, f_e=z2, q_ref=z2,
                                                       dq_hat=z2, ddq_hat=z2, dq_fd=z2, u=z2, I_e=z2, Omega=z2)))

        def labelled() -> bool:
            # The UI thread is not started: the test ticks, so nothing changes during the screenshots.
            now = time.time()
            app.tick(now)
            app.status(now)
            return app.slave_label.text.endswith("ismc-fd") and app.master_label.text.endswith("ismc-fd")

        wait_for(labelled, 10.0, "the labels to show the reported law", step=0.2)
        assert (app.master_label.text, app.slave_label.text) == ("MASTER · your side · ismc-fd",
                                                                 "SLAVE · remote robot · ismc-fd")
        yield f"http://127.0.0.1:{server.get_port()}", app
    finally:
        bus.close()
        server.stop()


def _settled(page, clip: dict) -> np.ndarray:  # noqa: ANN001 - a playwright Page
    """The canvas's pixels once two screenshots 0.5 s apart agree (viser renders on demand)."""
    last = None
    deadline = time.monotonic() + 180.0
    while time.monotonic() < deadline:
        shot = np.asarray(Image.open(io.BytesIO(page.screenshot(clip=clip, timeout=120_000))).convert("RGB"), int)
        if last is not None and np.array_equal(shot, last):
            return shot
        last = shot
        page.wait_for_timeout(500)
    raise AssertionError("the canvas never settled")


def _label_box(page, clip: dict, label: viser.LabelHandle) -> tuple[int, int, int, int]:  # noqa: ANN001
    """The label's pixels in the canvas (left, top, right, bottom; canvas coordinates).

    A label is one line of text: a changed region taller than three lines is not the label alone
    (something else was redrawn between the two screenshots), so it is measured again.
    """
    for _ in range(3):
        shown = _settled(page, clip)
        label.visible = False
        try:
            page.wait_for_timeout(500)
            hidden = _settled(page, clip)
        finally:
            label.visible = True
        ys, xs = np.nonzero(np.abs(shown - hidden).sum(axis=2) > 60)
        assert len(xs) > 50, f"label {label.text!r}: no pixels of it in the canvas"
        box = int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())
        if box[3] - box[1] < 3 * LABEL_HEIGHT_PX:
            return box
        step(f"label {label.text!r}: changed region {box} is not one line; measuring again")
    raise AssertionError(f"label {label.text!r}: could not isolate its pixels (last region {box})")


@pytest.mark.parametrize("viewport", VIEWPORTS, ids=[f"{w}x{h}" for w, h in VIEWPORTS])
def test_view_frames_both_robots_labels_and_wall(page_app, viewport: tuple[int, int],  # noqa: ANN001
                                                 artifacts: Path) -> None:
    executable = chromium_or_skip()
    from playwright.sync_api import sync_playwright

    url, app = page_app
    width, height = viewport
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=executable, args=FLAGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": width, "height": height}, accept_downloads=True)
            page.set_default_timeout(300_000)  # generous: the machine is shared
            page.goto(url)
            page.wait_for_function(
                "() => { const m = window.__viserMutable; const n = m && m.nodeRefFromName;"
                " return n && n['/master/arm/j1'] && n['/slave/arm/j2'] && n['/slave/wall'] && m.camera; }")
            left, top, right, bottom = page.evaluate(JS_CANVAS)
            cw, ch = round(right - left), round(bottom - top)
            # The page framed the scene for this canvas (the size this browser reported).
            wait_for(lambda: (cw, ch) in app._framed.values(), 120.0, f"the page to frame a {cw}x{ch} canvas")
            clip = {"x": left, "y": top, "width": right - left, "height": bottom - top}
            _settled(page, clip)  # the new camera is drawn
            boxes = {name: page.evaluate(JS_BOX, node) for name, node in
                     (("master", "/master/arm"), ("slave", "/slave/arm"), ("wall", "/slave/wall"))}
            page.screenshot(path=str(artifacts / f"web-view-{width}x{height}.png"))
            # The labels' pixels, without the ground: its grid's thin lines shift by a pixel
            # between two renders and would count as "changed" anywhere in the canvas.
            app.ground.visible = False
            for name, label in (("master label", app.master_label), ("slave label", app.slave_label)):
                x0, y0, x1, y1 = _label_box(page, clip, label)
                boxes[name] = [left + x0, top + y0, left + x1, top + y1]
            shot = _settled(page, clip)
            overlays = [[v - o for v, o in zip(box, (left, top, left, top), strict=True)]
                        for box in page.evaluate(JS_OVERLAYS)]
            with page.expect_download(timeout=300_000) as info:
                page.get_by_role("button", name="Save view (PNG)").click(force=True)
            saved = np.asarray(Image.open(info.value.path()).convert("RGB"), int)
            Image.fromarray(saved.astype(np.uint8)).save(artifacts / f"web-view-saved-{width}x{height}.png")
            Image.fromarray(shot.astype(np.uint8)).save(artifacts / f"web-view-canvas-{width}x{height}.png")
            assert info.value.suggested_filename.startswith("teleop-view-")
        finally:
            browser.close()
    step(f"{width}x{height}: canvas {[round(v) for v in (left, top, right, bottom)]}, "
         + ", ".join(f"{k} {[round(v) for v in b] if b else None}" for k, b in boxes.items()))
    for name, box in boxes.items():
        assert box is not None, f"{width}x{height}: the {name} is not drawn"
        x0, y0, x1, y1 = box
        # Strictly inside: a box on the canvas edge is one the edge cuts.
        assert left + 2 <= x0 and x1 <= right - 2 and top + 2 <= y0 and y1 <= bottom - 2, \
            f"{width}x{height}: the {name} {[round(v) for v in box]} is not inside the canvas " \
            f"{[round(v) for v in (left, top, right, bottom)]}"
    _check_saved_view(saved, shot, [(boxes[n][0] - left, boxes[n][1] - top, boxes[n][2] - left, boxes[n][3] - top)
                                    for n in ("master label", "slave label")], overlays, f"{width}x{height}")
    # Side by side as the page says: the master left of the slave, and the labels readable: the
    # master's ends before the slave's begins (overlapping labels are both in view, and unreadable).
    assert boxes["master"][2] < boxes["slave"][0]
    assert boxes["master label"][2] < boxes["slave label"][0], \
        f"{width}x{height}: the labels overlap: {boxes['master label']} and {boxes['slave label']}"


def _check_saved_view(saved: np.ndarray, shot: np.ndarray, labels: list[tuple[float, ...]],
                      overlays: list[list[float]], what: str) -> None:
    """The PNG the page sent is the view the browser shows: the same size, the same pixels (the scene
    is still: the test ticks the page) but for what the page lays over the view (``overlays``: its
    notifications; and the orientation widget in the bottom-left corner, which is not the scene), and
    the labels' text where the browser draws them."""
    assert abs(saved.shape[0] - shot.shape[0]) <= 1 and abs(saved.shape[1] - shot.shape[1]) <= 1, \
        f"{what}: saved view {saved.shape[:2]} is not the canvas {shot.shape[:2]}"
    h, w = min(saved.shape[0], shot.shape[0]), min(saved.shape[1], shot.shape[1])
    saved, shot = saved[:h, :w], shot[:h, :w]
    for x0, y0, x1, y1 in labels:
        dark = (saved[int(y0):int(y1) + 1, int(x0):int(x1) + 1].sum(axis=2) < 300).sum()
        assert dark >= 30, f"{what}: no label text in the saved view at {[round(v) for v in (x0, y0, x1, y1)]}"
    scene = np.ones((h, w), bool)
    scene[h - ORIENTATION_PX:, :ORIENTATION_PX] = False
    for x0, y0, x1, y1 in overlays:
        scene[max(0, int(y0) - 2):max(0, int(y1) + 3), max(0, int(x0) - 2):max(0, int(x1) + 3)] = False
    share = (np.abs(saved - shot).sum(axis=2) > 60)[scene].mean()
    assert share <= 0.002, f"{what}: {share:.2%} of the saved view's scene pixels differ from the page's"
    step(f"{what}: the saved view differs from the page's canvas in {share:.3%} of its scene pixels")


def test_a_clock_jump_back_clears_the_plots(page_app, web_sessions) -> None:  # noqa: ANN001
    """A replay that wraps (``--loop``) or is sought sends a clock that jumps back: the page starts its
    plots afresh instead of joining two moments of the run on one time axis. Paused clocks, and the
    test ticking the page with its own times, so nothing depends on how fast the host is."""
    _, app = page_app
    _, test_s = web_sessions
    keys = Keys("viewtest")
    z2 = [0.0, 0.0]
    now = time.time()

    def step_replay(seq: int, t: float) -> None:
        nonlocal now
        q = [0.1 * t, -0.05 * t]
        test_s.put(keys.master_state, encode(MasterState(seq=seq, t_send=now, q=q, dq=z2, ddq=z2, tau_h=z2,
                                                         tau_f=z2, f_h=z2, f_e_echo=z2)))
        test_s.put(keys.slave_state, encode(SlaveState(seq=seq, t_send=now, q=q, f_e=z2, q_ref=q, dq_hat=z2,
                                                       ddq_hat=z2, dq_fd=z2, u=z2, I_e=z2, Omega=z2)))
        test_s.put(keys.replay_clock, json.dumps({"t": t, "duration": 2.0, "playing": False, "speed": 1.0,
                                                  "file": "run.mcap"}))
        # The clock is put last on the same session: once it is there, so are the states.
        wait_for(lambda: (c := app.bus.replay_clock()) is not None and c[1].get("t") == t, 30.0,
                 f"the clock at {t} s", step=0.02)
        now += 0.1
        app.tick(now)

    for i, t in enumerate(np.arange(1.0, 1.95, 0.1)):  # 0.1 s apart: paused steps, not jumps
        step_replay(100 + i, round(float(t), 1))
    before = app.pos_plots[0].shown()
    # At least the ten steps (the fixture's own ticks may have drawn a sample or two before them).
    assert app.replay.active and app.replay.jumps == 0 and before is not None and len(before[0]) >= 10
    step_replay(200, 0.0)  # the wrap: back to the start
    assert app.replay.jumps == 1
    step_replay(201, 0.1)
    after = app.pos_plots[0].shown()
    # Only what came after the jump: two samples (a plot draws from two), 0.1 s apart.
    assert after is not None and len(after[0]) == 2 and np.allclose(after[0], [-0.1, 0.0])
    assert all(p.shown() is not None and len(p.shown()[0]) == 2 for p in app.plots)
