"""Velocity and acceleration estimators for the slave: the super-twisting step-by-step observer of
González et al. 2016 (eqs. 41, 42, 45; Floquet & Barbot 2007, the paper's ref. [18]) and a
finite-difference + low-pass baseline.

Per joint, from the measured position ``y`` alone, three cascaded super-twisting stages
(docs/paper-reading.md, eq. 40–45)::

    e1 = y  - x̂1    x̂1' = x̃2 + λ1 |e1|^½ sign(e1)          x̃2' = α1 sign(e1)
    e2 = x̃2 - x̂2    x̂2' = E1 [x̃3 + λ2 |e2|^½ sign(e2)]      x̃3' = E1 α2 sign(e2)
    e3 = x̃3 - x̂3    x̂3' = E2 [θ̃  + λ3 |e3|^½ sign(e3)]      θ̃'  = E2 α3 sign(e3)
    E1 = [|e1| <= ε1],  E2 = [|e1| <= ε1 and |e2| <= ε2]                                 (42)

The print of eq. 45 shifts the ``E`` indices by one (``θ̃1' = E2 …``); the cascade above follows
eq. 41 and ref. [18]: the injection that drives ``x̃_{j+1}`` is switched on by the same gate as the
stage's ``x̂_j`` equation.

Every stage is the super-twisting differentiator ``x̂' = x̃ + λ⌈e⌋^½, x̃' = α sign(e)`` fed with the
previous stage's ``x̃``. The three stages of all ``n`` joints are one vectorised update over
``(3, n)`` arrays: stage ``j`` reads the previous stage's ``x̃`` as it was at the start of the step.
For ``"explicit"`` this *is* forward Euler of eq. 45 as a whole (the paper does not say how it discretised). For
``"implicit"`` it is an IMEX split: each stage's set-valued sign is solved implicitly, in closed
form, in the manner of Brogliato, Polyakov & Efimov ("The implicit discretization of the
supertwisting sliding-mode control algorithm", IEEE TAC 65(8), 2020) and Acary & Brogliato (Syst.
Control Lett. 59, 2010); its input is taken from the previous sample. The cascade is feed-forward,
so with the gates open this delays stage ``j`` by ``j - 1`` samples and changes nothing else
(tested against a sequential cascade); it costs one sample of lag on ``x̃3`` and halves the cost
of a step. The gates are evaluated on the current sample for every stage: on ``e = u - x̂``
(explicit) or on the predicted error ``w = u - x̂ - h x̃`` (implicit, where ``u - x̂`` would
include one sample of motion).

``"implicit-cell"`` is the implicit form with the encoder's quantisation taken into the first
stage: a reading ``y`` says only that the position lies in ``[y − Δ/2, y + Δ/2]``, so the predicted
error is measured from that cell (zero inside it). With ``h²α1`` larger than the cell, the plain
implicit form's exact-sliding step lands on ``y`` every sample and ``x̃2`` becomes the raw
backward difference (the quantisation floor ``Δ / (h √6)`` RMS); from the cell, a prediction
inside it is kept, so ``x̃2`` integrates rather than copies. docs/observer.md has the numbers.

Gains low enough for that (Levant's rule on a small ``|q̈|`` bound) cannot follow a transient far
beyond the bound: after a restart while the slave moves, ``x̃2`` may change by only ``h α1`` per
sample and the closed loop diverges. So a sample whose predicted position lies more than ``far``
outside the cell runs the first stage with the larger ``recovery`` gains: a gain switched on the
observation error, in the manner of the variable-gain differentiators of Levant & Livne
("Globally convergent differentiators with variable gains", Int. J. Control 91(9), 2018). While
the motion respects the bound the prediction stays within a few quanta of the cell and the
switch never acts (docs/observer.md counts it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple, Protocol

import numpy as np
from numba import njit


class Estimate(NamedTuple):
    """What an estimator reports at one sample. Arrays are read-only views of the new state.

    Attributes:
        q: Position estimate ``(n,)``.
        dq: Velocity estimate ``(n,)``.
        ddq: Acceleration estimate ``(n,)``.
        converged: Super-twisting: every joint had gates E1 and E2 of eq. 42 on. FD: always True.
    """

    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    converged: bool


class Estimator(Protocol):
    """A block with typed state and a pure step (python-control's ``update(t, x, u)`` habit)."""

    def initial_state(self, y0: np.ndarray, dq0: np.ndarray | None = None) -> Any: ...

    def step(self, x: Any, y: np.ndarray) -> tuple[Any, Estimate]: ...


def _check_positive(name: str, values: tuple[float, ...], size: int) -> None:
    if not isinstance(values, tuple) or len(values) != size:
        raise ValueError(f"{name} = {values!r}: must be a tuple of {size} numbers")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"{name} = {values!r}: every entry must be a finite number > 0")


