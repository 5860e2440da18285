"""The import graph: every module imports only from its own layer or the layers below, and no
import, lazy or under ``TYPE_CHECKING`` included, closes a cycle (docs/architecture.md)."""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("shared", "master_app", "slave_app", "netem", "web")
NAMESPACE = "teleop_lab"  # installed as teleop_lab.shared, teleop_lab.web, ... (pyproject.toml)
PACKAGES = (NAMESPACE, *(f"{NAMESPACE}.{f}" for f in FOLDERS))

# Lowest first, by folder-relative name (``shared.sites`` is ``teleop_lab.shared.sites``). A module
# belongs to the layer of its longest matching prefix.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("base", ("shared", "shared.constraints", "shared.seeds", "shared.robots", "shared.messages", "shared.codec",
              "shared.config")),
    ("blocks", ("shared.blocks",)),
    ("sites", ("shared.scenario", "shared.scenario_flags", "shared.factory", "shared.site_step", "shared.sites")),
    ("loop", ("shared.loop", "shared.results")),
    ("analysis", ("shared.analysis",)),
    ("records", ("shared.record",)),
    ("experiment", ("shared.experiment", "shared.dispatch", "shared.sweep", "shared.reproduce", "shared.compare")),
    ("transport", ("shared.transport",)),
    ("services", ("master_app", "slave_app", "netem", "web")),
    ("cli", ("shared.cli",)),
]


def modules() -> dict[str, Path]:
    """Every module of the distribution by its installed name."""
    out = {}
    for folder in FOLDERS:
        for path in (ROOT / folder).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join((NAMESPACE, *(parts[:-1] if parts[-1] == "__init__" else parts)))
            out[name] = path
    return out


def layer_of(module: str) -> int:
    module = module.removeprefix(NAMESPACE + ".")
    best, rank = -1, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, rank = len(p), i
    if rank < 0:
        raise AssertionError(f"{module}: in no layer of LAYERS")
    return rank


