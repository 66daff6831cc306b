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
    """Base class of every error that replaybuf defines.

    Examples
    --------
    >>> issubclass(BufferFileError, ReplayBufError)
    True
    """


class BufferFileError(ReplayBufError, ValueError):
    """A buffer file is missing, truncated, corrupt, of a foreign layout or a newer version.

    It is also a ``ValueError``, as the reference's loading errors are.

    Examples
    --------
    >>> with open("not-a-buffer.h5", "wb") as f:
    ...     _ = f.write(b"hello")
    >>> try:
    ...     ReplayBuffer.load_hdf5("not-a-buffer.h5")
    ... except BufferFileError as err:
    ...     print(type(err).__name__, isinstance(err, ValueError))
    BufferFileError True
    """


class BufferFileNotFoundError(BufferFileError, FileNotFoundError):
    """There is no file at the path given to ``load_hdf5``.

    Examples
    --------
    >>> try:
    ...     ReplayBuffer.load_hdf5("missing.h5")
    ... except FileNotFoundError as err:
    ...     print(isinstance(err, BufferFileNotFoundError))
    True
    """
