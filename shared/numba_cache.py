"""Where numba caches the compiled site steps: by what the sources are, not where they are.

Numba's own locator for ``NUMBA_CACHE_DIR`` files each module under a hash of its folder's absolute
path, so a second checkout, a git worktree or a fresh clone of the same sources compiles everything
again (about 45 s on a 2-core host) next to an identical cache. :mod:`teleop_lab.shared` already
names the cache folder by a hash of every source file the compiled code can be made of; inside it,
this locator files each module by its folder *inside the package* (``.``, ``blocks``). Numba still
checks each file's content hash (its source stamp) before it loads anything, so a changed file
recompiles; only the folder's absolute path no longer counts.

Numba imports this class by name (``NUMBA_CACHE_LOCATOR_CLASSES``, set by :mod:`teleop_lab.shared`
only when it chose the cache folder itself) the first time a cached function is compiled or loaded;
files outside the package fall through to numba's own locators.
"""

from __future__ import annotations

import os
from pathlib import Path

from numba.core import config
from numba.core.caching import UserProvidedCacheLocator

#: The package's source folder, whichever checkout or installation this is.
ROOT = Path(__file__).resolve().parent


def package_subpath(py_file: str | os.PathLike[str], root: Path = ROOT) -> str | None:
    """The cache sub-folder of a source file inside ``root`` (``tree/<its folder in the package>``),
    or None for a file outside it."""
    try:
        rel = Path(py_file).resolve().parent.relative_to(root)
    except ValueError:
        return None
    return str(Path("tree", *rel.parts))


class PackageTreeLocator(UserProvidedCacheLocator):
    """Numba's locator for ``NUMBA_CACHE_DIR``, with the package-relative folder of the source."""

    def __init__(self, py_func: object, py_file: str) -> None:
        super().__init__(py_func, py_file)
        sub = package_subpath(py_file)
        assert sub is not None  # from_function only makes one for files in the package
        self._cache_path = os.path.join(config.CACHE_DIR, sub)

    @classmethod
    def from_function(cls, py_func: object, py_file: str) -> PackageTreeLocator | None:
        if package_subpath(py_file) is None:
            return None
        return super().from_function(py_func, py_file)
