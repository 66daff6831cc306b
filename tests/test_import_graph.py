"""The package's module-level import graph: no cycles where we promised none, no heavy imports.

The graph is read from the source with :mod:`ast`, without importing anything.
An edge ``a -> b`` means module ``a`` imports ``b`` while it is being imported:
a module-level ``import``/``from ... import``, including those in class bodies
and ``try``/``if`` blocks, but not those inside functions (they run later) or
under ``if TYPE_CHECKING:`` (they never run).  ``from pkg import name`` is an
edge to ``pkg.name`` when that is a module, else to ``pkg``.  The parent
packages Python initializes first (``pkg`` for ``import pkg.mod``) are not
edges: counting them would make every package whose ``__init__`` imports its
own submodules look cyclic.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

import replaybuf

# Subpackages (or modules) whose import cycles fail the test: a cycle through
# any module named by one of these prefixes is an error.
CHECKED_PREFIXES = (
    "replaybuf.batch",
    "replaybuf.core",
    "replaybuf.sampling",
    "replaybuf.buffer",
    "replaybuf.io",
)

# Not resolved: the package under test may be a link farm.
PACKAGE_DIR = Path(replaybuf.__file__).parent
ROOT = "replaybuf"


def _module_names(pkg_dir: Path, root: str) -> dict[str, Path]:
    """Every module of the package: dotted name -> source file."""
    names: dict[str, Path] = {}
    for path in sorted(pkg_dir.rglob("*.py")):
        parts = path.relative_to(pkg_dir).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join((root, *parts))] = path
    return names


def _is_type_checking(test: ast.expr) -> bool:
    """``TYPE_CHECKING`` or ``typing.TYPE_CHECKING`` (or any ``x.TYPE_CHECKING``)."""
    if isinstance(test, ast.Name):
        return test.id == "TYPE_CHECKING"
    return isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"


def _runtime_imports(nodes: list[ast.stmt]) -> Iterator[ast.Import | ast.ImportFrom]:
    """The import statements that run when the module is imported."""
    for node in nodes:
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            continue  # runs when called, not on import
        elif isinstance(node, ast.If) and _is_type_checking(node.test):
            yield from _runtime_imports(node.orelse)
        else:
            # class bodies, if/try/with/for/while/match blocks: all run on import
            for field in ("body", "orelse", "finalbody", "handlers", "cases"):
                children = getattr(node, field, None)
                if not isinstance(children, list):
                    continue
                for child in children:
                    if isinstance(child, ast.ExceptHandler | ast.match_case):
                        yield from _runtime_imports(child.body)
                    elif isinstance(child, ast.stmt):
                        yield from _runtime_imports([child])


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module a ``from X import ...`` names (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    parts = module.split(".") if is_package else module.split(".")[:-1]
    base = parts[: len(parts) - (node.level - 1)]
    return ".".join([*base, node.module] if node.module else base)


def import_graph(pkg_dir: Path = PACKAGE_DIR, root: str = ROOT) -> dict[str, set[str]]:
    """Module -> the package's modules it imports at module level."""
    modules = _module_names(pkg_dir, root)
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        targets: set[str] = set()
        for node in _runtime_imports(tree.body):
            if isinstance(node, ast.Import):
                targets.update(alias.name for alias in node.names)
                continue
            source = _resolve(name, path.name == "__init__.py", node)
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                targets.add(sub if sub in modules else source)
        graph[name] = {t for t in targets if t in modules and t != name}
    return graph


