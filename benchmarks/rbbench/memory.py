"""How many bytes a buffer holds: traced NumPy allocations and a walk over its arrays."""

from __future__ import annotations

import gc
import tracemalloc
from collections.abc import Callable
from types import FunctionType, ModuleType
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")

_NUMPY_DOMAIN: int = int(getattr(np.lib, "tracemalloc_domain", 389047))


def traced_build(build: Callable[[], T]) -> tuple[T, int]:
    """Run ``build()`` under tracemalloc; return its result and the NumPy bytes still held.

    NumPy reports every array data allocation to tracemalloc (its own domain),
    so this counts the storage a NumPy-based library allocated while building
    and filling, whether or not the arrays are reachable from Python
    attributes (cpprb's are not). Temporaries freed before the end are not
    counted. Torch tensors are not seen.
    """
    gc.collect()
    tracemalloc.start()
    try:
        obj = build()
        gc.collect()
        snap = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    held = sum(t.size for t in snap.traces if t.domain == _NUMPY_DOMAIN)
    return obj, held


def walked_nbytes(obj: Any, max_depth: int = 8) -> int:
    """Sum ``nbytes`` of the distinct NumPy memory blocks reachable through ``obj``'s attributes.

    Follows instance ``__dict__``/``__slots__``, dicts, lists and tuples; counts
    each underlying base array once (views share their base).
    """
    seen_objs: set[int] = set()
    seen_bases: dict[int, int] = {}

    def visit(o: Any, depth: int) -> None:
        if depth > max_depth or id(o) in seen_objs:
            return
        if isinstance(o, (ModuleType, type, FunctionType, str, bytes, int, float, bool)):
            return
        seen_objs.add(id(o))
        if isinstance(o, np.ndarray):
            base = o
            while isinstance(base.base, np.ndarray):
                base = base.base
            seen_bases[id(base)] = base.nbytes
            return
        if isinstance(o, dict):
            for v in o.values():
                visit(v, depth + 1)
            return
        if isinstance(o, (list, tuple)):
            for v in o:
                visit(v, depth + 1)
            return
        d = getattr(o, "__dict__", None)
        if isinstance(d, dict):
            for v in d.values():
                visit(v, depth + 1)
        for slot in getattr(type(o), "__slots__", ()):
            if isinstance(slot, str) and hasattr(o, slot):
                visit(getattr(o, slot), depth + 1)

    visit(obj, 0)
    return sum(seen_bases.values())
