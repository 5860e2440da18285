"""Tests of the slave's estimators (shared/blocks/observer.py): the super-twisting step-by-step
observer of eqs. 41, 42, 45 and the finite-difference baseline."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from teleop_lab.shared.blocks.observer import (
    Estimate,
    Estimator,
    FiniteDifferenceEstimator,
    FiniteDifferenceParams,
    SuperTwistingObserver,
    SuperTwistingParams,
    SuperTwistingState,
)

H = 1e-3
OPEN = (1e9, 1e9)  # ε large enough that the gates of eq. 42 never close


def sine(amp: float, freq: float, duration: float):
    t = np.arange(round(duration / H) + 1) * H
    w = 2 * math.pi * freq
    return t, amp * np.sin(w * t), amp * w * np.cos(w * t), -amp * w * w * np.sin(w * t)


def encoder(q: np.ndarray, bits: int) -> np.ndarray:
    delta = 2 * math.pi / 2**bits
    return np.round(q / delta) * delta


def run(est: Estimator, y: np.ndarray, x0=None):
    """Feed rows of ``y`` (steps × n) from ``initial_state(y[0])``; return dq, ddq, converged."""
    x = est.initial_state(y[0]) if x0 is None else x0
    dq, ddq, conv = np.zeros(y.shape), np.zeros(y.shape), np.zeros(len(y), bool)
    for k in range(1, len(y)):
        x, e = est.step(x, y[k])
        dq[k], ddq[k], conv[k] = e.dq, e.ddq, e.converged
    return dq, ddq, conv


def st(n: int = 1, **kw) -> SuperTwistingObserver:
    return SuperTwistingObserver(SuperTwistingParams(**kw), n, H)


def fd(n: int = 1) -> FiniteDifferenceEstimator:
    return FiniteDifferenceEstimator(FiniteDifferenceParams(), n, H)


def rms(x: np.ndarray, axis: int = 0) -> np.ndarray:
    return np.sqrt(np.mean(x**2, axis=axis))


# --- finite-time convergence --------------------------------------------------------------


@pytest.mark.parametrize("output", ["tilde", "hat"])
def test_implicit_converges_in_finite_time_and_stays(output: str) -> None:
    t, q, v, a = sine(0.5, 0.5, 10.0)
    obs = st(output=output)
    x0 = obs.initial_state(np.array([0.2]))  # wrong position, and at rest while q̇(0) = 1.57 rad/s
    dq, ddq, conv = run(obs, q[:, None], x0)
    ev, ea = np.abs(dq[:, 0] - v), np.abs(ddq[:, 0] - a)
    assert ev[1] > 1.0
    bad = np.nonzero((ev > 0.01) | (ea > 0.2) | ~conv)[0]
    t_conv = t[bad[-1] + 1]
    assert 0.0 < t_conv < 0.5  # reached in finite time, then kept for the remaining 9.5 s
    assert conv[t > t_conv].all()


def test_explicit_converges_to_its_chattering_band() -> None:
    t, q, v, _ = sine(0.5, 0.5, 10.0)
    dq, _, conv = run(st(discretization="explicit", output="hat"), q[:, None])
    assert np.abs(dq[t > 1.0, 0] - v[t > 1.0]).max() < 0.3
    assert conv.any() and not conv[t > 1.0].all()  # chattering makes gate E2 flicker


# --- numerical chattering -----------------------------------------------------------------


def test_explicit_tilde_chatters_by_alpha1_ts_and_hat_is_smoother() -> None:
    t, q, v, _ = sine(0.9, 0.5, 6.0)
    p = SuperTwistingParams(discretization="explicit")
    obs = SuperTwistingObserver(p, 1, H)
    x = obs.initial_state(q[:1])
    tilde, hat = [], []
    for k in range(1, len(t)):
        x, _ = obs.step(x, q[k : k + 1])
        tilde.append(x.xtil[0, 0])
        hat.append(x.xhat[1, 0])
    jumps_tilde = np.abs(np.diff(tilde))[2000:]
    jumps_hat = np.abs(np.diff(hat))[2000:]
    step = p.alpha[0] * H  # 0.25 rad/s: x̃2' = α1 sign(e1), forward Euler
    assert np.mean(np.isclose(jumps_tilde, step, rtol=1e-9)) > 0.99
    assert np.median(jumps_hat) < 0.2 * step


def test_implicit_removes_numerical_chattering() -> None:
    t, q, v, a = sine(0.9, 0.5, 10.0)
    m = t >= 2.0
    res = {}
    for disc in ("explicit", "implicit"):
        dq, ddq, _ = run(st(discretization=disc), q[:, None])
        ev = dq[m, 0] - v[m]
        res[disc] = rms(ev), rms(ddq[m, 0] - a[m]), np.max(np.abs(np.diff(ev)))
    assert res["implicit"][0] < 0.05 * res["explicit"][0]  # measured 0.003 vs 0.176 rad/s
    assert res["implicit"][1] < 0.05 * res["explicit"][1]  # measured 0.04 vs 3.4 rad/s²
    assert res["implicit"][2] < 0.01 * 250.0 * H < res["explicit"][2]  # per-step error jumps vs α1·Ts


# --- the implicit closed form --------------------------------------------------------------


def solve_stage_by_bisection(w: float, p: float, c: float) -> float:
    """e solving e + p |e|^½ sign(e) + c s = w, s ∈ Sign(e): independent of the closed form."""
    if -c <= w <= c:
        return 0.0
    lo, hi = (0.0, w) if w > 0 else (w, 0.0)
    for _ in range(200):
        e = 0.5 * (lo + hi)
        f = e + math.copysign(p * math.sqrt(abs(e)) + c, e if e != 0 else w) - w
        lo, hi = (e, hi) if f < 0 else (lo, e)
    return 0.5 * (lo + hi)


def test_implicit_step_solves_the_implicit_euler_inclusion() -> None:
    rng = np.random.default_rng(1)
    n = 400
    p = SuperTwistingParams(eps=OPEN)
    obs = SuperTwistingObserver(p, n, H)
    lam, alpha = np.array(p.lam)[:, None], np.array(p.alpha)[:, None]
    c = H * H * alpha
    w = c * rng.uniform(-3.0, 3.0, (3, n)) * np.exp(rng.uniform(-2, 6, (3, n)))  # both branches
    xt = rng.normal(0.0, 2.0, (3, n))
    y = rng.normal(0.0, 1.0, n)
    u = np.vstack((y, xt[:2]))
    xh = u - H * xt - w  # so that the predicted error u - x̂ - h x̃ is exactly w
    x0 = SuperTwistingState(xh, xt)
    x1, _ = obs.step(x0, y)
    s = (x1.xtil - xt) / (H * alpha)
    e = u - x1.xhat
    assert np.abs(s).max() <= 1 + 1e-9
    off, on = np.abs(w) > 1.01 * c, np.abs(w) < 0.99 * c  # off / on the sliding set |w| <= h²α
    assert off.sum() > 100 and on.sum() > 50
    np.testing.assert_allclose(s[off], np.sign(w[off]), atol=1e-9)
    np.testing.assert_allclose(e[on], 0.0, atol=1e-14)
    # x̂⁺ = x̂ + h x̃⁺ + hλ |e⁺|^½ s: the implicit Euler equation itself
    rhs = xh + H * x1.xtil + H * lam * np.sqrt(np.abs(e)) * s
    np.testing.assert_allclose(x1.xhat, rhs, atol=1e-13)
    ref = np.vectorize(solve_stage_by_bisection)(w, H * lam, c)
    np.testing.assert_allclose(e, ref, rtol=1e-9, atol=1e-15)


def sequential_cascade(y: np.ndarray, p: SuperTwistingParams) -> np.ndarray:
    """Scalar reference: stage j reads stage j-1's *updated* x̃ within the same sample."""
    xh, xt = [float(y[0]), 0.0, 0.0], [0.0, 0.0, 0.0]
    out = []
    for yk in y[1:]:
        u = float(yk)
        for j in range(3):
            hl, ha = H * p.lam[j], H * p.alpha[j]
            if p.discretization == "implicit":
                e = solve_stage_by_bisection(u - xh[j] - H * xt[j], hl, H * ha)
                s = math.copysign(1.0, e) if e != 0 else (u - xh[j] - H * xt[j]) / (H * ha)
                xt[j] += ha * s
                xh[j] = u - e
            else:
                e = u - xh[j]
                sg = float(np.sign(e))
                xh[j] += H * xt[j] + hl * math.sqrt(abs(e)) * sg
                xt[j] += ha * sg
            u = xt[j]
        out.append(xh + xt)
    return np.array(out)


