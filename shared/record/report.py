"""Metrics and figures from a record, by the same code as ``teleop experiment``.

Two kinds of record, two ways to the series that ``shared.analysis.metrics.compute`` and
``figures.paper_figures`` take:

- **experiment** (``record.mcap`` written by ``teleop experiment``): the series are rebuilt
  exactly (one master, one slave and one truth message per tick, floats exact) and judged with the
  scenario's ``K_p`` and delay, so ``metrics.json`` comes out identical to the experiment's
  (``realtime_factor``, a wall-clock measurement of the run, is copied from the record).
- **live** (``teleop record``): the series follow the slave's stream (``/slave/state``, its own
  ticks). The tracking reference is the slave's ``q_ref`` = ``K_p q_m^d``, which is already the
  delayed, scaled master position, so metrics are computed with ``K_p = I`` and delay 0: no
  assumption about the channel's delay enters the judgement. The master's series (figures only)
  are the latest master message sent at or before each slave tick (send clocks: exact on one host,
  off by the hosts' clock offset otherwise). ``delay_s`` in the output is the proxy's setting at
  the start of the recording, for reference.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from teleop_lab.shared.analysis import figures, metrics
from teleop_lab.shared.analysis.outdir import atomic_files
from teleop_lab.shared.analysis.series import MASTER_FIELDS, Recorder
from teleop_lab.shared.analysis.summary import run_metrics
from teleop_lab.shared.messages import MasterState, SlaveState
from teleop_lab.shared.record.mcap_reader import Record, read_record
from teleop_lab.shared.results import jsonable  # the experiment's own rounding, so files compare equal

if TYPE_CHECKING:
    from matplotlib.figure import Figure


class ReportError(ValueError):
    """A record that cannot be judged (no slave stream, too short...)."""


def experiment_series(rec: Record) -> dict[str, np.ndarray]:
    """The exact series of an in-process experiment's record."""
    ms, ss, ts = rec.structs("/master/state"), rec.structs("/slave/state"), rec.structs("/slave/truth")
    if not len(ms) == len(ss) == len(ts):
        raise ReportError(f"{rec.path}: {len(ms)} master, {len(ss)} slave and {len(ts)} truth messages: "
                          "not one of each per tick")
    r = Recorder()
    for m, s, truth in zip(ms, ss, ts, strict=True):
        r.add(m.t_send, m, s, truth)  # type: ignore[attr-defined, arg-type]
    return r.arrays()


def _unique_by_seq(msgs: list[Any]) -> list[Any]:
    """Sorted by ``seq``, each once (a restarted sender or duplicated delivery)."""
    seen: dict[int, Any] = {}
    for m in msgs:
        seen.setdefault(m.seq, m)
    return [seen[k] for k in sorted(seen)]


