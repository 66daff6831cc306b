"""The documentation: every public name has an example that runs, an API page, and the site builds.

The public names are those of ``replaybuf.__all__``, ``replaybuf.sampling.__all__``
and the integration modules' ``__all__`` (``replaybuf.sb3``, ``replaybuf.tianshou``);
a name added later is covered without touching this file.
"""

from __future__ import annotations

import doctest
import importlib
import importlib.util
import inspect
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import replaybuf

ROOT = Path(__file__).resolve().parents[1]
API_PAGES = ROOT / "docs" / "api"
PUBLIC_MODULES = (
    "replaybuf",
    "replaybuf.sampling",
    "replaybuf.sb3",
    "replaybuf.tianshou",
    "replaybuf.ray",
)
# Examples that need an optional dependency run only where it is installed.
NEEDS = {"replaybuf.io.minari": "minari", "replaybuf.collector": "gymnasium"}


def _module(name: str) -> Any:
    """The public module, or a skip when it does not exist yet or its extra is missing."""
    if importlib.util.find_spec(name) is None:
        pytest.skip(f"{name} does not exist (yet)")
    try:
        return importlib.import_module(name)
    except ImportError as err:
        pytest.skip(f"{name} needs an extra that is not installed: {err}")


def _public(module: Any) -> Iterator[tuple[str, Any]]:
    """``(qualified name, object)`` of each documented public name (classes and functions)."""
    for name in module.__all__:
        obj = getattr(module, name)
        # Plain values (``__version__``) carry no docstring of their own.
        if inspect.isclass(obj) or inspect.isfunction(obj):
            yield f"{module.__name__}.{name}", obj


def _examples(doc: str) -> str | None:
    """The text of a numpy-style Examples section, or None."""
    match = re.search(
        r"^\s*Examples\n\s*-{8,}\n(.*?)(?=^\s*\w[\w ]*\n\s*-{3,}\n|\Z)", doc, re.M | re.S
    )
    return match.group(1) if match else None


@pytest.mark.parametrize("module_name", PUBLIC_MODULES)
def test_every_public_name_has_an_example(module_name: str) -> None:
    module = _module(module_name)
    missing = []
    for qualname, obj in _public(module):
        doc = obj.__doc__  # its own docstring, not one inherited from a base class
        if not doc or not doc.strip():
            missing.append(f"{qualname}: no docstring")
            continue
        section = _examples(doc)
        if section is None:
            missing.append(f"{qualname}: the docstring has no 'Examples' section")
        elif ">>>" not in section:
            missing.append(f"{qualname}: the 'Examples' section has no '>>>' example")
    assert not missing, "public names without an example:\n" + "\n".join(missing)


def _globs(obj: Any, module: Any) -> dict[str, Any]:
    """What an example may use unimported: its module's names (as ``--doctest-modules``
    gives them), replaybuf's and the public module's public names, and ``np``."""
    globs = dict(vars(sys.modules[obj.__module__]))
    globs.update({n: getattr(replaybuf, n) for n in replaybuf.__all__})
    globs.update({n: getattr(module, n) for n in module.__all__})
    globs["np"] = np
    return globs


@pytest.mark.parametrize("module_name", PUBLIC_MODULES)
def test_examples_run(module_name: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    module = _module(module_name)
    monkeypatch.chdir(tmp_path)  # examples that write files write them here
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    finder = doctest.DocTestFinder()
    flags = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
    failures: list[str] = []
    ran = 0
    for qualname, obj in _public(module):
        need = NEEDS.get(obj.__module__)
        if need is not None and importlib.util.find_spec(need) is None:
            continue
        for test in finder.find(obj, qualname, globs=_globs(obj, module)):
            out: list[str] = []
            runner = doctest.DocTestRunner(optionflags=flags)
            result = runner.run(test, out=out.append)
            ran += result.attempted
            if result.failed:
                failures.append("".join(out))
    assert ran, f"no example ran for {module_name}"
    assert not failures, "examples that do not hold:\n" + "\n".join(failures)


def _documented() -> set[int]:
    """Ids of the objects the API pages render (their ``::: dotted.path`` lines)."""
    ids = set()
    for page in API_PAGES.glob("*.md"):
        for path in re.findall(r"^::: ([\w.]+)", page.read_text(encoding="utf-8"), re.M):
            parts = path.split(".")
            for cut in range(len(parts), 0, -1):
                try:
                    obj: Any = importlib.import_module(".".join(parts[:cut]))
                except ImportError:
                    continue
                for attr in parts[cut:]:
                    obj = getattr(obj, attr)
                ids.add(id(obj))
                break
    return ids


@pytest.mark.parametrize("module_name", PUBLIC_MODULES)
def test_api_pages_cover_every_public_name(module_name: str) -> None:
    module = _module(module_name)
    documented = _documented()
    missing = [q for q, obj in _public(module) if id(obj) not in documented]
    assert not missing, (
        "public names without an API page entry (add '::: <defining module>.<name>' to a "
        "page in docs/api/):\n" + "\n".join(missing)
    )


def test_site_builds_without_warnings(tmp_path: Path) -> None:
    for package in ("mkdocs", "mkdocstrings", "mkdocstrings_handlers.python"):
        if importlib.util.find_spec(package.split(".")[0]) is None:
            pytest.skip(f"the docs extra is not installed ({package} is missing)")
    site = tmp_path / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
         "-d", str(site)],
        cwd=ROOT, capture_output=True, text=True, timeout=180,
        env=dict(os.environ, PYTHONPATH=str(ROOT / "src")),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    pages = ["index.html", "api/buffers/index.html"]
    pages += [f"{name}/index.html" for name in ("migration", "file-format", "concurrency")]
    for page in pages:
        assert (site / page).is_file(), page
    tour = (site / "index.html").read_text(encoding="utf-8")
    assert "Frame stacking without storing frames twice" in tour  # the README's tour, included
    assert "--8&lt;--" not in tour and "--8<--" not in tour
    buffers = (site / "api" / "buffers" / "index.html").read_text(encoding="utf-8")
    assert 'id="replaybuf.buffer.presets.ReplayBuffer"' in buffers
    # The methods a sampler adds to its buffer are documented with the buffers.
    for method in ("update_weight", "set_beta", "init_weight", "get_weight"):
        assert f'id="replaybuf.sampling.prioritized.PrioritizedSampler.{method}"' in buffers
    # Sphinx roles become links, relative ones included (":meth:`get`" in a method of
    # ComposedReplayBuffer), or code; none is shown raw on any page.
    assert 'href="#replaybuf.buffer.composed.ComposedReplayBuffer.get"><code>get()</code></a>' in (
        buffers
    )
    raw = []
    for page in sorted(site.rglob("*.html")):
        text = page.read_text(encoding="utf-8")
        raw += [f"{page.relative_to(site)}: ...{text[m.start() : m.end() + 40]}"
                for m in RAW_ROLE.finditer(text)]  # fmt: skip
        raw += [f"{page.relative_to(site)}: a reST '::' before a literal block"
                for _ in re.finditer(r"\S::</p>", text)]  # fmt: skip
    assert not raw, "Sphinx markup shown raw on the site:\n" + "\n".join(raw)