@pytest.mark.parametrize("disc", ["explicit", "implicit"])
def test_vectorised_cascade_is_the_sequential_one_delayed_per_stage(disc: str) -> None:
    """Stage j reading stage j-1 from the start of the sample only delays it by j-1 samples."""
    t, q, _, _ = sine(0.3, 1.0, 0.4)
    p = SuperTwistingParams(discretization=disc, eps=OPEN)
    obs = SuperTwistingObserver(p, 1, H)
    x = obs.initial_state(q[:1])
    vec = []
    for k in range(1, len(t)):
        x, _ = obs.step(x, q[k : k + 1])
        vec.append(np.concatenate((x.xhat[:, 0], x.xtil[:, 0])))
    vec, ref = np.array(vec), sequential_cascade(q, p)
    for j in range(3):  # columns: x̂1 x̂2 x̂3 x̃2 x̃3 θ̃
        for col in (j, 3 + j):
            np.testing.assert_allclose(vec[j:, col], ref[: len(ref) - j, col], rtol=1e-7, atol=1e-9)


# --- quantisation and noise: explicit vs implicit vs finite differences ---------------------

CASES = [(17, 0.9, 0.5, 0.0), (17, 0.5, 2.0, 0.0), (12, 0.9, 0.5, 0.0), (17, 0.9, 0.5, 1e-4)]


