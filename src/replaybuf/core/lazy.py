"""Deferred imports of the compiled kernels, so that ``import replaybuf`` stays cheap.

Importing a kernel module imports numba and loads (or compiles) its kernels;
that happens on the first call that needs one.
"""

from __future__ import annotations

import importlib
from types import ModuleType

_loaded: dict[str, ModuleType] = {}


def imported(name: str) -> ModuleType:
    """Module ``name`` (a full dotted name), imported on the first call only.

    For the kernel modules of other layers (``replaybuf.sampling.prio_kernels``):
    the name is a string, so this module depends on none of them.
    """
    module = _loaded.get(name)
    if module is None:
        module = _loaded[name] = importlib.import_module(name)
    return module


def _module(name: str) -> ModuleType:
    module = imported(f"replaybuf.core.{name}")
    _loaded[name] = module  # the short key the accessors below look up first
    return module


def kernels() -> ModuleType:
    """:mod:`replaybuf.core.kernels`: navigation, stacks and the commit step."""
    module = _loaded.get("kernels")
    return module if module is not None else _module("kernels")


def tree_kernels() -> ModuleType:
    """:mod:`replaybuf.core.tree_kernels`: the sum/min tree."""
    module = _loaded.get("tree_kernels")
    return module if module is not None else _module("tree_kernels")


def mt_kernels() -> ModuleType:
    """:mod:`replaybuf.core.mt_kernels`: the MT19937 draws."""
    module = _loaded.get("mt_kernels")
    return module if module is not None else _module("mt_kernels")


def gather_kernels() -> ModuleType:
    """:mod:`replaybuf.core.gather_kernels`: fused frame-stack gathers."""
    module = _loaded.get("gather_kernels")
    return module if module is not None else _module("gather_kernels")
