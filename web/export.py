"""Data out of the page: the live plots as CSV, the 3-D view as PNG, and the live readout.

Files reach the browser through viser's file transfer (``ClientHandle.send_file_download``), so a
page opened through an SSH tunnel gets them on the user's machine, not on the server's disk.
"""

from __future__ import annotations

import io
import math

import numpy as np
from PIL import Image

from teleop_lab.shared.messages import SlaveState
from teleop_lab.web.plots import LivePlot
from teleop_lab.web.status import Delays, ms


def plots_csv(plots: list[LivePlot]) -> tuple[str, int]:
    """The data the plots show now, as one CSV table; returns ``(text, rows)``.

    Columns: ``t_s`` (seconds before the newest sample, the plots' x axis), then one column per
    plotted series, named ``<plot title> [<unit>]: <series>``. The values are those of the plots'
    data (what the page draws), so a paused plot exports what it shows. Every plot is sampled on
    the same UI ticks; a plot without data yet is left out.

    Args:
        plots: The live plots, in page order.

    Raises:
        ValueError: The plots are on different time axes (they never are: one tick feeds all).
    """
    header = ["t_s"]
    columns: list[np.ndarray] = []
    t: np.ndarray | None = None
    for p in plots:
        data = p.shown()
        if data is None:
            continue
        x, *ys = data
        if t is None:
            t = x
        elif len(x) != len(t) or not np.array_equal(x, t):
            raise ValueError(f"plot {p.spec.title!r} is on another time axis")
        for label, y in zip(p.spec.labels, ys, strict=True):
            header.append(f"{p.spec.title} [{p.spec.unit}]: {label}")
            columns.append(y)
    out = io.StringIO()
    out.write(",".join(_quote(h) for h in header) + "\n")
    if t is None:
        return out.getvalue(), 0
    for i in range(len(t)):
        out.write(",".join([repr(float(t[i])), *(_num(c[i]) for c in columns)]) + "\n")
    return out.getvalue(), len(t)


def _num(v: float) -> str:
    # repr: the shortest text that reads back as the same float; an empty cell for a missing one.
    return repr(float(v)) if math.isfinite(v) else ""


def _quote(text: str) -> str:
    return '"' + text.replace('"', '""') + '"' if any(c in text for c in ',"\n') else text


def readout(slave: SlaveState | None, d: Delays) -> str:
    """One markdown line: the slave's tracking error per joint and the measured delay each way.

    The tracking error is ``q_ref − q`` of the newest slave state: the delayed master command the
    slave tracks minus its encoder (what the position plots show as the gap between the grey and
    orange traces). The delays are the proxy's measured message age (p50) each way.
    """
    if slave is None:
        err = "tracking error –"
    else:
        e = np.asarray(slave.q_ref, float) - np.asarray(slave.q, float)
        err = "tracking error (q_ref − q) " + ", ".join(
            f"j{j + 1} **{v * 1e3:+.1f} mrad**" for j, v in enumerate(e))
    return (f"{err} · delay master → slave **{ms(d.proxy_down, 0)}**, "
            f"slave → master **{ms(d.proxy_up, 0)}**")


#: The page's background behind the 3-D view (viser's light theme), under the render's transparent pixels.
VIEW_BACKGROUND = (255, 255, 255)


def view_png(rgba: np.ndarray) -> bytes:
    """The browser's render of the 3-D view as a PNG, on the page's background.

    Args:
        rgba: The render, ``(height, width, 3 or 4)`` uint8 (transparent where nothing was drawn).

    Raises:
        ValueError: ``rgba`` is not an image.
    """
    a = np.asarray(rgba)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] not in (3, 4) or min(a.shape[:2]) < 1:
        raise ValueError(f"not an RGB(A) image: {a.dtype} {a.shape}")
    img = Image.new("RGB", (a.shape[1], a.shape[0]), VIEW_BACKGROUND)
    src = Image.fromarray(a, "RGBA" if a.shape[2] == 4 else "RGB")
    img.paste(src, (0, 0), src if a.shape[2] == 4 else None)
    out = io.BytesIO()
    img.save(out, format="PNG")
    return out.getvalue()
