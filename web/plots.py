"""Live uPlot charts: a rolling window of samples taken by the UI thread, redrawn at ~30 Hz.

uPlot takes the whole window on every update (about 300 points × a few series at 30 Hz, ~0.1 ms
to send), which is why the samples are the UI's ticks, not the services' 1 kHz messages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser
import viser.uplot as uplot


class RollingBuffer:
    """The last ``capacity`` samples of ``width`` values with their times (one numpy ring).

    Args:
        width: Values per sample.
        capacity: Samples kept.
    """

    def __init__(self, width: int, capacity: int) -> None:
        self.t = np.full(capacity, np.nan)
        self.v = np.full((capacity, width), np.nan)
        self._i = 0
        self._n = 0

    def push(self, t: float, values: np.ndarray) -> None:
        self.t[self._i] = t
        self.v[self._i] = values
        self._i = (self._i + 1) % len(self.t)
        self._n = min(self._n + 1, len(self.t))

    def clear(self) -> None:
        self.t[:] = np.nan
        self.v[:] = np.nan
        self._i = self._n = 0

    def ordered(self) -> tuple[np.ndarray, np.ndarray]:
        """(times, values) oldest first."""
        if self._n < len(self.t):
            return self.t[: self._n], self.v[: self._n]
        idx = np.r_[self._i: len(self.t), 0: self._i]
        return self.t[idx], self.v[idx]


@dataclass(frozen=True)
class PlotSpec:
    """One chart: a title, a unit, and its series' labels, colours, dashes and widths (buffer column order;
    uPlot draws them in that order, the last on top)."""

    title: str
    unit: str
    labels: tuple[str, ...]
    colors: tuple[str, ...]
    dashes: tuple[tuple[float, ...] | None, ...] = ()
    widths: tuple[float, ...] = ()


class LivePlot:
    """A uPlot chart over the last ``window_s`` seconds, x = seconds before now.

    The y range is the page's, not uPlot's: uPlot puts a flat trace (all zeros after a reset) on
    0–100, so each redraw sets the range to the data's, padded by 10 % (at least ``min_span``), and
    sends it only when the data leave it or fill less than a third of it.

    Args:
        server: The viser server (call inside the GUI container it belongs to).
        spec: What it shows.
        window_s: Width of the time window.
        rate_hz: Expected sample rate (sizes the buffer).
        height: Chart height in pixels.
        min_span: Smallest y span drawn, in the plot's unit (a flat trace is drawn mid-height).
    """

    def __init__(self, server: viser.ViserServer, spec: PlotSpec, window_s: float = 10.0,
                 rate_hz: float = 30.0, height: int = 170, min_span: float = 2e-3) -> None:
        self.spec, self.window_s, self.min_span = spec, window_s, min_span
        self.buffer = RollingBuffer(len(spec.labels), int(window_s * rate_hz * 1.5) + 8)
        self._shown: tuple[np.ndarray, ...] | None = None
        self._y: tuple[float, float] = (-1.0, 1.0)
        # The x series' label is only the legend's first entry; the legend shows no live values
        # (live=False), so it has no "s: --" entry either.
        series: list[uplot.Series] = [uplot.Series(label="t")]
        dashes = spec.dashes or (None,) * len(spec.labels)
        widths = spec.widths or (1.6,) * len(spec.labels)
        for label, color, dash, width in zip(spec.labels, spec.colors, dashes, widths, strict=True):
            s = uplot.Series(label=label, stroke=color, width=width)
            if dash is not None:
                s["dash"] = dash
            series.append(s)
        empty = tuple(np.zeros(1) for _ in range(len(spec.labels) + 1))
        self.handle = server.gui.add_uplot(
            data=empty,
            series=tuple(series),
            title=f"{spec.title} [{spec.unit}]",
            scales={"x": uplot.Scale(time=False, auto=False, range=(-window_s, 0.0)),
                    "y": uplot.Scale(auto=False, range=self._y)},
            axes=(uplot.Axis(label="time before now (s)", labelSize=18, size=36),
                  uplot.Axis(label=spec.unit, labelSize=18, size=56)),
            legend=uplot.Legend(show=True, live=False),
            # Room above the plot area: the top tick's label is centred on it and was cut in half.
            padding=(12, 8, 0, 0),
            height=height,
            aspect=2.0,
        )

    def push(self, t: float, values: np.ndarray) -> None:
        self.buffer.push(t, values)

    def clear(self) -> None:
        self.buffer.clear()

    def shown(self) -> tuple[np.ndarray, ...] | None:
        """The data the page draws now: ``(x, series...)`` (None before the first draw)."""
        return self._shown

    def redraw(self, now: float) -> None:
        """Send the window ending at ``now`` to the page."""
        t, v = self.buffer.ordered()
        keep = t >= now - self.window_s
        t, v = t[keep], v[keep]
        if len(t) < 2:
            return
        data = (t - now, *(v[:, k] for k in range(v.shape[1])))
        self._fit_y(v)
        self._shown = data
        self.handle.data = data

    def _fit_y(self, v: np.ndarray) -> None:
        finite = v[np.isfinite(v)]
        if finite.size == 0:
            return
        lo, hi = float(finite.min()), float(finite.max())
        y0, y1 = self._y
        if lo >= y0 and hi <= y1 and (hi - lo) >= (y1 - y0) / 3:
            return  # still a good fit: no message
        mid, half = (lo + hi) / 2, max((hi - lo) * 0.55, self.min_span / 2)
        self._y = (mid - half, mid + half)
        self.handle.scales = {**self.handle.scales, "y": uplot.Scale(auto=False, range=self._y)}
