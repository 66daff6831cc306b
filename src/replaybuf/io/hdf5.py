"""Saving buffers to HDF5 and loading them back, safely.

A file holds a buffer's configuration and its whole state, the same two
things a pickle holds (:meth:`ComposedReplayBuffer.state_dict`).

Layout (``FORMAT_VERSION`` 4; a file without compressed columns is written as
format 3, which it equals then)::

    (header)     512 bytes: "REPLAYBUF", the length and CRC-32 of the rest
    /            attrs: format="replaybuf-buffer", format_version, buffer_class,
                        library_version
    /config      attrs: the configuration (BufferConfig.to_attrs: stack_num, ...,
                        sampler, sampler.alpha, transforms, hindsight.horizon, ...);
                 dataset capacities (one per lane)
    /lanes/...   lane state arrays (cursor, lengths, last, ep_len, ep_start,
                 ep_return, capacity, generation); attribute writes
    /data/...    the column tree: groups for nested keys, one chunked dataset per
                 column of which only the stored rows are written; an object
                 column of strings has kind "str", one of other plain data
                 (:mod:`replaybuf.io.plain`) kind "json", a JSON text per row
    /nones/...   for a string column holding None: which rows are None
    /rng/...     MT19937 states of the sampling generators (keys, pos, gauss)
    /sampler/... the sampler's state: arrays as datasets, numbers as attributes
    /compressed/ the compressed columns (``compress=``), frames as they are stored
                 (format 4, :mod:`replaybuf.io.hdf5_compressed`)

The file begins with a 512-byte header outside HDF5's own structures (an HDF5
user block) that holds the length and CRC-32 of everything after it
(:func:`replaybuf.io.safety.seal`): a changed byte anywhere is detected before
HDF5 parses the file, so corrupted internal structures never reach libhdf5
(which hangs or crashes on some).

Format 2 is format 3 without "json" columns (it is read as such). Format 1
(replaybuf 0.1.0) had the same ``/lanes``, ``/data`` and ``/rng``,
the sampler settings and maximum priorities among the ``/config`` attributes
and the priorities in ``/extra/priorities``, and no header; it is still read.

Files written by Tianshou's ``save_hdf5`` (no header, no marker) are recognised
by their layout and read by :mod:`replaybuf.io.tianshou_files`.

Loading runs no code from the file and never half-loads: the path must be a
regular file; the header's checksum must hold; the whole structure is
inventoried and checked (links, external or virtual storage, dtypes,
attributes, declared sizes against the lanes and the memory this process can
allocate, declared rows that are not stored in the file) before any data is
read or allocated; data is read straight into the
new buffer, which is returned only once every part and their consistency were
checked. Anything wrong is a :class:`BufferFileError` naming what.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from replaybuf.buffer.config import BufferConfig
from replaybuf.core.atomic import replace_atomically
from replaybuf.core.compressed import CompressedColumn, CompressedRows
from replaybuf.errors import BufferFileError, BufferFileNotFoundError
from replaybuf.io import plain, tianshou_files
from replaybuf.io.registry import buffer_class
from replaybuf.io.safety import (
    SEAL_BYTES,
    Entry,
    check_seal,
    check_stored,
    inventory,
    memory_budget,
    plain_attr,
    seal,
)

if TYPE_CHECKING:
    from replaybuf.buffer.composed import ComposedReplayBuffer

FORMAT = "replaybuf-buffer"
FORMAT_VERSION = 4
# Files without compressed columns are written as format 3 (older versions read them).
_PLAIN_VERSION = 3
_COMPRESSIONS = (None, "gzip", "lzf")
_STR_KIND = "str"
_JSON_KIND = "json"
_PARTS = ("lanes", "rng", "sampler")
_TOP = frozenset({"config", "lanes", "data", "nones", "rng", "sampler"})
_TOP_V4 = _TOP | {"compressed"}
_TOP_V1 = frozenset({"config", "lanes", "data", "rng", "extra"})


# -- saving ------------------------------------------------------------------------------------


def save(
    buffer: ComposedReplayBuffer, path: str | os.PathLike[str], compression: str | None
) -> None:
    """Write ``buffer`` to ``path`` atomically (see :mod:`replaybuf.core.atomic`)."""
    if compression not in _COMPRESSIONS:
        raise ValueError(f"compression must be one of {_COMPRESSIONS}, got {compression!r}")
    target = os.fspath(path)
    if buffer.path is not None:  # memory-mapped or shared: others may be writing
        _save_live(buffer, target, compression)
        return
    with buffer.locked_state() as state:
        columns = _columns_to_save(state["data"])
        ranges = [(lo, hi) for lo, hi in _stored_ranges(state["lanes"]) if hi > lo]

        def write(tmp: str) -> None:
            with h5py.File(tmp, "w", userblock_size=SEAL_BYTES) as f:
                _write(f, type(buffer).__name__, buffer.config, state, columns, ranges, compression)
            seal(tmp)

        replace_atomically(target, write)


def _save_live(buffer: ComposedReplayBuffer, target: str, compression: str | None) -> None:
    """A snapshot of a buffer other processes may be writing (:mod:`replaybuf.io.snapshot`)."""
    from replaybuf.io import snapshot

    name = type(buffer).__name__

    def from_state(f: h5py.File, state: dict[str, Any], ranges: list[tuple[int, int]]) -> None:
        _write(f, name, buffer.config, state, _columns_to_save(state["data"]), ranges, compression)

    def locked(tmp: str) -> None:
        # Called holding the buffer's lock: locked_state() takes it again (re-entrant).
        with buffer.locked_state() as state:
            ranges = [(lo, hi) for lo, hi in _stored_ranges(state["lanes"]) if hi > lo]
            with h5py.File(tmp, "w", userblock_size=SEAL_BYTES) as f:
                from_state(f, state, ranges)

    def write(tmp: str) -> None:
        snapshot.write_live(buffer, tmp, from_state, locked)
        seal(tmp)

    replace_atomically(target, write)


def _stored_ranges(lanes: Mapping[str, Any]) -> list[tuple[int, int]]:
    """``[start, stop)`` of each lane's stored slots, from a lane state (a lane fills from 0)."""
    caps = np.asarray(lanes["capacity"], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(caps)[:-1]])
    lengths = np.asarray(lanes["lengths"], dtype=np.int64)
    return [(int(s), int(s + n)) for s, n in zip(starts, lengths, strict=True)]


