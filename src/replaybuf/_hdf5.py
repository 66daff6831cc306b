"""Saving buffers to HDF5 and loading them back, safely.

Layout (``FORMAT_VERSION`` 1)::

    /                 attrs: format="replaybuf-buffer", format_version, buffer_class,
                             library_version
    /config           attrs: stack_num, ignore_obs_next, save_only_last_obs,
                             sample_avail, random_seed (+ subclass settings);
                      dataset capacities (one per lane)
    /lanes/<name>     lane state arrays (cursor, lengths, last, ep_len, ep_start, ep_return)
    /data/...         the column tree: groups for nested keys, one dataset per column
    /rng/keys,pos,gauss  MT19937 states of the sampling generators
    /extra/...        subclass state (priorities, ...)

Nothing is pickled and only plain numeric, bool and string datasets are read,
so loading an untrusted file runs no code. Every check happens before the
buffer object exists: a load either returns a whole buffer or raises
:class:`BufferFileError`. Saves write a temporary file next to the target and
rename it over the target, so a crash never leaves a half-written file.
"""

from __future__ import annotations

import os
import tempfile
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from replaybuf.errors import BufferFileError, BufferFileNotFoundError

if TYPE_CHECKING:
    from replaybuf.buffer.base import ReplayBuffer

FORMAT = "replaybuf-buffer"
FORMAT_VERSION = 1
_COMPRESSIONS = (None, "gzip", "lzf")
_STR_KIND = "str"


# -- saving ------------------------------------------------------------------------------------


def save(buffer: ReplayBuffer, path: str | os.PathLike[str], compression: str | None) -> None:
    """Write ``buffer`` to ``path`` atomically."""
    if compression not in _COMPRESSIONS:
        raise ValueError(f"compression must be one of {_COMPRESSIONS}, got {compression!r}")
    columns = _columns_to_save(buffer)
    target = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(target))
    fd, tmp = tempfile.mkstemp(
        dir=folder, prefix="." + os.path.basename(target) + ".", suffix=".tmp"
    )
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            _write(f, buffer, columns, compression)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _columns_to_save(buffer: ReplayBuffer) -> list[tuple[str, np.ndarray, bool]]:
    """``(path, array, is_str)`` per column; refuses what HDF5 cannot hold without pickling."""
    _check_names(buffer._storage.tree, "")
    out = []
    for path, arr in buffer._storage.leaves():
        if arr.dtype.kind == "O":
            flat = arr.reshape(-1)
            if not all(isinstance(v, str) or v is None for v in flat):
                raise TypeError(
                    f"column '{path}' holds Python objects; replaybuf files store no pickles "
                    "(store numbers, bools or strings)"
                )
            out.append((path, arr, True))
        elif arr.dtype.kind in "biufcSU":
            out.append((path, arr, False))
        else:
            raise TypeError(f"column '{path}' has dtype {arr.dtype}, which cannot be saved")
    return out


def _check_names(node: dict[str, Any], prefix: str) -> None:
    """Every key must be one HDF5 name: no '/' (it would nest on load), not '' or '.'."""
    for key, child in node.items():
        if "/" in key or key in ("", "."):
            raise ValueError(f"key '{prefix}{key}' cannot be saved as an HDF5 name")
        if isinstance(child, dict):
            _check_names(child, f"{prefix}{key}/")


def _write(
    f: h5py.File,
    buffer: ReplayBuffer,
    columns: list[tuple[str, np.ndarray, bool]],
    compression: str | None,
) -> None:
    from replaybuf import __version__

    f.attrs["format"] = FORMAT
    f.attrs["format_version"] = FORMAT_VERSION
    f.attrs["buffer_class"] = type(buffer).__name__
    f.attrs["library_version"] = __version__
    config = f.create_group("config")
    settings = buffer._persist_config()
    config.create_dataset("capacities", data=buffer._lanes.capacity)
    for key, value in settings.items():
        config.attrs[key] = value
    lanes = f.create_group("lanes")
    for key, value in buffer._lanes.state_dict().items():
        lanes.create_dataset(key, data=value)
    data = f.create_group("data")
    for path in buffer._storage.inner_nodes():
        data.require_group(path)
    for path, arr, is_str in columns:
        if is_str:
            text = np.array(["" if v is None else v for v in arr.reshape(-1)], dtype=object)
            ds = data.create_dataset(
                path,
                data=text.reshape(arr.shape),
                dtype=h5py.string_dtype(),
                compression=compression,
            )
            ds.attrs["kind"] = _STR_KIND
        elif arr.dtype.kind == "U":
            ds = data.create_dataset(
                path, data=np.char.encode(arr, "utf-8"), compression=compression
            )
            ds.attrs["kind"] = "unicode"
        else:
            data.create_dataset(path, data=arr, compression=compression)
    rng = f.create_group("rng")
    for key, value in buffer._streams.state_arrays().items():
        rng.create_dataset(key, data=value)
    extra = f.create_group("extra")
    for key, value in buffer._persist_extra().items():
        extra.create_dataset(key, data=value)


