"""The blocks: each equation of the control scheme, its plant, sensors, channel and safety, once.

Their compiled functions never call BLAS (:mod:`shared.blocks.smallmat` has the small products),
but numba probes for SciPy's BLAS when it loads its array functions (``numba.np.arraymath``, on a
process's first compiled call) by importing ``scipy.linalg``: 0.1-0.2 s of CPU at every site
service's start here, and SciPy is installed wherever the web's URDF loader is (yourdfpy needs
``trimesh[easy]``). So that module is loaded here with ``scipy.linalg`` hidden: numba then takes
BLAS as absent for the few array functions it only defines with it (``np.cov`` and the like), and
any later function that does call BLAS still finds it, since numba imports it again when it compiles
one.
"""

from __future__ import annotations

import sys


def _load_numba_arraymath_without_blas_probe() -> None:
    if "numba.np.arraymath" in sys.modules or "scipy.linalg" in sys.modules:
        return  # already loaded, or SciPy's linalg is: the probe costs nothing more
    sys.modules["scipy.linalg"] = None  # type: ignore[assignment]  # an import of it raises ImportError
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        del sys.modules["scipy.linalg"]


_load_numba_arraymath_without_blas_probe()