def _columns_to_save(tree: Mapping[str, Any]) -> list[tuple[str, np.ndarray, str]]:
    """``(path, array, kind)`` per column; refuses what HDF5 cannot hold without pickling.

    ``kind`` is "" (a numeric or text array), "str" (objects: strings and None)
    or "json" (objects: other plain data).
    """
    out = []
    for path, arr in _leaves(tree, ""):
        if type(arr) is CompressedColumn or type(arr) is CompressedRows:
            continue  # kept compressed: written by _write from the tree
        if arr.dtype.kind == "O":
            flat = arr.reshape(-1)
            if all(isinstance(v, str) or v is None for v in flat):
                if any(isinstance(v, str) and "\0" in v for v in flat):
                    raise TypeError(f"column '{path}' holds a string with a NUL character")
                out.append((path, arr, _STR_KIND))
                continue
            for v in flat:
                bad = plain.first_unplain(v)
                if bad is not plain.PLAIN:
                    raise TypeError(
                        f"column '{path}' holds an object of type {type(bad).__name__}; "
                        "replaybuf files store no pickles, only plain data (None, bools, numbers, "
                        "strings, lists and dicts of these): drop the key or store its fields"
                    )
            out.append((path, arr, _JSON_KIND))
        elif arr.dtype.kind in "biufcSU":
            out.append((path, arr, ""))
        else:
            raise TypeError(f"column '{path}' has dtype {arr.dtype}, which cannot be saved")
    return out


def _leaves(tree: Mapping[str, Any], prefix: str) -> list[tuple[str, np.ndarray]]:
    """Every leaf with its path; refuses keys that are not single HDF5 names."""
    out: list[tuple[str, np.ndarray]] = []
    for key, child in tree.items():
        if "/" in key or key in ("", "."):
            raise ValueError(f"key '{prefix}{key}' cannot be saved as an HDF5 name")
        if isinstance(child, Mapping):
            out += _leaves(child, f"{prefix}{key}/")
        else:
            out.append((prefix + key, child))
    return out


