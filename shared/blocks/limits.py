"""The slave's limits, which hold whatever its control law computes."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def limit_torque(u: np.ndarray, dq: np.ndarray, v_max: np.ndarray, K_v: np.ndarray,
                 tau_max: np.ndarray) -> np.ndarray:
    """The limits that hold whatever the controller asked: braking above ``v_max``, then ``|u| <= tau_max``."""
    out = np.empty_like(u)
    for i in range(u.shape[0]):
        excess = dq[i] - v_max[i] if dq[i] > v_max[i] else (dq[i] + v_max[i] if dq[i] < -v_max[i] else 0.0)
        out[i] = min(max(u[i] - K_v[i] * excess, -tau_max[i]), tau_max[i])
    return out
