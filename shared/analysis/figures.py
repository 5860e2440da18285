"""Figures like the paper's: positions, velocities with estimates, accelerations, control signals,
estimation errors, the sliding variables. Master blue, slave red, estimates green, as in Figs. 3–14.

Each figure function returns its path and the names of the series it drew, so tests can check
the data behind a figure rather than its pixels.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from teleop_lab.shared.analysis.metrics import delayed  # noqa: E402

MASTER, SLAVE, EST, FD, REF = "tab:blue", "tab:red", "tab:green", "tab:gray", "k"
MAX_POINTS = 6000


def _thin(t: np.ndarray, *ys: np.ndarray) -> tuple[np.ndarray, ...]:
    step = max(1, len(t) // MAX_POINTS)
    return (t[::step], *(y[::step] for y in ys))


def _panel(ax, t, lines: list[tuple[np.ndarray, str, str, str]], ylabel: str) -> None:  # noqa: ANN001
    for y, color, label, style in lines:
        tt, yy = _thin(t, y)
        ax.plot(tt, yy, style, color=color, label=label, lw=1.0)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7, ncol=len(lines))


def _figure(rows: int, title: str) -> tuple[plt.Figure, np.ndarray]:
    fig, axes = plt.subplots(rows, 1, figsize=(9, 2.3 * rows + 0.6), sharex=True, squeeze=False)
    fig.suptitle(title, fontsize=10)
    return fig, axes[:, 0]


def _save(fig: plt.Figure, axes: np.ndarray, path: Path) -> Path:
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def paper_figures(s: dict[str, np.ndarray], *, title: str, delay_s: float, dt: float,
                  out: Path) -> dict[str, list[str]]:
    """Write the figure set into ``out``; returns ``{file name: [series drawn]}``."""
    t = s["t"]
    n = s["q_m"].shape[1]
    shift = int(round(delay_s / dt))
    drawn: dict[str, list[str]] = {}
    T = f"T = {delay_s * 1000:g} ms" if delay_s < 1 else f"T = {delay_s:g} s"

    fig, axes = _figure(n + 1, f"{title}: positions ({T})")
    for j in range(n):
        _panel(axes[j], t, [(s["q_m"][:, j], MASTER, "master $q_m$", "-"),
                            (delayed(s["q_m"], shift)[:, j], MASTER, "$q_m(t-T)$", ":"),
                            (s["q_s"][:, j], SLAVE, "slave $q_s$", "-")], f"joint {j + 1} (rad)")
    _panel(axes[n], t, [(s["f_e_true"][:, k], SLAVE, f"$f_e$[{k}]", "-") for k in range(s["f_e_true"].shape[1])]
           + [(s["f_e_echo"][:, k], MASTER, f"reflected $f_e^d$[{k}]", "--") for k in range(s["f_e_echo"].shape[1])],
           "contact force")
    drawn["positions.png"] = ["q_m", "q_s", "f_e_true", "f_e_echo"]
    _save(fig, axes, out / "positions.png")

    fig, axes = _figure(n, f"{title}: velocities, true and estimated ({T})")
    for j in range(n):
        _panel(axes[j], t, [(s["dq_m"][:, j], MASTER, "master", "-"), (s["dq_s"][:, j], SLAVE, "slave (true)", "-"),
                            (s["dq_hat"][:, j], EST, "observer", "--"), (s["dq_fd"][:, j], FD, "finite diff.", ":")],
               f"joint {j + 1} (rad/s)")
    drawn["velocities.png"] = ["dq_m", "dq_s", "dq_hat", "dq_fd"]
    _save(fig, axes, out / "velocities.png")

    fig, axes = _figure(n, f"{title}: accelerations ({T})")
    for j in range(n):
        _panel(axes[j], t, [(s["ddq_m"][:, j], MASTER, "master", "-"), (s["ddq_s"][:, j], SLAVE, "slave (true)", "-"),
                            (s["ddq_hat"][:, j], EST, "observer", "--")], f"joint {j + 1} (rad/s²)")
    drawn["accelerations.png"] = ["ddq_m", "ddq_s", "ddq_hat"]
    _save(fig, axes, out / "accelerations.png")

    fig, axes = _figure(2, f"{title}: control signals ({T})")
    _panel(axes[0], t, [(s["u_m"][:, j], MASTER, f"$u_m$[{j + 1}]", "-") for j in range(n)], "master (N m)")
    _panel(axes[1], t, [(s["u_s"][:, j], SLAVE, f"$u_s$[{j + 1}]", "-") for j in range(n)], "slave (N m)")
    drawn["controls.png"] = ["u_m", "u_s"]
    _save(fig, axes, out / "controls.png")

    fig, axes = _figure(2, f"{title}: estimation errors ({T})")
    dv, dvf = s["dq_hat"] - s["dq_s"], s["dq_fd"] - s["dq_s"]
    _panel(axes[0], t, [(dv[:, j], EST, f"observer [{j + 1}]", "-") for j in range(n)]
           + [(dvf[:, j], FD, f"finite diff. [{j + 1}]", ":") for j in range(n)], "velocity error (rad/s)")
    _panel(axes[1], t, [((s["ddq_hat"] - s["ddq_s"])[:, j], EST, f"observer [{j + 1}]", "-") for j in range(n)],
           "acceleration error (rad/s²)")
    drawn["estimation_errors.png"] = ["dq_hat", "dq_fd", "dq_s", "ddq_hat", "ddq_s"]
    _save(fig, axes, out / "estimation_errors.png")

    fig, axes = _figure(2, f"{title}: impedance residual and sliding variable ({T})")
    _panel(axes[0], t, [(s["I_e"][:, j], SLAVE, f"$I_e$[{j + 1}]", "-") for j in range(n)], "$I_e$ (eq. 7)")
    _panel(axes[1], t, [(s["Omega"][:, j], SLAVE, f"$\\Omega$[{j + 1}]", "-") for j in range(n)], "$\\Omega$ (eq. 11)")
    drawn["manifold.png"] = ["I_e", "Omega"]
    _save(fig, axes, out / "manifold.png")
    return drawn