def _groups(tree: Mapping[str, Any], prefix: str) -> list[str]:
    out = []
    for key, child in tree.items():
        if isinstance(child, Mapping):
            out.append(prefix + key)
            out += _groups(child, f"{prefix}{key}/")
    return out


def _write(
    f: h5py.File,
    class_name: str,
    config: BufferConfig,
    state: Mapping[str, Any],
    columns: list[tuple[str, np.ndarray, str]],
    ranges: list[tuple[int, int]],
    compression: str | None,
) -> None:
    from replaybuf import __version__

    packed = [
        (path, leaf)
        for path, leaf in _leaves(state["data"], "")
        if type(leaf) is CompressedColumn or type(leaf) is CompressedRows
    ]
    f.attrs["format"] = FORMAT
    f.attrs["format_version"] = FORMAT_VERSION if packed else _PLAIN_VERSION
    f.attrs["buffer_class"] = class_name
    f.attrs["library_version"] = __version__
    group = f.create_group("config")
    _whole_dataset(group, "capacities", np.array(config.capacities, dtype=np.int64))
    for key, value in config.to_attrs().items():
        group.attrs[key] = value
    # Per-slot state (generations, priorities) of a buffer far from full is mostly
    # zeros: the fast LZF filter keeps it from dominating the file; a fuller buffer's
    # is stored plain, as it reads back faster.
    sparse = 2 * sum(hi - lo for lo, hi in ranges) < sum(config.capacities)
    if sparse and compression is None:
        compression = "lzf"  # the unwritten rest of a chunk then takes no room either
    for part in _PARTS:
        group = f.create_group(part)
        for key, value in state[part].items():
            if isinstance(value, np.ndarray):
                _whole_dataset(group, key, value, sparse and value.nbytes >= 1 << 16)
            else:
                group.attrs[key] = value
    data = f.create_group("data")
    nones = f.create_group("nones")
    for path in _groups(state["data"], ""):
        data.require_group(path)
    for path, arr, kind in columns:
        if kind == _JSON_KIND:
            text = _column_dataset(data, path, arr.shape, h5py.string_dtype(), compression)
            text.attrs["kind"] = _JSON_KIND
            _write_rows(text, [_json_rows(arr[lo:hi]) for lo, hi in ranges], ranges)
        elif kind == _STR_KIND:
            text = _column_dataset(data, path, arr.shape, h5py.string_dtype(), compression)
            text.attrs["kind"] = _STR_KIND
            is_none = _nones(arr)
            _write_rows(text, [_utf8(arr[lo:hi]) for lo, hi in ranges], ranges)
            if is_none.any():
                mask = _column_dataset(nones, path, arr.shape, np.dtype(bool), compression)
                _write_rows(mask, [is_none[lo:hi] for lo, hi in ranges], ranges)
        elif arr.dtype.kind == "U":
            encoded = np.char.encode(arr, "utf-8")
            ds = _column_dataset(data, path, arr.shape, encoded.dtype, compression)
            ds.attrs["kind"] = "unicode"
            _write_rows(ds, [encoded[lo:hi] for lo, hi in ranges], ranges)
        else:
            ds = _column_dataset(data, path, arr.shape, arr.dtype, compression)
            _write_rows(ds, [arr[lo:hi] for lo, hi in ranges], ranges)
    if packed:
        from replaybuf.io import hdf5_compressed

        hdf5_compressed.write(f, packed, ranges)


def _whole_dataset(group: h5py.Group, name: str, value: np.ndarray, compress: bool = False) -> None:
    group.create_dataset(name, data=value, compression="lzf" if compress else None)


_CHUNK_BYTES = 1 << 20


