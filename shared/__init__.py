"""The shared core of teleop-lab: robots, blocks, sites, loop, analysis, records, transport.

Numba's cache checks only the source file of the function it compiled, not the files of the
functions it calls: a site step compiled before a change to a block's equation would be loaded
after it, unchanged. So, unless ``NUMBA_CACHE_DIR`` is set (the Docker image sets it; its sources
never change), the compiled code is cached under a folder named by a hash of every source file it
can be made of (``~/.cache/teleop-lab/numba/<hash>``): a changed file means a new folder and a
fresh compile. This runs before any module here imports numba, which reads the variable then.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def _numba_cache_dir() -> None:
    if "NUMBA_CACHE_DIR" in os.environ:
        return
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted([*here.glob("*.py"), *here.glob("blocks/*.py")]):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    os.environ["NUMBA_CACHE_DIR"] = str(Path.home() / ".cache" / "teleop-lab" / "numba" / digest.hexdigest()[:16])


_numba_cache_dir()
