"""Figures like the paper's: positions, velocities with estimates, accelerations, control signals,
estimation errors, the sliding variables. Master blue, slave red, estimates green, as in Figs. 3–14.

Each figure function returns its path and the names of the series it drew, so tests can check
the data behind a figure rather than its pixels; with ``keep``, the matplotlib Figures themselves
are handed back open, so tests can read their labels, line styles and legends.

Conventions every figure of the project follows (``shared.reproduce`` and ``shared.sweep`` use
the helpers here): every axis is labelled with its unit in parentheses; within one axes each line
has its own colour and style (joint ``k`` of a signal takes the ``k``-th shade and dash of its
family); legends sit outside the axes, to the right, so they never cover a curve; a force panel
of a run with no contact says so, since what it shows is the force sensor's noise.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from teleop_lab.shared.analysis.metrics import delayed  # noqa: E402

MASTER, SLAVE, EST, FD, REF = "tab:blue", "tab:red", "tab:green", "tab:gray", "k"
MAX_POINTS = 6000

# One family of shades per signal: joint k of a signal takes SHADES[family][k] and STYLES[k], so two
# joints of one signal in one axes differ in colour and dash, and two signals differ in family.
SHADES = {MASTER: ("tab:blue", "navy", "tab:cyan"), SLAVE: ("tab:red", "darkred", "tab:pink"),
          EST: ("tab:green", "darkgreen", "yellowgreen"), FD: ("tab:gray", "black", "silver"),
          REF: ("k", "dimgray", "silver")}
STYLES = ("-", "--", "-.", ":")
LEGEND_FONTSIZE = 7


def shade(family: str, k: int) -> str:
    """The colour of component ``k`` of a signal drawn in ``family`` (one of the colours above)."""
    shades = SHADES.get(family, (family,))
    return shades[k % len(shades)]


def dash(k: int) -> str:
    """The line style of component ``k`` (joint ``k + 1``) of a signal."""
    return STYLES[k % len(STYLES)]


def force_unit(task_dim: int) -> str:
    """The unit of a task-space force of dimension ``task_dim``.

    The joint task of the 1-DOF rotary joint is the only one-dimensional task (``shared.robots``:
    the planar arm's task is 2-D, a URDF's Cartesian 3-D), and a force there is a joint torque.
    """
    return "N m" if task_dim == 1 else "N"


def legend_outside(ax: Axes, ncol: int = 1, handles: list | None = None, labels: list[str] | None = None) -> None:
    """The legend to the right of ``ax``, outside its data area, so it covers no curve.

    Args:
        ax: The axes the legend belongs to.
        ncol: Its columns.
        handles, labels: Its entries (e.g. collected from every panel of a figure); default: the
            labelled artists of ``ax``.
    """
    entries = () if handles is None else (handles, labels)
    ax.legend(*entries, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
              fontsize=LEGEND_FONTSIZE, ncol=ncol, frameon=False)


def no_contact_reason(s: dict[str, np.ndarray], wall: bool | None = None) -> str | None:
    """Why a contact-force panel of this run shows only sensor noise, or None if it shows contact.

    ``wall`` is the scenario's wall setting where it is known (False: no wall at all). Otherwise the
    simulator's true contact force decides: identically zero means the wall was never touched. A
    record without truth (a real robot) cannot tell: None, the panel is drawn as measured.
    """
    if wall is False:
        return "no wall in this scenario"
    true = s.get("f_e_true")
    if true is None or not np.isfinite(true).any():
        return None
    if not np.any(np.abs(true[np.isfinite(true)]) > 0):
        return "no contact in this run (true f_e = 0 throughout)"
    return None


def _thin(t: np.ndarray, *ys: np.ndarray) -> tuple[np.ndarray, ...]:
    step = max(1, len(t) // MAX_POINTS)
    return (t[::step], *(y[::step] for y in ys))


def _panel(ax: Axes, t: np.ndarray, lines: list[tuple[np.ndarray, str, str, str]], ylabel: str,
           title: str | None = None) -> None:
    for y, color, label, style in lines:
        tt, yy = _thin(t, y)
        ax.plot(tt, yy, style, color=color, label=label, lw=1.0)
    ax.set_ylabel(ylabel, fontsize=8)
    if title:
        ax.set_title(title, fontsize=8, loc="left")
    ax.grid(alpha=0.3)
    legend_outside(ax)


def _figure(rows: int, title: str) -> tuple[Figure, np.ndarray]:
    fig, axes = plt.subplots(rows, 1, figsize=(10.5, 2.3 * rows + 0.6), sharex=True, squeeze=False)
    fig.suptitle(title, fontsize=10)
    return fig, axes[:, 0]


def save(fig: Figure, path: Path, *, dpi: int = 110, keep: dict[str, Figure] | None = None) -> Path:
    """Lay ``fig`` out (its outside legends included), write it to ``path``, and close it, or hand it to
    ``keep[path.name]`` open (tests read the Figure, not the pixels)."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    if keep is None:
        plt.close(fig)
    else:
        keep[path.name] = fig
    return path


def _save(fig: Figure, axes: np.ndarray, path: Path, keep: dict[str, Figure] | None) -> Path:
    axes[-1].set_xlabel("time (s)")
    return save(fig, path, keep=keep)


def _per_joint(a: np.ndarray, family: str, label: str, offset: int = 0) -> list[tuple[np.ndarray, str, str, str]]:
    """One line per column of ``a``: its own shade of ``family`` and its own dash (``offset`` shifts the
    dashes, so a signal drawn beside another of the same shape is dashed where the other is solid)."""
    return [(a[:, k], shade(family, k), f"{label}[{k + 1}]", dash(k + offset)) for k in range(a.shape[1])]


