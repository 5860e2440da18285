"""The metrics measure what their names say: identities on series built for the purpose, and on runs."""

from __future__ import annotations

import numpy as np

from teleop_lab.shared.analysis import metrics as M
from teleop_lab.shared.experiment import run
from teleop_lab.shared.scenario import load

DT = 1e-3


def _series(n: int, q_m: np.ndarray, q_s: np.ndarray, echo: np.ndarray, u: np.ndarray) -> dict[str, np.ndarray]:
    """The series compute() reads, with the rest at rest."""
    z = np.zeros((n, q_m.shape[1]))
    return {"t": np.arange(n) * DT, "q_m": q_m, "q_s": q_s, "seq_m": np.arange(n), "echo_seq_s": echo,
            "f_e_true": z, "observer_converged": np.ones(n, bool), "hold": np.zeros(n, bool),
            "dq_hat": z, "dq_s": z, "dq_fd": z, "ddq_hat": z, "ddq_s": z, "I_e": z, "u_s": u}


def test_tracking_received_follows_the_delay_each_message_had() -> None:
    """A slave exactly on the master message it had, under a delay that jitters from 50 to 150 ms:
    no error against what it received, an error against the nominal 50 ms shift."""
    n = 4000
    rng = np.random.default_rng(1)
    q_m = np.sin(2 * np.pi * 0.5 * np.arange(n) * DT)[:, None] * [1.0, 0.5]
    age = rng.integers(50, 151, n)
    echo = np.maximum.accumulate(np.arange(n) - age)  # newest arrived wins: never goes back
    echo[echo < 0] = -1
    q_s = np.where((echo >= 0)[:, None], q_m[np.maximum(echo, 0)], 0.0)
    m = M.compute(_series(n, q_m, q_s, echo, np.zeros((n, 2))), K_p=np.eye(2), delay_s=0.05, dt=DT)
    assert m["tracking_nrmse_received"] == 0.0
    assert m["tracking_nrmse"] > 0.02  # the extra 0-100 ms of age, counted as error
    # Without the seqs (a live record's judged series) it says nothing rather than something wrong.
    s = _series(n, q_m, q_s, echo, np.zeros((n, 2)))
    del s["seq_m"]
    assert np.isnan(M.compute(s, K_p=np.eye(2), delay_s=0.05, dt=DT)["tracking_nrmse_received"])


def test_chattering_is_the_switching_part_of_the_torque() -> None:
    n = 6000
    t = np.arange(n) * DT
    slow = 0.3 * np.sin(2 * np.pi * 0.5 * t)
    switching = 0.1 * np.sign(np.sin(2 * np.pi * 250 * t + 0.1))  # ±0.1 N m at 250 Hz
    u = np.column_stack((slow, slow + switching))
    rms, share = M.chattering(u, t >= 1.0, DT)
    assert rms[0] < 1e-3  # a 0.5 Hz motion is slow against 50 ms
    assert abs(rms[1] - 0.1) < 0.002
    slow_rms = 0.3 / np.sqrt(2)
    assert abs(share[1] - 0.1 / np.hypot(0.1, slow_rms)) < 0.01 and share[0] < 0.005
    assert all(0.0 <= x <= 1.0 for x in share)


def test_on_a_run_received_tracking_is_nominal_tracking_for_a_constant_delay_and_not_with_jitter() -> None:
    sc = load("paper-2dof-sine", {"duration": 3.0})
    m = run(scenario=sc).metrics
    assert m["tracking_nrmse_received"] == m["tracking_nrmse"]  # every message exactly T old
    jittered = run(scenario=load("paper-2dof-sine", {"duration": 3.0, "channel.jitter": 0.1})).metrics
    assert jittered["tracking_nrmse_received"] < jittered["tracking_nrmse"]
    assert len(m["chattering_rms"]) == 2 and all(0.0 <= x <= 1.0 for x in m["chattering_share"])