# -- loading -----------------------------------------------------------------------------------


def load(cls: type[ReplayBuffer], path: str | os.PathLike[str]) -> ReplayBuffer:
    """Read a buffer written by :func:`save`; raise :class:`BufferFileError` for anything else."""
    target = os.fspath(path)
    if not os.path.exists(target):
        raise BufferFileNotFoundError(f"no buffer file at {target}")
    try:
        f = h5py.File(target, "r")
    except OSError as exc:
        raise BufferFileError(f"{target} is not a readable HDF5 file ({exc})") from None
    try:
        with f:
            return _read(cls, f, target)
    except BufferFileError:
        raise
    except (KeyError, OSError, ValueError, TypeError, RuntimeError) as exc:
        raise BufferFileError(f"{target} is damaged or incomplete: {exc}") from None


def _read(cls: type[ReplayBuffer], f: h5py.File, target: str) -> ReplayBuffer:
    from replaybuf.buffer.registry import buffer_class

    if f.attrs.get("format") != FORMAT:
        raise BufferFileError(f"{target} is not a replaybuf buffer file (no '{FORMAT}' marker)")
    version = int(f.attrs.get("format_version", -1))
    if version > FORMAT_VERSION:
        raise BufferFileError(
            f"{target} uses format {version}; this replaybuf reads up to {FORMAT_VERSION}: upgrade"
        )
    if version < 1:
        raise BufferFileError(f"{target} has an invalid format version {version}")
    name = _text(f.attrs.get("buffer_class"))
    file_cls = buffer_class(name)
    if file_cls is None:
        raise BufferFileError(f"{target} holds an unknown buffer class {name!r}")
    if not issubclass(file_cls, cls):
        raise BufferFileError(f"{target} holds a {name}, which is not a {cls.__name__}")
    config = {k: _plain(v) for k, v in f["config"].attrs.items()}
    capacities = _numeric(f["config/capacities"], "config/capacities", "iu")
    if capacities.ndim != 1 or capacities.size == 0 or (capacities < 1).any():
        raise BufferFileError(f"{target}: lane capacities {capacities.tolist()} are invalid")
    lanes = {key: _numeric(ds, f"lanes/{key}", "biuf") for key, ds in f["lanes"].items()}
    maxsize = int(capacities.sum())
    tree = _read_tree(f["data"], maxsize, "")
    rngs = {key: _numeric(f[f"rng/{key}"], f"rng/{key}", "uif") for key in ("keys", "pos", "gauss")}
    extra = {key: _numeric(ds, f"extra/{key}", "biuf") for key, ds in f.get("extra", {}).items()}
    try:
        return file_cls._restore(capacities, config, lanes, tree, rngs, extra)
    except (ValueError, TypeError, KeyError) as exc:
        raise BufferFileError(f"{target} holds an inconsistent buffer: {exc}") from None


def _read_tree(group: h5py.Group, rows: int, prefix: str) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for key in group:
        path = prefix + key
        if not isinstance(group.get(key, getlink=True), h5py.HardLink):
            # Soft links may dangle; external links would read another file.
            raise BufferFileError(f"'data/{path}' is a link; buffer files hold only data")
        item = group[key]
        if isinstance(item, h5py.Group):
            tree[key] = _read_tree(item, rows, path + "/")
            continue
        kind = _text(item.attrs.get("kind", ""))
        if kind == _STR_KIND:
            if not h5py.check_string_dtype(item.dtype):
                raise BufferFileError(f"column '{path}' claims strings but is {item.dtype}")
            raw = item.asstr()[()]
            arr = np.empty(np.shape(raw), dtype=object)
            arr[...] = raw
        elif kind == "unicode":
            arr = np.char.decode(_numeric(item, path, "S"), "utf-8")
        else:
            arr = _numeric(item, path, "biufc")
        if arr.ndim == 0 or arr.shape[0] != rows:
            raise BufferFileError(f"column '{path}' has {arr.shape[:1]} rows, expected {rows}")
        tree[key] = arr
    return tree


def _numeric(ds: Any, path: str, kinds: str) -> np.ndarray:
    if not isinstance(ds, h5py.Dataset):
        raise BufferFileError(f"'{path}' should be a dataset")
    if ds.dtype.kind not in kinds:
        raise BufferFileError(f"'{path}' has unsupported dtype {ds.dtype}")
    return np.asarray(ds[()])


def _plain(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    return value


def _text(value: Any) -> str:
    value = _plain(value)
    return value if isinstance(value, str) else ""