def _column_dataset(
    group: h5py.Group, path: str, shape: tuple[int, ...], dtype: Any, compression: str | None
) -> h5py.Dataset:
    # Chunked, so rows never written (slots holding nothing) take no room in the file;
    # chunks of whole rows (about 1 MiB), so stored rows read back in big pieces.
    row_bytes = max(1, int(np.prod(shape[1:], dtype=np.int64)) * np.dtype(dtype).itemsize)
    rows = max(1, min(shape[0], _CHUNK_BYTES // row_bytes))
    chunks = (rows, *shape[1:])
    return group.create_dataset(
        path, shape=shape, dtype=dtype, chunks=chunks, compression=compression
    )


def _write_rows(ds: h5py.Dataset, parts: list[np.ndarray], ranges: list[tuple[int, int]]) -> None:
    for part, (lo, hi) in zip(parts, ranges, strict=True):
        ds[lo:hi] = part


def _nones(arr: np.ndarray) -> np.ndarray:
    """Where an object array holds None."""
    return np.array([v is None for v in arr.reshape(-1)], dtype=bool).reshape(arr.shape)


def _json_rows(arr: np.ndarray) -> np.ndarray:
    return np.array([plain.encode(v) for v in arr.reshape(-1)], dtype=object).reshape(arr.shape)


def _utf8(arr: np.ndarray) -> np.ndarray:
    return np.array(["" if v is None else v for v in arr.reshape(-1)], dtype=object).reshape(
        arr.shape
    )


# -- loading -----------------------------------------------------------------------------------


def load(
    cls: type[ComposedReplayBuffer],
    path: str | os.PathLike[str],
    compute_reward_fn: Any = None,
    max_bytes: int | None = None,
    drop_unknown: bool = False,
) -> ComposedReplayBuffer:
    """Read a buffer written by :func:`save`, or by Tianshou's ``save_hdf5``
    (:mod:`replaybuf.io.tianshou_files`); raise :class:`BufferFileError` for anything else.

    ``max_bytes`` bounds the memory the file's columns may claim (default:
    what this process can allocate, :func:`replaybuf.io.safety.memory_budget`).
    ``drop_unknown`` (Tianshou's files only) drops the keys that hold values
    outside the allow-list instead of refusing.
    """
    target = os.fspath(path)
    _check_regular(target)
    try:
        sealed = check_seal(target)  # before HDF5 parses a byte of the file
    except BufferFileError as exc:
        raise BufferFileError(f"{target}: {exc}") from None
    try:
        f = h5py.File(target, "r")
    except OSError as exc:
        raise BufferFileError(f"{target} is not a readable HDF5 file ({exc})") from None
    with f:
        try:
            if not sealed and tianshou_files.looks_like_tianshou(f):
                budget = memory_budget() if max_bytes is None else max_bytes
                file_cls, config, state = tianshou_files.read(
                    cls, f, compute_reward_fn, budget, drop_unknown
                )
            else:
                file_cls, config, state = _read(
                    cls, f, target, compute_reward_fn, max_bytes, sealed
                )
        except BufferFileError as exc:
            raise BufferFileError(f"{target}: {exc}") from None
        except (KeyError, OSError, ValueError, TypeError, RuntimeError, AttributeError) as exc:
            raise BufferFileError(f"{target} is damaged or incomplete: {exc}") from None
        except MemoryError as exc:
            raise BufferFileError(
                f"{target} needs more memory than this process has: {exc or 'out of memory'}"
            ) from None
        try:
            # Columns are still sources: they are read into the new buffer here.
            return file_cls.from_state(config, state)
        except BufferFileError as exc:
            raise BufferFileError(f"{target}: {exc}") from None
        except MemoryError as exc:  # the storage names the column and its bytes
            raise BufferFileError(
                f"{target} needs more memory than this process has: {exc} "
                "(max_bytes= bounds what a file may claim)"
            ) from None
        except OSError as exc:
            raise BufferFileError(f"{target} is damaged or incomplete: {exc}") from None
        except (ValueError, TypeError, KeyError) as exc:
            raise BufferFileError(f"{target} holds an inconsistent buffer: {exc}") from None


def _check_regular(target: str) -> None:
    """Refuse anything but a regular file before HDF5 opens it (a FIFO would hang it)."""
    try:
        info = os.stat(target)
    except FileNotFoundError:
        raise BufferFileNotFoundError(f"no buffer file at {target}") from None
    except OSError as exc:
        raise BufferFileError(f"{target} cannot be read ({exc})") from None
    if not stat.S_ISREG(info.st_mode):
        raise BufferFileError(f"{target} is not a regular file")


def _read(
    cls: type[ComposedReplayBuffer],
    f: h5py.File,
    target: str,
    compute_reward_fn: Any,
    max_bytes: int | None,
    sealed: bool,
) -> tuple[type[ComposedReplayBuffer], BufferConfig, dict[str, Any]]:
    if f.attrs.get("format") != FORMAT:
        raise BufferFileError(f"{target} is not a replaybuf buffer file (no '{FORMAT}' marker)")
    version = f.attrs.get("format_version", -1)
    if isinstance(version, np.generic):
        version = version.item()
    if isinstance(version, bool) or not isinstance(version, int):
        raise BufferFileError(f"invalid format version {version!r}")
    if version > FORMAT_VERSION:
        raise BufferFileError(
            f"uses format {version}; this replaybuf reads up to {FORMAT_VERSION}: upgrade"
        )
    if version < 1:
        raise BufferFileError(f"invalid format version {version}")
    entries = {e.path: e for e in inventory(f)}
    tops = {path.split("/")[1] for path in entries if path != "/"}
    unknown = sorted(tops - (_TOP_V1 if version == 1 else _TOP_V4 if version >= 4 else _TOP))
    if unknown:
        raise BufferFileError(f"holds objects a buffer file does not have: {unknown}")
    if version >= 2 and not sealed:
        raise BufferFileError(
            "has no checksum header (files of format 2 and later are sealed when saved)"
        )
    name = plain_attr(f.attrs.get("buffer_class", ""), "buffer_class")
    file_cls = buffer_class(name) if isinstance(name, str) else None
    if file_cls is None:
        raise BufferFileError(f"holds an unknown buffer class {name!r}")
    if issubclass(cls, file_cls) and getattr(cls, "__name__", "") == name:
        # A face of the same class in another API (replaybuf.tianshou's buffers save as
        # the replaybuf class they wrap): loading through it gives that face back.
        file_cls = cls
    if not issubclass(file_cls, cls):
        raise BufferFileError(f"holds a {name}, which is not a {cls.__name__}")
    reader = _Reader(f, entries, version)
    capacities = reader.array("config/capacities", "iu", limit=1 << 20)
    empty = capacities.tolist() == [0]  # ReplayBuffer(0)
    if capacities.ndim != 1 or capacities.size == 0 or ((capacities < 1).any() and not empty):
        raise BufferFileError(f"lane capacities {capacities.tolist()[:8]} are invalid")
    if capacities.max() > 2**48 or capacities.sum() > 2**48:
        raise BufferFileError("lane capacities are beyond any buffer's size")
    maxsize = int(capacities.sum())
    lanes_limit = 8 * (maxsize + capacities.size) + 4096
    attrs = reader.attrs("config")
    state: dict[str, Any] = {
        "lanes": reader.part("lanes", "biuf", lanes_limit),
        "rng": reader.part("rng", "iuf", 2 * 626 * (capacities.size + 2)),
    }
    code = {"hindsight": {"compute_reward_fn": compute_reward_fn}}
    if version == 1:
        config, state["sampler"] = _config_v1(name, capacities, attrs, reader, lanes_limit, code)
    else:
        config = BufferConfig.from_attrs(capacities.tolist(), attrs, code)
        state["sampler"] = reader.part("sampler", "biuf", lanes_limit)
    budget = memory_budget() if max_bytes is None else max_bytes
    state["data"] = reader.columns(maxsize, budget)
    if "/compressed" in entries:
        from replaybuf.io import hdf5_compressed

        packed, _ = hdf5_compressed.read(f, entries, capacities, max(budget - reader.used, 0))
        for key, column in packed:
            _graft(state["data"], key, column, config)
    return file_cls, config, state


def _graft(tree: dict[str, Any], key: str, column: Any, config: BufferConfig) -> None:
    """Put a compressed column read from a file at ``key`` of the column tree."""
    from replaybuf.core.compressed import compressed_path

    if compressed_path(config.compress, key, column.row_shape, column.dtype) != column.codec:
        raise BufferFileError(
            f"compressed column '{key}': the configuration (compress={config.compress!r}) "
            "does not compress it"
        )
    node = tree
    *parents, leaf = key.split("/")
    for part in parents:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise BufferFileError(f"compressed column '{key}': '{part}' is a column, not a group")
        node = child
    if leaf in node:
        raise BufferFileError(f"column '{key}' is stored both compressed and plain")
    node[leaf] = column


class _Reader:
    """Reads checked parts of an inventoried file."""

    def __init__(self, f: h5py.File, entries: dict[str, Entry], version: int) -> None:
        self.f, self.entries, self.version = f, entries, version
        self.used = 0  # bytes the columns read so far claim

    def _entry(self, path: str, group: bool) -> Entry:
        entry = self.entries.get("/" + path)
        if entry is None:
            raise KeyError(f"'{path}' is missing")
        if entry.is_group != group:
            raise BufferFileError(f"'{path}' should be a {'group' if group else 'dataset'}")
        return entry

    def attrs(self, path: str) -> dict[str, Any]:
        return dict(self._entry(path, True).attrs)

    def array(self, path: str, kinds: str, limit: int) -> np.ndarray:
        """A whole small dataset, its size and dtype checked before it is read."""
        entry = self._entry(path, False)
        if entry.dtype == "str" or np.dtype(entry.dtype).kind not in kinds:
            raise BufferFileError(f"'{path}' has unsupported dtype {entry.dtype}")
        if entry.size > limit:
            raise BufferFileError(f"'{path}' declares {entry.size} values, more than it can hold")
        return np.asarray(self.f[path][()])

    def part(self, path: str, kinds: str, limit: int) -> dict[str, Any]:
        """A state part: its numbers from the attributes, its arrays from the datasets."""
        part: dict[str, Any] = dict(self._entry(path, True).attrs)
        for key in self.f[path]:
            part[key] = self.array(f"{path}/{key}", kinds, limit)
        return part

    def columns(self, rows: int, budget: int) -> dict[str, Any]:
        """The column tree as sources; declared sizes checked against ``rows`` and ``budget``."""
        self._entry("data", True)
        total = 0
        tree: dict[str, Any] = {}
        for path, entry in self.entries.items():
            if not path.startswith("/data/") or entry.is_group:
                continue
            key = path[len("/data/") :]
            if len(entry.shape) == 0 or entry.shape[0] != rows:
                raise BufferFileError(f"column '{key}' has {entry.shape[:1]} rows, expected {rows}")
            kind = dict(entry.attrs).get("kind", "")
            if kind in (_STR_KIND, _JSON_KIND):
                if kind == _JSON_KIND and self.version < 3:
                    raise BufferFileError(f"column '{key}': JSON columns need format 3")
                if entry.dtype != "str":
                    raise BufferFileError(f"column '{key}' claims strings but is {entry.dtype}")
                itemsize = 8
            elif kind == "unicode":
                if not entry.dtype.startswith("|S"):
                    raise BufferFileError(f"column '{key}' claims text but is {entry.dtype}")
                itemsize = 4 * np.dtype(entry.dtype).itemsize
            elif entry.dtype == "str" or np.dtype(entry.dtype).kind not in "biufc":
                raise BufferFileError(f"column '{key}' has unsupported dtype {entry.dtype}")
            else:
                itemsize = np.dtype(entry.dtype).itemsize
            total += entry.size * itemsize
            if total > budget:
                raise BufferFileError(
                    f"its columns need more than {budget / 2**30:.1f} GiB of memory "
                    "(pass max_bytes= to load_hdf5 to allow more)"
                )
            node = tree
            *parents, leaf = key.split("/")
            for part in parents:
                node = node.setdefault(part, {})
            none_entry = self.entries.get("/nones/" + key)
            node[leaf] = _ColumnSource(self.f, key, entry, kind, none_entry, self.version)
        self.used = total
        for path, entry in self.entries.items():  # empty nested groups (info with no keys)
            if path.startswith("/data/") and entry.is_group:
                node = tree
                for part in path[len("/data/") :].split("/"):
                    node = node.setdefault(part, {})
                if not isinstance(node, dict):
                    raise BufferFileError(f"'{path}' is both a column and a group")
        return tree


class _ColumnSource:
    """One column of a file, read (stored rows only) straight into the buffer's array."""

    def __init__(
        self,
        f: h5py.File,
        key: str,
        entry: Entry,
        kind: str,
        nones: Entry | None,
        version: int,
    ) -> None:
        self.f, self.key, self.entry, self.kind, self.nones, self.version = (
            f,
            key,
            entry,
            kind,
            nones,
            version,
        )
        self.shape = entry.shape
        if kind in (_STR_KIND, _JSON_KIND):
            self.dtype = np.dtype(object)
        elif kind == "unicode":
            self.dtype = np.dtype(f"<U{np.dtype(entry.dtype).itemsize}")
        else:
            self.dtype = np.dtype(entry.dtype)
        if nones is not None and (nones.shape != entry.shape or nones.dtype != "|b1"):
            raise BufferFileError(f"'nones/{key}' does not fit column '{key}'")

    def check_rows(self, ranges: list[tuple[int, int]]) -> None:
        """Refuse the column if the rows ``ranges`` were declared but never written."""
        check_stored(self.f["data/" + self.key], f"data/{self.key}", ranges)
        if self.nones is not None:
            check_stored(self.f["nones/" + self.key], f"nones/{self.key}", ranges)

    def read_into(self, out: np.ndarray, ranges: list[tuple[int, int]]) -> None:
        """Fill the rows ``ranges`` of ``out`` from the file."""
        ds = self.f["data/" + self.key]
        ranges = [(lo, hi) for lo, hi in ranges if hi > lo]
        if self.kind == _STR_KIND:
            mask = self.f["nones/" + self.key] if self.nones is not None else None
            for lo, hi in ranges:
                out[lo:hi] = ds.asstr()[lo:hi]
                if mask is not None:
                    out[lo:hi][mask[lo:hi]] = None
        elif self.kind == _JSON_KIND:
            for lo, hi in ranges:
                rows = ds.asstr()[lo:hi]
                try:
                    values = [plain.decode(t) for t in rows.reshape(-1)]
                except ValueError as exc:
                    raise BufferFileError(f"column '{self.key}' holds bad JSON: {exc}") from None
                block = np.empty(len(values), dtype=object)
                for i, v in enumerate(values):
                    block[i] = v
                out[lo:hi] = block.reshape(rows.shape)
        elif self.kind == "unicode":
            for lo, hi in ranges:
                out[lo:hi] = np.char.decode(ds[lo:hi], "utf-8")
        else:
            for lo, hi in ranges:
                ds.read_direct(out, np.s_[lo:hi], np.s_[lo:hi])


# Format 1 named the layout by class; these took one row per lane.
_V1_MANAGERS = frozenset(
    {
        "ReplayBufferManager",
        "VectorReplayBuffer",
        "PrioritizedVectorReplayBuffer",
        "CachedReplayBuffer",
        "HERVectorReplayBuffer",
    }
)


def _config_v1(
    name: str,
    capacities: np.ndarray,
    attrs: dict[str, Any],
    reader: _Reader,
    limit: int,
    code: Mapping[str, Mapping[str, Any]],
) -> tuple[BufferConfig, dict[str, Any]]:
    """Configuration and sampler state of a format-1 file."""
    plain: dict[str, Any] = {
        k: attrs[k]
        for k in (
            "stack_num",
            "ignore_obs_next",
            "save_only_last_obs",
            "sample_avail",
            "random_seed",
        )
        if k in attrs
    }
    plain.update(rows_per_lane=name in _V1_MANAGERS, cached=name == "CachedReplayBuffer")
    sampler: dict[str, Any] = {}
    if "alpha" in attrs:
        plain.update(
            sampler="prioritized",
            **{f"sampler.{k}": attrs[k] for k in ("alpha", "beta", "weight_norm")},
        )
        sampler = {k: attrs[k] for k in ("beta", "max_prio", "min_prio")}
        sampler["priorities"] = reader.array("extra/priorities", "biuf", limit)
    else:
        plain["sampler"] = "uniform"
    if "horizon" in attrs:
        plain.update(transforms="hindsight", **{
            f"hindsight.{k}": attrs[k] for k in ("horizon", "future_k")
        })  # fmt: skip
    return BufferConfig.from_attrs(capacities.tolist(), plain, code), sampler
