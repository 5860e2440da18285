"""The shared core of teleop-lab: robots, blocks, sites, loop, analysis, records, transport.

Numba's cache checks only the source file of the function it compiled, not the files of the
functions it calls: a site step compiled before a change to a block's equation would be loaded
after it, unchanged. So, unless ``NUMBA_CACHE_DIR`` is set (the Docker image sets it; its sources
never change), the compiled code is cached under a folder named by a hash of every source file it
can be made of (``~/.cache/teleop-lab/numba/<hash>``: the site step, the blocks and what they
import from this package): a change to one of them means a new folder and a fresh compile; a change
elsewhere (the scenario loader, the CLI) keeps the cache. Inside that folder each module is filed
by its folder in the package, not by its absolute path (:mod:`teleop_lab.shared.numba_cache`), so
another checkout or a fresh clone of the same sources loads what this one compiled. This runs before
any module here imports numba, which reads the variables then.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

#: Where compiled code lives: the site step and the blocks; the hash also takes in every module of
#: this package that they import (transitively), since numba freezes the globals it reads from them.
_COMPILED = ("site_step.py", "blocks/*.py")
#: ``NUMBA_CACHE_LOCATOR_CLASSES``: the package's locator first, then numba's own (by their names).
_LOCATORS = ("teleop_lab.shared.numba_cache.PackageTreeLocator,UserProvidedCacheLocator,InTreeCacheLocator,"
             "UserWideCacheLocator,IPythonCacheLocator,ZipCacheLocator")
_IMPORT = re.compile(r"^\s*from teleop_lab\.shared(?:\.([\w.]+))? import ([\w, ]+)", re.M)


def _compiled_sources(here: Path) -> list[Path]:
    """The compiled modules and the package modules they import, transitively."""
    todo = [p for pattern in _COMPILED for p in here.glob(pattern)]
    seen: set[Path] = set()
    while todo:
        path = todo.pop()
        if path in seen or not path.is_file():
            continue
        seen.add(path)
        for module, names in _IMPORT.findall(path.read_text()):
            base = here.joinpath(*module.split(".")) if module else here
            if base.with_suffix(".py").is_file():
                todo.append(base.with_suffix(".py"))
            else:  # ``from teleop_lab.shared[.pkg] import a, b``: modules of a package
                todo += [base / f"{name.strip()}.py" for name in names.split(",")]
    return sorted(seen)


def _numba_cache_dir() -> None:
    if "NUMBA_CACHE_DIR" in os.environ:
        return
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in _compiled_sources(here):
        digest.update(path.relative_to(here).as_posix().encode())
        digest.update(path.read_bytes())
    os.environ["NUMBA_CACHE_DIR"] = str(Path.home() / ".cache" / "teleop-lab" / "numba" / digest.hexdigest()[:16])
    os.environ.setdefault("NUMBA_CACHE_LOCATOR_CLASSES", _LOCATORS)


_numba_cache_dir()
