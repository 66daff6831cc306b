"""The cross-process lock of a file-backed buffer: a thread lock plus an ``flock``."""

from __future__ import annotations

import contextlib
import fcntl
import os
import threading
import weakref
from collections.abc import Callable

import numpy as np

from replaybuf.core import robustmutex
from replaybuf.core.dirfiles import open_own

__all__ = ["MutexLock", "ProcessLock"]


class _Fd:
    """A descriptor that a finalizer closes (the lock may be dropped without ``close``)."""

    __slots__ = ("fd",)

    def __init__(self, fd: int) -> None:
        self.fd = fd

    def close(self) -> None:
        fd, self.fd = self.fd, -1
        if fd >= 0:
            with contextlib.suppress(OSError):
                os.close(fd)


class _TwoLevelLock:
    """What both cross-process locks share: a ``threading.RLock`` for a process's threads,
    the process-wide part (:meth:`_let_go`) taken by the outermost holder only."""

    _rlock: threading.RLock
    _depth: int
    _pid: int
    on_acquire: Callable[[], None] | None

    def _process_handle(self) -> int:
        """What a compiled commit takes the process-wide part with (-1: closed)."""
        raise NotImplementedError

    def _let_go(self) -> None:
        raise NotImplementedError

    def hold_threads(self) -> int:
        """Take the thread lock only, for a compiled commit that takes the process-wide
        part itself (through the handle returned: a lock file descriptor or a mutex
        address). -1, with the thread lock let go again, when it cannot: this thread
        holds the lock already (the commit would wait for itself), the lock is closed,
        or the process forked since."""
        self._rlock.acquire()
        handle = self._process_handle()
        if self._depth or handle < 0 or self._pid != os.getpid():
            self._rlock.release()
            return -1
        return handle

    def release_threads(self) -> None:
        """Let go of the thread lock :meth:`hold_threads` took."""
        self._rlock.release()

    def _taken(self) -> None:
        """The outermost acquisition holds both parts: record it, run ``on_acquire`` (a
        raise there lets both go again)."""
        self._depth = 1
        if self.on_acquire is not None:
            try:
                self.on_acquire()
            except BaseException:
                self._depth = 0
                self._let_go()
                self._rlock.release()
                raise

    def release(self) -> None:
        self._depth -= 1
        if self._depth == 0:
            self._let_go()
        self._rlock.release()

    def release_all(self) -> None:
        """Let go of every acquisition the holding thread (the caller) has: for an error
        path, before :meth:`close` (a mutex left held by a process that then unmaps it
        is never taken over)."""
        while self._depth > 0:
            self.release()

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        raise NotImplementedError

    def __enter__(self) -> bool:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


class ProcessLock(_TwoLevelLock):
    """A re-entrant lock across the threads of a process and across processes.

    Threads of one process take a ``threading.RLock``; the outermost holder in
    a process also takes an exclusive ``flock`` on the directory's ``lock``
    file, which the kernel drops when the process dies, ``kill -9`` included.
    ``on_acquire`` runs after every outermost acquisition (the buffer checks
    there whether the previous holder died half-way, and whether the
    manifest moved). A forked child opens the lock file again
    (a descriptor shared with the parent would share its lock). A lock
    dropped without :meth:`close` closes its file when it is collected.
    """

    #: What :meth:`hold_threads` returns names a lock file descriptor (the commit ``flock``s it).
    kind = 0

    def __init__(self, path: str, on_acquire: Callable[[], None] | None = None) -> None:
        self._path = path
        self._rlock = threading.RLock()
        self._depth = 0
        self._file = _Fd(open_own(path, "the lock file", create=True))
        self._fd = self._file.fd
        self._closer = weakref.finalize(self, self._file.close)
        self._pid = os.getpid()
        self.on_acquire = on_acquire
        _LOCKS.add(self)

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        if self._fd < 0:
            raise ValueError(f"this buffer was closed ({os.path.dirname(self._path)})")
        if not self._rlock.acquire(blocking, timeout):
            return False
        if self._depth == 0:
            try:
                if self._pid != os.getpid():
                    self.after_fork()
                fcntl.flock(self._fd, fcntl.LOCK_EX)
            except BaseException:
                self._rlock.release()
                raise
            self._taken()
        else:
            self._depth += 1
        return True

    def _process_handle(self) -> int:
        return self._fd

    def _let_go(self) -> None:
        fcntl.flock(self._fd, fcntl.LOCK_UN)

    def after_fork(self) -> None:
        """In a forked child: a fresh thread lock and a lock file descriptor of its own."""
        self._rlock = threading.RLock()
        self._depth = 0
        if self._fd < 0:
            return  # closed in the parent
        self._file.close()
        self._fd = -1  # closed, should the lock file be refused now
        self._file.fd = self._fd = open_own(self._path, "the lock file", create=True)
        self._pid = os.getpid()

    def close(self) -> None:
        """Close the lock file (the lock must not be held)."""
        _LOCKS.discard(self)
        self._closer()
        self._fd = -1