@pytest.fixture(scope="module")
def scores() -> dict:
    """RMSE (velocity, acceleration) per estimator, one joint per case, over t ∈ [2 s, 8 s]."""
    t, cols = None, []
    for i, (bits, amp, freq, noise) in enumerate(CASES):
        t, q, v, a = sine(amp, freq, 8.0)
        meas = q + np.random.default_rng(i).normal(0.0, noise, q.shape) if noise else q
        cols.append((encoder(meas, bits), v, a))
    y, v, a = (np.stack([c[k] for c in cols], axis=1) for k in range(3))
    n, m = len(CASES), t >= 2.0
    levant = SuperTwistingParams.levant((79.0, 992.0, 12468.0))  # the motion envelope of CASES
    makers = {
        "explicit": lambda: st(n, discretization="explicit"),
        "implicit": lambda: st(n),
        "implicit-hat": lambda: st(n, output="hat"),
        "levant": lambda: SuperTwistingObserver(levant, n, H),
        "fd": lambda: fd(n),
    }
    out = {}
    for name, make in makers.items():
        dq, ddq, _ = run(make(), y)
        out[name] = rms(dq[m] - v[m]), rms(ddq[m] - a[m])
    out["signal"] = rms(v[m]), rms(a[m])
    return out


def test_17bit_slow_implicit_beats_fd_beats_explicit_on_velocity(scores: dict) -> None:
    vi, vf, ve = scores["implicit"][0][0], scores["fd"][0][0], scores["explicit"][0][0]
    assert vi < 0.5 * vf and vf < 0.5 * ve  # measured 0.020 < 0.050 < 0.177 rad/s


def test_17bit_fast_fd_lags_and_implicit_wins_on_velocity(scores: dict) -> None:
    vi, vf = scores["implicit"][0][1], scores["fd"][0][1]
    assert vi < 0.2 * vf  # measured 0.035 vs 0.443 rad/s: the 20 Hz low-pass lag


