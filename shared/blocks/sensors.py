"""Sensors of a real rig: an incremental encoder (quantisation + noise) and a force sensor (noise).

Both are seeded. Their random draws are made in blocks, since one small numpy draw per tick costs
more than the quantisation itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from teleop_lab.shared.constraints import NonNeg, NonNegInt

_BLOCK = 4096
_EMPTY = np.zeros(0)


class _NoiseStream:
    def __init__(self, std: float, n: int, seed: int) -> None:
        self._std, self._n = std, n
        self._rng = np.random.default_rng(seed)
        self._buf = np.zeros((0, n))
        self._i = 0

    def next(self) -> np.ndarray:
        if self._i >= len(self._buf):
            self._buf = self._rng.normal(0.0, self._std, size=(_BLOCK, self._n))
            self._i = 0
        self._i += 1
        return self._buf[self._i - 1]


@dataclass(frozen=True)
class EncoderParams:
    """An incremental encoder per joint.

    Attributes:
        counts_per_rev: Counts per revolution after quadrature (0 = ideal, no quantisation).
        noise_std: Gaussian noise added before quantisation, rad (electrical noise, vibration).
    """

    counts_per_rev: NonNegInt = 8192
    noise_std: NonNeg = 0.0


@njit(cache=True)
def encoder_reading(q: np.ndarray, noise: np.ndarray, resolution: float) -> np.ndarray:
    """``y = Δ round((q + noise) / Δ)`` (``Δ = 0``: no quantisation); ``noise`` may be empty."""
    y = q + noise if noise.shape[0] else q.copy()
    if resolution:
        y = np.round(y / resolution) * resolution
    return y


class Encoder:
    """Measured position ``y = Δ round((q + noise) / Δ)``, ``Δ = 2π / counts_per_rev``."""

    def __init__(self, params: EncoderParams, n: int, seed: int) -> None:
        self.params = params
        self.resolution = 2 * math.pi / params.counts_per_rev if params.counts_per_rev else 0.0
        self._noise = _NoiseStream(params.noise_std, n, seed) if params.noise_std > 0 else None

    def noise(self) -> np.ndarray:
        """This tick's noise draw (empty for a noiseless encoder)."""
        return self._noise.next() if self._noise else _EMPTY

    def measure(self, q: np.ndarray) -> np.ndarray:
        return encoder_reading(np.asarray(q, float), self.noise(), self.resolution)


@dataclass(frozen=True)
class ForceSensorParams:
    """Attributes: noise_std: Gaussian noise per task axis (N or N m)."""

    noise_std: NonNeg = 0.0


class ForceSensor:
    """Measured contact force ``f_e + noise``."""

    def __init__(self, params: ForceSensorParams, m: int, seed: int) -> None:
        self._noise = _NoiseStream(params.noise_std, m, seed) if params.noise_std > 0 else None

    def noise(self) -> np.ndarray:
        """This tick's noise draw (empty for a noiseless sensor)."""
        return self._noise.next() if self._noise else _EMPTY

    def measure(self, f: np.ndarray) -> np.ndarray:
        return force_reading(np.asarray(f, float), self.noise())


@njit(cache=True)
def force_reading(f: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """``f + noise`` (``noise`` may be empty)."""
    return f + noise if noise.shape[0] else f.copy()
