"""Metrics from received streams: how a distributed run is judged, by the same code as an in-process one.

A process that subscribes to ``<prefix>/slave/state`` (``teleop demo``, the tests, the benchmark)
collects the raw payloads with a :class:`StreamRecorder`, turns them into the series names of
:mod:`shared.analysis.series` with :func:`slave_series`, and scores them with :func:`tracking`. The
same :func:`tracking` takes the series of ``teleop experiment`` (``run(...).series``), so both runs
are compared on one definition.

Tracking is judged against what the slave was asked to track, ``q_ref = K_p q_m^d`` (in the slave's
own messages), not against the master's stream shifted by a nominal delay: over a real network the
delay the slave saw is measured, not known, and its clock is not the master's.
"""

from __future__ import annotations

import json
import statistics
import threading
import time

import numpy as np
import zenoh

from teleop_lab.shared.analysis.series import SLAVE_FIELDS, SLAVE_FLAGS, TRUTH_FIELDS
from teleop_lab.shared.codec import DecodeError, slave_state_decoder, slave_truth_decoder


class StreamRecorder:
    """A Zenoh callback that keeps ``(arrival wall time, payload)`` of every sample, decoding nothing.

    Appending is all it does, so it costs the network thread ~1 µs per message; decoding happens
    once, at the end (:func:`slave_series`).
    """

    def __init__(self) -> None:
        self.payloads: list[tuple[float, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        self.payloads.append((time.time(), sample.payload.to_bytes()))

    def since(self, t_wall: float) -> list[tuple[float, bytes]]:
        """The payloads that arrived at or after wall time ``t_wall``."""
        return [p for p in list(self.payloads) if p[0] >= t_wall]


class StatsRecorder:
    """A Zenoh callback for ``<prefix>/*/stats``: the JSON windows of each service, by service name."""

    def __init__(self) -> None:
        self.windows: dict[str, list[dict]] = {}
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        service = str(sample.key_expr).rsplit("/", 2)[-2]
        try:
            window = json.loads(sample.payload.to_string())
        except ValueError:
            return  # somebody else's garbage on a stats key: not ours to judge here
        with self._lock:
            self.windows.setdefault(service, []).append(window)

    def get(self, service: str) -> list[dict]:
        with self._lock:
            return list(self.windows.get(service, []))


def slave_series(payloads: list[tuple[float, bytes]], n: int | None = None,
                 truth: list[tuple[float, bytes]] | None = None) -> dict[str, np.ndarray]:
    """Decode received ``SlaveState`` payloads into the series of an experiment (same names).

    With ``truth`` (received ``SlaveTruth`` payloads of a simulated slave), the ground-truth series
    (``q_s``, ``dq_s``, ...) too, joined by ``seq``; NaN where a state's truth did not arrive.

    ``t`` is the sender's ``t_send`` relative to the first message (the slave's own clock, so no
    clock offset enters), ``t_recv`` the arrival wall time; undecodable payloads are skipped and
    counted in ``undecodable`` (a 0-d array, so the result stays a dict of arrays).
    """
    dec = slave_state_decoder(n)
    msgs, t_recv, bad = [], [], 0
    for arrived, payload in payloads:
        try:
            msgs.append(dec.decode(payload))
            t_recv.append(arrived)
        except DecodeError:
            bad += 1
    out: dict[str, np.ndarray] = {"undecodable": np.asarray(bad)}
    if not msgs:
        return out
    t_send = np.array([m.t_send for m in msgs])
    out |= {"t": t_send - t_send[0], "t_send": t_send, "t_recv": np.asarray(t_recv),
            "seq": np.array([m.seq for m in msgs])}
    out |= {name: np.array([getattr(m, attr) for m in msgs], float) for name, attr in SLAVE_FIELDS.items()}
    out |= {name: np.array([getattr(m, attr) for m in msgs], bool) for name, attr in SLAVE_FLAGS.items()}
    if truth is not None:
        decode_truth, by_seq = slave_truth_decoder(n).decode, {}
        for _, payload in truth:
            try:
                x = decode_truth(payload)
            except DecodeError:
                continue
            by_seq[x.seq] = x
        rows = [by_seq.get(m.seq) for m in msgs]
        n_joints, m_task = len(msgs[0].q), len(msgs[0].f_e)
        for name, attr in TRUTH_FIELDS.items():
            missing = [np.nan] * (m_task if attr == "f_e" else n_joints)
            out[name] = np.array([getattr(r, attr) if r is not None else missing for r in rows], float)
    return out


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else float("nan")


def tracking(series: dict[str, np.ndarray], settle_s: float = 1.0) -> dict[str, float]:
    """Tracking of the slave: error ``q − q_ref`` (the slave's measured ``q``, ``q_ref = K_p q_m^d``:
    both on the slave's own stream, as a real deployment sees them), joints pooled.

    Samples count from ``settle_s`` after the first sample in which the slave tracks (not ``hold``)
    and only outside ``hold``: a slave service usually starts before its master and holds until the
    master's first message, which would otherwise eat the settling time.

    Returns:
        ``tracking_nrmse`` (RMS error / RMS ``q_ref``), ``tracking_max_error`` (rad), ``samples``
        used, ``hold_fraction`` of all samples (NaN metrics if the slave never tracked).
    """
    t, hold = series["t"], series["hold"]
    active = ~hold
    out = {"tracking_nrmse": float("nan"), "tracking_max_error": float("nan"), "samples": 0.0,
           "hold_fraction": float(np.mean(hold)) if hold.size else float("nan")}
    if not active.any():
        return out
    sel = active & (t >= t[int(np.argmax(active))] + settle_s)
    err, ref = series["q_s_meas"][sel] - series["q_ref"][sel], series["q_ref"][sel]
    scale = _rms(ref)
    out.update(tracking_nrmse=_rms(err) / scale if scale > 0 else float("nan"), samples=float(sel.sum()),
               tracking_max_error=float(np.max(np.abs(err))) if err.size else float("nan"))
    return out


def loop_summary(windows: list[dict], skip: int = 1) -> dict[str, float]:
    """Loop statistics over a service's stats windows (the first ``skip`` ones are start-up).

    Percentiles of different windows cannot be pooled exactly: ``p50_ms``/``p99_ms`` are the median
    over windows, ``p99_worst_ms`` the worst window; the overrun rate is pooled (overruns / ticks).
    """
    # A window with fewer than two ticks has no period: its percentiles are NaN, null in JSON.
    loops = [w["loop"] for w in windows if w["loop"]["p50_ms"] is not None]
    loops = loops[skip:] or loops
    if not loops:
        return {"windows": 0}
    ticks = sum(w["ticks"] for w in loops)
    return {"windows": len(loops), "p50_ms": statistics.median(w["p50_ms"] for w in loops),
            "p99_ms": statistics.median(w["p99_ms"] for w in loops),
            "p99_worst_ms": max(w["p99_ms"] for w in loops),
            "overrun_rate": sum(w["overruns"] for w in loops) / ticks if ticks else float("nan"),
            "rate_hz": ticks / sum(w["window_s"] for w in loops)}


def age_summary(netem_windows: list[dict], direction: str, skip: int = 1) -> dict[str, float]:
    """End-to-end age (ms) of one direction (``master/state``, ``slave/state``) from netem's stats.

    Median of the windows' p50 and worst window p99, over windows that released something.
    """
    ages = [w[direction]["age_ms"] for w in netem_windows if w[direction]["age_ms"]["p50"] is not None]
    ages = ages[skip:] or ages
    if not ages:
        return {"windows": 0}
    return {"windows": len(ages), "p50_ms": statistics.median(a["p50"] for a in ages),
            "p99_ms": max(a["p99"] for a in ages)}
