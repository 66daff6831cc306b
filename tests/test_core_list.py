"""tests/core.txt, the core tests that .ci/run runs on Python 3.10 and 3.13 against the wheel.

There the environment holds replaybuf's own dependencies, pytest and Hypothesis only, so a
listed file must import nothing else when pytest collects it, directly or through a tests/
helper (``_*.py``). The run itself is the final word; this catches it before the run.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
# What the core environments hold: the wheel's dependencies and the two test tools.
INSTALLED = {"replaybuf", "numpy", "numba", "h5py", "pytest", "_pytest", "hypothesis"}
# Parts of replaybuf that import an optional extra when imported.
NEEDS_AN_EXTRA = ("replaybuf.ray", "replaybuf.tianshou", "replaybuf.sb3", "replaybuf.integrations")


def core_files() -> list[str]:
    lines = (line.split("#", 1)[0].strip() for line in (HERE / "core.txt").read_text().splitlines())
    return [line for line in lines if line]


def module_level_imports(path: Path) -> set[str]:
    """The modules ``path`` imports when it is imported (not those inside functions)."""
    found: set[str] = set()
    body = list(ast.parse(path.read_text(encoding="utf-8")).body)
    while body:
        node = body.pop(0)
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module)
        elif isinstance(node, ast.If | ast.Try):  # e.g. a guarded import at module level
            body.extend(node.body)
            body.extend(getattr(node, "orelse", []))
            for handler in getattr(node, "handlers", []):
                body.extend(handler.body)
    return found


def not_installed(path: Path, seen: set[Path]) -> list[str]:
    """Modules ``path`` and the helpers it imports need beyond the core environment."""
    seen.add(path)
    missing = []
    for name in sorted(module_level_imports(path)):
        root = name.split(".")[0]
        helper = HERE / f"{root}.py"
        if root.startswith("_") and helper.is_file():
            if helper not in seen:
                missing += not_installed(helper, seen)
        elif name.startswith(NEEDS_AN_EXTRA) or (
            root not in INSTALLED and root not in sys.stdlib_module_names
        ):
            missing.append(f"{path.name}: {name}")
    return missing


def test_the_core_list_names_test_files_once() -> None:
    files = core_files()
    assert files and len(files) == len(set(files))
    for name in files:
        assert name.startswith("test_") and name.endswith(".py"), name
        assert (HERE / name).is_file(), f"tests/core.txt names {name}, which does not exist"


def test_core_files_import_no_optional_extra() -> None:
    missing = [m for name in core_files() for m in not_installed(HERE / name, set())]
    assert not missing, "core tests importing what the core environments lack:\n" + "\n".join(
        missing
    )


def test_the_check_sees_an_extra_through_a_helper() -> None:
    # _tianshou_dqn.py imports torch and tianshou at module level; _state.py nothing extra.
    assert any("torch" in m for m in not_installed(HERE / "_tianshou_dqn.py", set()))
    assert not_installed(HERE / "_state.py", set()) == []
