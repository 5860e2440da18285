"""Metrics of a run, computed from its time series alone, so that an in-process experiment and a
distributed run (its recorded streams) are judged by the same code.

Definitions (the output contract of ``teleop experiment``):
- ``tracking_nrmse``: RMS of ``q_s(t) − K_p q_m(t − T)`` after ``settle_s``, over the RMS of
  ``K_p q_m``, joints pooled. ``T`` is the channel's delay *setting*, known to the evaluation only:
  with jitter or loss the slave acts on messages older than ``T``, and this metric counts that
  extra age as tracking error.
- ``tracking_nrmse_received``: the same against the master's position in the message the slave
  really had at each sample (its ``echo_seq``: the delay each message actually had, jitter and
  loss included), over samples where it had one; the same scale. Equal to ``tracking_nrmse`` for a
  constant delay; nan for a series without the master's seqs (a live record's report).
- ``tracking_nrmse_free``: the same over samples without contact (the wall holds the slave back
  on purpose while in contact).
- ``velocity_rmse_observer`` / ``velocity_rmse_fd``: per joint, against the simulator's true
  velocity, after ``observer_gates_s``.
- ``observer_gates_s``: when the observer's gates (eq. 42) have first been on for 0.2 s.
- ``observer_convergence_s``: the time from the run's start after which the observer's velocity
  error ``|dq̂ − q̇|`` stays within ``velocity_band`` on every joint, up to the end of the run or the
  first contact, whichever comes first (an impact is a new initial error). The band is stated by
  the caller: :func:`shared.analysis.summary.run_metrics` takes ``BAND_COUNTS`` encoder counts per
  sample (``3 Δ / Ts``: the backward difference's own error is up to ``Δ / Ts``). From an initial
  error (``observer.initial_error``) it is the finite-time convergence the observer promises; the
  time of the last judged sample (the run's last, or the one before the first contact) if the
  error is outside the band there; nan without a band.
- ``manifold_rms``: RMS of the residual ``I_e`` (eq. 7) after ``settle_s``, outside watchdog holds.
- ``chattering_rms``: per joint, the RMS of the slave's torque ``u_s`` about its centred moving
  average over ``CHATTER_WINDOW_S`` (50 ms), after ``settle_s``: the part of the torque that
  switches faster than the motion; in N m (N for a prismatic joint). ``chattering_share``: that
  part's share of the torque's RMS, ``rms_fast / √(rms_fast² + rms_average²)`` (0: smooth; 1: all
  switching, nothing slow).
"""

from __future__ import annotations

import numpy as np

#: The moving average the chattering metric takes the torque's switching part about: 50 ms, far
#: above the 1 ms sample and below the paper's motions (0.1–0.5 Hz; a contact transient's ~0.1 s).
CHATTER_WINDOW_S = 0.05


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else float("nan")


def in_contact(s: dict[str, np.ndarray]) -> np.ndarray:
    """Per sample: whether the slave touches the environment (its true contact force is not 0)."""
    return np.any(s["f_e_true"] != 0.0, axis=1)


def first_contact(s: dict[str, np.ndarray]) -> int:
    """The index of the first sample in contact, or the series' length without contact."""
    touching = np.flatnonzero(in_contact(s))
    return int(touching[0]) if touching.size else len(s["f_e_true"])


def delayed(series: np.ndarray, shift: int) -> np.ndarray:
    """``series(t − shift·Ts)``, holding the first sample before the start."""
    if shift <= 0:
        return series
    out = np.empty_like(series)
    out[shift:] = series[:-shift] if shift < len(series) else series[:0]
    out[: min(shift, len(series))] = series[0]
    return out


def convergence_time(t: np.ndarray, converged: np.ndarray, hold_s: float = 0.2) -> float:
    """Earliest time at which ``converged`` has been true for ``hold_s`` without a break.

    Quantisation can flick a gate of eq. 42 off for a sample long after the observer reached
    its accuracy; "stays on forever" would then never happen, so a sustained first arrival is
    the convergence time. The run's end if it never happens.
    """
    dt = float(t[1] - t[0]) if len(t) > 1 else 1.0
    need = max(1, int(round(hold_s / dt)))
    run = 0
    for i, ok in enumerate(converged):
        run = run + 1 if ok else 0
        if run >= need:
            return float(t[i - need + 1])
    return float(t[-1])


