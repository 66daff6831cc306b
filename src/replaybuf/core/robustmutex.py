"""A robust, process-shared POSIX mutex living in a shared buffer's memory.

An uncontended ``flock`` pair is two system calls (about 2-3 µs on a
virtual machine), more than half of what a whole compiled add costs; a
mutex in shared memory is one atomic instruction each way. It is
*robust*: when its holder dies (``kill -9`` included), the kernel marks it,
and the next taker gets ``EOWNERDEAD`` with the mutex held, marks it
consistent and goes on; what the dead holder left half-way is the undo
journal's business, as with ``flock``. It is *error-checking*: a thread
taking it twice gets ``EDEADLK`` instead of waiting for itself.

Only shared-memory buffers use it: their directory in ``/dev/shm`` never
outlives the last process that has it open (it is then swept), so no stale
mutex state can survive a reboot, which a memory-mapped directory on disk
could (those keep ``flock``). Where the C library has no robust mutexes
(:func:`available` is False) shared buffers keep ``flock`` too.
"""

from __future__ import annotations

import ctypes
import errno
import functools
from typing import Any

import numpy as np

__all__ = ["MUTEX_BYTES", "available", "functions", "init", "lock", "unlock"]

# pthread_mutex_t is 40 bytes on x86-64 glibc and 48 on aarch64: room for either.
MUTEX_BYTES = 64
_ATTR_BYTES = 64
_PROCESS_SHARED, _ROBUST, _ERRORCHECK = 1, 1, 2


@functools.cache
def _libc() -> Any:
    libc = ctypes.CDLL(None, use_errno=True)
    ptr, num = ctypes.c_void_p, ctypes.c_int
    signatures = {
        "pthread_mutex_init": [ptr, ptr],
        "pthread_mutex_lock": [ptr],
        "pthread_mutex_unlock": [ptr],
        "pthread_mutex_consistent": [ptr],
        "pthread_mutexattr_init": [ptr],
        "pthread_mutexattr_setpshared": [ptr, num],
        "pthread_mutexattr_setrobust": [ptr, num],
        "pthread_mutexattr_settype": [ptr, num],
        "pthread_mutexattr_destroy": [ptr],
    }
    for name, argtypes in signatures.items():
        fn = getattr(libc, name)
        fn.restype = ctypes.c_int
        fn.argtypes = argtypes
    return libc


@functools.cache
def available() -> bool:
    """Whether this C library has robust process-shared mutexes (glibc on Linux has)."""
    try:
        libc = _libc()
    except (OSError, AttributeError):
        return False
    attr = ctypes.create_string_buffer(_ATTR_BYTES)
    if libc.pthread_mutexattr_init(attr) != 0:
        return False
    try:
        return (
            libc.pthread_mutexattr_setpshared(attr, _PROCESS_SHARED) == 0
            and libc.pthread_mutexattr_setrobust(attr, _ROBUST) == 0
            and libc.pthread_mutexattr_settype(attr, _ERRORCHECK) == 0
        )
    finally:
        libc.pthread_mutexattr_destroy(attr)


def init(memory: np.ndarray) -> None:
    """Make a fresh robust, process-shared, error-checking mutex in ``memory`` (uint8,
    :data:`MUTEX_BYTES`), which no process may be using."""
    if memory.dtype != np.uint8 or memory.shape != (MUTEX_BYTES,):
        raise ValueError(f"a mutex needs {MUTEX_BYTES} bytes of uint8 memory")
    libc = _libc()
    attr = ctypes.create_string_buffer(_ATTR_BYTES)
    _check(libc.pthread_mutexattr_init(attr), "pthread_mutexattr_init")
    try:
        _check(libc.pthread_mutexattr_setpshared(attr, _PROCESS_SHARED), "setpshared")
        _check(libc.pthread_mutexattr_setrobust(attr, _ROBUST), "setrobust")
        _check(libc.pthread_mutexattr_settype(attr, _ERRORCHECK), "settype")
        memory[...] = 0
        _check(libc.pthread_mutex_init(_address(memory), attr), "pthread_mutex_init")
    finally:
        libc.pthread_mutexattr_destroy(attr)


def lock(memory: np.ndarray) -> bool:
    """Take the mutex in ``memory`` (waiting); True if its previous holder had died
    holding it (it is made consistent: the caller recovers what that holder left)."""
    libc = _libc()
    address = _address(memory)
    status = libc.pthread_mutex_lock(address)
    if status == errno.EOWNERDEAD:
        _check(libc.pthread_mutex_consistent(address), "pthread_mutex_consistent")
        return True
    _check(status, "pthread_mutex_lock")
    return False


def unlock(memory: np.ndarray) -> None:
    """Let go of the mutex in ``memory`` (held by this thread)."""
    _check(_libc().pthread_mutex_unlock(_address(memory)), "pthread_mutex_unlock")


def functions() -> tuple[int, int, int, int]:
    """For the compiled commit: the addresses of ``pthread_mutex_lock``, ``_unlock`` and
    ``_consistent``, and ``EOWNERDEAD``."""
    libc = _libc()

    def at(fn: Any) -> int:
        return int(ctypes.cast(fn, ctypes.c_void_p).value or 0)

    return (
        at(libc.pthread_mutex_lock),
        at(libc.pthread_mutex_unlock),
        at(libc.pthread_mutex_consistent),
        errno.EOWNERDEAD,
    )


def _address(memory: np.ndarray) -> int:
    return int(memory.ctypes.data)


def _check(status: int, what: str) -> None:
    if status != 0:
        raise OSError(status, f"{what}: {errno.errorcode.get(status, status)}")
