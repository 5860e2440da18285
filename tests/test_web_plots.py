"""The live plots' configuration and y range, the CSV export, and the framing arithmetic, in process.

A real viser server holds the charts (their props are what a browser receives); the browser-level
checks of the same features are in tests/test_web_export.py and tests/test_web_view.py.
"""

from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest
import viser
from PIL import Image

from teleop_lab.web import framing
from teleop_lab.web.export import VIEW_BACKGROUND, plots_csv, readout, view_png
from teleop_lab.web.plots import LivePlot, PlotSpec
from teleop_lab.web.status import Delays, loss_verdict, overrun_verdict, verdict
from tests.harness.net import free_port


@pytest.fixture
def server():  # noqa: ANN201 - a ViserServer
    s = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        yield s
    finally:
        s.stop()


def _plot(server: viser.ViserServer, title: str = "Position, joint 1") -> LivePlot:
    return LivePlot(server, PlotSpec(title, "rad", ("master now", "slave", "master delayed (q_ref)"),
                                     ("#111111", "#222222", "#333333"), ((4.0, 4.0), None, (9.0, 3.0, 2.0, 3.0)),
                                     (1.6, 1.6, 2.2)), rate_hz=10.0)


def test_flat_trace_after_a_reset_gets_a_range_around_it(server: viser.ViserServer) -> None:
    p = _plot(server)
    for k in range(20):  # a moving run: a range around its data
        p.push(100.0 + k * 0.1, np.array([2.0 * math.sin(k), 0.4, 0.45]))
    p.redraw(102.0)
    y0, y1 = p.handle.scales["y"]["range"]
    data = 2.0 * np.sin(np.arange(20))
    assert y0 < data.min() and y1 > data.max() and y1 - y0 < 1.2 * (data.max() - data.min())
    p.clear()  # Reset: everything at rest, exactly zero
    for k in range(20):
        p.push(110.0 + k * 0.1, np.zeros(3))
    p.redraw(112.0)
    y0, y1 = p.handle.scales["y"]["range"]
    assert y0 == pytest.approx(-1e-3) and y1 == pytest.approx(1e-3)  # not uPlot's 0-100: centred, 2 mrad
    assert p.handle.scales["y"]["auto"] is False and p.handle.scales["x"]["range"] == (-10.0, 0.0)


def test_axes_legend_and_reference_drawn_last(server: viser.ViserServer) -> None:
    p = _plot(server)
    h = p.handle
    assert h.axes[0]["label"] == "time before now (s)" and h.axes[1]["label"] == "rad"
    assert h.legend == {"show": True, "live": False}  # no "s: --" value column
    assert h.padding[0] > 0  # room for the top tick's label
    labels = [s["label"] for s in h.series]
    assert labels[-1] == "master delayed (q_ref)"  # uPlot draws the last series on top
    assert h.series[-1]["dash"] == (9.0, 3.0, 2.0, 3.0) and h.series[-1]["width"] > h.series[2]["width"]


def test_csv_export_holds_what_the_plots_draw(server: viser.ViserServer) -> None:
    a, b = _plot(server), _plot(server, "Position, joint 2")
    for k in range(30):
        v = np.array([0.1 * k, -0.2 * k, 1.0 / 3.0 + k])
        a.push(50.0 + k / 15, v)
        b.push(50.0 + k / 15, -v)
    for p in (a, b):
        p.redraw(52.0)
    text, rows = plots_csv([a, b])
    table = list(csv.reader(io.StringIO(text)))
    assert rows == 30 == len(table) - 1
    assert table[0] == ["t_s"] + [f"Position, joint {j} [rad]: {s}" for j in (1, 2)
                                  for s in ("master now", "slave", "master delayed (q_ref)")]
    values = np.array([[float(x) for x in r] for r in table[1:]])
    expect = np.column_stack([a.handle.data[0], *a.handle.data[1:], *b.handle.data[1:]])
    assert np.array_equal(values, expect)  # exact: floats written in their shortest exact form
    assert plots_csv([_plot(server)]) == ("t_s\n", 0)  # no data: a header, no rows


