"""A griffe extension for the API site: Sphinx roles in docstrings become links or code.

replaybuf's docstrings are NumPy-style and cross-reference with Sphinx roles
(``:class:`~replaybuf.ReplayBuffer```, ``:meth:`sample```), which read well in
``help()`` and in editors; mkdocstrings shows them raw. Before mkdocstrings
parses a docstring, this rewrites each role:

- to an optional autoref (``<autoref optional identifier=...>``), which
  mkdocs-autorefs turns into a link when the target is rendered on some page
  and into plain code when it is not;
- to plain code when the target is not a name griffe knows (``IndexError``).

Targets resolve as Sphinx resolves them: absolute paths, names relative to the
object, its class, its module and its packages (``:meth:`get``` in a class),
``.module`` relative to the package; ``~`` shows the last component, ``!``
suppresses the link, ``title <target>`` gives a title. Functions and methods
show ``()``, as Sphinx's default does. ``mkdocs.yml`` loads this file
(``extensions:`` of the python handler); ``tests/test_docs.py`` checks that no
role reaches the built site.
"""

from __future__ import annotations

import html
import re
from collections.abc import Iterator
from functools import partial
from typing import Any

from griffe import AliasResolutionError, CyclicAliasError, Extension, GriffeLoader, Module, Object

# The roles of Sphinx's Python domain, optionally with the ``py:`` prefix.
ROLE = re.compile(
    r":(?:py:)?(?P<role>class|meth|func|mod|attr|data|exc|obj|const):`(?P<text>[^`]+)`"
)
_EXPLICIT = re.compile(r"^(?P<title>.*?)\s*<(?P<target>[^<>]+)>$", re.S)
# reST's "text::" before an indented literal block (Markdown already makes the
# block code): the colons become one, as Sphinx prints it.
LITERAL_INTRO = re.compile(r"^(?P<line>(?!\s*(?:>>>|\.\.\.)).*?\S)::\n(?=[ \t]*\n)", re.M)


class SphinxRoles(Extension):
    """Rewrite the Sphinx roles of every docstring of a package once it is loaded."""

    def on_package(self, *, pkg: Module, loader: GriffeLoader, **kwargs: Any) -> None:
        for obj in _objects(pkg):
            docstring = obj.docstring
            if docstring is not None and ":" in docstring.value:
                text = ROLE.sub(partial(_render, obj=obj, loader=loader), docstring.value)
                docstring.value = LITERAL_INTRO.sub(r"\g<line>:\n", text)


def _objects(root: Object) -> Iterator[Object]:
    """``root`` and every object defined under it (re-exports are their targets' business)."""
    stack = [root]
    while stack:
        obj = stack.pop()
        yield obj
        stack.extend(m for m in obj.members.values() if isinstance(m, Object))


def _render(match: re.Match[str], obj: Object, loader: GriffeLoader) -> str:
    role, text = match["role"], match["text"].strip()
    explicit = _EXPLICIT.match(text)
    if explicit:
        title, target, link = explicit["title"], explicit["target"].strip(), True
    else:
        link = not text.startswith("!")
        target = text.lstrip("!~")
        title = target.rsplit(".", 1)[-1] if text.startswith("~") else target
    if role in ("meth", "func") and not title.endswith(")"):
        title += "()"
    identifier = _resolve(target.removesuffix("()"), obj, loader) if link else None
    if title.startswith("."):  # a relative name reads better resolved
        title = identifier or title.lstrip(".")
    code = f"<code>{html.escape(title)}</code>"
    if identifier is None:
        return code
    return f'<autoref optional identifier="{html.escape(identifier)}">{code}</autoref>'


def _resolve(target: str, obj: Object, loader: GriffeLoader) -> str | None:
    """The canonical path ``target`` names from within ``obj``, or None if griffe has none."""
    if target.startswith("."):  # relative to the package, as in ``:mod:`._tree```
        package = obj.module if obj.module.is_package else obj.module.parent
        candidates = [f"{package.path}{target}"] if package is not None else []
    else:
        candidates = []
        scope: Object | None = obj
        while scope is not None:
            candidates.append(f"{scope.path}.{target}")
            scope = scope.parent
        candidates.append(target)
    for path in candidates:
        try:
            found = loader.modules_collection[path]
        except (KeyError, AliasResolutionError, CyclicAliasError):
            continue
        try:
            return str(found.canonical_path)
        except (AliasResolutionError, CyclicAliasError):
            return path
    return None
