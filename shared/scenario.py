"""One typed scenario: robots, gains, delay, signal and wall, loaded from TOML and validated.

A scenario file may start from a built-in one (``base = "paper-2dof-sine"``) and change only what
differs. Every error names the field and the value, in one line (:class:`ScenarioError`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np

from teleop_lab.shared.blocks.environment import WallParams
from teleop_lab.shared.blocks.operator import OperatorParams
from teleop_lab.shared.blocks.sensors import EncoderParams, ForceSensorParams
from teleop_lab.shared.constraints import Check, NonNeg, Positive


class ScenarioError(ValueError):
    """A scenario that cannot run: ``field = value: reason``.

    One error may hold several mistakes (:meth:`of`): a file with two wrong fields is reported
    whole, in one line, so that a user fixes both at once. ``path``, ``value`` and ``reason`` are
    the first mistake's; ``errors`` lists every one (itself alone for a single mistake).
    """

    def __init__(self, path: str, value: Any, reason: str) -> None:
        # A key with a newline or another control character is shown escaped: the message stays one line.
        shown = path if path.isprintable() else repr(path)[1:-1]
        super().__init__(f"{shown} = {value!r}: {reason}")
        self.path, self.value, self.reason = path, value, reason
        self.errors: list[ScenarioError] = [self]

    @classmethod
    def of(cls, errors: list[ScenarioError]) -> ScenarioError:
        """One error holding every mistake of ``errors`` (flattened), in the order found.

        Args:
            errors: At least one error; an error that already holds several contributes each.
        """
        flat = [e for err in errors for e in err.errors]
        if len(flat) == 1:
            return flat[0]
        first = flat[0]
        combined = cls(first.path, first.value, first.reason)
        combined.errors = flat
        combined.args = (f"{len(flat)} mistakes: " + "; ".join(str(e) for e in flat),)
        return combined


class _Mistakes:
    """Collects the :class:`ScenarioError` of each of several independent checks, to raise them at once."""

    def __init__(self) -> None:
        self.errors: list[ScenarioError] = []

    def check(self, fn: Any, *args: Any) -> Any:
        """``fn(*args)``, or None with its error kept if it raised :class:`ScenarioError`."""
        try:
            return fn(*args)
        except ScenarioError as exc:
            self.errors.append(exc)
            return None

    def add(self, error: ScenarioError) -> None:
        self.errors.append(error)

    def raise_any(self) -> None:
        if self.errors:
            raise ScenarioError.of(self.errors)


#: The control laws (``Scenario.controller``) and the slave's estimators (``ObserverConfig.kind``).
Controller = Literal["ismc", "ismc-fd", "pd", "pf", "wave", "tdpa"]
ObserverKind = Literal["super-twisting", "finite-difference"]
CONTROLLERS: tuple[str, ...] = typing.get_args(Controller)
OBSERVER_KINDS: tuple[str, ...] = typing.get_args(ObserverKind)

# A gain matrix: a scalar (times I), a diagonal (list), or a full matrix (list of lists).
MatrixSpec = float | tuple[float, ...] | tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class RobotConfig:
    """Attributes:
    kind: ``1dof`` (Table 1 joint), ``2dof`` (Table 2 planar arm) or ``urdf``.
    inertia: 1dof: rotor inertia; 2dof: joint inertia at home (diag). Empty: the paper's values.
    damping: Viscous damping per joint (Tables 1–2 ``c``).
    lengths, link_masses: 2dof link geometry.
    urdf, ee_frame: the URDF file (relative to the scenario file) and its end-effector frame.
    q0: Initial joint position.
    """

    kind: Literal["1dof", "2dof", "urdf"] = "1dof"
    inertia: tuple[Positive, ...] = ()
    damping: tuple[NonNeg, ...] = ()
    lengths: tuple[Positive, ...] = (0.2, 0.2)
    link_masses: tuple[Positive, ...] = (0.05, 0.05)
    urdf: str = ""
    ee_frame: str = ""
    q0: tuple[float, ...] = ()


@dataclass(frozen=True)
class MasterConfig:
    robot: RobotConfig = RobotConfig()
    M_bar: Annotated[MatrixSpec, Check(gt=0.0)] = 0.0005
    C_bar: Annotated[MatrixSpec, Check(ge=0.0)] = 0.2
    K_bar: Annotated[MatrixSpec, Check(ge=0.0)] = 0.9
    K_f: Annotated[MatrixSpec, Check(ge=0.0)] = 0.1


@dataclass(frozen=True)
class SlaveConfig:
    """Attributes (beyond eq. 8–11's gains):
    mass_mismatch: True slave inertia = nominal × (1 + mass_mismatch) (eq. 24's uncertainty).
    torque_limit: Saturation of ``u_s`` per joint (N m), always enforced.
    velocity_limit: Joint speed above which a braking torque acts (rad/s).
    watchdog_s: Gap in master messages after which the slave holds still.
    """

    robot: RobotConfig = RobotConfig()
    M_bar: Annotated[MatrixSpec, Check(gt=0.0)] = 0.0005
    C_bar: Annotated[MatrixSpec, Check(ge=0.0)] = 0.15
    K_bar: Annotated[MatrixSpec, Check(ge=0.0)] = 1.5
    K_p: Annotated[MatrixSpec, Check(gt=0.0)] = 1.0
    K_i: Annotated[MatrixSpec, Check(ge=0.0)] = 1.0
    K_g: Annotated[MatrixSpec, Check(ge=0.0)] = 0.001
    mass_mismatch: Annotated[float, Check(gt=-1.0)] = 0.0
    torque_limit: tuple[Positive, ...] = (1.9,)
    velocity_limit: tuple[Positive, ...] = (20.0,)
    watchdog_s: Positive = 0.1
    hold_stiffness: NonNeg = 2.0
    hold_damping: NonNeg = 0.2


@dataclass(frozen=True)
class ObserverConfig:
    """The slave's velocity/acceleration estimator (eq. 41–45, or the baseline).

    The default is the super-twisting observer discretised ``implicit-cell`` with gains from
    Levant's rule on ``bounds`` and recovery gains for a lost sliding (docs/observer.md: why, and
    how the bounds were chosen). The paper's own gains and form are a scenario:
    ``examples/scenarios/paper-observer-1dof.toml`` and ``paper-observer-2dof.toml``.

    Attributes:
        lam, alpha: The three stages' gains λ, α; empty (``[]``, the default): Levant's rule on
            ``bounds`` (``λ = 1.5 √L``, ``α = 1.1 L`` per stage,
            :func:`shared.blocks.observer.levant_gains`).
        bounds: ``L1, L2, L3``: the ``|q̈|``, ``|q⃛|``, ``|q⁽⁴⁾|`` the rule's gains are made for
            (rad/s², rad/s³, rad/s⁴). ``L1`` is chosen per scenario as the largest value of a grid
            whose estimate equals the raw backward difference in at most 3 % of the moving samples
            (bench/observer_accuracy.py: 10 for the 1-DOF slave, 6 for the 2-DOF one, 40 on the coarse
            encoders of 12 and 13 bits). With 6, the 2-DOF slave's peaks (7-9.6 rad/s²) exceed it: the
            rule's "bound" is then a gain setting, not a bound of the motion.
        discretization: ``implicit-cell`` (default): each stage's sign solved implicitly, the
            measurement taken as its encoder cell (``Δ/2`` either side,
            ``Δ = 2π / encoder.counts_per_rev``); ``implicit``: the same on the reading itself
            (with the paper's gains on a 17-bit encoder, the raw backward difference);
            ``explicit``: forward Euler.
        recovery_bound: ``implicit-cell`` only: the ``|q̈|`` (rad/s²) of the recovery gains (Levant's
            rule), used by the first stage in a sample whose predicted position lies more than
            ``recovery_counts`` encoder counts outside the cell; 0: no recovery.
        recovery_counts: That distance, in counts.
        initial_error: The estimator's velocity estimate at the start, per joint (rad/s, or m/s
            for a prismatic joint), while the slave starts at rest: an initial estimation error
            to measure the convergence from (``observer_convergence_s``); empty: none.
    """

    kind: ObserverKind = "super-twisting"
    lam: tuple[Positive, ...] = ()
    alpha: tuple[Positive, ...] = ()
    bounds: tuple[Positive, Positive, Positive] = (10.0, 1000.0, 10000.0)
    eps: tuple[Positive, Positive] = (0.01, 0.05)
    discretization: Literal["explicit", "implicit", "implicit-cell"] = "implicit-cell"
    output: Literal["tilde", "hat"] = "tilde"
    recovery_bound: NonNeg = 400.0
    recovery_counts: Positive = 4.0
    fd_cutoff_hz: Positive = 20.0
    initial_error: tuple[float, ...] = ()


# An empty gain () means "derived from the scenario's impedance gains" (see each config).
OptionalMatrix = Annotated[MatrixSpec, Check(ge=0.0)]


@dataclass(frozen=True)
class PDConfig:
    """``pd``: Nuño et al.'s P+d (proportional coupling + damping injection), joint space.

    Attributes:
        K: Coupling stiffness; empty: the slave's ``K_bar``.
        B_m, B_s: Damping injection at master and slave; empty: the smallest that meets the
            delay-dependent condition ``4 B_m B_s > 2 T̄² K²`` for ``delay_bound`` with 20 % margin,
            and at least the impedance's ``C_bar``.
        delay_bound: ``T̄``, the largest one-way delay the gains are designed for (the controller
            never knows the true ``T``).
    """

    K: OptionalMatrix = ()
    B_m: OptionalMatrix = ()
    B_s: OptionalMatrix = ()
    delay_bound: Positive = 0.5


@dataclass(frozen=True)
class WaveConfig:
    """``wave``: Niemeyer & Slotine's wave variables (scattering), joint space.

    Attributes:
        b: Wave impedance; empty: the slave's ``C_bar`` (matched to the slave's damping).
        K_s, B_s: The slave's local PD on the velocity the waves command; empty: ``K_bar``, ``C_bar``.
        drift_rate: The drift compensation's rate ``λ`` (1/s, ≥ 0; 0 is the plain scheme); empty:
            ``2 K_s / B_s`` per joint (:func:`shared.blocks.wave_controller.drift_rate` states the
            rule; 20 1/s on the paper's 1-DOF slave).
    """

    b: OptionalMatrix = ()
    K_s: OptionalMatrix = ()
    B_s: OptionalMatrix = ()
    drift_rate: OptionalMatrix = ()


@dataclass(frozen=True)
class TDPAConfig:
    """``tdpa``: position-position coupling made passive by Ryu-Hannaford passivity observers and
    controllers at both ports, in the energy-reference form for a delayed channel.

    Attributes:
        K, B: Coupling stiffness and relative damping; empty: the slave's ``K_bar``, ``C_bar``.
        B_s: Local damping injection at the slave (none by default: the PCs do the dissipating).
        enabled: False runs the bare coupling without passivity controllers (for comparison).
    """

    K: OptionalMatrix = ()
    B: OptionalMatrix = ()
    B_s: OptionalMatrix = 0.0
    enabled: bool = True


@dataclass(frozen=True)
class DelayProfileConfig:
    """A delay that changes in time, ``T(t)`` from the run's start, replacing ``channel.delay`` (a
    direction with its own ``delay_forward`` / ``delay_back`` keeps it). Order is kept as ever: a
    falling delay never lets a later message overtake an earlier one. Jitter and loss come on top.

    Attributes:
        kind: ``constant`` (no profile), ``steps`` (each of ``points`` held until the next), ``ramps``
            (linear between ``points``), ``sine`` (``channel.delay + amplitude sin(2π frequency_hz t)``,
            never below 0), ``trace`` (a replayed file of measured one-way delays: ``file``, rows of
            ``t, delay`` in s, each held until the next; relative to the scenario file).
        points: ``[[t, delay], ...]`` in s, ``t`` increasing; before the first and after the last the
            nearest point's delay holds.
        amplitude, frequency_hz: The sine's (s, Hz).
        file: The trace's CSV file.
    """

    kind: Literal["constant", "steps", "ramps", "sine", "trace"] = "constant"
    points: tuple[tuple[NonNeg, NonNeg], ...] = ()
    amplitude: NonNeg = 0.0
    frequency_hz: NonNeg = 0.0
    file: str = ""


@dataclass(frozen=True)
class ChannelConfig:
    """The network between the sites (the paper's ``T1`` master → slave, ``T2`` slave → master).

    Attributes:
        delay: One-way delay ``T`` (s) of both directions, unless one is set on its own below.
        delay_forward: ``T1``, master → slave (s); left out: ``delay``.
        delay_back: ``T2``, slave → master (s); left out: ``delay``.
        jitter: Extra delay drawn uniformly from ``[0, jitter]`` s per message, both directions.
        loss: Probability that a message is dropped, both directions.
        profile: A delay that changes in time instead of ``delay`` (:class:`DelayProfileConfig`).
    """

    delay: NonNeg = 0.0
    delay_forward: NonNeg | None = None
    delay_back: NonNeg | None = None
    jitter: NonNeg = 0.0
    loss: Annotated[float, Check(ge=0.0, le=1.0)] = 0.0
    profile: DelayProfileConfig = DelayProfileConfig()

    @property
    def forward(self) -> float:
        """``T1``: the master → slave delay (s)."""
        return self.delay if self.delay_forward is None else self.delay_forward

    @property
    def back(self) -> float:
        """``T2``: the slave → master delay (s)."""
        return self.delay if self.delay_back is None else self.delay_back


@dataclass(frozen=True)
class Scenario:
    """Everything a run needs. ``controller`` is the control law of both sites:

    ``ismc`` (the paper: eq. 3 master, eq. 8–11 slave, super-twisting observer), ``ismc-fd`` (the
    same fed by the finite-difference + low-pass estimator), ``pd`` (Nuño P+d), ``wave``
    (Niemeyer-Slotine wave variables), ``tdpa`` (time-domain passivity approach).
    """

    name: str = "custom"
    description: str = ""
    duration: Positive = 10.0
    dt: Annotated[float, Check(gt=0.0, le=0.01)] = 0.001
    seed: int = 0
    controller: Controller = "ismc"
    feedforward: Literal["exact", "paper"] = "exact"
    llewellyn_band_hz: Positive = 10.0
    channel: ChannelConfig = ChannelConfig()
    master: MasterConfig = MasterConfig()
    slave: SlaveConfig = SlaveConfig()
    observer: ObserverConfig = ObserverConfig()
    pd: PDConfig = PDConfig()
    wave: WaveConfig = WaveConfig()
    tdpa: TDPAConfig = TDPAConfig()
    encoder: EncoderParams = EncoderParams()
    force_sensor: ForceSensorParams = ForceSensorParams()
    wall: WallParams = WallParams()
    operator: OperatorParams = OperatorParams()
    source: str = field(default="", compare=False)


# --- loading ------------------------------------------------------------------------------------

_BUILTIN = resources.files("teleop_lab.shared") / "scenarios"


def builtin_names() -> list[str]:
    return sorted(p.name.removesuffix(".toml") for p in _BUILTIN.iterdir() if p.name.endswith(".toml"))


def _read_toml(name_or_path: str) -> tuple[dict[str, Any], Path | None]:
    path = Path(name_or_path)
    try:
        is_file = path.suffix == ".toml" or path.exists()
    except (OSError, ValueError) as exc:  # a name too long, or with a NUL (found by fuzz/fuzz_scenario.py)
        raise ScenarioError("scenario", name_or_path, f"not a usable file name ({exc})") from None
    if is_file:
        try:
            return tomllib.loads(path.read_text(encoding="utf-8")), path
        except OSError as exc:
            raise ScenarioError("scenario", name_or_path, f"cannot read ({exc.strerror})") from None
        except UnicodeDecodeError as exc:  # TOML is UTF-8 text; found by fuzz/fuzz_scenario.py
            raise ScenarioError("scenario", name_or_path, f"not UTF-8 text (byte {exc.start})") from None
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError("scenario", name_or_path, f"not valid TOML ({exc})") from None
        except RecursionError:  # tomllib recurses per nesting level: [[[[... deep enough overflows
            raise ScenarioError("scenario", name_or_path, "not valid TOML (nested too deeply)") from None
    if name_or_path not in builtin_names():
        raise ScenarioError("scenario", name_or_path, f"no such file or built-in ({', '.join(builtin_names())})")
    return tomllib.loads((_BUILTIN / f"{name_or_path}.toml").read_text()), None


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def load(name_or_path: str, overrides: dict[str, Any] | None = None) -> Scenario:
    """A built-in scenario by name, or a TOML file (optionally ``base = "<built-in>"``).

    ``overrides`` are dotted keys (``{"channel.delay": 0.25}``) applied last, as the CLI does.

    Raises:
        ScenarioError: every field that is wrong (in the file and in ``overrides``), each with its
            value and why, in one error.
    """
    data, path = _read_toml(name_or_path)
    seen = {name_or_path}
    while "base" in data:
        base_name = data.pop("base")
        if not isinstance(base_name, str) or base_name in seen:
            raise ScenarioError("base", base_name, "must name another built-in scenario, without cycles")
        seen.add(base_name)
        base, _ = _read_toml(base_name)
        data = _merge(base, data)
    mistakes = _Mistakes()
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for i, key in enumerate(parents):
            node = node.setdefault(key, {})
            if not isinstance(node, dict):  # e.g. `channel = 5` in the file and --delay on the command line
                mistakes.add(ScenarioError(".".join(parents[: i + 1]), node, f"must be a table (to set {dotted})"))
                break
        else:
            node[leaf] = value
    data.setdefault("name", path.stem if path else name_or_path)
    # The file's and the overrides' mistakes together: a user fixes them all in one go.
    scenario = mistakes.check(_convert, Scenario, data, "")
    mistakes.raise_any()
    if path is not None:
        scenario = dataclasses.replace(scenario, source=str(path.resolve()))
    return scenario


def convert_scenario(data: dict[str, Any]) -> Scenario:
    """A :class:`Scenario` from plain data (as TOML gives it), validated field by field."""
    return _convert(Scenario, _lists(data), "")


def replace_tables(scenario: Scenario, data: dict[str, Any]) -> Scenario:
    """``scenario`` with some of its tables changed (``{"wall": {"position": 0.3}}``), validated.

    Raises:
        ScenarioError: naming the field, as for a file; ``scenario`` is unchanged.
    """
    hints, names = _fields_of(Scenario)
    changes, mistakes = {}, _Mistakes()
    for table, values in data.items():
        if table not in names:
            mistakes.add(ScenarioError(table, values, f"unknown key (known: {', '.join(sorted(names))})"))
            continue
        current = getattr(scenario, table)
        if isinstance(values, dict) and dataclasses.is_dataclass(current):
            values = {**_lists(dataclasses.asdict(current)), **values}
        changes[table] = mistakes.check(_convert, hints[table], values, table)
    mistakes.raise_any()
    return dataclasses.replace(scenario, **changes)


def _lists(x: Any) -> Any:
    # asdict() gives tuples; the converter reads TOML's lists.
    if isinstance(x, dict):
        return {k: _lists(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_lists(v) for v in x]
    return x


def _convert(tp: Any, value: Any, where: str) -> Any:
    check = None
    if typing.get_origin(tp) is Annotated:
        tp, *extras = typing.get_args(tp)
        check = next((e for e in extras if isinstance(e, Check)), None)
    out = _convert_plain(tp, value, where)
    if check is not None:
        _apply_check(check, out, where)
    return out


def _convert_plain(tp: Any, value: Any, where: str) -> Any:
    label = where or "scenario"
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ScenarioError(label, value, "must be a table")
        hints, names = _fields_of(tp)
        mistakes, kwargs = _Mistakes(), {}
        for key, v in value.items():
            if key not in names:
                mistakes.add(ScenarioError(_join(where, key), v, f"unknown key (known: {', '.join(sorted(names))})"))
            else:
                kwargs[key] = mistakes.check(_convert, hints[key], v, _join(where, key))
        mistakes.raise_any()  # every field of the table checked before any is reported
        return tp(**kwargs)
    if tp is MatrixSpec:
        return _matrix_spec(value, label)
    origin = typing.get_origin(tp)
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise ScenarioError(label, value, f"must be one of {', '.join(map(repr, typing.get_args(tp)))}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ScenarioError(label, value, "must be a list")
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(value)
        elif len(value) != len(args):
            raise ScenarioError(label, value, f"must have {len(args)} elements")
        mistakes = _Mistakes()
        out = tuple(mistakes.check(_convert, a, v, f"{label}[{i}]") for i, (a, v) in enumerate(zip(args, value,
                                                                                                  strict=True)))
        mistakes.raise_any()
        return out
    if origin in (types.UnionType, typing.Union):
        # ``X | None``: a field that may be left out (None, its default: TOML has no null).
        args = typing.get_args(tp)
        some = [a for a in args if a is not type(None)]
        if len(args) != 2 or len(some) != 1:
            raise TypeError(f"unsupported union at {label}")
        return None if value is None else _convert(some[0], value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(label, value, "must be true or false")
        return value
    if tp is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ScenarioError(label, value, "must be an integer")
        return value
    if tp is float:
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ScenarioError(label, value, "must be a number")
        if not math.isfinite(value):
            raise ScenarioError(label, value, "must be finite")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(label, value, "must be a string")
        return value
    raise TypeError(f"unsupported field type {tp!r} at {label}")


@functools.cache
def _fields_of(tp: type) -> tuple[dict[str, Any], frozenset[str]]:
    # get_type_hints re-evaluates every annotation (tens of ms for Scenario): once per class is enough,
    # since a service validates run-time settings on its control thread.
    hints = typing.get_type_hints(tp, include_extras=True)
    return hints, frozenset(f.name for f in dataclasses.fields(tp) if f.init)


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _matrix_spec(value: Any, label: str) -> MatrixSpec:
    if isinstance(value, list) and value and all(isinstance(row, list) for row in value):
        rows = tuple(tuple(_convert(float, v, f"{label}[{i}][{j}]") for j, v in enumerate(row))
                     for i, row in enumerate(value))
        if any(len(row) != len(rows) for row in rows):
            raise ScenarioError(label, value, "a full matrix must be square")
        return rows
    if isinstance(value, list):
        return tuple(_convert(float, v, f"{label}[{i}]") for i, v in enumerate(value))
    return _convert(float, value, label)


def _apply_check(check: Check, value: Any, label: str) -> None:
    if isinstance(value, tuple) and value and isinstance(value[0], tuple):
        # Full matrix: the bound applies to its eigenvalues (positive definite for gt=0).
        A = np.asarray(value, float)
        if not np.allclose(A, A.T):
            raise ScenarioError(label, [list(r) for r in value], "must be symmetric")
        lowest = float(np.linalg.eigvalsh(A).min())
        _bound(check, lowest, label, [list(r) for r in value], " (its smallest eigenvalue)",
               "positive definite" if check.gt == 0 else None)
        return
    mistakes = _Mistakes()
    for i, v in enumerate(value) if isinstance(value, tuple) else [(None, value)]:
        if isinstance(v, float | int) and not isinstance(v, bool):
            mistakes.check(_bound, check, v, label if i is None else f"{label}[{i}]", v, "", None)
    mistakes.raise_any()


def _bound(check: Check, v: float, label: str, shown: Any, what: str, name: str | None) -> None:
    if check.gt is not None and not v > check.gt:
        raise ScenarioError(label, shown, f"must be {name or f'> {check.gt:g}'}{what}")
    if check.ge is not None and not v >= check.ge:
        raise ScenarioError(label, shown, f"must be >= {check.ge:g}{what}")
    if check.le is not None and not v <= check.le:
        raise ScenarioError(label, shown, f"must be <= {check.le:g}{what}")