def test_convergence_is_when_the_error_enters_its_band_for_good() -> None:
    t = np.arange(3000) * DT
    tau, band = 0.1, 0.01
    err = np.exp(-t / tau)[:, None] * [1.0, -0.5]  # the first joint's is the slower to enter
    assert abs(M.band_entry(t, err, band, len(t)) - tau * np.log(1.0 / band)) <= DT
    err[2000, 1] = 0.02  # one excursion later: it entered for good only after it
    assert M.band_entry(t, err, band, len(t)) == t[2001]
    assert M.band_entry(t, err, band, 1500) < t[2000]  # judged up to a first contact at 1.5 s
    assert M.band_entry(t, np.zeros((3000, 2)), band, len(t)) == 0.0


def test_an_observer_started_off_the_truth_converges_and_the_metric_says_when() -> None:
    """From a 1 rad/s initial error (``observer.initial_error``): the first estimate starts there,
    the error enters the 3-count band within the run, and a form that never gets there (the
    paper's explicit discretisation on this encoder) reads the run's length."""
    sc = load("paper-2dof-sine", {"duration": 2.0, "observer.initial_error": [1.0, -1.0]})
    r = run(scenario=sc)
    m, s = r.metrics, r.series
    band = 3 * (2 * np.pi / sc.encoder.counts_per_rev) / sc.dt
    assert m["observer_band"] == band and m["observer_gates_s"] > 0
    assert (np.sign(s["dq_hat"][0]) == [1.0, -1.0]).all()  # the first estimate is on the initial error's side
    assert (np.abs(s["dq_hat"][0] - s["dq_s"][0]) > band).all()
    k = int(round(m["observer_convergence_s"] / sc.dt))
    assert 0 < k < len(s["t"]) - 1
    err = np.abs(s["dq_hat"] - s["dq_s"])
    assert (err[k:] <= band).all() and (err[k - 1] > band).any()  # in for good from k, out just before
    explicit = run(scenario=load("paper-2dof-sine", {"duration": 2.0, "observer.initial_error": [1.0, -1.0],
                                                      "observer.discretization": "explicit"})).metrics
    assert explicit["observer_convergence_s"] == 2.0 - sc.dt


def test_derivative_tracking_is_zero_on_the_delayed_master_and_scales_with_an_offset() -> None:
    n, shift = 3000, 40
    t = np.arange(n) * DT
    w = 2 * np.pi * 0.5
    s = {"dq_m": np.cos(w * t)[:, None] * w, "ddq_m": -np.sin(w * t)[:, None] * w * w}
    s["dq_s"], s["ddq_s"] = M.delayed(s["dq_m"], shift), M.delayed(s["ddq_m"], shift)
    mask = t >= 1.0
    on = M.derivative_tracking(s, K_p=np.eye(1), delay_s=shift * DT, dt=DT, mask=mask)
    assert on == {"velocity_nrmse": 0.0, "acceleration_nrmse": 0.0}
    # The slave at twice the reference: an error as large as the reference itself.
    s["dq_s"], s["ddq_s"] = 2 * s["dq_s"], 2 * s["ddq_s"]
    off = M.derivative_tracking(s, K_p=np.eye(1), delay_s=shift * DT, dt=DT, mask=mask)
    assert np.isclose(off["velocity_nrmse"], 1.0) and np.isclose(off["acceleration_nrmse"], 1.0)


def test_contact_onset_and_velocity_error_peaks_read_the_first_contact() -> None:
    n, k0 = 1000, 600
    z = np.zeros((n, 2))
    f = z.copy()
    f[k0:, 1] = 1.0
    ddq_s, ddq_hat = z.copy(), z.copy()
    ddq_s[k0 + 3, 1], ddq_hat[k0 + 10, 0] = -8.0, 2.0  # the jump, and an estimate 7 samples late, a quarter of it
    dq_hat = z.copy()
    dq_hat[100, 0], dq_hat[k0 + 50, 1] = 0.01, -0.3  # free-motion error, then a larger one in contact
    s = {"t": np.arange(n) * DT, "f_e_true": f, "ddq_s": ddq_s, "ddq_hat": ddq_hat, "dq_hat": dq_hat, "dq_s": z}
    onset = M.contact_onset(s, DT)
    assert onset == {"onset_s": k0 * DT, "peak_true": 8.0, "peak_hat": 2.0, "lag_s": 7 * DT}
    assert M.velocity_error_peaks(s) == {"free": 0.01, "contact": 0.3}
    s["f_e_true"] = z
    assert np.isnan(M.contact_onset(s, DT)["peak_true"]) and np.isnan(M.velocity_error_peaks(s)["contact"])


