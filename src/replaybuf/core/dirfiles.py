"""The files of a buffer directory: which names are the buffer's, how they are opened,
the checked manifest, and removing a shared directory (only what the buffer made).

A buffer directory holds, and a buffer only ever touches, these names:

- ``replaybuf.json``, the manifest (JSON with a CRC-32 of its content);
- ``a<N>.bin``, one raw array each;
- ``lock`` and ``handles``, the lock files;
- ``.replaybuf.json.<pid>.<random>.tmp``, a manifest being written.

Every one of them must be a regular file with one name: a symbolic link, a
hard link, a directory or a device in its place is refused (a write through
it would land outside the buffer), naming the file.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import math
import os
import re
import stat
import time
import zlib
from typing import Any

import numpy as np

from replaybuf.errors import BufferFileError

__all__ = [
    "FORMAT",
    "MANIFEST",
    "VERSION",
    "encode_manifest",
    "is_array_file",
    "open_own",
    "read_manifest",
    "remove_if_unused",
    "remove_own_files",
    "sweep_orphans",
    "unfinished",
]

FORMAT = "replaybuf-directory"
VERSION = 1
MANIFEST = "replaybuf.json"
LOCK_FILES = ("lock", "handles")
_FILE = re.compile(r"^a(\d{1,12})\.bin$")
_TEMP = re.compile(r"^\.replaybuf\.json\.(\d{1,10})\.[0-9a-f]{16}\.tmp$")
_MAX_MANIFEST = 64 << 20
_NUMBER_KINDS = frozenset("biufc")
_KEYS = frozenset({"format", "version", "kind", "next_file", "arrays", "meta", "crc32"})


def is_array_file(name: str) -> bool:
    """Whether ``name`` is the name of an array file (``a<N>.bin``)."""
    return _FILE.match(name) is not None


def file_number(name: str) -> int:
    m = _FILE.match(name)
    return -1 if m is None else int(m[1])


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs (someone else's live process counts)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def temp_pid(name: str) -> int | None:
    """The process id in the name of a manifest being written, or None for other names."""
    m = _TEMP.match(name)
    return None if m is None else int(m[1])


def open_own(path: str, what: str, *, create: bool = False, write: bool = True) -> int:
    """A descriptor of the buffer's file ``path``; BufferFileError unless it is a regular
    file with one name (no link, directory or device in its place)."""
    flags = (os.O_RDWR if write else os.O_RDONLY) | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
    if create:
        flags |= os.O_CREAT
    try:
        fd = os.open(path, flags, 0o600)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            why = "is a symbolic link"
        elif exc.errno == errno.EISDIR:
            why = "is a directory"
        elif exc.errno == errno.ENOENT:
            why = "is missing"
        else:
            why = f"cannot be opened ({exc.strerror})"
        raise BufferFileError(f"{path}: {what} {why}; a buffer's files must be its own") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise BufferFileError(f"{path}: {what} is not a regular file")
        if st.st_nlink > 1:
            raise BufferFileError(
                f"{path}: {what} has {st.st_nlink} names (a hard link): a buffer's files "
                "must be its own, a write would change the other name's file too"
            )
    except BaseException:
        os.close(fd)
        raise
    return fd


# -- the manifest ----------------------------------------------------------------------------


def _body(doc: dict[str, Any]) -> bytes:
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()


def encode_manifest(doc: dict[str, Any]) -> bytes:
    """The manifest's bytes: ``doc`` with the CRC-32 of its content added."""
    return _body({**doc, "crc32": zlib.crc32(_body(doc))})


def read_manifest(root: str) -> dict[str, Any]:
    """The checked manifest of ``root`` (without its checksum); BufferFileError naming
    what is wrong."""
    path = os.path.join(root, MANIFEST)
    try:
        fd = open_own(path, MANIFEST, write=False)
    except BufferFileError:
        if not os.path.lexists(path):
            raise BufferFileError(f"{root} is not a buffer directory (no {MANIFEST})") from None
        raise
    try:
        size = os.fstat(fd).st_size
        if size > _MAX_MANIFEST:
            raise BufferFileError(f"{root}: {MANIFEST} is {size} bytes, more than a manifest holds")
        with os.fdopen(os.dup(fd), "rb") as fh:
            raw = fh.read(_MAX_MANIFEST + 1)
    finally:
        os.close(fd)
    try:
        doc = json.loads(raw.decode("utf-8"))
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
    crc = doc.pop("crc32", None)
    try:
        actual = zlib.crc32(_body(doc))
    except ValueError:  # NaN or infinity: never written by us
        actual = None
    if type(crc) is not int or crc != actual:
        raise BufferFileError(
            f"{root}: {MANIFEST} does not match its checksum (crc32): it was changed or damaged"
        )
    _check_manifest(root, doc)
    return doc