def live_series(rec: Record) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Series of a distributed run's record, on the slave's ticks, and notes on how they were made."""
    topic = "/slave/state" if rec.messages.get("/slave/state") else "/link/slave/state"
    slaves: list[SlaveState] = _unique_by_seq(rec.structs(topic))  # type: ignore[arg-type]
    if len(slaves) < 3:
        raise ReportError(f"{rec.path}: {len(slaves)} slave messages: nothing to judge")
    mtopic = "/master/state" if rec.messages.get("/master/state") else "/link/master/state"
    masters: list[MasterState] = sorted(rec.structs(mtopic), key=lambda m: m.t_send)  # type: ignore[arg-type]
    # The simulator's truth, where the record has it (a real slave publishes none), by the slave's seq.
    truths = {x.seq: x for x in rec.structs("/slave/truth")}
    t_send = np.array([s.t_send for s in slaves])
    t0 = float(t_send[0])
    r = Recorder()
    if masters:
        mt = np.array([m.t_send for m in masters])
        idx = np.clip(np.searchsorted(mt, t_send, side="right") - 1, 0, len(masters) - 1)
        for s, i in zip(slaves, idx, strict=True):
            r.add(s.t_send - t0, masters[i], s, truths.get(s.seq))
    else:
        n = len(slaves[0].q)
        nan_master = MasterState(seq=-1, t_send=np.nan, **{f: [np.nan] * n for f in MASTER_FIELDS.values()})
        for s in slaves:
            r.add(s.t_send - t0, nan_master, s, truths.get(s.seq))
    series = r.arrays()
    with_truth = sum(s.seq in truths for s in slaves)
    if with_truth < len(slaves):
        # Judged on what the slave measured where the truth is missing (none at all for a real robot).
        missing = np.isnan(series["q_s"]).any(axis=1)
        series["q_s"][missing] = series["q_s_meas"][missing]
    seqs = np.array([s.seq for s in slaves])
    notes = {"slave_topic": topic, "master_topic": mtopic if masters else None,
             "slave_messages": len(slaves), "slave_seq_gaps": int(seqs[-1] - seqs[0] + 1 - len(seqs)),
             "truth_messages": with_truth,
             "q_s": "ground truth" if with_truth == len(slaves) else "measured q where the record has no truth",
             "t0_unix_s": t0}
    return series, notes


def report(path: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray], dict[str, Any]]:
    """``(metrics, series, figure arguments)`` of the record at ``path``."""
    rec = read_record(path)
    if rec.kind == "experiment":
        return _experiment_report(rec)
    return _live_report(rec)


def _experiment_report(rec: Record) -> tuple[dict[str, Any], dict[str, np.ndarray], dict[str, Any]]:
    scenario = rec.scenario()
    if scenario is None:
        raise ReportError(f"{rec.path}: an experiment record without its scenario")
    series = experiment_series(rec)
    # The experiment's own function: the same keys, in the same order, as its metrics.json.
    m = run_metrics(scenario, series, rec.meta("experiment", "realtime_factor"))
    # The wall setting tells the figures whether a flat contact force means "no wall" (sensor noise only).
    fig = {"title": scenario.name, "delay_s": scenario.channel.forward, "dt": scenario.dt,
           "wall": bool(scenario.wall.enabled)}
    return m, series, fig


def _live_report(rec: Record) -> tuple[dict[str, Any], dict[str, np.ndarray], dict[str, Any]]:
    series, notes = live_series(rec)
    t = series["t"]
    dt = float(np.round(np.median(np.diff(t)), 6))
    n = series["q_ref"].shape[1]
    judged = dict(series)
    judged["q_m"] = series["q_ref"]  # q_ref = K_p q_m^d: already delayed and scaled
    judged.pop("seq_m", None)  # the master's seqs no longer index q_m: no "received" reference
    m = metrics.compute(judged, K_p=np.eye(n), delay_s=0.0, dt=dt)
    channel = rec.metadata.get("channel", {})
    delay = rec.meta("channel", "delay_s")
    m["delay_s"] = delay
    m["steps"] = len(t)
    m["dt_s"] = dt
    m["source"] = {"kind": "live", "reference": "slave q_ref (K_p q_m^d), delay 0",
                   "delay_source": channel.get("source", "unknown"), **notes}
    title = rec.meta("scenario", "name") or Path(rec.path).stem
    # No wall setting: the page can move or remove the wall during a live run; the truth decides.
    fig = {"title": str(title), "delay_s": float(delay or 0.0), "dt": dt, "wall": None}
    return m, series, fig


def write_report(path: str | Path, out: str | Path, keep: dict[str, Figure] | None = None) -> list[Path]:
    """Write ``metrics.json``, ``timeseries.npz``, the figures and ``figures.json`` into ``out``.

    Each file is complete or absent: written into a temporary folder, then moved. ``keep``: the
    figures' matplotlib Figures, left open, by file name (for tests).
    """
    m, series, fig = report(path)
    with atomic_files(out) as (tmp, written):
        (tmp / "metrics.json").write_text(json.dumps(jsonable(m), indent=2) + "\n")
        np.savez_compressed(tmp / "timeseries.npz", **series)
        drawn = figures.paper_figures(series, title=fig["title"], delay_s=fig["delay_s"], dt=fig["dt"], out=tmp,
                                      wall=fig["wall"], keep=keep)
        (tmp / "figures.json").write_text(json.dumps(drawn, indent=2) + "\n")
    return written
