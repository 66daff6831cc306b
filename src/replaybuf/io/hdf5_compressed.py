"""Compressed columns in buffer files: kept compressed, checked before they are used.

A buffer with compressed columns (``compress=``) saves their frames as they
are, never decoded and encoded again, in the file's ``/compressed`` group
(format 4; a file without compressed columns stays format 3)::

    /compressed/c<k>   attrs: key (the column's key path), codec, dtype,
                       row_shape (text: "84,84"; "" for scalar rows)
        index          (rows, 4) int64: each slot's record
                       (:mod:`replaybuf.core.compress_kernels`); zeros for
                       slots that hold nothing
        arena<j>       uint8: lane j's records, packed from 0

Loading checks, before any arena byte is read or memory is taken for it:
the attributes (a known codec, a numeric dtype, a row of at least 2 bytes),
the index's shape and dtype, one arena per lane, each no larger than its
lane's rows could need (every record and its key frame at most a row each),
their sizes against the memory budget, and every index row that points at
a record: offsets and lengths inside the lane's arena, no record or key
longer than a row. Then each record is decoded once into scratch: a frame
that decodes to anything but exactly one row, including one that would
decode to more (a decompression bomb: LZ4's safe decoder stops at the row's
size), is refused. Everything refused is a :class:`BufferFileError` naming
the column.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import h5py
import numpy as np

from replaybuf.core.codecs import CODECS
from replaybuf.core.compress_kernels import INDEX_WIDTH, KINFO, KOFF, LEN, OFF
from replaybuf.core.compressed import (
    MAX_ROW_BYTES,
    MIN_ARENA,
    CompressedColumn,
    CompressedRows,
    first_damaged,
)
from replaybuf.errors import BufferFileError
from replaybuf.io.safety import Entry

__all__ = ["GROUP", "is_compressed", "read", "write"]

GROUP = "compressed"


def is_compressed(leaf: Any) -> bool:
    """Whether a column tree's leaf is a compressed column (live or as rows)."""
    return type(leaf) is CompressedColumn or type(leaf) is CompressedRows


def write(
    f: h5py.File,
    columns: list[tuple[str, Any]],
    ranges: list[tuple[int, int]],
) -> None:
    """Write ``(path, column)`` of the compressed columns; ``ranges`` are the stored slots."""
    group = f.create_group(GROUP)
    for k, (path, column) in enumerate(columns):
        # A live column's records are packed into copies (no frame is encoded again);
        # a state's rows (state_dict) are packed already.
        rows = column.copy() if type(column) is CompressedColumn else column
        index = np.array(rows.index, dtype=np.int64)
        stored = np.zeros(index.shape[0], dtype=bool)
        for lo, hi in ranges:
            stored[lo:hi] = True
        index[~stored] = 0
        g = group.create_group(f"c{k}")
        g.attrs["key"] = path
        g.attrs["codec"] = rows.codec
        g.attrs["dtype"] = rows.dtype.str
        g.attrs["row_shape"] = ",".join(str(n) for n in rows.row_shape)
        g.create_dataset("index", data=index, compression="lzf" if not stored.all() else None)
        for j, arena in enumerate(rows.arenas):
            g.create_dataset(f"arena{j}", data=np.asarray(arena, dtype=np.uint8))