def moving_average(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average of each column of ``x`` over ``width`` samples (odd; shorter at the
    ends, where the window is cut)."""
    half = width // 2
    c = np.cumsum(np.vstack((np.zeros((1, x.shape[1])), x)), axis=0)
    i = np.arange(len(x))
    lo, hi = np.maximum(i - half, 0), np.minimum(i + half + 1, len(x))
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


def chattering(u: np.ndarray, mask: np.ndarray, dt: float, window_s: float = CHATTER_WINDOW_S
               ) -> tuple[list[float], list[float]]:
    """Per joint: the RMS of ``u`` about its moving average over ``window_s`` where ``mask`` holds
    (samples within half a window of either end left out), and its share ``rms_fast /
    √(rms_fast² + rms_average²)`` in [0, 1]."""
    width = max(1, int(round(window_s / dt))) | 1
    half = width // 2
    inside = mask.copy()
    inside[:half], inside[len(inside) - half:] = False, False
    slow = moving_average(u, width)
    rms = [_rms(c) for c in (u - slow)[inside].T]
    rms_slow = [_rms(c) for c in slow[inside].T]
    total = [float(np.hypot(r, a)) for r, a in zip(rms, rms_slow, strict=True)]
    return rms, [r / h if h > 0 else float("nan") for r, h in zip(rms, total, strict=True)]


def received_reference(s: dict[str, np.ndarray], K_p: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``K_p q_m`` of the master message the slave had at each sample (by its ``echo_seq``) and
    where it had one, or None without the seqs in the series."""
    if "seq_m" not in s or "echo_seq_s" not in s:
        return None
    seq, echo = s["seq_m"], s["echo_seq_s"]
    order = np.argsort(seq, kind="stable")
    pos = np.clip(np.searchsorted(seq[order], echo), 0, len(seq) - 1)
    idx = order[pos]
    have = (echo >= 0) & (seq[idx] == echo)
    return s["q_m"][idx] @ K_p.T, have


def band_entry(t: np.ndarray, error: np.ndarray, band: float, until: int) -> float:
    """The time after which every column of ``error`` stays within ``±band`` over ``[0, until)``
    (``t[0]`` if it always was; ``t[until - 1]`` if the last sample is outside)."""
    if until <= 0:
        return float("nan")
    outside = np.flatnonzero(np.any(np.abs(error[:until]) > band, axis=1))
    if not outside.size:
        return float(t[0])
    last = int(outside[-1])
    return float(t[min(last + 1, until - 1)])


def compute(s: dict[str, np.ndarray], *, K_p: np.ndarray, delay_s: float, dt: float,
            settle_s: float = 1.0, velocity_band: float | None = None) -> dict[str, object]:
    """All metrics of one run from its series (see the module docstring)."""
    t = s["t"]
    ref = delayed(s["q_m"], int(round(delay_s / dt))) @ K_p.T
    err = s["q_s"] - ref
    after = t >= t[0] + settle_s
    scale = _rms(ref[after])
    touching = in_contact(s)
    free = after & ~touching
    t_conv = convergence_time(t, s["observer_converged"])
    conv = t >= t_conv
    vel_err_obs = s["dq_hat"][conv] - s["dq_s"][conv]
    vel_err_fd = s["dq_fd"][conv] - s["dq_s"][conv]
    acc_err_obs = s["ddq_hat"][conv] - s["ddq_s"][conv]
    active = after & ~s["hold"]
    received = received_reference(s, K_p)
    nrmse_received = float("nan")
    if received is not None and scale > 0 and (after & received[1]).any():
        use = after & received[1]
        nrmse_received = _rms(s["q_s"][use] - received[0][use]) / scale
    chatter_rms, chatter_share = chattering(s["u_s"], after, dt)
    converged_s = float("nan")
    if velocity_band is not None:
        converged_s = band_entry(t, s["dq_hat"] - s["dq_s"], velocity_band, first_contact(s)) - float(t[0])
    return {
        "tracking_nrmse": _rms(err[after]) / scale if scale > 0 else float("nan"),
        "tracking_nrmse_received": nrmse_received,
        "tracking_nrmse_free": _rms(err[free]) / scale if scale > 0 and free.any() else float("nan"),
        "tracking_max_error": float(np.max(np.abs(err[after]))) if after.any() else float("nan"),
        "velocity_rmse_observer": [_rms(c) for c in vel_err_obs.T],
        "velocity_rmse_fd": [_rms(c) for c in vel_err_fd.T],
        "acceleration_rmse_observer": [_rms(c) for c in acc_err_obs.T],
        "observer_gates_s": t_conv - float(t[0]),
        "observer_convergence_s": converged_s,
        "manifold_rms": _rms(s["I_e"][active]),
        "contact_time_s": float(np.count_nonzero(touching) * dt),
        "hold_time_s": float(np.count_nonzero(s["hold"]) * dt),
        "max_torque_slave": float(np.max(np.abs(s["u_s"]))),
        "chattering_rms": chatter_rms,
        "chattering_share": chatter_share,
    }


def derivative_tracking(s: dict[str, np.ndarray], *, K_p: np.ndarray, delay_s: float, dt: float,
                        mask: np.ndarray) -> dict[str, float]:
    """The slave's true velocity and acceleration against the delayed master's, where ``mask`` holds:
    ``velocity_nrmse`` is the RMS of ``q̇_s − K_p q̇_m(t − T)`` over the RMS of ``K_p q̇_m(t − T)``,
    ``acceleration_nrmse`` the same for ``q̈`` (nan where the reference is zero or nothing is masked)."""
    shift = int(round(delay_s / dt))
    out = {}
    for name, slave, master in (("velocity_nrmse", "dq_s", "dq_m"), ("acceleration_nrmse", "ddq_s", "ddq_m")):
        ref = delayed(s[master], shift) @ np.asarray(K_p).T
        scale = _rms(ref[mask]) if mask.any() else 0.0
        out[name] = _rms((s[slave] - ref)[mask]) / scale if scale > 0 else float("nan")
    return out


def contact_onset(s: dict[str, np.ndarray], dt: float, window_s: float = 0.05) -> dict[str, float]:
    """The slave's true acceleration and the observer's estimate over ``window_s`` from the first
    contact: each one's peak ``|q̈|`` (worse joint) and the estimate's peak's lag behind the true
    one's; nan without contact."""
    k0 = first_contact(s)
    if k0 == len(s["t"]):
        return {"onset_s": float("nan"), "peak_true": float("nan"), "peak_hat": float("nan"),
                "lag_s": float("nan")}
    span = slice(k0, min(len(s["t"]), k0 + max(1, int(round(window_s / dt)))))
    true, hat = np.abs(s["ddq_s"][span]), np.abs(s["ddq_hat"][span])
    k_true, k_hat = np.unravel_index(np.argmax(true), true.shape)[0], np.unravel_index(np.argmax(hat), hat.shape)[0]
    return {"onset_s": float(s["t"][k0] - s["t"][0]), "peak_true": float(true.max()), "peak_hat": float(hat.max()),
            "lag_s": float((k_hat - k_true) * dt)}


def velocity_error_peaks(s: dict[str, np.ndarray]) -> dict[str, float]:
    """The largest observer velocity error ``|dq̂ − q̇|`` (any joint) before the first contact (from
    the run's start: a high-gain observer's peaking shows there) and from it on (nan without contact)."""
    err = np.abs(s["dq_hat"] - s["dq_s"])
    k0 = first_contact(s)
    return {"free": float(err[:k0].max()) if k0 > 0 else float("nan"),
            "contact": float(err[k0:].max()) if k0 < len(err) else float("nan")}


# --- comparison metrics (``teleop sweep``, ``teleop reproduce``) ----------------------------------
#
# In the line of the teleoperation literature (e.g. Nuño et al.'s and Artigas et al.'s
# evaluations): position error against a delay-free reference run, its maximum, force tracking,
# position drift, and the energy of the channel as a passivity observer measures it.


def reference_error(s: dict[str, np.ndarray], s0: dict[str, np.ndarray], *, delay_s: float, dt: float,
                    settle_s: float = 1.0) -> dict[str, float]:
    """The slave against a delay-free run of the same scenario and law.

    With ``T = 0`` the slave follows ``q_s⁰(t)``; the best a delayed teleoperator can do is the
    same motion ``T`` later, ``q_s⁰(t − T)``: ``ref_rmse`` is the RMS of ``q_s(t) − q_s⁰(t − T)``
    after ``settle_s`` (joints pooled), ``ref_nrmse`` that over the RMS of ``q_s⁰``, and
    ``ref_max_error`` the largest absolute deviation.
    """
    n = min(len(s["t"]), len(s0["t"]))
    ref = delayed(s0["q_s"][:n], int(round(delay_s / dt)))
    err = s["q_s"][:n] - ref
    after = s["t"][:n] >= s["t"][0] + settle_s
    scale = _rms(ref[after])
    return {"ref_rmse": _rms(err[after]), "ref_nrmse": _rms(err[after]) / scale if scale > 0 else float("nan"),
            "ref_max_error": float(np.max(np.abs(err[after]))) if after.any() else float("nan")}


def channel_energy(s: dict[str, np.ndarray], dt: float) -> np.ndarray:
    """Energy that has flowed into the two-port between the robots, ``E(t) = Σ Ts (−τ_m·q̇_m − τ_s·q̇_s)``.

    ``τ_m``, ``τ_s`` are the torques the coupling applied to each robot (series ``tau_port_m``,
    ``tau_port_s``), ``q̇`` the true velocities. It is Ryu & Hannaford's passivity observer of the
    whole channel, evaluated offline with both ports on one clock (no real site can: each sees its
    own port now and the other's ``T`` late). A passive channel keeps ``E(t) ≥ 0``; a negative
    ``E`` is energy the channel made.
    """
    power = -np.sum(s["tau_port_m"] * s["dq_m"], axis=1) - np.sum(s["tau_port_s"] * s["dq_s"], axis=1)
    return np.cumsum(power) * dt


def force_error(s: dict[str, np.ndarray], kappa: np.ndarray, settle_s: float = 1.0) -> dict[str, float]:
    """What the operator feels against the force the slave meets, as it reaches the master.

    ``f_fb`` is the force the law reflects to the master (task space), ``f_e_echo`` the slave's
    measured force as the master received it, ``κ`` the reflection the law intends (``K_f`` for
    ismc, ``I`` else). ``force_rmse`` is the RMS of ``f_fb + κ f_e^d`` after ``settle_s``: in free
    motion it is the drag the coupling makes the operator feel, in contact also the misreflected
    force; ``force_nrmse`` divides it by the RMS of ``κ f_e^d`` (nan without contact).
    """
    after = s["t"] >= s["t"][0] + settle_s
    want = -(s["f_e_echo"] @ np.asarray(kappa).T)
    err = s["f_fb"][after] - want[after]
    scale = _rms(want[after])
    return {"force_rmse": _rms(err), "force_nrmse": _rms(err) / scale if scale > 1e-9 else float("nan")}


def force_transparency(s: dict[str, np.ndarray], kappa: np.ndarray, *, delay_s: float, dt: float
                       ) -> dict[str, float]:
    """The operator's force at the master port against the environment's, in contact only: the same
    measure for every law (Lawrence's force tracking).

    ``f_h`` is the force the operator applies at the master's end effector: with a force-source
    operator, what the hand has to push with is what it feels. ``f_e^d`` (``f_e_echo``) is the force
    the slave measured, as it reached the master; ``κ`` the force scaling the law intends (``K_f``
    for ismc, ``I`` else). Judged where what reaches the master comes from a contact (the true
    contact ``T`` earlier): ``transparency_rmse`` is the RMS of ``f_h − κ f_e^d`` there,
    ``transparency_nrmse`` that over the RMS of ``κ f_e^d`` there (0: the hand meets exactly the
    scaled environment; both nan without contact).
    """
    touching = delayed(in_contact(s), int(round(delay_s / dt)))
    if not touching.any():
        return {"transparency_rmse": float("nan"), "transparency_nrmse": float("nan")}
    want = s["f_e_echo"][touching] @ np.asarray(kappa).T
    err = _rms(s["f_h"][touching] - want)
    scale = _rms(want)
    return {"transparency_rmse": err, "transparency_nrmse": err / scale if scale > 1e-9 else float("nan")}


def felt_stiffness(s1: dict[str, np.ndarray], s2: dict[str, np.ndarray], tail_s: float = 2.0) -> dict[str, float]:
    """The stiffness the operator feels, ``K_t = Δf_h / Δq_m`` (Lawrence's ``Z_t`` at zero frequency),
    from two runs that push with two constant forces: each one's mean ``f_h`` and master position
    over its last ``tail_s`` (one joint), and how far the master still moves there (its largest
    standard deviation over the step between the two, ``unsettled``: above 0.1 it had not come to rest)."""
    def rest(s: dict[str, np.ndarray]) -> tuple[float, float, float]:
        tail = s["t"] >= s["t"][-1] - tail_s
        return float(np.mean(s["f_h"][tail, 0])), float(np.mean(s["q_m"][tail, 0])), float(np.std(s["q_m"][tail, 0]))

    (f1, x1, sd1), (f2, x2, sd2) = rest(s1), rest(s2)
    dx = x2 - x1
    return {"K_t": (f2 - f1) / dx if dx != 0 else float("inf"), "dq_m": dx,
            "unsettled": max(sd1, sd2) / abs(dx) if dx != 0 else float("inf")}


def wall_contact(s: dict[str, np.ndarray], depth: np.ndarray, tail_s: float = 1.0) -> dict[str, float]:
    """How the slave meets a wall: ``depth`` is its penetration ``n·x − position`` per sample (rad for
    the 1-DOF joint; the caller computes it from the task position).

    Returns ``max_depth`` (the deepest penetration, 0 without contact), ``overshoot`` (``max_depth``
    minus the mean depth over the last ``tail_s``: how far the impact carried it past where it came to
    rest) and ``bounces`` (how often the contact was lost and made again after the first contact;
    contact as :func:`in_contact`, the true contact force not 0).
    """
    touching = in_contact(s)
    if not touching.any():
        return {"max_depth": 0.0, "overshoot": 0.0, "bounces": 0.0}
    max_depth = float(np.max(np.maximum(depth, 0.0)))
    tail = s["t"] >= s["t"][-1] - tail_s
    made = int(np.count_nonzero(touching[1:] & ~touching[:-1])) + int(touching[0])
    return {"max_depth": max_depth, "overshoot": max_depth - float(np.mean(np.maximum(depth[tail], 0.0))),
            "bounces": float(made - 1)}


def position_drift(s: dict[str, np.ndarray], *, K_p: np.ndarray, delay_s: float, dt: float,
                   tail: float = 0.25) -> float:
    """Steady offset between the slave and the delayed master: ``max_j |mean(q_s − K_p q_m(t − T))|``
    over the last ``tail`` of the run (wave variables' known weakness: velocities are sent, not
    positions)."""
    err = s["q_s"] - delayed(s["q_m"], int(round(delay_s / dt))) @ np.asarray(K_p).T
    k = max(1, int(len(err) * tail))
    return float(np.max(np.abs(np.mean(err[-k:], axis=0))))


def compare(s: dict[str, np.ndarray], s0: dict[str, np.ndarray] | None, *, K_p: np.ndarray, kappa: np.ndarray,
            delay_s: float, dt: float, settle_s: float = 1.0, delay_back_s: float | None = None
            ) -> dict[str, float]:
    """The comparison metrics of one run (``s0``: its delay-free reference run, or None); ``delay_s``
    is the master → slave delay ``T1`` the tracking is judged with, ``delay_back_s`` the slave → master
    ``T2`` the reflected force had (None: ``delay_s``)."""
    t = s["t"]
    after = t >= t[0] + settle_s
    err = s["q_s"] - delayed(s["q_m"], int(round(delay_s / dt))) @ np.asarray(K_p).T
    E = channel_energy(s, dt)
    out = {"tracking_rmse": _rms(err[after]), **force_error(s, kappa, settle_s),
           **force_transparency(s, kappa, delay_s=delay_s if delay_back_s is None else delay_back_s, dt=dt),
           "drift": position_drift(s, K_p=K_p, delay_s=delay_s, dt=dt),
           "energy_final": float(E[-1]), "energy_min": float(np.min(E)),
           "slave_velocity_max": float(np.max(np.abs(s["dq_s"])))}
    out |= reference_error(s, s0, delay_s=delay_s, dt=dt, settle_s=settle_s) if s0 is not None else {
        "ref_rmse": float("nan"), "ref_nrmse": float("nan"), "ref_max_error": float("nan")}
    return out
