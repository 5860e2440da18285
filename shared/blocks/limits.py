"""The slave's limits, which hold whatever its control law computes."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def limit_torque(u: np.ndarray, dq: np.ndarray, v_max: np.ndarray, K_v: np.ndarray,
                 tau_max: np.ndarray) -> np.ndarray:
    """The limits that hold whatever the controller asked: ``|u| <= tau_max``, then braking above
    ``v_max`` from that saturated torque, saturated again.

    The braking acts on the saturated torque, so that a controller asking for far more than the
    limit cannot outweigh it: at 10 % over ``v_max`` (``K_v = tau_max / (0.1 v_max)``) the torque
    along the motion is at most zero, whatever was asked.
    """
    out = np.empty_like(u)
    for i in range(u.shape[0]):
        excess = dq[i] - v_max[i] if dq[i] > v_max[i] else (dq[i] + v_max[i] if dq[i] < -v_max[i] else 0.0)
        ui = min(max(u[i], -tau_max[i]), tau_max[i])
        out[i] = min(max(ui - K_v[i] * excess, -tau_max[i]), tau_max[i])
    return out