def test_readout_and_verdicts() -> None:
    from teleop_lab.shared.messages import SlaveState

    z = [0.0, 0.0]
    s = SlaveState(seq=1, t_send=0.0, q=[0.1, -0.2], f_e=z, q_ref=[0.1125, -0.2], dq_hat=z, ddq_hat=z, dq_fd=z,
                   u=z, I_e=z, Omega=z)
    text = readout(s, Delays(250.0, 251.4, math.nan, math.nan))
    assert "j1 **+12.5 mrad**" in text and "j2 **+0.0 mrad**" in text
    assert "master → slave **250 ms**" in text and "slave → master **251 ms**" in text
    assert readout(None, Delays(math.nan, math.nan, math.nan, math.nan)).startswith("tracking error –")
    assert [verdict(v, (1.0, 10.0)) for v in (0.0, 1.0, 5.0, 121.0, math.nan)] == \
        ["fine", "fine", "degraded", "**bad**", "–"]
    assert loss_verdict(1, 9999) == "0.01 %, fine" and loss_verdict(9856, 10000).endswith("**bad**")
    assert overrun_verdict(121.0) == "(**bad**)" and overrun_verdict(math.nan) == ""


@pytest.mark.parametrize("size", [(502, 720), (822, 1000), (1142, 1080), (300, 900)])
def test_framing_keeps_every_point_and_its_pixels_inside(size: tuple[int, int]) -> None:
    rng = np.random.default_rng(size[0])
    keep = [framing.Keep(tuple(rng.uniform(-1, 1, 3)), *rng.uniform(0, 60, 4)) for _ in range(12)]
    w, h = size
    fov = math.radians(50)
    pos, look = framing.frame(keep, (0.0, -3.2, 3.0), fov, w, h, margin_px=12.0)
    boxes = np.array(framing.project(keep, pos, look, np.array([0.0, 0.0, 1.0]), fov, w, h))
    assert boxes[:, 0].min() >= 12 - 1e-6 and boxes[:, 1].min() >= 12 - 1e-6
    assert boxes[:, 2].max() <= w - 12 + 1e-6 and boxes[:, 3].max() <= h - 12 + 1e-6
    # As close as that allows: one side touches its margin (within a pixel).
    gaps = [boxes[:, 0].min() - 12, boxes[:, 1].min() - 12, w - 12 - boxes[:, 2].max(), h - 12 - boxes[:, 3].max()]
    assert min(gaps) < 1.0, gaps
    # Centred: the drawing's free space left and right (or top and bottom) agree within a few pixels.
    assert abs(gaps[0] - gaps[2]) < 4.0 or abs(gaps[1] - gaps[3]) < 4.0, gaps


def test_view_png_puts_the_render_on_the_page_background() -> None:
    rgba = np.zeros((40, 60, 4), np.uint8)  # a browser's render: transparent where nothing was drawn
    rgba[10:20, 5:25] = (45, 110, 220, 255)
    rgba[30:35, 40:50] = (0, 0, 0, 128)  # half-transparent: blended with the background
    img = np.asarray(Image.open(io.BytesIO(view_png(rgba))).convert("RGB"), int)
    assert img.shape == (40, 60, 3)
    assert tuple(img[0, 0]) == VIEW_BACKGROUND and tuple(img[15, 10]) == (45, 110, 220)
    assert all(abs(v - 127) <= 1 for v in img[32, 45])
    rgb = np.full((8, 9, 3), 7, np.uint8)
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(view_png(rgb)))), rgb)
    for bad in (np.zeros((4, 4), np.uint8), np.zeros((4, 4, 2), np.uint8), np.zeros((4, 4, 4)),
                np.zeros((0, 4, 4), np.uint8)):
        with pytest.raises(ValueError, match="not an RGB"):
            view_png(bad)