def paper_figures(s: dict[str, np.ndarray], *, title: str, delay_s: float, dt: float, out: Path,
                  wall: bool | None = None, keep: dict[str, Figure] | None = None) -> dict[str, list[str]]:
    """Write the figure set into ``out``; returns ``{file name: [series drawn]}``.

    Args:
        s: The run's series (``shared.analysis.series``).
        title: The figures' title (the scenario's name).
        delay_s: The channel's one-way delay, for the delayed master position.
        dt: The sample time.
        out: The folder the PNGs go to.
        wall: The scenario's wall setting, where known; without it the data decide whether the
            contact-force panel shows contact or only sensor noise (:func:`no_contact_reason`).
        keep: If given, each Figure is stored under its file name, open, instead of closed.
    """
    t = s["t"]
    n = s["q_m"].shape[1]
    m = s["f_e"].shape[1]
    unit = force_unit(m)
    shift = int(round(delay_s / dt))
    drawn: dict[str, list[str]] = {}
    T = f"T = {delay_s * 1000:g} ms" if delay_s < 1 else f"T = {delay_s:g} s"

    fig, axes = _figure(n + 1, f"{title}: positions ({T})")
    for j in range(n):
        _panel(axes[j], t, [(s["q_m"][:, j], MASTER, "master $q_m$", "-"),
                            (delayed(s["q_m"], shift)[:, j], MASTER, "$q_m(t-T)$", ":"),
                            (s["q_s"][:, j], SLAVE, "slave $q_s$", "-")], f"joint {j + 1} position (rad)")
    if (reason := no_contact_reason(s, wall)) is None:
        _panel(axes[n], t, _per_joint(s["f_e_true"], SLAVE, "contact $f_e$")
               + _per_joint(s["f_e_echo"], MASTER, "reflected $f_e^d$", 1), f"contact force ({unit})")
        drawn["positions.png"] = ["q_m", "q_s", "f_e_true", "f_e_echo"]
    else:
        # No contact: the true force is 0 and what the sensor reads (and the master is sent) is its
        # noise; drawn as such, so nobody reads a contact into it.
        _panel(axes[n], t, _per_joint(s["f_e"], FD, "measured $f_e$"), f"sensor noise ({unit})",
               title=f"{reason}: the measured force is the sensor's noise only (the master is sent it, delayed)")
        drawn["positions.png"] = ["q_m", "q_s", "f_e"]
    _save(fig, axes, out / "positions.png", keep)

    fig, axes = _figure(n, f"{title}: velocities, true and estimated ({T})")
    for j in range(n):
        _panel(axes[j], t, [(s["dq_m"][:, j], MASTER, "master", "-"), (s["dq_s"][:, j], SLAVE, "slave (true)", "-"),
                            (s["dq_hat"][:, j], EST, "observer", "--"), (s["dq_fd"][:, j], FD, "finite diff.", ":")],
               f"joint {j + 1} velocity (rad/s)")
    drawn["velocities.png"] = ["dq_m", "dq_s", "dq_hat", "dq_fd"]
    _save(fig, axes, out / "velocities.png", keep)

    fig, axes = _figure(n, f"{title}: accelerations ({T})")
    for j in range(n):
        _panel(axes[j], t, [(s["ddq_m"][:, j], MASTER, "master", "-"), (s["ddq_s"][:, j], SLAVE, "slave (true)", "-"),
                            (s["ddq_hat"][:, j], EST, "observer", "--")], f"joint {j + 1} acceleration (rad/s²)")
    drawn["accelerations.png"] = ["ddq_m", "ddq_s", "ddq_hat"]
    _save(fig, axes, out / "accelerations.png", keep)

    fig, axes = _figure(2, f"{title}: control signals ({T})")
    _panel(axes[0], t, _per_joint(s["u_m"], MASTER, "$u_m$"), "master torque (N m)")
    _panel(axes[1], t, _per_joint(s["u_s"], SLAVE, "$u_s$"), "slave torque (N m)")
    drawn["controls.png"] = ["u_m", "u_s"]
    _save(fig, axes, out / "controls.png", keep)

    fig, axes = _figure(2, f"{title}: estimation errors ({T})")
    dv, dvf = s["dq_hat"] - s["dq_s"], s["dq_fd"] - s["dq_s"]
    _panel(axes[0], t, _per_joint(dv, EST, "observer") + _per_joint(dvf, FD, "finite diff.", 1),
           "velocity error (rad/s)")
    _panel(axes[1], t, _per_joint(s["ddq_hat"] - s["ddq_s"], EST, "observer"), "acceleration error (rad/s²)")
    drawn["estimation_errors.png"] = ["dq_hat", "dq_fd", "dq_s", "ddq_hat", "ddq_s"]
    _save(fig, axes, out / "estimation_errors.png", keep)

    fig, axes = _figure(2, f"{title}: impedance residual and sliding variable ({T})")
    # I_e (eq. 7) is a sum of joint torques; Ω (eq. 11) its time integral.
    _panel(axes[0], t, _per_joint(s["I_e"], SLAVE, "$I_e$"), "$I_e$, eq. 7 (N m)")
    _panel(axes[1], t, _per_joint(s["Omega"], SLAVE, "$\\Omega$"), "$\\Omega$, eq. 11 (N m s)")
    drawn["manifold.png"] = ["I_e", "Omega"]
    _save(fig, axes, out / "manifold.png", keep)
    return drawn
