"""What a buffer file may contain, checked before any of its data is read.

:func:`inventory` walks the whole file once, through the HDF5 links
themselves, and refuses anything a buffer file never holds: soft or external
links, datasets that read from other files (external raw storage) or other
datasets (virtual datasets), dtypes other than plain numbers, bools, fixed
bytes and UTF-8 strings, and attributes other than plain scalars. Each object
it lists comes with its declared shape and dtype, so sizes can be checked
before anything is allocated.

:func:`seal` writes, into the first 512 bytes that HDF5 leaves to the user,
a header with the length and CRC-32 of the rest of the file; :func:`check_seal`
verifies it before HDF5 opens the file, so a changed byte is detected before
libhdf5 parses structures it could hang or crash on.

:func:`check_stored` refuses a dataset whose rows to be read were declared
but never written (a small file can declare gigabytes it does not hold; HDF5
would hand out its fill value for them), and :func:`memory_budget` says how
much memory this process can take for a file's data.
"""

from __future__ import annotations

import json
import math
import os
import zlib
from dataclasses import dataclass
from typing import Any

import h5py
import numpy as np

from replaybuf.errors import BufferFileError

__all__ = [
    "SEAL_BYTES",
    "Entry",
    "check_seal",
    "check_stored",
    "inventory",
    "memory_budget",
    "plain_attr",
    "seal",
]

SEAL_BYTES = 512  # the HDF5 user block that holds the header
_MAGIC = b"REPLAYBUF "
_NUMERIC = "biufc"


@dataclass(frozen=True)
class Entry:
    """One object of a file: a group or a dataset, with its checked attributes."""

    path: str
    is_group: bool
    shape: tuple[int, ...]
    dtype: str
    attrs: tuple[tuple[str, Any], ...]

    @property
    def size(self) -> int:
        """Number of elements a dataset declares."""
        return math.prod(self.shape)


def plain_attr(value: Any, where: str) -> Any:
    """An attribute value as a Python bool/int/float/str; BufferFileError for anything else."""
    if isinstance(value, bytes):
        try:
            return value.decode("utf-8")
        except UnicodeDecodeError:
            raise BufferFileError(f"attribute {where} is not UTF-8 text") from None
    if isinstance(value, np.generic) and value.dtype.kind in "biufU":
        value = value.item()
    if isinstance(value, bool | int | float | str):
        return value
    raise BufferFileError(f"attribute {where} is not a plain number, bool or text")


def _dataset_dtype(ds: h5py.Dataset, path: str) -> str:
    dtype = ds.dtype
    if h5py.check_string_dtype(dtype) is not None:
        info = h5py.check_string_dtype(dtype)
        if info.length is not None or info.encoding != "utf-8":
            raise BufferFileError(f"'{path}' holds strings that are not variable-length UTF-8")
        return "str"
    if dtype.kind in _NUMERIC or dtype.kind == "S":
        if dtype.fields is not None or dtype.subdtype is not None:
            raise BufferFileError(f"'{path}' has a structured dtype {dtype}")
        return dtype.str
    raise BufferFileError(f"'{path}' has unsupported dtype {dtype}")


def _check_storage(ds: h5py.Dataset, path: str) -> None:
    if ds.is_virtual:
        raise BufferFileError(f"'{path}' is a virtual dataset (it reads other datasets or files)")
    if ds.id.get_create_plist().get_external_count() > 0:
        raise BufferFileError(f"'{path}' keeps its data in external files")


def inventory(f: h5py.File) -> list[Entry]:
    """Every object of ``f`` (hard links only), checked as the module docstring says."""
    entries: list[Entry] = []
    stack: list[tuple[str, h5py.Group]] = [("", f)]
    while stack:
        prefix, group = stack.pop()
        entries.append(Entry(prefix or "/", True, (), "", _attrs(group, prefix or "/")))
        for name in sorted(group):
            path = f"{prefix}/{name}"
            link = group.get(name, getlink=True)
            if not isinstance(link, h5py.HardLink):
                kind = type(link).__name__
                raise BufferFileError(f"'{path}' is a {kind}; buffer files hold only data")
            item = group.get(name)
            if isinstance(item, h5py.Group):
                stack.append((path, item))
            elif isinstance(item, h5py.Dataset):
                _check_storage(item, path)
                entries.append(
                    Entry(
                        path,
                        False,
                        tuple(item.shape),
                        _dataset_dtype(item, path),
                        _attrs(item, path),
                    )
                )
            else:
                raise BufferFileError(f"'{path}' is neither a group nor a dataset")
    entries.sort(key=lambda e: e.path)
    return entries


def _attrs(obj: h5py.HLObject, path: str) -> tuple[tuple[str, Any], ...]:
    out = []
    for key in sorted(obj.attrs):
        out.append((key, plain_attr(obj.attrs[key], f"{path}@{key}")))
    return tuple(out)


def _crc_of_file(fh: Any, start: int) -> tuple[int, int]:
    fh.seek(start)
    crc, size = 0, 0
    while chunk := fh.read(1 << 22):
        crc = zlib.crc32(chunk, crc)
        size += len(chunk)
    return crc, size


def seal(path: str) -> None:
    """Write the header into the user block of the HDF5 file at ``path`` (made with
    ``userblock_size=SEAL_BYTES``)."""
    with open(path, "r+b") as fh:
        crc, size = _crc_of_file(fh, SEAL_BYTES)
        header = _MAGIC + json.dumps({"bytes": size, "crc32": crc}).encode("ascii") + b"\n"
        fh.seek(0)
        fh.write(header.ljust(SEAL_BYTES, b"\0"))
        fh.flush()
        os.fsync(fh.fileno())


