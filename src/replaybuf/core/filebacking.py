"""Backings whose arrays are files mapped into memory: a directory on disk, or in ``/dev/shm``.

One :class:`FileBacking` is a directory (its names: :mod:`replaybuf.core.dirfiles`):

- ``replaybuf.json``, the manifest: format and version, every array's name,
  file, dtype and shape in allocation order, ``meta`` (what the buffer
  needs besides arrays: its configuration, the column tree) and a CRC-32
  of all that. It is replaced atomically whenever it changes (an array
  allocated, the meta changed); changes that belong together (a journal
  grown, a reward shape with its wider returns) are one replacement
  (:meth:`FileBacking.changes`).
- ``a<N>.bin``: one raw array each (C order, no header, no pickles), mapped
  with ``mmap`` and seen as plain NumPy arrays.
- ``lock`` (the cross-process lock of :class:`ProcessLock`) and ``handles``
  (each attached backing holds a shared ``flock`` on it while it lives).

``kind="memmap"`` is a directory the user names; it outlives the process and
:meth:`replaybuf.ReplayBuffer.open` reopens it. ``kind="shared"`` is a fresh
directory under ``/dev/shm``: its handle is passed to other processes, and
the last handle to close (or be collected, or the last process to exit,
even by ``kill -9``: the kernel drops its ``flock``) deletes what the buffer
made there.

A process killed at any instruction leaves a directory that opens: a new
array's file is named by the manifest only once it is whole, the file of a
replaced array is unlinked only after the manifest stops naming it, and
what a dead writer left unnamed (array files, manifest temporaries) is
removed by the next :meth:`FileBacking.sweep_leftovers` or reused by the
next allocation.

Both reserve their files' space when allocating (``posix_fallocate``), so a
full disk or ``/dev/shm`` is a ``MemoryError`` naming the array, never a bus
error at the first write.

The ``sync/header`` array (the first of every directory) holds the manifest
epoch: a process that finds it moved since it last read the manifest
re-reads it (:meth:`FileBacking.reload`), which is how a column one process
adds becomes visible to the others.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import mmap
import os
import secrets
import tempfile
import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from replaybuf.core.atomic import sync_folder
from replaybuf.core.backing import Backing
from replaybuf.core.dirfiles import (
    FORMAT,
    MANIFEST,
    VERSION,
    encode_manifest,
    is_array_file,
    open_own,
    pid_alive,
    read_manifest,
    remove_if_unused,
    sweep_orphans,
    temp_pid,
    unfinished,
)
from replaybuf.core.processlock import ProcessLock, after_fork_in_child
from replaybuf.errors import BufferFileError

__all__ = ["FileBacking", "ProcessLock", "shared_root", "sweep_orphans"]

_NUMBER_KINDS = frozenset("biufc")
# A small array's contents are kept across an attach (constructors write initial values).
_SMALL = 1 << 20
HEADER = "sync/header"
_EPOCH = 0


def shared_root() -> str:
    """Where shared buffers live: ``/dev/shm`` when it exists, else the temporary folder."""
    return "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()


def _free_bytes(folder: str) -> int | None:
    try:
        st = os.statvfs(folder)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


class _Handle:
    """What a backing holds open: released by :meth:`FileBacking.close` or, for a backing
    dropped without it, by a finalizer (at the latest when the interpreter exits)."""

    __slots__ = ("fd", "root", "temporary")

    def __init__(self, root: str, fd: int, temporary: bool) -> None:
        self.root = root
        self.fd = fd
        self.temporary = temporary

    def release(self) -> None:
        fd, self.fd = self.fd, -1
        if fd < 0:
            return
        with contextlib.suppress(OSError):
            os.close(fd)  # drops this handle's shared lock
        if self.temporary:
            remove_if_unused(self.root)


@dataclass
class _Changes:
    """A group of manifest changes made as one replacement (:meth:`FileBacking.changes`)."""

    entries: dict[str, dict[str, Any]]
    arrays: dict[str, np.ndarray]
    maps: dict[str, mmap.mmap]
    meta: dict[str, Any]
    created: list[str] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)
    dirty: bool = False


class FileBacking(Backing):
    """Arrays in files of one directory, mapped into memory (see the module docstring).

    Use :meth:`create` for a new directory and :meth:`attach` for an existing one.
    """

    kind: ClassVar[str] = "memmap"

    def __init__(self, root: str, kind: str) -> None:
        self.root = os.path.abspath(root)
        self.kind = kind  # type: ignore[misc]
        self.temporary = kind == "shared"
        self._entries: dict[str, dict[str, Any]] = {}
        self._arrays: dict[str, np.ndarray] = {}
        self._maps: dict[str, mmap.mmap] = {}
        self.meta: dict[str, Any] = {}
        self._next = 0
        self.epoch = 0
        self._kept: list[tuple[np.ndarray, np.ndarray]] | None = None
        self._changes: _Changes | None = None
        self._handle = _Handle(self.root, -1, False)
        self._release: Callable[[], Any] = self._handle.release
        self.header = np.zeros(4, dtype=np.int64)
        self.closed = False

    # -- making -------------------------------------------------------------------------------

    @classmethod
    def create(cls, root: str | None, kind: str) -> FileBacking:
        """A new backing in directory ``root`` (made; it must not exist or be empty, or
        hold only what a creation that did not finish left).

        ``root=None`` (shared) makes a fresh directory under :func:`shared_root`.
        """
        if root is None:
            sweep_orphans(shared_root())
            root = os.path.join(shared_root(), f"replaybuf-{os.getpid()}-{secrets.token_hex(6)}")
        root = os.fspath(root)
        if os.path.lexists(root):
            if not os.path.isdir(root) or os.path.islink(root):
                raise FileExistsError(f"{root} exists and is not a directory")
            if os.listdir(root) and not unfinished(root):
                raise FileExistsError(
                    f"{root} is not empty: a new buffer needs a new or empty directory "
                    "(reopen an existing one with ReplayBuffer.open)"
                )
        else:
            os.makedirs(root)
        backing = cls(root, kind)
        backing._hold_handle()
        backing._write_manifest()
        backing.header = backing.allocate(HEADER, (4,), np.int64)
        return backing

    @classmethod
    def attach(cls, root: str) -> FileBacking:
        """The backing of the buffer directory ``root``; BufferFileError if it is not one."""
        root = os.fspath(root)
        if not os.path.isdir(root):
            raise BufferFileError(f"{root} is not a directory holding a buffer")
        probe = read_manifest(root)
        if probe["meta"].get("class") is None:
            raise BufferFileError(
                f"{root} holds no buffer: the process making one there stopped before it "
                "was made (a new buffer may be made in it)"
            )
        backing = cls(root, probe["kind"])
        try:
            backing._hold_handle()
            if not os.path.lexists(os.path.join(root, MANIFEST)):
                raise BufferFileError(f"{root}: the shared buffer was closed by its last user")
            backing._load(read_manifest(root))
            if HEADER not in backing._arrays:
                raise BufferFileError(f"{root}: the manifest lacks '{HEADER}'")
        except BaseException:
            backing.abandon()
            raise
        backing.header = backing._arrays[HEADER]
        backing._kept = []
        return backing

    @property
    def attaching(self) -> bool:
        """Whether a buffer is being rebuilt on this backing (until :meth:`finish_attach`)."""
        return self._kept is not None

    def finish_attach(self) -> None:
        """Undo what constructors wrote into small arrays while a buffer was rebuilt on this."""
        for arr, saved in self._kept or ():
            arr[...] = saved
        self._kept = None

    def _hold_handle(self) -> None:
        fd = open_own(os.path.join(self.root, "handles"), "the handle lock file", create=True)
        try:
            fcntl.flock(fd, fcntl.LOCK_SH)
        except BaseException:
            os.close(fd)
            raise
        self._handle = _Handle(self.root, fd, self.temporary)
        # A backing dropped without close() lets go when collected, or at exit.
        self._release = weakref.finalize(self, self._handle.release)
        _LIVE.add(self)

    # -- the Backing API ----------------------------------------------------------------------

    def allocate(self, name: str, shape: tuple[int, ...], dtype: Any, fill: Any = 0) -> np.ndarray:
        dtype = np.dtype(dtype)
        shape = tuple(int(n) for n in shape)
        if dtype.kind not in _NUMBER_KINDS or dtype.hasobject:
            what = name[len("columns/") :] if name.startswith("columns/") else name
            raise TypeError(
                f"key '{what}': storage '{self.kind}' holds numbers and bools only, this value "
                f"needs dtype {dtype} (objects and strings live in RAM buffers)"
            )
        if self._kept is not None:
            return self._existing(name, shape, dtype)
        nbytes = math.prod(shape) * dtype.itemsize
        file, arr, mm = self._make_file(name, shape, dtype, nbytes)
        if fill != 0:
            arr[...] = fill
        old = self._entries.get(name)
        self._entries.pop(name, None)  # re-inserted last: allocation order is kept
        self._entries[name] = {"file": file, "dtype": dtype.str, "shape": list(shape)}
        self._arrays[name] = arr
        if mm is not None:
            self._maps[name] = mm
        else:
            self._maps.pop(name, None)
        self._changed()
        if old is not None:
            self._drop(old["file"])
        return arr

    def _existing(self, name: str, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
        """While a buffer is rebuilt: the array the directory holds, exactly as asked for."""
        entry = self._entries.get(name)
        if entry is None:
            raise BufferFileError(f"{self.root}: the manifest lacks the array '{name}'")
        if tuple(entry["shape"]) != shape or entry["dtype"] != dtype.str:
            raise BufferFileError(
                f"{self.root}: array '{name}' ({entry['file']}) is {entry['dtype']} "
                f"{entry['shape']}, the buffer needs {dtype.str} {list(shape)}"
            )
        arr = self._arrays[name]
        if arr.nbytes <= _SMALL:
            self._kept.append((arr, arr.copy()))  # type: ignore[union-attr]
        return arr

    def _make_file(
        self, name: str, shape: tuple[int, ...], dtype: np.dtype, nbytes: int
    ) -> tuple[str, np.ndarray, mmap.mmap | None]:
        named = {e["file"] for e in self._entries.values()}
        while True:
            file = f"a{self._next}.bin"
            self._next += 1
            if file in named:
                continue
            path = os.path.join(self.root, file)
            try:
                fd = _create(path)
            except FileExistsError:
                # Unnamed by the manifest (we hold the lock): a dead writer's leftover.
                with contextlib.suppress(OSError):
                    os.unlink(path)
                try:
                    fd = _create(path)
                except FileExistsError:
                    continue  # not ours to remove (a folder): take the next name
            break
        if self._changes is not None:
            self._changes.created.append(file)
        try:
            if nbytes:
                try:
                    os.posix_fallocate(fd, 0, nbytes)
                except OSError as exc:
                    free = _free_bytes(self.root)
                    raise MemoryError(
                        f"no room in {self.root} for '{name}' ({nbytes} bytes"
                        + (f", {free} free" if free is not None else "")
                        + f"): {exc.strerror}"
                    ) from None
                mm = mmap.mmap(fd, nbytes)
            else:
                mm = None
        except BaseException:
            os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(path)
            raise
        os.close(fd)
        if mm is None:
            return file, np.zeros(shape, dtype=dtype), None
        return file, np.frombuffer(mm, dtype=dtype).reshape(shape), mm

    def names(self) -> list[str]:
        return list(self._entries)

    def release(self, name: str) -> None:
        entry = self._entries.pop(name, None)
        if entry is None:
            return
        self._arrays.pop(name, None)
        self._maps.pop(name, None)  # unmapped when the last view of it goes
        self._changed()
        self._drop(entry["file"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self._arrays[name]

    def __contains__(self, name: object) -> bool:
        return name in self._arrays

    def shape_of(self, name: str) -> tuple[int, ...] | None:
        entry = self._entries.get(name)
        return None if entry is None else tuple(entry["shape"])

    def describe(self, name: str) -> str:
        """``'name' (aN.bin)``: an array and its file, for error messages."""
        entry = self._entries.get(name)
        return f"'{name}'" if entry is None else f"'{name}' ({entry['file']})"

    def get_meta(self, key: str) -> Any:
        return self.meta.get(key)

    def set_meta(self, key: str, value: Any) -> None:
        """Keep ``value`` (plain JSON data) in the manifest under ``key``."""
        if self.meta.get(key) == value:
            return
        self.meta[key] = value
        self._changed()

    @contextlib.contextmanager
    def changes(self) -> Iterator[None]:
        """Make the allocations, releases and meta changes inside one manifest replacement.

        Until the end nothing another process (or a reopen after a crash) reads
        changes: new arrays live in files the manifest does not name yet, and
        the files of replaced arrays are unlinked only after the manifest
        stopped naming them. If the body raises, the backing is as before.
        """
        if self._changes is not None:
            yield
            return
        group = _Changes(dict(self._entries), dict(self._arrays), dict(self._maps), dict(self.meta))
        self._changes = group
        try:
            yield
        except BaseException:
            self._changes = None
            self._entries, self._arrays, self._maps = group.entries, group.arrays, group.maps
            self.meta = group.meta
            for file in group.created:
                self._unlink(file)
            raise
        self._changes = None
        if group.dirty:
            self._changed()
        for file in group.dropped:
            self._unlink(file)

    def flush(self) -> None:
        """Write every mapped page and the manifest to the device (``msync``, ``fsync``)."""
        for mm in list(self._maps.values()):
            with contextlib.suppress(ValueError):  # closed
                mm.flush()
        sync_folder(self.root)

    def close(self) -> None:
        """Let go of this handle; a shared directory goes with its last handle.

        Arrays taken from the backing before stay readable (their pages are
        mapped until the last view of them goes); a shared buffer's memory is
        freed once its files are deleted and those views are gone.
        """
        if self.closed:
            return
        self.closed = True
        _LIVE.discard(self)
        self._arrays.clear()
        self._maps.clear()  # each map closes when the last array over it goes
        self._release()

    def abandon(self) -> None:
        """Let go of this handle without deleting anything (an open that failed)."""
        self._handle.temporary = False
        self.close()

    def reopen_after_fork(self) -> None:
        """In a forked child: hold a handle of one's own (the parent's lock is shared)."""
        handle = self._handle
        if handle.fd >= 0:
            os.close(handle.fd)  # the parent keeps its lock through its own descriptor
            handle.fd = -1
            fd = open_own(os.path.join(self.root, "handles"), "the handle lock file", create=True)
            fcntl.flock(fd, fcntl.LOCK_SH)
            handle.fd = fd

    def sweep_leftovers(self) -> list[str]:
        """Remove what dead writers left unnamed: array files the manifest does not name
        and manifest temporaries of processes that are gone. Call holding the lock."""
        named = {e["file"] for e in self._entries.values()}
        removed: list[str] = []
        try:
            with os.scandir(self.root) as it:
                entries = list(it)
        except OSError:
            return removed
        for entry in entries:
            pid = temp_pid(entry.name)
            stray = is_array_file(entry.name) and entry.name not in named
            if (stray or (pid is not None and not pid_alive(pid))) and not entry.is_dir(
                follow_symlinks=False
            ):
                with contextlib.suppress(OSError):
                    os.unlink(entry.path)
                    removed.append(entry.name)
        return removed

    # -- the manifest -------------------------------------------------------------------------

    def _changed(self) -> None:
        self.array_epoch += 1
        if self._changes is not None:
            self._changes.dirty = True
            return
        self._write_manifest()
        if HEADER in self._arrays:
            self.header[_EPOCH] += 1
            self.epoch = int(self.header[_EPOCH])

    def _drop(self, file: str) -> None:
        """The file of an array no longer named: unlinked once the manifest says so."""
        if self._changes is not None:
            self._changes.dropped.append(file)
        else:
            self._unlink(file)

    def stale(self) -> bool:
        """Whether another handle changed the manifest since this one read it."""
        return self._epoch_view[_EPOCH] != self.epoch

    @property
    def header(self) -> np.ndarray:
        """``sync/header``: the manifest epoch (the first array of every directory)."""
        return self._header

    @header.setter
    def header(self, arr: np.ndarray) -> None:
        self._header = arr
        self._epoch_view = arr.data

    def reload(self) -> None:
        """Read the manifest again and map what changed (another process allocated)."""
        self._load(read_manifest(self.root))

    def _write_manifest(self) -> None:
        doc = {
            "format": FORMAT,
            "version": VERSION,
            "kind": self.kind,
            "next_file": self._next,
            "arrays": [{"name": n, **e} for n, e in self._entries.items()],
            "meta": self.meta,
        }
        data = encode_manifest(doc)
        tmp = os.path.join(self.root, f".{MANIFEST}.{os.getpid()}.{secrets.token_hex(8)}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600)
        try:
            try:
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view) :]
                if not self.temporary:
                    os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, os.path.join(self.root, MANIFEST))
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        if not self.temporary:
            sync_folder(self.root)

    def _load(self, doc: dict[str, Any]) -> None:
        self.array_epoch += 1
        entries: dict[str, dict[str, Any]] = {}
        for item in doc["arrays"]:
            entries[item["name"]] = {k: item[k] for k in ("file", "dtype", "shape")}
        arrays: dict[str, np.ndarray] = {}
        maps: dict[str, mmap.mmap] = {}
        for name, entry in entries.items():
            old = self._entries.get(name)
            if old == entry and name in self._arrays:
                arrays[name] = self._arrays[name]
                if name in self._maps:
                    maps[name] = self._maps[name]
                continue
            arr, mm = self._map(name, entry)
            arrays[name] = arr
            if mm is not None:
                maps[name] = mm
        self._entries, self._arrays, self._maps = entries, arrays, maps
        self.meta = doc["meta"]
        self._next = max(self._next, doc["next_file"])
        if HEADER in arrays:
            if arrays[HEADER].shape != (4,) or arrays[HEADER].dtype != np.int64:
                raise BufferFileError(f"{self.root}: '{HEADER}' is not 4 int64 (the epoch)")
            self.header = arrays[HEADER]
            self.epoch = int(self.header[_EPOCH])

    def _map(self, name: str, entry: dict[str, Any]) -> tuple[np.ndarray, mmap.mmap | None]:
        dtype = np.dtype(entry["dtype"])
        shape = tuple(entry["shape"])
        nbytes = math.prod(shape) * dtype.itemsize
        fd = open_own(os.path.join(self.root, entry["file"]), f"the file of '{name}'")
        try:
            size = os.fstat(fd).st_size
            if size != nbytes:
                raise BufferFileError(
                    f"{self.root}: the file of '{name}' ({entry['file']}) holds {size} bytes, "
                    f"its shape {list(shape)} and dtype {dtype} need {nbytes}"
                )
            if not nbytes:
                return np.zeros(shape, dtype=dtype), None
            mm = mmap.mmap(fd, nbytes)
        finally:
            os.close(fd)
        return np.frombuffer(mm, dtype=dtype).reshape(shape), mm

    def _unlink(self, file: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(os.path.join(self.root, file))


def _create(path: str) -> int:
    # O_EXCL also refuses a symbolic link in the way (it is never followed).
    return os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600)


_LIVE: weakref.WeakSet[FileBacking] = weakref.WeakSet()


def _after_fork_in_child() -> None:
    after_fork_in_child()
    for backing in list(_LIVE):
        with contextlib.suppress(OSError, BufferFileError):
            backing.reopen_after_fork()


os.register_at_fork(after_in_child=_after_fork_in_child)
