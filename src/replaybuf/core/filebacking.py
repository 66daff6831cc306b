"""Backings whose arrays are files mapped into memory: a directory on disk, or in ``/dev/shm``.

One :class:`FileBacking` is a directory:

- ``replaybuf.json``, the manifest: format and version, every array's name,
  file, dtype and shape in allocation order, and ``meta`` (what the buffer
  needs besides arrays: its configuration, the column tree). It is replaced
  atomically whenever it changes (an array allocated, the meta changed).
- ``a<N>.bin``: one raw array each (C order, no header, no pickles), mapped
  with ``mmap`` and seen as plain NumPy arrays.
- ``lock`` (the cross-process lock of :class:`ProcessLock`) and ``handles``
  (each attached backing holds a shared ``flock`` on it while it lives).

``kind="memmap"`` is a directory the user names; it outlives the process and
:meth:`replaybuf.ReplayBuffer.open` reopens it. ``kind="shared"`` is a fresh
directory under ``/dev/shm``: its handle is passed to other processes, and
the last handle to close (or the last process to exit, even by ``kill -9``:
the kernel drops its ``flock``) leaves it for the next closer to delete.

Both reserve their files' space when allocating (``posix_fallocate``), so a
full disk or ``/dev/shm`` is a ``MemoryError`` naming the array, never a bus
error at the first write.

The ``sync/header`` array (the first of every directory) holds the manifest
epoch: a process that finds it moved since it last read the manifest
re-reads it (:meth:`FileBacking.reload`), which is how a column one process
adds becomes visible to the others.
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import json
import math
import mmap
import os
import re
import secrets
import shutil
import stat
import tempfile
import threading
import time
import weakref
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from replaybuf.core.atomic import sync_folder
from replaybuf.core.backing import Backing
from replaybuf.errors import BufferFileError

__all__ = ["FORMAT", "FileBacking", "ProcessLock", "shared_root"]

FORMAT = "replaybuf-directory"
VERSION = 1
MANIFEST = "replaybuf.json"
_FILE = re.compile(r"^a\d{1,12}\.bin$")
_MAX_MANIFEST = 64 << 20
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
        self._handle_fd = -1
        self.header = np.zeros(4, dtype=np.int64)
        self.closed = False

    # -- making -------------------------------------------------------------------------------

    @classmethod
    def create(cls, root: str | None, kind: str) -> FileBacking:
        """A new backing in directory ``root`` (made; it must not exist or be empty).

        ``root=None`` (shared) makes a fresh directory under :func:`shared_root`.
        """
        if root is None:
            sweep_orphans(shared_root())
            root = os.path.join(shared_root(), f"replaybuf-{os.getpid()}-{secrets.token_hex(6)}")
        root = os.fspath(root)
        if os.path.lexists(root):
            if not os.path.isdir(root) or os.path.islink(root):
                raise FileExistsError(f"{root} exists and is not a directory")
            if os.listdir(root):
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
        manifest = os.path.join(root, MANIFEST)
        if not os.path.isfile(manifest) or os.path.islink(manifest):
            raise BufferFileError(f"{root} is not a buffer directory (no {MANIFEST})")
        probe = _read_manifest(root)
        backing = cls(root, probe["kind"])
        backing._hold_handle()
        if not os.path.isfile(manifest):
            backing.close()
            raise BufferFileError(f"{root}: the shared buffer was closed by its last user")
        backing._load(_read_manifest(root))
        if HEADER not in backing._arrays:
            backing.close()
            raise BufferFileError(f"{root}: the manifest lacks '{HEADER}'")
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
        fd = os.open(os.path.join(self.root, "handles"), os.O_RDWR | os.O_CREAT, 0o600)
        fcntl.flock(fd, fcntl.LOCK_SH)
        self._handle_fd = fd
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
            entry = self._entries.get(name)
            if entry is not None and tuple(entry["shape"]) == shape and entry["dtype"] == dtype.str:
                arr = self._arrays[name]
                if arr.nbytes <= _SMALL:
                    self._kept.append((arr, arr.copy()))
                return arr
        nbytes = math.prod(shape) * dtype.itemsize
        file = f"a{self._next}.bin"
        self._next += 1
        arr, mm = self._make_file(file, name, shape, dtype, nbytes)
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
            self._unlink(old["file"])
        return arr

    def _make_file(
        self, file: str, name: str, shape: tuple[int, ...], dtype: np.dtype, nbytes: int
    ) -> tuple[np.ndarray, mmap.mmap | None]:
        path = os.path.join(self.root, file)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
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
            return np.zeros(shape, dtype=dtype), None
        return np.frombuffer(mm, dtype=dtype).reshape(shape), mm

    def names(self) -> list[str]:
        return list(self._entries)

    def release(self, name: str) -> None:
        entry = self._entries.pop(name, None)
        if entry is None:
            return
        self._arrays.pop(name, None)
        self._maps.pop(name, None)  # unmapped when the last view of it goes
        self._changed()
        self._unlink(entry["file"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self._arrays[name]

    def __contains__(self, name: object) -> bool:
        return name in self._arrays

    def shape_of(self, name: str) -> tuple[int, ...] | None:
        entry = self._entries.get(name)
        return None if entry is None else tuple(entry["shape"])

    def get_meta(self, key: str) -> Any:
        return self.meta.get(key)

    def set_meta(self, key: str, value: Any) -> None:
        """Keep ``value`` (plain JSON data) in the manifest under ``key``."""
        if self.meta.get(key) == value:
            return
        self.meta[key] = value
        self._changed()

    def flush(self) -> None:
        """Write every mapped page and the manifest to the device (``msync``, ``fsync``)."""
        for mm in list(self._maps.values()):
            with contextlib.suppress(ValueError):  # closed
                mm.flush()
        sync_folder(self.root)

    def close(self) -> None:
        """Let go of this handle; a shared directory goes with its last handle."""
        if self.closed:
            return
        self.closed = True
        _LIVE.discard(self)
        self._arrays.clear()
        self._maps.clear()  # each map closes when the last array over it goes
        fd, self._handle_fd = self._handle_fd, -1
        if fd < 0:
            return
        os.close(fd)  # drops this handle's shared lock
        if self.temporary:
            _remove_if_unused(self.root)

    def reopen_after_fork(self) -> None:
        """In a forked child: hold a handle of one's own (the parent's lock is shared)."""
        if self._handle_fd >= 0:
            os.close(self._handle_fd)  # the parent keeps its lock through its own descriptor
            self._handle_fd = -1
            self._hold_handle()

    # -- the manifest -------------------------------------------------------------------------

    def _changed(self) -> None:
        self.array_epoch += 1
        self._write_manifest()
        if HEADER in self._arrays:
            self.header[_EPOCH] += 1
            self.epoch = int(self.header[_EPOCH])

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
        self._load(_read_manifest(self.root))

    def _write_manifest(self) -> None:
        doc = {
            "format": FORMAT,
            "version": VERSION,
            "kind": self.kind,
            "next_file": self._next,
            "arrays": [{"name": n, **e} for n, e in self._entries.items()],
            "meta": self.meta,
        }
        data = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
        tmp = os.path.join(self.root, f".{MANIFEST}.{os.getpid()}.{secrets.token_hex(8)}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, data)
            if not self.temporary:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, os.path.join(self.root, MANIFEST))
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
            self.header = arrays[HEADER]
            self.epoch = int(self.header[_EPOCH])

    def _map(self, name: str, entry: dict[str, Any]) -> tuple[np.ndarray, mmap.mmap | None]:
        dtype = np.dtype(entry["dtype"])
        shape = tuple(entry["shape"])
        nbytes = math.prod(shape) * dtype.itemsize
        path = os.path.join(self.root, entry["file"])
        try:
            fd = os.open(path, os.O_RDWR | getattr(os, "O_NOFOLLOW", 0))
        except OSError as exc:
            raise BufferFileError(
                f"{self.root}: the file of '{name}' is missing ({exc.strerror})"
            ) from None
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                raise BufferFileError(f"{self.root}: the file of '{name}' is not a regular file")
            if st.st_size != nbytes:
                raise BufferFileError(
                    f"{self.root}: the file of '{name}' holds {st.st_size} bytes, "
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


def _read_manifest(root: str) -> dict[str, Any]:
    """The checked manifest of ``root``; BufferFileError naming what is wrong."""
    path = os.path.join(root, MANIFEST)
    try:
        size = os.path.getsize(path)
        if size > _MAX_MANIFEST:
            raise BufferFileError(f"{root}: {MANIFEST} is {size} bytes, more than a manifest holds")
        with open(path, "rb") as fh:
            doc = json.loads(fh.read().decode("utf-8"))
    except FileNotFoundError:
        raise BufferFileError(f"{root} is not a buffer directory (no {MANIFEST})") from None
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise BufferFileError(f"{root}: {MANIFEST} is not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise BufferFileError(f"{root}: {MANIFEST} is not a replaybuf manifest")
    version = doc.get("version")
    if type(version) is not int or version < 1:
        raise BufferFileError(f"{root}: manifest version {version!r} is not a version")
    if version > VERSION:
        raise BufferFileError(
            f"{root}: manifest version {version} is newer than this replaybuf reads ({VERSION})"
        )
    if doc.get("kind") not in ("memmap", "shared"):
        raise BufferFileError(f"{root}: manifest kind {doc.get('kind')!r} is unknown")
    if type(doc.get("next_file")) is not int or doc["next_file"] < 0:
        raise BufferFileError(f"{root}: manifest 'next_file' is not a count")
    if not isinstance(doc.get("meta"), dict):
        raise BufferFileError(f"{root}: manifest 'meta' is not an object")
    arrays = doc.get("arrays")
    if not isinstance(arrays, list):
        raise BufferFileError(f"{root}: manifest 'arrays' is not a list")
    seen: set[str] = set()
    files: set[str] = set()
    for item in arrays:
        if not isinstance(item, dict) or set(item) != {"name", "file", "dtype", "shape"}:
            raise BufferFileError(f"{root}: manifest entry {item!r} is malformed")
        name, file, dtype, shape = item["name"], item["file"], item["dtype"], item["shape"]
        if not isinstance(name, str) or not name or name in seen:
            raise BufferFileError(f"{root}: manifest array name {name!r} is empty or repeated")
        if not isinstance(file, str) or not _FILE.match(file) or file in files:
            raise BufferFileError(f"{root}: array '{name}' names the file {file!r}")
        try:
            dt = np.dtype(dtype) if isinstance(dtype, str) else None
        except TypeError:
            dt = None
        if dt is None or dt.kind not in _NUMBER_KINDS or dt.str != dtype:
            raise BufferFileError(f"{root}: array '{name}' has the dtype {dtype!r}")
        if (
            not isinstance(shape, list)
            or len(shape) > 32
            or not all(type(n) is int and 0 <= n < 1 << 50 for n in shape)
            or math.prod(shape) * dt.itemsize >= 1 << 56
        ):
            raise BufferFileError(f"{root}: array '{name}' has the shape {shape!r}")
        seen.add(name)
        files.add(file)
    return doc


def _remove_if_unused(root: str) -> bool:
    """Delete the shared directory ``root`` unless another handle holds it."""
    try:
        fd = os.open(os.path.join(root, "handles"), os.O_RDWR)
    except OSError:
        return False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return False  # someone still holds it
        # Holding it exclusively: attachers wait on their shared lock, then find it gone.
        with contextlib.suppress(OSError):
            os.unlink(os.path.join(root, MANIFEST))
        shutil.rmtree(root, ignore_errors=True)
        return True
    finally:
        os.close(fd)


_ORPHAN_AGE = 60.0  # seconds: older than any create() between its mkdir and its flock


def sweep_orphans(folder: str) -> list[str]:
    """Delete the shared buffers in ``folder`` that no live process holds; return them.

    Every live handle holds a shared ``flock`` on its directory's ``handles`` file, and
    the kernel drops it with the process, so a directory whose lock can be taken
    exclusively was left by processes that all died without closing (``kill -9``).
    """
    removed: list[str] = []
    try:
        with os.scandir(folder) as entries:
            candidates = [e.path for e in entries if e.name.startswith("replaybuf-")]
    except OSError:
        return removed
    for root in candidates:
        try:
            if time.time() - os.stat(root).st_mtime < _ORPHAN_AGE:
                continue
        except OSError:
            continue
        if _remove_if_unused(root):
            removed.append(root)
    return removed


class ProcessLock:
    """A re-entrant lock across the threads of a process and across processes.

    Threads of one process take a ``threading.RLock``; the outermost holder in
    a process also takes an exclusive ``flock`` on the directory's ``lock``
    file, which the kernel drops when the process dies, ``kill -9`` included.
    ``on_acquire`` runs after every outermost acquisition (the buffer checks
    there whether the previous holder died half-way, and whether the
    manifest moved). A forked child opens the lock file again
    (a descriptor shared with the parent would share its lock).
    """

    def __init__(self, path: str, on_acquire: Callable[[], None] | None = None) -> None:
        self._path = path
        self._rlock = threading.RLock()
        self._depth = 0
        self._fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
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
            self._depth = 1
            if self.on_acquire is not None:
                try:
                    self.on_acquire()
                except BaseException:
                    self._depth = 0
                    fcntl.flock(self._fd, fcntl.LOCK_UN)
                    self._rlock.release()
                    raise
        else:
            self._depth += 1
        return True

    def release(self) -> None:
        self._depth -= 1
        if self._depth == 0:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        self._rlock.release()

    def __enter__(self) -> bool:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    def after_fork(self) -> None:
        """In a forked child: a fresh thread lock and a lock file descriptor of its own."""
        self._rlock = threading.RLock()
        self._depth = 0
        with contextlib.suppress(OSError):
            os.close(self._fd)
        self._fd = os.open(self._path, os.O_RDWR | os.O_CREAT, 0o600)
        self._pid = os.getpid()

    def close(self) -> None:
        """Close the lock file (the lock must not be held)."""
        _LOCKS.discard(self)
        with contextlib.suppress(OSError):
            os.close(self._fd)
        self._fd = -1


_LIVE: weakref.WeakSet[FileBacking] = weakref.WeakSet()
_LOCKS: weakref.WeakSet[ProcessLock] = weakref.WeakSet()


def _after_fork_in_child() -> None:
    for lock in list(_LOCKS):
        lock.after_fork()
    for backing in list(_LIVE):
        with contextlib.suppress(OSError):
            backing.reopen_after_fork()


def _close_all() -> None:
    for backing in list(_LIVE):
        with contextlib.suppress(Exception):
            backing.close()


os.register_at_fork(after_in_child=_after_fork_in_child)
atexit.register(_close_all)
