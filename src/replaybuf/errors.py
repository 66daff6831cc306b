"""The exceptions replaybuf raises where no builtin says it well enough.

Every class derives from a builtin as well, so ``except ValueError`` in user
code written for the reference implementation keeps working.
"""

from __future__ import annotations

__all__ = [
    "BufferFileError",
    "BufferFileNotFoundError",
    "ReplayBufError",
]


class ReplayBufError(Exception):
    """Base class of every error that replaybuf defines."""


class BufferFileError(ReplayBufError, ValueError):
    """A buffer file is missing, truncated, corrupt, of a foreign layout or a newer version."""


class BufferFileNotFoundError(BufferFileError, FileNotFoundError):
    """There is no file at the path given to ``load_hdf5``."""