@dataclass(frozen=True)
class SuperTwistingParams:
    """Gains of the observer (defaults: the paper's, Section 4.1).

    Attributes:
        lam: λ1..λ3, the ``|e|^½`` injection gains of the three stages.
        alpha: α1..α3, the integrated ``sign(e)`` gains.
        eps: ε1, ε2 of the gates of eq. 42 (rad, rad/s).
        discretization: ``"explicit"`` (forward Euler) or ``"implicit"`` (closed-form
            implicit Euler of each stage, no numerical chattering).
        output: report ``x̃2, x̃3`` (``"tilde"``) or ``x̂2, x̂3`` (``"hat"``) as ``dq, ddq``.
        cell: For ``"implicit-cell"``: half the encoder's quantum ``Δ/2`` (rad). The first stage
            then takes the measurement as the cell ``[y − cell, y + cell]`` the true position lies
            in, and corrects only a predicted position outside it (the projection on the cell).
            On a fine encoder with the paper's gains, ``h²α1`` is several quanta, so plain
            ``"implicit"`` lands on ``y`` at every sample and its ``x̃2`` is the raw backward
            difference of the encoder (docs/observer.md).
        far: For ``"implicit-cell"``: a predicted position farther than this outside the cell
            (rad) means the first stage has lost sliding (a restart while moving, a blow); that
            sample's first stage then uses ``recovery`` instead of ``λ1, α1``. 0: never.
        recovery: ``(λ1, α1)`` of such a sample.
    """

    lam: tuple[float, float, float] = (30.0, 75.0, 130.0)
    alpha: tuple[float, float, float] = (250.0, 150.0, 200.0)
    eps: tuple[float, float] = (0.01, 0.05)
    discretization: Literal["explicit", "implicit", "implicit-cell"] = "implicit"
    output: Literal["tilde", "hat"] = "tilde"
    cell: float = 0.0
    far: float = 0.0
    recovery: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        _check_positive("lam", self.lam, 3)
        _check_positive("alpha", self.alpha, 3)
        _check_positive("eps", self.eps, 2)
        if self.discretization not in ("explicit", "implicit", "implicit-cell"):
            raise ValueError(f"discretization = {self.discretization!r}: must be 'explicit', 'implicit' or "
                             "'implicit-cell'")
        if self.output not in ("tilde", "hat"):
            raise ValueError(f"output = {self.output!r}: must be 'tilde' or 'hat'")
        for name in ("cell", "far"):
            c = getattr(self, name)
            if isinstance(c, bool) or not isinstance(c, int | float) or not math.isfinite(c) or c < 0:
                raise ValueError(f"{name} = {c!r}: must be a finite distance >= 0 (rad)")
        if self.far > 0:
            _check_positive("recovery", self.recovery, 2)

    @classmethod
    def levant(cls, lipschitz: tuple[float, float, float], **kwargs: Any) -> SuperTwistingParams:
        """Gains from Levant's rule ``λ = 1.5 √L, α = 1.1 L`` for each stage.

        Levant, "Robust exact differentiation via sliding mode technique", Automatica 34(3), 1998,
        and Int. J. Control 76(9/10), 2003. Stage ``j`` differentiates a signal whose second
        derivative is ``y^(j+1)``, so ``L_j`` bounds ``|q̈|``, ``|q⃛|``, ``|q^(4)|`` respectively.

        Args:
            lipschitz: ``(L1, L2, L3)``, bounds of acceleration, jerk and snap.
            **kwargs: Other fields of :class:`SuperTwistingParams`.
        """
        lam, alpha = levant_gains(lipschitz)
        return cls(lam=lam, alpha=alpha, **kwargs)