def read(
    f: h5py.File,
    entries: Mapping[str, Entry],
    capacities: np.ndarray,
    budget: int,
) -> tuple[list[tuple[str, CompressedRows]], int]:
    """The compressed columns of ``f``, checked (see the module docstring), and the bytes
    they take; ``budget`` is the memory they may claim."""
    prefix = f"/{GROUP}/"
    if f"/{GROUP}" in entries and not entries[f"/{GROUP}"].is_group:
        raise BufferFileError(f"'{GROUP}' should be a group")
    caps = np.asarray(capacities, dtype=np.int64)
    edges = np.concatenate([[0], np.cumsum(caps)]).astype(np.int64)
    rows = int(edges[-1])
    names = sorted(
        {p[len(prefix) :].split("/")[0] for p in entries if p.startswith(prefix)},
        key=lambda n: (len(n), n),
    )
    out: list[tuple[str, CompressedRows]] = []
    used = 0
    seen: set[str] = set()
    for name in names:
        where = f"{GROUP}/{name}"
        group = entries.get("/" + where)
        if group is None or not group.is_group:
            raise BufferFileError(f"'{where}' should be a group of one compressed column")
        attrs = dict(group.attrs)
        key = _key(attrs.get("key"), where)
        if key in seen:
            raise BufferFileError(f"compressed column '{key}' is stored twice")
        seen.add(key)
        what = f"compressed column '{key}'"
        codec, dtype, row_shape = _kind(attrs, what)
        width = math.prod(row_shape) * dtype.itemsize
        children = {p[len("/" + where) + 1 :] for p in entries if p.startswith(f"/{where}/")}
        expected = {"index", *(f"arena{j}" for j in range(caps.size))}
        if children != expected:
            raise BufferFileError(
                f"{what} holds {sorted(children)[:8]}, not an index and one arena per lane "
                f"({caps.size})"
            )
        index_entry = entries[f"/{where}/index"]
        if index_entry.shape != (rows, INDEX_WIDTH) or index_entry.dtype != "<i8":
            raise BufferFileError(
                f"{what}: its index is {index_entry.dtype} {index_entry.shape}, not int64 "
                f"{(rows, INDEX_WIDTH)}"
            )
        sizes = []
        for j in range(caps.size):
            entry = entries[f"/{where}/arena{j}"]
            if entry.dtype != "|u1" or len(entry.shape) != 1:
                raise BufferFileError(
                    f"{what}: arena {j} is {entry.dtype} {entry.shape}, not bytes"
                )
            # Each stored record and its key frame take at most a row each.
            bound = 2 * int(caps[j]) * width + MIN_ARENA
            if entry.shape[0] > bound:
                raise BufferFileError(
                    f"{what}: arena {j} declares {entry.shape[0]} bytes, more than the "
                    f"{int(caps[j])} rows of its lane could need ({bound})"
                )
            sizes.append(int(entry.shape[0]))
        used += rows * INDEX_WIDTH * 8 + sum(sizes)
        if used > budget:
            raise BufferFileError(
                f"{what}: its frames need more than {budget / 2**30:.1f} GiB of memory "
                "(pass max_bytes= to load_hdf5 to allow more)"
            )
        index = np.empty((rows, INDEX_WIDTH), dtype=np.int64)
        if rows:
            f[f"{where}/index"].read_direct(index)
        _check_index(index, edges, np.array(sizes, dtype=np.int64), width, what)
        arenas = []
        for j, size in enumerate(sizes):
            arena = np.empty(size, dtype=np.uint8)
            if size:
                f[f"{where}/arena{j}"].read_direct(arena)
            arenas.append(arena)
        column = CompressedRows(codec, row_shape, dtype, index, arenas, edges, key)
        bad = first_damaged(column, np.flatnonzero(index[:, LEN]).astype(np.int64))
        if bad is not None:
            raise BufferFileError(
                f"{what}: the frame of slot {bad} does not decode to one row of {width} bytes"
            )
        out.append((key, column))
    return out, used


def _key(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise BufferFileError(f"'{where}' does not name its column's key (attribute 'key')")
    parts = value.split("/")
    if any(not part or part == "." for part in parts) or "\0" in value:
        raise BufferFileError(f"'{where}' names an invalid key path {value!r}")
    return value


def _kind(attrs: Mapping[str, Any], what: str) -> tuple[str, np.dtype, tuple[int, ...]]:
    """The codec, row dtype and row shape a compressed column's attributes declare."""
    codec = attrs.get("codec")
    if codec not in CODECS:
        raise BufferFileError(f"{what}: unknown codec {codec!r} (known: {list(CODECS)})")
    text = attrs.get("dtype")
    try:
        dtype = np.dtype(text) if isinstance(text, str) else None
    except TypeError:
        dtype = None
    if dtype is None or dtype.kind not in "biufc" or dtype.hasobject:
        raise BufferFileError(f"{what}: unsupported dtype {text!r}")
    shape_text = attrs.get("row_shape")
    if not isinstance(shape_text, str):
        raise BufferFileError(f"{what}: its row shape {shape_text!r} is not text")
    try:
        row_shape = tuple(int(n) for n in shape_text.split(",")) if shape_text else ()
    except ValueError:
        raise BufferFileError(f"{what}: invalid row shape {shape_text!r}") from None
    if any(n < 1 or n > MAX_ROW_BYTES for n in row_shape):
        raise BufferFileError(f"{what}: invalid row shape {row_shape}")
    width = math.prod(row_shape) * dtype.itemsize
    if not 2 <= width <= MAX_ROW_BYTES:
        raise BufferFileError(f"{what}: rows of {width} bytes cannot be compressed rows")
    return str(codec), dtype, row_shape


def _check_index(
    index: np.ndarray, edges: np.ndarray, sizes: np.ndarray, width: int, what: str
) -> None:
    """Every index row that points at a record points inside its lane's arena."""
    used = np.flatnonzero(index[:, LEN])
    if not used.size:
        return
    lane = np.searchsorted(edges, used, side="right") - 1
    size = sizes[lane]
    off, n, koff, info = (index[used, c] for c in (OFF, LEN, KOFF, KINFO))
    klen = info & 0xFFFFFFFF
    delta = (koff != off) & (n < width)
    problems = (
        ((n < 0) | (n > width), "claims a frame longer than a row ({n} bytes)"),
        ((off < 0) | (off > size - n), "has a frame past its lane's arena (offset {off})"),
        (info < 0, "has an invalid key field"),
        (delta & ((klen <= 0) | (klen > width)), "has a key frame of {klen} bytes"),
        (delta & ((koff < 0) | (koff > size - klen)), "has a key frame past its arena"),
    )
    for bad, text in problems:
        hit = np.flatnonzero(bad)
        if hit.size:
            i = int(hit[0])
            detail = text.format(n=int(n[i]), off=int(off[i]), klen=int(klen[i]))
            raise BufferFileError(f"{what}: slot {int(used[i])} {detail}")
