"""What the operator can do from the page, validated, as messages on the bus.

Every GUI callback of :mod:`web.app` lands here and does one thing: check the input, then publish
(an ``OperatorCommand`` to the master, JSON to the slave, a ``get`` to the proxy). Nothing here
touches a controller: physics stays in the services. A rejected input returns a :class:`Notice`
saying why and sends nothing, so the run is left exactly as it was.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np

from teleop_lab.shared.blocks.environment import WallParams
from teleop_lab.shared.factory import with_controller
from teleop_lab.shared.scenario import Scenario
from teleop_lab.web.bus import Bus
from teleop_lab.web.record import WebRecorder
from teleop_lab.web.status import format_netem

PRESETS = ("off", "sine", "random", "step")
OBSERVERS = ("super-twisting", "finite-difference")
#: The fastest pace the page asks of a lockstep proxy (× real time): beyond it the plots and the
#: 3-D view, drawn at the page's rate, would show a blur; 0 asks for no pacing at all.
MAX_PACE = 100.0


@dataclass(frozen=True)
class Notice:
    """The result of an operator action, shown in the page.

    Attributes:
        ok: False when the input was refused (by the page or by a service).
        text: One line a person can act on.
    """

    ok: bool
    text: str


@dataclass(frozen=True)
class Task:
    """What the page needs to know about the task space of the robots.

    Attributes:
        kind: ``joint`` (1-DOF: the task is the joint angle), ``planar`` (xy) or ``cartesian``.
        dim: Task-space dimension ``m``.
        reach: Robot size in metres (sets limits and drawing scale).
        force_unit, position_unit, stiffness_unit: Units shown in labels.
        max_amplitude: Largest preset force the page sends (per axis).
        max_stiffness: Largest wall stiffness the page sends.
    """

    kind: str
    dim: int
    reach: float

    @property
    def force_unit(self) -> str:
        return "N m" if self.kind == "joint" else "N"

    @property
    def position_unit(self) -> str:
        return "rad" if self.kind == "joint" else "m"

    @property
    def stiffness_unit(self) -> str:
        return "N m/rad" if self.kind == "joint" else "N/m"

    @property
    def max_amplitude(self) -> float:
        return 2.0 if self.kind == "joint" else 20.0

    @property
    def max_stiffness(self) -> float:
        return 50.0 if self.kind == "joint" else 5000.0

    @property
    def max_wall_position(self) -> float:
        return math.pi if self.kind == "joint" else 2.0 * self.reach

    def target_from_point(self, p: np.ndarray) -> tuple[float, ...]:
        """The coupling target for a gizmo at ``p`` (base frame): xy, xyz, or the polar angle."""
        if self.kind == "planar":
            return (float(p[0]), float(p[1]))
        if self.kind == "cartesian":
            return (float(p[0]), float(p[1]), float(p[2]))
        return (math.atan2(float(p[1]), float(p[0])),)


@dataclass
class OperatorState:
    """Shared by GUI callbacks (writers) and the UI thread (reader), under ``lock``.

    Attributes:
        coupling: True while the master is coupled to the gizmo (else the gizmo follows the hand).
        dragging: True between a drag's start and end.
        target: The last coupling target sent.
        commands: Commands sent so far.
    """

    coupling: bool = False
    dragging: bool = False
    target: tuple[float, ...] = ()
    commands: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)


@dataclass(frozen=True)
class NetemSettings:
    delay_s: float  # T1, master -> slave
    jitter_s: float
    loss: float
    delay_back_s: float  # T2, slave -> master


#: The delay profiles the page can set (a replayed trace is read by netem only at its start).
PROFILE_KINDS = ("constant", "steps", "ramps", "sine")


def parse_profile_points(text: str) -> list[tuple[float, float]]:
    """``"0: 100, 5: 400"`` as ``[(0.0, 100.0), (5.0, 400.0)]`` (s, ms); ValueError naming the bad item."""
    pairs = []
    for item in text.split(","):
        parts = item.split(":")
        try:
            if len(parts) != 2:
                raise ValueError
            t, ms = float(parts[0]), float(parts[1])
            if not (math.isfinite(t) and math.isfinite(ms)):
                raise ValueError
        except ValueError:
            raise ValueError(f"profile point {item.strip()!r}: must be 't: ms' (seconds from now, delay in ms), "
                             "e.g. '0: 100, 5: 400'") from None
        pairs.append((t, ms))
    return pairs


class Actions:
    """The operator's actions on the bus.

    Args:
        bus: The web UI's bus.
        task: Task-space facts of the robots.
        scenario: The scenario the services were started with: the slave's wall (the page keeps
            its own copy up to date), its estimator, and what a controller change is checked
            against (joint count, gains).
        recorder: The record button's recorder (MCAP, as ``teleop record``).
        n: Joint count of the robots.
    """

    def __init__(self, bus: Bus, task: Task, scenario: Scenario, recorder: WebRecorder, n: int) -> None:
        self.bus, self.task, self.recorder = bus, task, recorder
        self.operator = OperatorState()
        self.scenario, self.n = scenario, n
        self.wall = scenario.wall
        self.observer = scenario.observer.kind
        self.wall_version = 0  # bumped when the page's wall model changes (the UI redraws it)
        self.resets = 0  # bumped on every reset (the UI clears its plots)
        self._lock = threading.Lock()

    # --- the master's operator -------------------------------------------------------------

    def gizmo(self, phase: str, position: np.ndarray) -> Notice | None:
        """A drag of the gizmo: couple the master to the gizmo's position (task-space target)."""
        p = np.asarray(position, float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            return Notice(False, f"gizmo position {p.tolist()} is not a 3-D point; nothing sent")
        target = self.task.target_from_point(p)
        with self.operator.lock:
            self.operator.coupling = True
            self.operator.dragging = phase != "end"
            self.operator.target = target
            self.operator.commands += 1
        self.bus.send_command("coupling", target=target)
        return None if phase != "end" else Notice(True, f"coupled to target {_fmt(target)} "
                                                        f"{self.task.position_unit}")

    def preset(self, kind: str, amplitude: tuple[float, ...] | float, frequency_hz: float,
               seed: float) -> Notice:
        """Switch the operator to a preset signal (``off``, ``sine``, ``random``, ``step``)."""
        if kind not in PRESETS:
            return Notice(False, f"input {kind!r}: must be one of {', '.join(PRESETS)}; nothing sent")
        a = np.atleast_1d(np.asarray(amplitude, float))
        if a.shape == (1,):
            a = np.repeat(a, self.task.dim)
        if a.shape != (self.task.dim,):
            return Notice(False, f"amplitude {a.tolist()}: needs {self.task.dim} values; nothing sent")
        if not np.all(np.isfinite(a)) or np.any(np.abs(a) > self.task.max_amplitude):
            return Notice(False, f"amplitude {_fmt(a)}: each must be within ±{self.task.max_amplitude:g} "
                                 f"{self.task.force_unit}; nothing sent")
        if not (math.isfinite(frequency_hz) and 0.01 <= frequency_hz <= 10.0):
            return Notice(False, f"frequency {frequency_hz:g} Hz: must be in [0.01, 10] Hz; nothing sent")
        if not (math.isfinite(seed) and float(seed).is_integer() and 0 <= seed < 2**31):
            return Notice(False, f"seed {seed:g}: must be an integer in [0, 2^31); nothing sent")
        with self.operator.lock:
            self.operator.coupling = False
            self.operator.dragging = False
            self.operator.target = ()
            self.operator.commands += 1
        amp = tuple(float(x) for x in a) if kind != "off" else ()
        self.bus.send_command(kind, amplitude=amp, frequency_hz=frequency_hz, seed=int(seed))
        if kind == "off":
            return Notice(True, "operator off: no force on the master (the gizmo follows its hand)")
        return Notice(True, f"input {kind}: amplitude {_fmt(a)} {self.task.force_unit}, "
                            f"{frequency_hz:g} Hz, seed {int(seed)}")

    # --- the network ----------------------------------------------------------------------------

    def netem(self, delay_ms: float, jitter_ms: float, loss_pct: float, back_ms: float | None = None) -> Notice:
        """Ask the proxy to change delay, jitter and loss; the reply (or refusal) is the notice.

        ``delay_ms`` is the master -> slave delay ``T1``, and the slave -> master ``T2`` too unless
        ``back_ms`` gives that one on its own.
        """
        back = delay_ms if back_ms is None else back_ms
        for name, value, hi in (("delay", delay_ms, 5000.0), ("delay back", back, 5000.0),
                                ("jitter", jitter_ms, 1000.0), ("loss", loss_pct, 100.0)):
            unit = "%" if name == "loss" else "ms"
            if not (math.isfinite(value) and 0.0 <= value <= hi):
                return Notice(False, f"{name} {value:g} {unit}: must be in [0, {hi:g}] {unit}; nothing sent")
        change = {"delay": delay_ms / 1e3, "jitter": jitter_ms / 1e3, "loss": loss_pct / 100.0}
        if back != delay_ms:  # else "delay" alone: the same both ways
            change["delay_back"] = back / 1e3
        reply = self.bus.netem(change)
        if not reply.ok:
            return Notice(False, reply.text)
        return Notice(True, f"netem now: {format_netem(reply.data)}")

    def netem_profile(self, kind: str, points: str, amplitude_ms: float, frequency_hz: float) -> Notice:
        """Ask the proxy to vary its delay in time; the reply (or refusal) is the notice.

        Args:
            kind: ``constant`` (no profile: each direction's set delay), ``steps`` or ``ramps`` (the
                delay of ``points``, held or linear between them) or ``sine`` (the set delay
                ``± amplitude_ms`` at ``frequency_hz``).
            points: ``"t: ms, t: ms, ..."``: seconds from now and the delay then (ms).
            amplitude_ms, frequency_hz: The sine's.

        The proxy applies it, its time counted from now, to the directions without a delay of their
        own, and checks it (times increasing, delays within its bound); a refusal changes nothing.
        """
        profile: dict | None
        if kind == "constant":
            profile = None
        elif kind == "sine":
            for name, value, hi, unit in (("amplitude", amplitude_ms, 5000.0, "ms"),
                                          ("frequency", frequency_hz, 100.0, "Hz")):
                if not (math.isfinite(value) and 0.0 <= value <= hi):
                    return Notice(False, f"sine {name} {value:g} {unit}: must be in [0, {hi:g}] {unit}; nothing sent")
            profile = {"kind": "sine", "amplitude": amplitude_ms / 1e3, "frequency_hz": frequency_hz}
        elif kind in ("steps", "ramps"):
            try:
                pairs = parse_profile_points(points)
            except ValueError as exc:
                return Notice(False, f"{exc}; nothing sent")
            profile = {"kind": "points", "points": [[t, ms / 1e3] for t, ms in pairs], "linear": kind == "ramps"}
        else:
            return Notice(False, f"profile {kind!r}: must be one of {', '.join(PROFILE_KINDS)}; nothing sent")
        reply = self.bus.netem({"profile": profile})
        if not reply.ok:
            return Notice(False, reply.text)
        return Notice(True, f"netem now: {format_netem(reply.data)}")

    def set_pace(self, pace: float) -> Notice:
        """Ask the lockstep proxy to pace the run at ``pace`` × real time (0: as fast as it can)."""
        if not (math.isfinite(pace) and 0.0 <= pace <= MAX_PACE):
            return Notice(False, f"pace {pace:g}: must be in [0, {MAX_PACE:g}] × real time (0: unpaced); nothing sent")
        reply = self.bus.netem({"pace": pace})
        if not reply.ok:
            return Notice(False, reply.text)
        return Notice(True, f"netem now: {format_netem(reply.data)}")

    def netem_settings(self) -> tuple[NetemSettings | None, str]:
        """The proxy's current settings (None and the reason if it does not answer)."""
        reply = self.bus.netem()
        if not reply.ok or reply.data is None:
            return None, reply.text
        d = reply.data
        try:
            return NetemSettings(float(d.get("delay_forward", d["delay"])), float(d["jitter"]), float(d["loss"]),
                                 float(d.get("delay_back", d["delay"]))), format_netem(d)
        except (KeyError, TypeError, ValueError):
            return None, f"unexpected reply {reply.text!r}"

    # --- the slave ------------------------------------------------------------------------------

    def set_wall(self, enabled: bool, position: float, stiffness: float) -> Notice:
        """Send the slave's wall (the normal stays the scenario's)."""
        t = self.task
        if not (math.isfinite(position) and abs(position) <= t.max_wall_position):
            return Notice(False, f"wall position {position:g} {t.position_unit}: must be within "
                                 f"±{t.max_wall_position:g} {t.position_unit}; nothing sent")
        if not (math.isfinite(stiffness) and 0.0 <= stiffness <= t.max_stiffness):
            return Notice(False, f"wall stiffness {stiffness:g} {t.stiffness_unit}: must be in "
                                 f"[0, {t.max_stiffness:g}] {t.stiffness_unit}; nothing sent")
        wall = {"enabled": bool(enabled), "position": float(position), "stiffness": float(stiffness),
                "damping": float(self.wall.damping), "normal": list(self.wall.normal)}
        self.bus.configure_slave({"wall": wall})
        with self._lock:
            self.wall = WallParams(enabled=bool(enabled), normal=tuple(self.wall.normal),
                                   position=float(position), stiffness=float(stiffness),
                                   damping=self.wall.damping)
            self.wall_version += 1
        state = "on" if enabled else "off"
        return Notice(True, f"wall {state} at {position:g} {t.position_unit}, {stiffness:g} {t.stiffness_unit}: "
                            "sent; waiting for the slave to confirm")

    def set_observer(self, kind: str) -> Notice:
        """Switch the slave's velocity estimator."""
        if kind not in OBSERVERS:
            return Notice(False, f"observer {kind!r}: must be one of {', '.join(OBSERVERS)}; nothing sent")
        self.bus.configure_slave({"observer": kind})
        self.observer = kind
        return Notice(True, f"estimator {kind}: sent; waiting for the slave to confirm")

    def set_controller(self, kind: str) -> Notice:
        """Switch both sites to the control law ``kind``: a reset with the new law.

        Checked first as the sites check it (:func:`shared.factory.with_controller`: one of
        :data:`shared.factory.CONTROLLERS`, and gains the law can run with), so a refusal sends
        nothing. Each site reports the law it runs in its stats; the page shows them (a site that
        did not switch shows as a mismatch).
        """
        try:
            with_controller(self.scenario, kind, self.n)
        except ValueError as exc:
            return Notice(False, f"{exc}; nothing sent")
        self._restart({"controller": kind})
        return Notice(True, f"controller {kind}: master and slave restarted at rest with it, operator off "
                            "(the labels show what each site reports it runs)")

    def reset(self) -> Notice:
        """Restart the run: fresh master and slave sites at rest, and the operator off.

        The operator is switched off explicitly as well: a master too old to know
        ``master/config`` then still settles back to rest through its impedance (eq. 3).
        """
        self._restart({"reset": True})
        return Notice(True, "reset: fresh master and slave at rest, operator off")

    def _restart(self, changes: dict) -> None:
        # Both halves of the law restart together: each site rebuilds its own from the same scenario
        # (shared.sites). The fresh master's stream reaches the slave T later; until then the slave
        # follows what the old master sent, still in flight in the proxy.
        self.bus.configure_master(changes)
        self.bus.configure_slave(changes)
        with self.operator.lock:
            self.operator.coupling = False
            self.operator.dragging = False
            self.operator.target = ()
        self.bus.send_command("off")
        with self._lock:
            self.resets += 1

    # --- recording --------------------------------------------------------------------------

    def toggle_recording(self) -> Notice:
        """Start an MCAP record of the deployment's streams, or stop it.

        Returns at once: the recorder starts and stops on its own thread (the proxy query and the
        final drain take up to seconds); the page shows its progress and the file's path.
        """
        ok, text = self.recorder.toggle()
        return Notice(ok, text)


def _fmt(v) -> str:  # noqa: ANN001 - any sequence of floats
    return "(" + ", ".join(f"{float(x):.3g}" for x in v) + ")"