# -- what the API site renders -----------------------------------------------------------------

# A role as Markdown renders it (":class:<code>X</code>") or left untouched.
RAW_ROLE = re.compile(r":(?:py:)?(?:class|meth|func|mod|attr|data|exc|obj|const):(?:<code>|`)")
SECTION = re.compile(r"^(?P<indent>[ \t]*)(?P<name>[A-Z][\w ]*)\n(?P=indent)-{3,}\n", re.M)
GROUPED = ("Parameters", "Other Parameters", "Attributes")


def _rendered_objects() -> Iterator[tuple[str, Any]]:
    """``(path, object)`` of what the API pages show: each ``:::`` target and, for a
    class, the methods defined in it."""
    for page in sorted(API_PAGES.glob("*.md")):
        for path in re.findall(r"^::: ([\w.]+)", page.read_text(encoding="utf-8"), re.M):
            module_name, _, attr = path.rpartition(".")
            try:
                owner: Any = importlib.import_module(path)
            except ImportError:
                try:
                    owner = getattr(importlib.import_module(module_name), attr)
                except ImportError:
                    continue  # an optional extra: its page is checked where it is installed
                except AttributeError:  # a method: Class.method
                    cls_module, _, cls_name = module_name.rpartition(".")
                    owner = getattr(getattr(importlib.import_module(cls_module), cls_name), attr)
            yield path, owner
            if inspect.isclass(owner):
                for name, member in vars(owner).items():
                    if not name.startswith("_") and inspect.isfunction(member):
                        yield f"{path}.{name}", member


def _items(doc: str) -> Iterator[tuple[str, list[str], str | None]]:
    """``(section, names, type or None)`` of each item header of the numpy sections
    in ``GROUPED``."""
    doc = inspect.cleandoc(doc)
    heads = list(SECTION.finditer(doc))
    for k, head in enumerate(heads):
        if head["name"] not in GROUPED:
            continue
        body = doc[head.end() : heads[k + 1].start() if k + 1 < len(heads) else len(doc)]
        for line in body.splitlines():
            if not line or line[0].isspace():
                continue  # a description line, or a blank one
            names, _, kind = line.partition(" : ") if " : " in line else line.partition(":")
            yield head["name"], [n.strip() for n in names.split(",")], kind.strip() or None


def _signature_facts(obj: Any, section: str) -> dict[str, tuple[str, str]]:
    """``name -> (annotation, default)`` as griffe reads them for ``section`` of ``obj``."""
    if section == "Attributes":
        hints = inspect.get_annotations(obj) if inspect.isclass(obj) else {}
        fields = getattr(obj, "__dataclass_fields__", {})
        return {
            n: (str(a), repr(getattr(fields.get(n), "default", None))) for n, a in hints.items()
        }
    try:
        sig = inspect.signature(obj.__init__ if inspect.isclass(obj) else obj)
    except (TypeError, ValueError):
        return {}
    return {n: (str(p.annotation), repr(p.default)) for n, p in sig.parameters.items()}


def test_grouped_parameters_are_typed_right_on_the_api_site() -> None:
    # griffe gives every name of a parameter group such as "a, b:" the annotation and
    # default of the first one in the signature, so the site shows b's wrongly; an
    # attribute group it reads as one name, with no type.
    wrong = []
    for path, obj in _rendered_objects():
        doc = inspect.getdoc(obj) if inspect.isclass(obj) else obj.__doc__
        for section, names, kind in _items(doc or ""):
            if len(names) < 2:
                continue
            facts = _signature_facts(obj, section)
            known = [facts[n] for n in names if n in facts]
            annotations = {a for a, _ in known} if kind is None else set()
            defaults = {d for _, d in known}
            if section == "Attributes" or len(annotations) > 1 or len(defaults) > 1:
                wrong.append(f"{path} ({section}): {', '.join(names)}")
    assert not wrong, (
        "grouped names the site would show with wrong or no types (give each its own "
        "entry):\n" + "\n".join(wrong)
    )