def imports_of(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """Every project module ``path`` imports anywhere in it (function bodies, ``TYPE_CHECKING``)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.add(mod)
            found |= {f"{mod}.{a.name}" for a in node.names}  # ``from pkg import module``
    out = set()
    for mod in found:
        while mod and mod not in known:
            mod = mod.rpartition(".")[0]
        # A package's (empty) ``__init__`` imported on the way to a module is not an edge.
        parent = known.get(mod) is not None and known[mod].name == "__init__.py" and name.startswith(mod + ".")
        if mod and mod != name and mod not in PACKAGES and not parent:
            out.add(mod)
    return out


def graph() -> dict[str, set[str]]:
    known = modules()
    return {name: imports_of(name, path, known) for name, path in known.items()}


def upward(g: dict[str, set[str]]) -> list[str]:
    return [f"{a} ({LAYERS[layer_of(a)][0]}) imports {b} ({LAYERS[layer_of(b)][0]})"
            for a, deps in sorted(g.items()) for b in sorted(deps) if layer_of(b) > layer_of(a)]


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_every_module_has_a_layer() -> None:
    for name in modules():
        layer_of(name)


def test_no_module_imports_from_a_layer_above_its_own() -> None:
    assert upward(graph()) == []


def test_no_import_cycle() -> None:
    assert cycles(graph()) == []


def test_nothing_imports_a_folder_by_its_bare_name() -> None:
    """``import shared`` would load the same files a second time, as other modules (from a checkout)."""
    bare = re.compile(rf"^\s*(from|import) ({'|'.join(FOLDERS)})\b", re.M)
    files = [*modules().values(), *(p for d in ("tests", "bench", "fuzz") for p in (ROOT / d).rglob("*.py"))]
    hits = [f"{p.relative_to(ROOT)}: {m.group(0).strip()}" for p in files for m in bare.finditer(p.read_text())]
    assert hits == []


@pytest.mark.parametrize("edge", [("shared.blocks.observer", "shared.sites"), ("shared.sites", "web.app")])
def test_the_check_sees_an_upward_import(edge: tuple[str, str]) -> None:
    edge = (f"{NAMESPACE}.{edge[0]}", f"{NAMESPACE}.{edge[1]}")
    g = graph()
    g[edge[0]] = g[edge[0]] | {edge[1]}
    assert any(line.startswith(f"{edge[0]} (") and f"imports {edge[1]} (" in line for line in upward(g))


def test_the_check_sees_a_cycle_within_a_layer() -> None:
    g = graph()
    factory, sites = f"{NAMESPACE}.shared.factory", f"{NAMESPACE}.shared.sites"
    g[factory] = g[factory] | {sites}
    assert [factory, sites] in cycles(g)


def test_the_compile_cache_key_covers_what_compiled_code_imports() -> None:
    """The numba cache folder is named by a hash of the compiled modules and what they import
    (shared/__init__.py): that set must be the import graph's closure, or an edit to a block could
    load stale compiled code."""
    import teleop_lab.shared as shared

    g, known = graph(), modules()
    here = ROOT / "shared"
    start = [n for n, p in known.items() if p.parent == here / "blocks" or p == here / "site_step.py"]
    closure, todo = set(), list(start)
    while todo:
        name = todo.pop()
        if name not in closure:
            closure.add(name)
            todo += sorted(g[name])
    hashed = {p.resolve() for p in shared._compiled_sources(Path(shared.__file__).resolve().parent)}
    assert {known[n].resolve() for n in closure} <= hashed, "modules compiled code imports, missing from the key"
    assert here / "scenario.py" not in hashed and here / "cli" / "demo.py" not in hashed


def test_a_copy_of_the_sources_elsewhere_loads_the_compiled_steps(tmp_path: Path) -> None:
    """The compiled code is filed by the package-relative folder of its source, so a second checkout
    of the same sources (a fresh clone, a worktree) loads it; a file outside the package is left to
    numba's own locators. (A changed source gets another cache folder: the test above.)"""
    from teleop_lab.shared import numba_cache, site_step
    from teleop_lab.shared.loop import warm_up

    here = ROOT / "shared"
    other = tmp_path / "clone" / "teleop_lab" / "shared"
    assert numba_cache.package_subpath(here / "site_step.py") == "tree"
    assert numba_cache.package_subpath(here / "blocks" / "ismc.py") == str(Path("tree", "blocks"))
    assert numba_cache.package_subpath(other / "blocks" / "ismc.py", root=other) == str(Path("tree", "blocks"))
    assert numba_cache.package_subpath(tmp_path / "elsewhere.py") is None
    warm_up()  # compiled (or loaded) here
    assert type(site_step.master_tick._cache._impl._locator).__name__ == "PackageTreeLocator"
    shutil.copytree(here, other, ignore=shutil.ignore_patterns("__pycache__"))
    code = ("import teleop_lab.shared.site_step as s; from teleop_lab.shared.loop import warm_up; "
            "print(s.__file__, warm_up()[1])")
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "clone")}
    env.pop("NUMBA_CACHE_DIR", None), env.pop("NUMBA_CACHE_LOCATOR_CLASSES", None)  # chosen by the copy itself
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == [str(other / "site_step.py"), "False"], out.stdout  # loaded, not compiled


def test_loading_the_compiled_steps_leaves_scipy_linalg_unimported(tmp_path: Path) -> None:
    """Numba's probe for SciPy's BLAS is skipped (shared/blocks/__init__.py): a site's compiled steps
    load and run without ``scipy.linalg``, which SciPy is installed beside (yourdfpy needs it) but
    no compiled step calls; a later import of it still works."""
    import scipy  # noqa: F401  # installed: otherwise the check below could not fail

    code = ("import sys; from teleop_lab.shared.loop import warm_up; warm_up(); "
            "print('scipy.linalg' in sys.modules); import scipy.linalg; print(scipy.linalg.norm([3.0, 4.0]))")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["False", "5.0"], out.stdout