def levant_gains(lipschitz: tuple[float, ...]) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``(λ, α)`` of the three stages by Levant's rule ``λ = 1.5 √L``, ``α = 1.1 L``.

    Levant, "Robust exact differentiation via sliding mode technique", Automatica 34(3), 1998.
    Stage ``j`` differentiates a signal whose second derivative is ``y^(j+1)``, so ``L_j`` bounds
    ``|q̈|``, ``|q⃛|``, ``|q⁽⁴⁾|`` respectively.
    """
    _check_positive("lipschitz", tuple(lipschitz), 3)
    lam, alpha = zip(*(levant_stage(L) for L in lipschitz), strict=True)
    return lam, alpha  # type: ignore[return-value]


def levant_stage(L: float) -> tuple[float, float]:
    """``(λ, α) = (1.5 √L, 1.1 L)``: Levant's rule for one super-twisting stage whose input's
    second derivative is bounded by ``L``."""
    return 1.5 * math.sqrt(L), 1.1 * L


@dataclass(frozen=True, slots=True)
class SuperTwistingState:
    """State of the observer, stage-major.

    Attributes:
        xhat: ``(3, n)``: x̂1 (position), x̂2 (velocity), x̂3 (acceleration).
        xtil: ``(3, n)``: x̃2 (velocity), x̃3 (acceleration), θ̃ (jerk).
    """

    xhat: np.ndarray
    xtil: np.ndarray


def _as_positions(y: np.ndarray, n: int, what: str = "y0") -> np.ndarray:
    y = np.array(y, dtype=float).reshape(-1)
    if y.shape != (n,) or not np.all(np.isfinite(y)):
        raise ValueError(f"{what} must be {n} finite values, got {y!r}")
    return y


def _check_n_dt(n: int, dt: float) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n = {n!r}: must be a positive integer")
    if isinstance(dt, bool) or not isinstance(dt, int | float) or not math.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt = {dt!r}: must be a finite number of seconds > 0")


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@njit(cache=True)
def _st_kernel(xh: np.ndarray, xt: np.ndarray, y: np.ndarray, h: float, lam: np.ndarray, alpha: np.ndarray,
               eps1: float, eps2: float, implicit: bool, cell: float, far: float, lam_r: float,
               alpha_r: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """One sample of the three stages for every joint (compiled: ~1 µs instead of ~26 numpy calls).

    Stage ``j`` reads the previous stage's ``x̃`` as it was at the start of the step, as in the
    vectorised form the tests pin down.
    """
    n = y.shape[0]
    xh_new, xt_new = np.empty((3, n)), np.empty((3, n))
    dxh, dxt, err = np.empty(3), np.empty(3), np.empty(3)
    converged = True
    for i in range(n):
        for j in range(3):
            u = y[i] if j == 0 else xt[j - 1, i]  # the cascade of eq. 41: y, x̃2, x̃3
            hl, c, a = h * lam[j], h * h * alpha[j], alpha[j]
            if implicit:
                # Implicit Euler of one stage, s ∈ Sign(e⁺) set-valued at 0:
                #   x̃⁺ = x̃ + hα s,  x̂⁺ = x̂ + h x̃⁺ + hλ |e⁺|^½ s,  e⁺ = u − x̂⁺
                # => e⁺ + (hλ |e⁺|^½ + h²α) s = w,  w = u − x̂ − h x̃ (the predicted error).
                # |w| <= h²α: e⁺ = 0 and s = w / (h²α) ∈ [−1, 1], the exact sliding step; else
                # s = sign(w) and r = |e⁺|^½ solves r² + hλ r − (|w| − h²α) = 0. Both cases:
                # x̂⁺ − x̂ = h x̃ + (hλ √(mx + h²λ²/4 − h²α) + h²α − h²λ²/2) s, mx = max(|w|, h²α).
                w = u - xh[j, i] - h * xt[j, i]
                if j == 0:
                    # The encoder says only that q lies in its cell [y − cell, y + cell]: a predicted
                    # position inside it is no error (the projection on the cell; cell = 0: none).
                    w -= min(max(w, -cell), cell)
                    if far > 0.0 and abs(w) > far:
                        # Sliding lost (a restart, a blow): this sample with the recovery gains.
                        hl, c, a = h * lam_r, h * h * alpha_r, alpha_r
                err[j] = abs(w)
                mx = max(err[j], c)
                sgn = w / mx
                dxh[j] = h * xt[j, i] + (hl * math.sqrt(mx + hl * hl / 4.0 - c) + c - hl * hl / 2.0) * sgn
            else:
                # Forward Euler of eq. 45.
                d = u - xh[j, i]
                sgn = 1.0 if d > 0.0 else (-1.0 if d < 0.0 else 0.0)
                err[j] = abs(d)
                dxh[j] = h * xt[j, i] + hl * math.sqrt(err[j]) * sgn
            dxt[j] = h * a * sgn
        # Gates of eq. 42: stage 2 runs if |e1| <= ε1, stage 3 if also |e2| <= ε2 (NaN fails both).
        g1 = 1.0 if err[0] <= eps1 else 0.0
        g2 = g1 if err[1] <= eps2 else 0.0
        if g2 == 0.0 or not err[2] == err[2]:
            converged = False
        for j, g in ((0, 1.0), (1, g1), (2, g2)):
            xh_new[j, i] = xh[j, i] + g * dxh[j]
            xt_new[j, i] = xt[j, i] + g * dxt[j]
    return xh_new, xt_new, converged


#: Estimator codes of :func:`estimate` (the compiled site step's estimator switch).
SUPER_TWISTING, FINITE_DIFFERENCE = 0, 1


@njit(cache=True)
def estimate(kind: int, c: np.ndarray, X: np.ndarray, y: np.ndarray,
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """One sample of either estimator on its state stacked in one array, for the compiled site step.

    ``SUPER_TWISTING``: ``X = [x̂1, x̂2, x̂3, x̃2, x̃3, θ̃]`` (6 × n), ``c`` as
    :attr:`SuperTwistingObserver.coefficients`. ``FINITE_DIFFERENCE``: ``X = [y, v, a]`` (3 × n),
    ``c = (keep, gain)``. Returns ``(X⁺, q̂, dq̂, ddq̂, converged)``; ``X`` is not touched.
    """
    n = y.shape[0]
    if kind == SUPER_TWISTING:
        xh, xt, converged = _st_kernel(X[0:3], X[3:6], y, c[0], c[1:4], c[4:7], c[7], c[8], c[9] != 0.0, c[10],
                                       c[12], c[13], c[14])
        out = np.empty((6, n))
        out[0:3], out[3:6] = xh, xt
        if c[11] != 0.0:
            return out, out[0], out[1], out[2], converged
        return out, out[0], out[3], out[4], converged
    yy, dq, ddq = _fd_kernel(X[0], X[1], X[2], y, c[0], c[1])
    out = np.empty((3, n))
    out[0], out[1], out[2] = yy, dq, ddq
    return out, out[0], out[1], out[2], True


class SuperTwistingObserver:
    """The super-twisting step-by-step observer (eqs. 41, 42, 45), over ``n`` joints."""

    code = SUPER_TWISTING

    def __init__(self, params: SuperTwistingParams, n: int, dt: float) -> None:
        _check_n_dt(n, dt)
        self.params, self.n, self.dt = params, n, float(dt)
        self._lam, self._alpha = np.array(params.lam, float), np.array(params.alpha, float)
        self._eps1, self._eps2 = float(params.eps[0]), float(params.eps[1])
        self._implicit = params.discretization in ("implicit", "implicit-cell")
        self._cell = params.cell if params.discretization == "implicit-cell" else 0.0
        self._hat = params.output == "hat"
        cell_form = params.discretization == "implicit-cell" and params.far > 0
        self._recovery = (params.far, *params.recovery) if cell_form else (0.0, 0.0, 0.0)
        #: ``(h, λ1..3, α1..3, ε1, ε2, implicit, cell, hat, far, λ1r, α1r)`` for :func:`estimate`.
        self.coefficients = np.array([self.dt, *self._lam, *self._alpha, self._eps1, self._eps2,
                                      float(self._implicit), self._cell, float(self._hat), *self._recovery])

    def stacked(self, x: SuperTwistingState) -> np.ndarray:
        """``x`` as the one array :func:`estimate` steps."""
        return np.concatenate([x.xhat, x.xtil])

    def initial_state(self, y0: np.ndarray, dq0: np.ndarray | None = None) -> SuperTwistingState:
        """``x̂1 = y0``; the velocity estimates ``x̂2 = x̃2 = dq0`` (zero if None); the rest zero."""
        xhat, xtil = np.zeros((3, self.n)), np.zeros((3, self.n))
        xhat[0] = _as_positions(y0, self.n)
        if dq0 is not None:
            xhat[1] = xtil[0] = _as_positions(dq0, self.n, "dq0")
        return SuperTwistingState(_frozen(xhat), _frozen(xtil))

    def step(self, x: SuperTwistingState, y: np.ndarray) -> tuple[SuperTwistingState, Estimate]:
        """Advance one sample ``dt`` with the new position measurement ``y`` (shape ``(n,)``).

        Pure: ``x`` is not touched; the new state's arrays are fresh and read-only.
        """
        xh, xt, converged = _st_kernel(x.xhat, x.xtil, np.asarray(y, float), self.dt, self._lam, self._alpha,
                                       self._eps1, self._eps2, self._implicit, self._cell, *self._recovery)
        xh, xt = _frozen(xh), _frozen(xt)
        if self._hat:
            est = Estimate(xh[0], xh[1], xh[2], converged)
        else:
            est = Estimate(xh[0], xt[0], xt[1], converged)
        return SuperTwistingState(xh, xt), est


@dataclass(frozen=True)
class FiniteDifferenceParams:
    """Backward difference + first-order low-pass, the usual encoder baseline.

    Attributes:
        cutoff_hz: Corner of the low-pass applied to the velocity, and again to the difference of
            the filtered velocity (the acceleration).
    """

    cutoff_hz: float = 20.0

    def __post_init__(self) -> None:
        c = self.cutoff_hz
        if isinstance(c, bool) or not isinstance(c, int | float) or not math.isfinite(c) or c <= 0:
            raise ValueError(f"cutoff_hz = {c!r}: must be a finite frequency > 0")


@dataclass(frozen=True, slots=True)
class FiniteDifferenceState:
    """Last measurement, filtered velocity and filtered acceleration, each ``(n,)``."""

    y: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray


class FiniteDifferenceEstimator:
    """``v = LPF((y_k - y_{k-1}) / dt)``, ``a = LPF((v_k - v_{k-1}) / dt)``."""

    code = FINITE_DIFFERENCE

    def __init__(self, params: FiniteDifferenceParams, n: int, dt: float) -> None:
        _check_n_dt(n, dt)
        self.params, self.n, self.dt = params, n, float(dt)
        # Exact discretisation of 1/(τs + 1) for a piecewise-constant input: pole e^{-dt/τ}.
        beta = 1.0 - math.exp(-2.0 * math.pi * params.cutoff_hz * self.dt)
        self._keep, self._gain = 1.0 - beta, beta / self.dt
        #: ``(keep, gain)`` for :func:`estimate`.
        self.coefficients = np.array([self._keep, self._gain])

    def stacked(self, x: FiniteDifferenceState) -> np.ndarray:
        """``x`` as the one array :func:`estimate` steps."""
        return np.stack([x.y, x.dq, x.ddq])

    def initial_state(self, y0: np.ndarray, dq0: np.ndarray | None = None) -> FiniteDifferenceState:
        """At ``y0``, the filtered velocity ``dq0`` (zero if None), no acceleration."""
        y = _as_positions(y0, self.n)
        dq = np.zeros(self.n) if dq0 is None else _as_positions(dq0, self.n, "dq0")
        return FiniteDifferenceState(_frozen(y), _frozen(dq), _frozen(np.zeros(self.n)))

    def step(self, x: FiniteDifferenceState, y: np.ndarray) -> tuple[FiniteDifferenceState, Estimate]:
        """Advance one sample with the new measurement ``y``. Pure."""
        y, dq, ddq = _fd_kernel(x.y, x.dq, x.ddq, np.asarray(y, float), self._keep, self._gain)
        y, dq, ddq = _frozen(y), _frozen(dq), _frozen(ddq)
        return FiniteDifferenceState(y, dq, ddq), Estimate(y, dq, ddq, True)


@njit(cache=True)
def _fd_kernel(y0: np.ndarray, dq0: np.ndarray, ddq0: np.ndarray, y: np.ndarray, keep: float,
               gain: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    dq = keep * dq0 + gain * (y - y0)
    return y.copy(), dq, keep * ddq0 + gain * (dq - dq0)