class MutexLock(_TwoLevelLock):
    """The cross-process lock of a shared-memory buffer: a thread lock plus a robust mutex
    in the buffer's memory (:mod:`replaybuf.core.robustmutex`).

    It behaves as :class:`ProcessLock` (re-entrant across a process's threads,
    ``on_acquire`` after every outermost acquisition, a dead holder's lock taken
    over, ``kill -9`` included) at a fraction of the cost: no system call
    unless another process holds it.
    """

    #: What :meth:`hold_threads` returns is the mutex's address.
    kind = 1

    def __init__(
        self, memory: np.ndarray, root: str, on_acquire: Callable[[], None] | None = None
    ) -> None:
        self._memory: np.ndarray | None = memory
        self._address = int(memory.ctypes.data)
        self._root = root
        _HANDLES[root] = _HANDLES.get(root, 0) + 1
        self._forget = weakref.finalize(self, _drop_handle, root)  # close() or collection
        self._rlock = threading.RLock()
        self._depth = 0
        self._pid = os.getpid()
        self.on_acquire = on_acquire
        _LOCKS.add(self)

    def _mutex(self) -> np.ndarray:
        memory = self._memory
        if memory is None:
            raise ValueError("this buffer was closed")
        return memory

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        memory = self._mutex()
        if not self._rlock.acquire(blocking, timeout):
            return False
        if self._depth == 0:
            try:
                robustmutex.lock(memory)  # a dead holder's: the journal tells what it left
            except robustmutex.HeldByThisThread:
                if _HANDLES.get(self._root, 0) > 1:
                    self._rlock.release()
                    raise RuntimeError(
                        f"this thread holds the lock of the buffer in {self._root} through "
                        "another handle of it: one thread must not nest two handles' calls"
                    ) from None
                # This handle's own acquisition went unrecorded: an exception (a signal
                # handler's SystemExit) came between the mutex call and the bookkeeping
                # of an earlier acquire or release. The thread holds it: go on.
            except BaseException:
                robustmutex.let_go_if_held(memory)
                self._rlock.release()
                raise
            self._taken()
        else:
            self._depth += 1
        return True

    def _process_handle(self) -> int:
        return -1 if self._memory is None else self._address

    def _let_go(self) -> None:
        robustmutex.unlock(self._mutex())

    def after_fork(self) -> None:
        """In a forked child: a fresh thread lock (the mutex is the same one, not held here:
        a fork while a thread holds it would leave the child waiting on the parent)."""
        self._rlock = threading.RLock()
        self._depth = 0
        self._pid = os.getpid()

    def close(self) -> None:
        """Stop using the mutex (it must not be held)."""
        _LOCKS.discard(self)
        self._forget()
        self._memory = None


_LOCKS: weakref.WeakSet[ProcessLock | MutexLock] = weakref.WeakSet()
# Open MutexLocks of this process per buffer directory (another handle's hold is not ours).
_HANDLES: dict[str, int] = {}


def _drop_handle(root: str) -> None:
    left = _HANDLES.get(root, 1) - 1
    if left > 0:
        _HANDLES[root] = left
    else:
        _HANDLES.pop(root, None)


def after_fork_in_child() -> None:
    for lock in list(_LOCKS):
        with contextlib.suppress(Exception):
            lock.after_fork()
