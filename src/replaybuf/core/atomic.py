"""Replacing a file atomically: write a temporary file beside it, sync, rename, sync the folder.

- The temporary file is ``.<name>.<pid>.<random>.tmp`` in the target's folder
  (a rename is atomic only within one file system), created with the mode a
  normal new file gets (``0o666`` less the umask), never readable by others
  when the umask says so.
- A save killed half-way leaves its temporary file behind; the next save into
  the same folder removes those whose process is gone, so they never pile up.
- A target that is a symbolic link is followed: the file it points to is
  replaced and the link keeps pointing at the new file.
- After the rename the folder itself is synced, so the new name survives a
  power cut too.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import secrets
from collections.abc import Callable, Iterator

__all__ = ["replace_atomically", "stale_temporaries", "sync_folder"]

_TMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[0-9a-f]{16}\.tmp$")


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    return True


def stale_temporaries(folder: str, name: str) -> list[str]:
    """Temporary files of saves of ``name`` in ``folder`` whose process no longer runs."""
    out = []
    with contextlib.suppress(OSError), os.scandir(folder) as entries:
        for entry in entries:
            m = _TMP.match(entry.name)
            if m and m["name"] == name and not _alive(int(m["pid"])):
                out.append(entry.path)
    return out


@contextlib.contextmanager
def _temporary(folder: str, name: str) -> Iterator[str]:
    """A new empty file beside the target, removed again unless it was renamed."""
    for _ in range(16):
        tmp = os.path.join(folder, f".{name}.{os.getpid()}.{secrets.token_hex(8)}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        break
    else:  # pragma: no cover - sixteen random collisions
        raise FileExistsError(errno.EEXIST, "could not create a temporary file", folder)
    try:
        yield tmp
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def sync_folder(folder: str) -> None:
    """``fsync`` a folder, so that names made or renamed in it survive a power cut."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return  # a platform that cannot open folders (Windows): rename is all it has
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse to sync a folder; the rename is still atomic
    finally:
        os.close(fd)


def replace_atomically(target: str, write: Callable[[str], None]) -> None:
    """Call ``write(path)`` on a temporary file, then make it ``target`` atomically.

    If ``write`` raises (or the process is killed), ``target`` is as it was.
    """
    real = os.path.realpath(target)
    folder, name = os.path.split(real)
    for path in stale_temporaries(folder, name):
        with contextlib.suppress(OSError):
            os.unlink(path)
    with _temporary(folder, name) as tmp:
        write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, real)
    sync_folder(folder)
