"""Deferred imports, so that ``import replaybuf`` stays cheap."""

from __future__ import annotations

from types import ModuleType

_kernels: ModuleType | None = None


def kernels() -> ModuleType:
    """The numba kernels module, imported (and its kernels compiled or loaded) on first use."""
    global _kernels
    if _kernels is None:
        from replaybuf import _kernels as module

        _kernels = module
    return _kernels