def cyclic_components(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components that hold a cycle (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1 or v in graph.get(v, ()):
                components.append(component)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return components


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (``[a, b, ..., a]``) per strongly connected component that has one."""
    return [_cycle_in(graph, c) for c in cyclic_components(graph)]


def _cycle_in(graph: dict[str, set[str]], component: set[str]) -> list[str]:
    """A shortest cycle through the smallest name of a strongly connected component."""
    start = min(component)
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph.get(v, set()) & component):
                if w == start:
                    return [*paths[v], start]
                if w not in paths:
                    paths[w] = [*paths[v], w]
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"no cycle through {start} in {sorted(component)}")


def _checked(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


# -- the checks -----------------------------------------------------------------------------


@pytest.mark.parametrize("prefix", CHECKED_PREFIXES)
def test_no_import_cycle(prefix: str) -> None:
    graph = import_graph()
    assert any(_checked(m, prefix) for m in graph), f"no module named {prefix}*"
    bad = [c for c in cyclic_components(graph) if any(_checked(m, prefix) for m in c)]
    lines = [f"{' -> '.join(_cycle_in(graph, c))}  (all in the cycles: {sorted(c)})" for c in bad]
    assert not bad, "module-level import cycles:\n" + "\n".join(lines)


def test_batch_layers() -> None:
    """The graph the test sees is the real one: Batch sits on top of its helpers."""
    graph = import_graph()
    top = {"replaybuf.batch", "replaybuf.batch._batch"}
    helpers = ["replaybuf.batch._core", "replaybuf.batch._convert"]
    helpers += ["replaybuf.batch._ops", "replaybuf.batch._tree"]
    assert graph["replaybuf.batch._batch"] == set(helpers)
    assert graph["replaybuf.batch._core"] == set()
    for helper in helpers:
        assert not graph[helper] & top, f"{helper} imports {graph[helper] & top}"
    assert "replaybuf.batch" in graph["replaybuf"]


def test_graph_reader_and_cycle_finder(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from pkg.a import A\n")
    (pkg / "a.py").write_text(
        "from typing import TYPE_CHECKING\n"
        "from . import b\n"
        "if TYPE_CHECKING:\n"
        "    from pkg.c import C\n"
        "else:\n"
        "    import pkg.sub.d\n"
        "class A:\n"
        "    from .sub import d as _d\n"
        "def f():\n"
        "    from pkg import c\n"
    )
    (pkg / "b.py").write_text("try:\n    from .sub.d import x\nexcept ImportError:\n    pass\n")
    (pkg / "c.py").write_text("from pkg import A\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "d.py").write_text("from .. import b\nx = 1\n")
    graph = import_graph(pkg, "pkg")
    assert graph == {
        "pkg": {"pkg.a"},
        "pkg.a": {"pkg.b", "pkg.sub.d"},
        "pkg.b": {"pkg.sub.d"},
        "pkg.c": {"pkg"},
        "pkg.sub": set(),
        "pkg.sub.d": {"pkg.b"},
    }
    assert find_cycles(graph) == [["pkg.b", "pkg.sub.d", "pkg.b"]]
    assert find_cycles({"x": {"x"}}) == [["x", "x"]]
    assert find_cycles({"x": {"y"}, "y": set()}) == []


def test_import_does_not_import_heavy_dependencies() -> None:
    # gymnasium (with tqdm and matplotlib) is checked in test_collector.py;
    # test_segtree.py checks numba for replaybuf.segtree alone.
    src = str(PACKAGE_DIR.parent)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([src, os.environ.get("PYTHONPATH", "")]))
    code = (
        "import sys, replaybuf\n"
        "heavy = [m for m in ('numba', 'h5py', 'torch', 'ray') if m in sys.modules]\n"
        "assert not heavy, f'import replaybuf imported {heavy}'\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr


# The layers, lowest first: a module may import only its own layer and those below it.
# ``buffer`` is the one exception the faces need: the spec's save and load methods
# reach ``io`` inside functions (called later, never while importing).
LAYERS = ("batch", "core", "sampling", "buffer", "io")
# Top-level modules that belong to a layer.
_LAYER_OF_MODULE = {"replaybuf.errors": "batch", "replaybuf.limiter": "sampling"}


def _layer(module: str) -> int | None:
    if module in _LAYER_OF_MODULE:
        return LAYERS.index(_LAYER_OF_MODULE[module])
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else None


def _all_imports(tree: ast.Module) -> Iterator[tuple[ast.Import | ast.ImportFrom, bool]]:
    """Every import statement but those under ``if TYPE_CHECKING:``, with whether it runs
    on import (False: inside a function)."""

    def walk(nodes: list[ast.stmt], in_function: bool) -> Iterator[Any]:
        for node in nodes:
            if isinstance(node, ast.Import | ast.ImportFrom):
                yield node, not in_function
            elif isinstance(node, ast.If) and _is_type_checking(node.test):
                yield from walk(node.orelse, in_function)
            else:
                inner = in_function or isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
                for child in ast.iter_child_nodes(node):
                    if isinstance(child, ast.stmt):
                        yield from walk([child], inner)
                    elif isinstance(child, ast.ExceptHandler | ast.match_case):
                        yield from walk(child.body, inner)

    yield from walk(tree.body, False)


def layer_violations(pkg_dir: Path = PACKAGE_DIR, root: str = ROOT) -> list[str]:
    """``module -> target (line)`` for every import of a higher layer."""
    modules = _module_names(pkg_dir, root)
    bad = []
    for name, path in modules.items():
        own = _layer(name)
        if own is None:
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node, at_import in _all_imports(tree):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                targets = [_resolve(name, path.name == "__init__.py", node)]
            for target in targets:
                level = _layer(target) if target.startswith(root + ".") else None
                if level is None or level <= own:
                    continue
                if LAYERS[own] == "buffer" and LAYERS[level] == "io" and not at_import:
                    continue  # the faces' save/load methods
                bad.append(f"{name} -> {target} (line {node.lineno})")
    return bad


def test_each_layer_imports_only_the_layers_below() -> None:
    """core never reaches sampling, buffer or io; sampling never buffer or io; ..."""
    assert layer_violations() == []


def test_layer_check_finds_an_upward_import(tmp_path: Path) -> None:
    pkg = tmp_path / "replaybuf"
    for sub in ("core", "io"):
        (pkg / sub).mkdir(parents=True)
        (pkg / sub / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "io" / "files.py").write_text("X = 1\n")
    (pkg / "core" / "low.py").write_text("def f():\n    from replaybuf.io.files import X\n")
    assert layer_violations(pkg, "replaybuf") == [
        "replaybuf.core.low -> replaybuf.io.files (line 2)"
    ]
