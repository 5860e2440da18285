"""``record.mcap`` of an in-process experiment, written next to its ``metrics.json``.

``teleop experiment`` keeps every message of its run (``run(keep_messages=True)``), and the
record's ``/master/state`` and ``/slave/state`` hold them whole: the same messages, field for
field, that a lockstep run of the services publishes (``seq`` is the tick, ``t_send`` the
simulated time). A run that kept only its series (a sweep's) has its messages rebuilt from them,
with every field the series hold (floats exact, and the slave's ``echo_seq``); what they do not
keep is not invented: the other ``echo_*`` fields are the "none" defaults (-1/null), the energy and
wave fields empty. There are
no ``/link/*`` channels (the in-process channel is a delay line whose output the slave's
``q_ref`` already shows).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import msgspec
from mcap.writer import CompressionType

from teleop_lab.shared.analysis.series import MASTER_FIELDS, SLAVE_FIELDS, SLAVE_FLAGS, TRUTH_FIELDS
from teleop_lab.shared.messages import MasterState, SlaveState, SlaveTruth
from teleop_lab.shared.record.mcap_writer import RecordWriter, hosts, record_info, versions
from teleop_lab.shared.record.schema import struct_to_json, topic_name
from teleop_lab.shared.results import Result

MASTER_TOPIC, SLAVE_TOPIC = topic_name("master/state"), topic_name("slave/state")
TRUTH_TOPIC = topic_name("slave/truth")
_MASTER, _SLAVE = msgspec.msgpack.Decoder(MasterState), msgspec.msgpack.Decoder(SlaveState)
_TRUTH = msgspec.msgpack.Decoder(SlaveTruth)


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists are kept whole)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out |= flatten(v, key + ".")
        else:
            out[key] = v
    return out


def scenario_metadata(writer: RecordWriter, scenario: Any) -> None:
    """The ``scenario``, ``parameters``, ``controller`` and ``channel`` records of a scenario."""
    data = asdict(scenario)
    writer.metadata("scenario", {"name": scenario.name, "json": json.dumps(data)})
    writer.metadata("parameters", flatten(data))
    writer.metadata("controller", {"slave": str(scenario.controller), "observer": str(scenario.observer.kind)})
    writer.metadata("channel", {"delay_s": scenario.channel.forward, "delay_back_s": scenario.channel.back,
                                "source": "scenario",
                                "note": "for evaluation only: the controllers never read it"})


def write_experiment_record(result: Result, path: str | Path) -> Path:
    """Write an in-process run (``teleop experiment``'s or one of ``teleop sweep``'s) as an MCAP record.

    Args:
        result: The run: its scenario, series and metrics.
        path: The file to write (complete, with summary, when this returns).
    """
    sc, s = result.scenario, result.series
    # Written in one go into a temporary folder: no periodic flush needed, big chunks compress best.
    with RecordWriter(path, chunk_size=1024 * 1024, flush_interval=None, compression=CompressionType.ZSTD) as w:
        kept = result.messages
        w.metadata("teleop", record_info("experiment", dt=sc.dt, steps=len(s.get("t", ())),
                                         note="every message of the run: seq = tick, t_send = simulated time"
                                         if kept is not None else "messages rebuilt from the run's series: "
                                         "seq = tick, t_send = simulated time, echo_seq kept, other echo_* not"))
        scenario_metadata(w, sc)
        w.metadata("versions", versions())
        w.metadata("hosts", hosts("experiment"))
        m = result.metrics
        w.metadata("experiment", {k: m[k] for k in ("realtime_factor", "steps", "delay_s") if k in m})
        w.channel(MASTER_TOPIC)
        w.channel(SLAVE_TOPIC)
        w.channel(TRUTH_TOPIC)
        if not s:
            return Path(path)
        t = s["t"].tolist()
        if kept is not None:
            for k, ((mb, sb, tb), tk) in enumerate(zip(kept, t, strict=True)):
                ns = round(tk * 1e9)
                for topic, msg in ((MASTER_TOPIC, _MASTER.decode(mb)), (SLAVE_TOPIC, _SLAVE.decode(sb)),
                                   (TRUTH_TOPIC, _TRUTH.decode(tb))):
                    w.write(topic, struct_to_json(msg), log_time_ns=ns, publish_time_ns=ns, sequence=k)
            return Path(path)
        mcols = {f: s[name].tolist() for name, f in MASTER_FIELDS.items()}
        scols = {f: s[name].tolist() for name, f in SLAVE_FIELDS.items()}
        scols |= {f: s[name].tolist() for name, f in SLAVE_FLAGS.items()}
        tcols = {f: s[name].tolist() for name, f in TRUTH_FIELDS.items()}
        if "echo_seq_s" in s:  # which master message the slave acted on: the "received" tracking needs it
            scols["echo_seq"] = s["echo_seq_s"].tolist()
        for k, tk in enumerate(t):
            ns = round(tk * 1e9)
            mm = MasterState(seq=k, t_send=tk, **{f: c[k] for f, c in mcols.items()})
            ss = SlaveState(seq=k, t_send=tk, **{f: c[k] for f, c in scols.items()})
            tt = SlaveTruth(seq=k, t_send=tk, **{f: c[k] for f, c in tcols.items()})
            for topic, msg in ((MASTER_TOPIC, mm), (SLAVE_TOPIC, ss), (TRUTH_TOPIC, tt)):
                w.write(topic, struct_to_json(msg), log_time_ns=ns, publish_time_ns=ns, sequence=k)
    return Path(path)