def test_force_transparency_is_zero_for_a_hand_that_meets_the_scaled_wall_and_one_for_no_hand() -> None:
    n, shift = 2000, 100
    t = np.arange(n) * DT
    f_true = np.where((t > 0.5) & (t < 1.2), 2.0, 0.0)[:, None]
    echo = M.delayed(f_true, shift)  # what reached the master, T = 0.1 s later
    kappa = np.array([[0.1]])
    s = {"t": t, "f_e_true": f_true, "f_e_echo": echo, "f_h": echo * 0.1}
    assert M.force_transparency(s, kappa, delay_s=shift * DT, dt=DT) == {"transparency_rmse": 0.0,
                                                                         "transparency_nrmse": 0.0}
    s["f_h"] = np.zeros_like(echo)
    assert np.isclose(M.force_transparency(s, kappa, delay_s=shift * DT, dt=DT)["transparency_nrmse"], 1.0)
    s["f_e_true"] = np.zeros_like(echo)
    assert np.isnan(M.force_transparency(s, kappa, delay_s=shift * DT, dt=DT)["transparency_nrmse"])


def test_the_stiffness_the_ismc_operator_feels_is_what_eq3_and_eq7_give_at_rest() -> None:
    from teleop_lab.shared import reproduce

    for k_e in (0.5, 50.0):
        felt = reproduce.stiffness_case(("ismc", k_e, True))
        model = reproduce.ismc_felt_stiffness(reproduce.stiffness_scenario("ismc", k_e, 0.3, True), k_e)
        assert felt["unsettled"] <= 0.1, felt
        assert abs(felt["K_t"] / model - 1) < 0.02, (k_e, felt, model)


def test_wall_contact_counts_a_bounce_and_the_overshoot_past_rest() -> None:
    # In, out, in again: the depth peaks at 10 mrad, leaves the wall, returns and rests at 5 mrad.
    depth = np.concatenate([np.linspace(-0.01, 0.01, 200), np.linspace(0.01, -0.002, 100),
                            np.linspace(-0.002, 0.005, 100), np.full(1600, 0.005)])
    s = {"t": np.arange(depth.size) * 1e-3, "f_e_true": (5.0 * np.maximum(depth, 0.0))[:, None]}
    got = M.wall_contact(s, depth, tail_s=1.0)
    assert got["bounces"] == 1.0
    assert np.isclose(got["max_depth"], 0.01) and np.isclose(got["overshoot"], 0.005)
    free = {"t": s["t"], "f_e_true": np.zeros((depth.size, 1))}
    assert M.wall_contact(free, np.full(depth.size, -0.1)) == {"max_depth": 0.0, "overshoot": 0.0, "bounces": 0.0}


def test_a_push_into_the_wall_comes_to_rest_at_the_depth_of_the_ismc_statics() -> None:
    # Eq. 3 and eq. 7 at rest with f_e = k_e δ: K̄_s (q_wall + δ − K_p q_m) = −k_e δ, K̄_m q_m = f_h − K_f k_e δ.
    from teleop_lab.shared import reproduce

    k_e = 50.0
    sc = reproduce.contact_scenario("ismc", k_e, 0.0, True)
    K_m, K_f, K_s, K_p = (float(np.ravel(v)[0]) for v in (sc.master.K_bar, sc.master.K_f, sc.slave.K_bar,
                                                            sc.slave.K_p))
    f_h, q_w = reproduce.CONTACT_PUSH, sc.wall.position
    delta = K_s * (K_p * f_h / K_m - q_w) / (K_s + k_e + K_s * K_p * K_f * k_e / K_m)
    got = reproduce.contact_case(("ismc", k_e, 0.0, True))
    rest = got["max_depth"] - got["overshoot"]
    assert got["bounces"] == 0.0 and abs(rest / delta - 1) < 0.02, (got, delta)