def test_12bit_slow_fd_wins_on_velocity(scores: dict) -> None:
    vi, vf, ve, vl = (scores[k][0][2] for k in ("implicit", "fd", "explicit", "levant"))
    assert vf < vi < ve  # measured 0.074 < 0.213 < 0.283 rad/s
    assert vf < vl < 0.6 * vi  # Levant's gains halve the differentiator's error (0.109), FD still wins


def test_noise_slow_fd_beats_implicit_tilde_but_not_hat(scores: dict) -> None:
    vi, vh, vf, ve = (scores[k][0][3] for k in ("implicit", "implicit-hat", "fd", "explicit"))
    assert vh < vf < vi < ve  # measured 0.031 < 0.052 < 0.106 < 0.196 rad/s


def test_acceleration_fd_wins_slow_paper_gains_fail_fast_levant_wins_fast(scores: dict) -> None:
    ai, af, ae = scores["implicit"][1], scores["fd"][1], scores["explicit"][1]
    assert af[0] < ai[0] < ae[0]  # 17-bit slow: measured 0.38 < 1.6 < 3.4 rad/s²
    # 2 Hz: α2 = 150 < |q⃛| ≈ 990 rad/s³, stage 2 cannot follow: no better than ddq = 0.
    assert ai[1] > 0.9 * scores["signal"][1][1]
    assert scores["levant"][1][1] < 0.7 * af[1]  # measured 6.1 vs 11.1 rad/s²


# --- purity, API, validation ---------------------------------------------------------------


@pytest.mark.parametrize(
    "make",
    [lambda: st(2, discretization="explicit"), lambda: st(2), lambda: st(2, output="hat"), lambda: fd(2)],
)
def test_step_is_pure(make) -> None:
    est = make()
    x = est.initial_state(np.array([0.1, -0.2]))
    for y in ([0.12, -0.19], [0.13, -0.18]):
        x, _ = est.step(x, np.array(y))
    before = {f.name: np.copy(getattr(x, f.name)) for f in dataclasses.fields(x)}
    y = np.array([0.2, -0.1])
    x1, e1 = est.step(x, y)
    x2, e2 = est.step(x, y)
    for k, v in before.items():
        np.testing.assert_array_equal(getattr(x, k), v)
        assert getattr(x1, k) is not getattr(x, k)
        np.testing.assert_array_equal(getattr(x1, k), getattr(x2, k))
    assert isinstance(e1, Estimate) and e1.dq.shape == (2,) and e1.ddq.shape == (2,)
    with pytest.raises(ValueError):
        e1.dq[0] = 1.0  # read-only: the estimate shares memory with the new state
    after = {k: np.copy(getattr(x1, k)) for k in before}
    y[:] = 9.0  # the caller reusing its measurement buffer does not reach into the state
    for k, v in after.items():
        np.testing.assert_array_equal(getattr(x1, k), v)


def test_fd_converged_always_and_exact_on_a_ramp() -> None:
    t = np.arange(2001) * H
    dq, ddq, conv = run(fd(1), (0.3 * t)[:, None])
    assert conv[1:].all()
    assert abs(dq[-1, 0] - 0.3) < 1e-9 and abs(ddq[-1, 0]) < 1e-6


def test_levant_rule() -> None:
    p = SuperTwistingParams.levant((4.0, 9.0, 16.0), discretization="explicit")
    assert p.lam == pytest.approx((3.0, 4.5, 6.0)) and p.alpha == pytest.approx((4.4, 9.9, 17.6))
    assert p.discretization == "explicit"


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"lam": (30.0, -1.0, 130.0)}, "lam"),
        ({"lam": (30.0, 75.0)}, "lam"),
        ({"alpha": (250.0, math.nan, 200.0)}, "alpha"),
        ({"alpha": (250.0, math.inf, 200.0)}, "alpha"),
        ({"eps": (0.0, 0.05)}, "eps"),
        ({"discretization": "rk4"}, "discretization"),
        ({"output": "both"}, "output"),
    ],
)
def test_bad_super_twisting_params_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SuperTwistingParams(**kwargs)


