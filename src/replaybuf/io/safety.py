"""What a buffer file may contain, checked before any of its data is read.

:func:`inventory` walks the whole file once, through the HDF5 links
themselves, and refuses anything a buffer file never holds: soft or external
links, datasets that read from other files (external raw storage) or other
datasets (virtual datasets), dtypes other than plain numbers, bools, fixed
bytes and UTF-8 strings, and attributes other than plain scalars. Each object
it lists comes with its declared shape and dtype, so sizes can be checked
before anything is allocated.

:func:`digest` is the SHA-256 of that inventory (paths, kinds, shapes, dtypes
and every attribute, in a canonical order): stored in the file's root as
``metadata_sha256``, it detects any change to the file's structure or
settings. Dataset contents carry their own ``crc32`` attribute.
"""

from __future__ import annotations

import hashlib
import json
import math
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import h5py
import numpy as np

from replaybuf.errors import BufferFileError

__all__ = ["Entry", "crc32_of", "digest", "inventory", "plain_attr"]

DIGEST_ATTR = "metadata_sha256"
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
        if path == "/" and key == DIGEST_ATTR:
            continue
        out.append((key, plain_attr(obj.attrs[key], f"{path}@{key}")))
    return tuple(out)


def digest(entries: Iterable[Entry]) -> str:
    """SHA-256 of the inventory in a canonical text form."""
    rows = [
        [e.path, e.is_group, list(e.shape), e.dtype, [[k, _canonical(v)] for k, v in e.attrs]]
        for e in entries
    ]
    text = json.dumps(rows, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def _canonical(value: Any) -> Any:
    # Tag floats so 1 and 1.0 (and NaN) differ and survive JSON exactly.
    if isinstance(value, float):
        return ["float", value.hex()]
    if isinstance(value, bool):
        return ["bool", value]
    return value


def crc32_of(parts: Iterable[Any], crc: int = 0) -> int:
    """CRC-32 of the bytes of ``parts`` (C-contiguous arrays or bytes), in order."""
    for part in parts:
        if isinstance(part, np.ndarray):
            crc = zlib.crc32(np.ascontiguousarray(part).reshape(-1).view(np.uint8).data, crc)
        else:
            crc = zlib.crc32(part, crc)
    return crc