def _check_manifest(root: str, doc: dict[str, Any]) -> None:
    extra = set(doc) - _KEYS
    if extra:
        raise BufferFileError(f"{root}: manifest has unknown fields {sorted(extra)}")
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
        if not isinstance(file, str) or not is_array_file(file) or file in files:
            raise BufferFileError(f"{root}: array '{name}' names the file {file!r}")
        if file_number(file) >= doc["next_file"]:
            raise BufferFileError(
                f"{root}: array '{name}' names {file}, beyond the manifest's 'next_file' "
                f"({doc['next_file']}): the next array would overwrite it"
            )
        try:
            dt = np.dtype(dtype) if isinstance(dtype, str) else None
        except TypeError:
            dt = None
        if dt is None or dt.kind not in _NUMBER_KINDS or dt.str != dtype or dt.fields:
            raise BufferFileError(f"{root}: array '{name}' ({file}) has the dtype {dtype!r}")
        if not dt.isnative:
            raise BufferFileError(
                f"{root}: array '{name}' ({file}) has the byte-swapped dtype {dtype!r} "
                "(a buffer writes its arrays in this machine's byte order)"
            )
        if (
            not isinstance(shape, list)
            or len(shape) > 32
            or not all(type(n) is int and 0 <= n < 1 << 50 for n in shape)
            or math.prod(shape) * dt.itemsize >= 1 << 56
        ):
            raise BufferFileError(f"{root}: array '{name}' ({file}) has the shape {shape!r}")
        seen.add(name)
        files.add(file)


# -- removing a shared directory ---------------------------------------------------------------


def _named_files(root: str) -> set[str]:
    try:
        doc = read_manifest(root)
    except BufferFileError:
        return set()
    return {item["file"] for item in doc["arrays"]}


def remove_own_files(root: str, folder: bool = True) -> None:
    """Delete the buffer's files in ``root`` (the names listed in the module docstring),
    then (``folder``) ``root`` itself if nothing else is left in it. Other files and
    folders stay."""
    named = _named_files(root)
    with contextlib.suppress(OSError):  # attachers waiting on the handle lock find it gone
        os.unlink(os.path.join(root, MANIFEST))
    try:
        with os.scandir(root) as it:
            entries = list(it)
    except OSError:
        return
    for entry in entries:
        name = entry.name
        ours = (
            name in named
            or is_array_file(name)
            or name in LOCK_FILES
            or name == MANIFEST
            or temp_pid(name) is not None
        )
        try:
            if ours and not entry.is_dir(follow_symlinks=False):
                os.unlink(entry.path)  # a link goes, never what it points to
        except OSError:
            pass
    if folder:
        with contextlib.suppress(OSError):
            os.rmdir(root)  # only if empty: the user's own files keep it


def remove_if_unused(root: str, folder: bool = True) -> bool:
    """Delete the buffer in ``root`` (see :func:`remove_own_files`) unless a handle
    holds it."""
    try:
        fd = open_own(os.path.join(root, "handles"), "the handle lock file")
    except BufferFileError:
        return False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return False  # someone still holds it
        # Holding it exclusively: attachers wait on their shared lock, then find it gone.
        remove_own_files(root, folder)
        return True
    finally:
        os.close(fd)


def unfinished(root: str) -> bool:
    """Whether ``root`` holds only what a buffer creation that did not finish left (and
    nobody holds it): then it is cleared for a new buffer."""
    try:
        names = os.listdir(root)
    except OSError:
        return False
    ours = all(
        n in ("lock", "handles", MANIFEST) or is_array_file(n) or temp_pid(n) is not None
        for n in names
    )
    if not ours:
        return False
    if MANIFEST in names:
        try:
            if read_manifest(root)["meta"].get("class") is not None:
                return False  # a buffer: reopen it
        except BufferFileError:
            return False
    if "handles" in names:
        return remove_if_unused(root, folder=False)
    remove_own_files(root, folder=False)
    return True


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
        if remove_if_unused(root):
            removed.append(root)
    return removed