def test_bad_other_arguments_name_the_field() -> None:
    with pytest.raises(ValueError, match="cutoff_hz"):
        FiniteDifferenceParams(cutoff_hz=0.0)
    with pytest.raises(ValueError, match="dt"):
        SuperTwistingObserver(SuperTwistingParams(), 2, 0.0)
    with pytest.raises(ValueError, match="n ="):
        FiniteDifferenceEstimator(FiniteDifferenceParams(), 0, H)
    with pytest.raises(ValueError, match="lipschitz"):
        SuperTwistingParams.levant((1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="y0"):
        st(2).initial_state(np.zeros(3))
    with pytest.raises(ValueError, match="dq0"):
        st(2).initial_state(np.zeros(2), np.array([1.0, np.nan]))


# --- implicit-cell: the encoder reading as its quantisation cell ---------------------------


def test_implicit_cell_with_no_cell_is_the_implicit_form_bit_for_bit() -> None:
    _, q, _, _ = sine(0.9, 0.5, 3.0)
    y = encoder(q, 17)[:, None]
    a = run(st(discretization="implicit"), y)
    b = run(st(discretization="implicit-cell", cell=0.0), y)
    for x, z in zip(a, b, strict=True):
        assert np.array_equal(x, z)


def test_implicit_cell_corrects_only_a_prediction_outside_the_cell() -> None:
    cell = 1e-4
    obs = st(discretization="implicit-cell", cell=cell, eps=OPEN)
    x = SuperTwistingState(np.array([[0.0], [0.0], [0.0]]), np.array([[0.5], [0.0], [0.0]]))
    # Prediction x̂ + h x̃ = 5e-4, reading 5.5e-4: inside [y − cell, y + cell]: no correction at all.
    x1, _ = obs.step(x, np.array([5.5e-4]))
    assert x1.xhat[0, 0] == pytest.approx(5e-4, abs=1e-15) and x1.xtil[0, 0] == 0.5
    # Reading 1e-3: the prediction is 4e-4 below the cell's lower edge 6e-4; the step solves the
    # implicit inclusion on that excess, as the plain implicit form would on a reading of 6e-4.
    x2, _ = obs.step(x, np.array([1e-3]))
    ref, _ = st(eps=OPEN).step(x, np.array([1e-3 - cell]))
    assert np.allclose(x2.xhat, ref.xhat, rtol=0, atol=1e-15) and np.allclose(x2.xtil, ref.xtil, rtol=0, atol=1e-15)


def test_cell_must_be_a_finite_half_width() -> None:
    for bad in (-1e-5, math.nan, math.inf, True):
        with pytest.raises(ValueError, match="cell"):
            SuperTwistingParams(cell=bad)  # type: ignore[arg-type]


def closed_loop_velocity(name: str, over: dict | None = None, duration: float = 8.0) -> dict[str, float]:
    """A closed-loop run of scenario ``name``: the slave's velocity estimate against the
    simulator's truth from t = 2 s: its RMSE, the finite-difference baseline's on the same
    trajectory, the quantisation floor Δ/(Ts √6), and the share of the samples where the encoder
    moved in which the estimate is the raw backward difference (to 1e-9)."""
    from teleop_lab.shared.experiment import run as run_experiment
    from teleop_lab.shared.scenario import load

    sc = load(name, {"duration": duration, **(over or {})})
    s = run_experiment(scenario=sc).series
    sel = s["t"] >= 2.0
    bd = np.vstack([np.zeros((1, s["q_s_meas"].shape[1])), np.diff(s["q_s_meas"], axis=0)]) / sc.dt
    moving = sel[:, None] & (bd != 0)
    assert moving.sum() > 1000  # the slave moves in this window
    return {"rmse": float(rms(s["dq_hat"][sel] - s["dq_s"][sel], axis=None)),
            "fd": float(rms(s["dq_fd"][sel] - s["dq_s"][sel], axis=None)),
            "floor": 2 * math.pi / sc.encoder.counts_per_rev / sc.dt / math.sqrt(6),
            "equal_raw": float(np.mean(np.abs(s["dq_hat"] - bd)[moving] < 1e-9))}


PAPER = ["paper-1dof", "paper-1dof-delay", "paper-2dof-sine", "paper-2dof-random", "paper-2dof-contact"]


@pytest.mark.parametrize("name", PAPER)
def test_default_observer_is_not_the_raw_backward_difference(name: str) -> None:
    """The issue's criterion: the default observer's velocity equals the raw backward difference
    in at most 5 % of the moving samples, on every paper scenario (measured: 1.4-2.7 %), and it
    stays below the quantisation floor."""
    v = closed_loop_velocity(name, duration=12.0 if name in ("paper-1dof-delay", "paper-2dof-contact") else 8.0)
    print(f"\n{name}: {v}")
    assert v["equal_raw"] <= 0.05
    assert v["rmse"] < v["floor"]


def test_default_observer_beats_the_floor_and_fd_on_paper_2dof_sine() -> None:
    v = closed_loop_velocity("paper-2dof-sine")
    print(f"\n{v}")
    assert v["rmse"] < v["floor"] and v["rmse"] < v["fd"]  # measured 0.0070 < 0.0073 < 0.0196 over 10 s


@pytest.mark.parametrize("n", [1, 2])
def test_the_papers_observer_copies_the_raw_difference(n: int) -> None:
    """The paper's gains, implicit, on the 17-bit encoder (the example scenario keeps them): the raw
    backward difference in every moving sample, the finding that made them a scenario, not the default."""
    v = closed_loop_velocity(f"examples/scenarios/paper-observer-{n}dof.toml")
    assert v["equal_raw"] > 0.99


def test_recovery_never_acts_while_the_motion_respects_the_bound() -> None:
    """Without the recovery gains, paper-2dof-sine gives the same messages bit for bit: the prediction
    never leaves the cell by recovery_counts there."""
    from teleop_lab.shared.loop import build
    from teleop_lab.shared.scenario import load

    def slave_messages(over: dict) -> list:
        loop = build(load("paper-2dof-sine", {"duration": 4.0, **over}))
        return [loop.step(k * 1e-3)[1] for k in range(4000)]

    a, b = slave_messages({}), slave_messages({"observer.recovery_bound": 0.0})
    for field in ("q", "dq_hat", "ddq_hat", "u", "Omega"):
        assert np.array_equal([getattr(m, field) for m in a], [getattr(m, field) for m in b]), field
    assert np.ptp([m.q for m in a], axis=0).min() > 0.3  # and the slave did move


def test_recovery_gains_catch_a_motion_far_beyond_the_bound() -> None:
    """Started at rest while the joint already turns at 1 rad/s (a restart while moving): with
    α1 = 1.1 · 6 the estimate may change by 6.6 mrad/s per sample and needs > 150 samples; the
    recovery gains (Levant's rule on 400 rad/s²) bring it within 0.1 rad/s in under 30 ms."""
    cell = math.pi / 2**17
    lam, alpha = SuperTwistingParams.levant((6.0, 1000.0, 10000.0)).lam, SuperTwistingParams.levant(
        (6.0, 1000.0, 10000.0)).alpha
    t = np.arange(501) * H
    y = encoder(0.1 + 1.0 * t, 17)[:, None]

    def settle(**kw) -> float:
        dq, _, _ = run(st(lam=lam, alpha=alpha, discretization="implicit-cell", cell=cell, **kw), y)
        off = np.nonzero(np.abs(dq[:, 0] - 1.0) > 0.1)[0]
        return float(t[off[-1] + 1]) if off[-1] + 1 < len(t) else math.inf

    slow = settle()
    fast = settle(far=8 * cell, recovery=(30.0, 440.0))
    assert slow > 0.15 and fast < 0.03, (slow, fast)


def test_recovery_needs_its_gains() -> None:
    with pytest.raises(ValueError, match="recovery"):
        SuperTwistingParams(discretization="implicit-cell", cell=1e-5, far=1e-4)
    with pytest.raises(ValueError, match="far"):
        SuperTwistingParams(far=-1.0)
