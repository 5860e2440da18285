"""Time series from the message streams: what a run leaves, in process or distributed.

The recorder keeps messages in chunks and stacks each chunk into arrays, so a long run costs a
few arrays, not millions of small objects.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from teleop_lab.shared.messages import MasterState, SlaveState, SlaveTruth

# Series name -> message field (a name ending in _m is the master's, _s / _s_meas the slave's).
MASTER_FIELDS = {"q_m": "q", "dq_m": "dq", "ddq_m": "ddq", "f_h": "f_h", "tau_h": "tau_h",
                 "tau_f": "tau_f", "f_e_echo": "f_e_echo", "u_m": "u"}
# Which message each side acted on: the master's own seq and the slave's echo of the master seq it
# had (what the channel really delivered, jitter and loss included).
SEQ_FIELDS = {"seq_m": ("m", "seq"), "echo_seq_s": ("s", "echo_seq")}
SLAVE_FIELDS = {"q_s_meas": "q", "f_e": "f_e", "q_ref": "q_ref", "dq_hat": "dq_hat",
                "ddq_hat": "ddq_hat", "dq_fd": "dq_fd", "u_s": "u", "I_e": "I_e", "Omega": "Omega"}
# The simulator's ground truth (SlaveTruth), which the metrics judge measurements and estimates against.
TRUTH_FIELDS = {"q_s": "q", "dq_s": "dq", "ddq_s": "ddq", "f_e_true": "f_e"}
SLAVE_FLAGS = {"hold": "hold", "observer_converged": "observer_converged"}


class Recorder:
    """Collects each tick's master and slave messages and the slave's ground truth, and returns
    named arrays. A tick without truth (a record of a real robot) has NaN truth series."""

    # Ticks per chunk. Small enough that a chunk's messages are still in the CPU's caches when they
    # are stacked: paper-2dof-random in process, 20 s, stacking took 14.5 us a tick with 2000 and
    # 7.5 with 100 (docs/bench-core.md has the run's realtime factor).
    CHUNK = 100

    def __init__(self) -> None:
        self._t: list[float] = []
        self._m: list[MasterState] = []
        self._s: list[SlaveState] = []
        self._truth: list[SlaveTruth | None] = []
        self._chunks: list[dict[str, np.ndarray]] = []

    def add(self, t: float, m: MasterState, s: SlaveState, truth: SlaveTruth | None) -> None:
        self._t.append(t)
        self._m.append(m)
        self._s.append(s)
        self._truth.append(truth)
        if len(self._t) >= self.CHUNK:
            self._flush()

    def _flush(self) -> None:
        if not self._t:
            return
        chunk = {"t": np.asarray(self._t)}
        chunk |= _stack(self._m, MASTER_FIELDS)
        chunk |= _stack(self._s, SLAVE_FIELDS)
        chunk |= _truth(self._truth, self._s)
        for name, (side, attr) in SEQ_FIELDS.items():
            msgs = self._m if side == "m" else self._s
            chunk[name] = np.fromiter((getattr(x, attr) for x in msgs), np.int64, len(msgs))
        for name, attr in SLAVE_FLAGS.items():
            chunk[name] = np.fromiter((getattr(s, attr) for s in self._s), bool, len(self._s))
        self._chunks.append(chunk)
        self._t, self._m, self._s, self._truth = [], [], [], []

    def last_chunk(self) -> dict[str, np.ndarray]:
        """The chunk just stacked (for checks made as the run goes)."""
        return self._chunks[-1] if self._chunks else {}

    def arrays(self) -> dict[str, np.ndarray]:
        self._flush()
        if not self._chunks:
            return {}
        return {k: np.concatenate([c[k] for c in self._chunks]) for k in self._chunks[0]}


def _stack(msgs: Iterable, fields: dict[str, str]) -> dict[str, np.ndarray]:
    msgs = list(msgs)
    return {name: np.array([getattr(m, attr) for m in msgs], dtype=float) for name, attr in fields.items()}


def _truth(truths: list[SlaveTruth | None], slaves: list[SlaveState]) -> dict[str, np.ndarray]:
    if all(x is not None for x in truths):
        return _stack(truths, TRUTH_FIELDS)
    n, m = len(slaves[0].q), len(slaves[0].f_e)
    out = {name: np.full((len(truths), m if attr == "f_e" else n), np.nan) for name, attr in TRUTH_FIELDS.items()}
    for i, x in enumerate(truths):
        if x is not None:
            for name, attr in TRUTH_FIELDS.items():
                out[name][i] = getattr(x, attr)
    return out


def first_nonfinite(chunk: dict[str, np.ndarray]) -> tuple[str, int] | None:
    """``(series, index)`` of the earliest non-finite value in a chunk, or None."""
    numbers = [a.ravel() for a in chunk.values() if a.dtype != bool]
    # One pass over the whole chunk first: a run checks every chunk and almost every one is finite.
    if not numbers or np.isfinite(np.concatenate(numbers)).all():
        return None
    best: tuple[str, int] | None = None
    for name, a in chunk.items():
        if a.dtype == bool:
            continue
        bad = ~np.isfinite(a.reshape(len(a), -1)).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            if best is None or i < best[1]:
                best = (name, i)
    return best