def check_seal(path: str) -> bool:
    """Verify the header of the file at ``path``: True if it holds, False if the file
    has none (format 1), BufferFileError if it does not hold."""
    with open(path, "rb") as fh:
        head = fh.read(SEAL_BYTES)
        if not head.startswith(_MAGIC):
            return False
        line = head[len(_MAGIC) :].split(b"\n", 1)[0]
        try:
            fields = json.loads(line.decode("ascii"))
            size, crc = int(fields["bytes"]), int(fields["crc32"])
        except (ValueError, KeyError, TypeError, UnicodeDecodeError):
            raise BufferFileError("its checksum header is damaged") from None
        actual_crc, actual_size = _crc_of_file(fh, SEAL_BYTES)
    if actual_size != size:
        raise BufferFileError(
            f"does not match its checksum header: {actual_size} bytes follow it, "
            f"not {size} (truncated or changed)"
        )
    if actual_crc != crc:
        raise BufferFileError("does not match its checksum: it was changed or damaged")
    return True


# -- declared data that is not in the file -----------------------------------------------------


def check_stored(ds: h5py.Dataset, path: str, ranges: list[tuple[int, int]]) -> None:
    """Refuse ``ds`` unless its rows ``ranges`` (``[lo, hi)`` of the first axis) are stored.

    Contiguous data is stored whole or not at all; chunked data chunk by chunk,
    and every chunk that holds a row to be read must be there. Counted from the
    chunk index only: nothing of the data is read or allocated.
    """
    rows = _merged([(lo, hi) for lo, hi in ranges if hi > lo])
    if not rows or ds.size == 0:
        return
    plist = ds.id.get_create_plist()
    layout = plist.get_layout()
    if layout == h5py.h5d.COMPACT:
        return  # kept in the object's header, always there
    if layout == h5py.h5d.CONTIGUOUS:
        if ds.id.get_storage_size() == 0:
            raise BufferFileError(
                f"'{path}' declares {_declared(ds)} that the file does not hold (never written)"
            )
        return
    if layout != h5py.h5d.CHUNKED:
        raise BufferFileError(f"'{path}' has an unknown storage layout")
    chunks = ds.chunks
    per_row = math.prod(-(-n // c) for n, c in zip(ds.shape[1:], chunks[1:], strict=True))
    need = [(lo // chunks[0], (hi - 1) // chunks[0] + 1) for lo, hi in rows]
    need = _merged(need)
    wanted = sum(hi - lo for lo, hi in need) * per_row
    have = ds.id.get_num_chunks()
    if have < wanted:
        raise BufferFileError(
            f"'{path}' declares {_declared(ds)}, of which the rows to be read need {wanted} "
            f"chunks; the file holds {have} (the others were never written)"
        )
    counts: dict[int, int] = {}

    def count(info: Any) -> None:
        if info.size:
            k = info.chunk_offset[0] // chunks[0]
            counts[k] = counts.get(k, 0) + 1

    ds.id.chunk_iter(count)
    for lo, hi in need:
        for k in range(lo, hi):  # at most `have` of them, as checked above
            if counts.get(k, 0) < per_row:
                first = k * chunks[0]
                raise BufferFileError(
                    f"'{path}' declares rows {first} to {min(first + chunks[0], ds.shape[0]) - 1} "
                    "that the file does not hold (never written)"
                )


def _merged(ranges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    out: list[tuple[int, int]] = []
    for lo, hi in sorted(ranges):
        if out and lo <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], hi))
        else:
            out.append((lo, hi))
    return out


def _declared(ds: h5py.Dataset) -> str:
    return f"{ds.shape} values ({ds.size * ds.dtype.itemsize} bytes)"


# -- how much memory this process can take -------------------------------------------------------

_UNLIMITED = 1 << 60


def memory_budget() -> int:
    """Bytes this process can still allocate, about: the least of what its address-space
    limit leaves (``RLIMIT_AS`` less what it maps), what its cgroup's memory limit
    leaves, and the available memory (``MemAvailable``); the physical memory where
    none of these can be read."""
    limits = [_rlimit_left(), _cgroup_left(), _meminfo_available()]
    known = [n for n in limits if n is not None]
    if not known:
        try:
            return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
        except (ValueError, OSError, AttributeError):
            return 1 << 40
    return max(0, min(known))


def _read_int(path: str) -> int | None:
    try:
        with open(path, encoding="ascii") as fh:
            text = fh.read().strip()
    except (OSError, UnicodeDecodeError):
        return None
    if text == "max":
        return _UNLIMITED
    try:
        return int(text)
    except ValueError:
        return None


def _rlimit_left() -> int | None:
    try:
        import resource
    except ImportError:  # Windows
        return None
    soft = resource.getrlimit(resource.RLIMIT_AS)[0]
    if soft == resource.RLIM_INFINITY or soft >= _UNLIMITED:
        return None
    return soft - _status_kib("VmSize") * 1024


def _status_kib(field: str) -> int:
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


def _cgroup_left() -> int | None:
    pairs = [
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),  # v2
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",  # v1
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ]
    for limit_path, usage_path in pairs:
        limit = _read_int(limit_path)
        if limit is None:
            continue
        if limit >= _UNLIMITED:
            return None
        return limit - (_read_int(usage_path) or 0)
    return None


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None
