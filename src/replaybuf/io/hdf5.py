"""Saving buffers to HDF5 and loading them back, safely.

A file holds a buffer's configuration and its whole state, the same two
things a pickle holds (:meth:`ComposedReplayBuffer.state_dict`).

Layout (``FORMAT_VERSION`` 2)::

    /            attrs: format="replaybuf-buffer", format_version, buffer_class,
                        library_version
    /config      attrs: the configuration (BufferConfig.to_attrs: stack_num, ...,
                        sampler, sampler.alpha, transforms, hindsight.horizon, ...);
                 dataset capacities (one per lane)
    /lanes/...   lane state arrays (cursor, lengths, last, ep_len, ep_start,
                 ep_return, capacity, generation)
    /data/...    the column tree: groups for nested keys, one dataset per column
    /rng/...     MT19937 states of the sampling generators (keys, pos, gauss)
    /sampler/... the sampler's state: arrays as datasets, numbers as attributes

Format 1 (replaybuf 0.1.0) had the same ``/lanes``, ``/data`` and ``/rng``,
the sampler settings and maximum priorities among the ``/config`` attributes
and the priorities in ``/extra/priorities``; it is still read.

Nothing is pickled and only plain numeric, bool and string datasets are read,
so loading an untrusted file runs no code. Every check happens before the
buffer object is handed out: a load either returns a whole buffer or raises
:class:`BufferFileError`. Saves write a temporary file next to the target and
rename it over the target, so a crash never leaves a half-written file.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from replaybuf.buffer.config import BufferConfig
from replaybuf.errors import BufferFileError, BufferFileNotFoundError
from replaybuf.io.registry import buffer_class

if TYPE_CHECKING:
    from replaybuf.buffer.composed import ComposedReplayBuffer

FORMAT = "replaybuf-buffer"
FORMAT_VERSION = 2
_COMPRESSIONS = (None, "gzip", "lzf")
_STR_KIND = "str"
_PARTS = ("lanes", "rng", "sampler")


# -- saving ------------------------------------------------------------------------------------


def save(
    buffer: ComposedReplayBuffer, path: str | os.PathLike[str], compression: str | None
) -> None:
    """Write ``buffer`` to ``path`` atomically."""
    if compression not in _COMPRESSIONS:
        raise ValueError(f"compression must be one of {_COMPRESSIONS}, got {compression!r}")
    target = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(target))
    with buffer.locked_state() as state:
        columns = _columns_to_save(state["data"])
        fd, tmp = tempfile.mkstemp(
            dir=folder, prefix="." + os.path.basename(target) + ".", suffix=".tmp"
        )
        os.close(fd)
        try:
            with h5py.File(tmp, "w") as f:
                _write(f, type(buffer).__name__, buffer.config, state, columns, compression)
            with open(tmp, "rb") as fh:
                os.fsync(fh.fileno())
            os.replace(tmp, target)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise


def _columns_to_save(tree: Mapping[str, Any]) -> list[tuple[str, np.ndarray, bool]]:
    """``(path, array, is_str)`` per column; refuses what HDF5 cannot hold without pickling."""
    out = []
    for path, arr in _leaves(tree, ""):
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
    columns: list[tuple[str, np.ndarray, bool]],
    compression: str | None,
) -> None:
    from replaybuf import __version__

    f.attrs["format"] = FORMAT
    f.attrs["format_version"] = FORMAT_VERSION
    f.attrs["buffer_class"] = class_name
    f.attrs["library_version"] = __version__
    group = f.create_group("config")
    group.create_dataset("capacities", data=np.array(config.capacities, dtype=np.int64))
    for key, value in config.to_attrs().items():
        group.attrs[key] = value
    for part in _PARTS:
        group = f.create_group(part)
        for key, value in state[part].items():
            if isinstance(value, np.ndarray):
                group.create_dataset(key, data=value)
            else:
                group.attrs[key] = value
    data = f.create_group("data")
    for path in _groups(state["data"], ""):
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


# -- loading -----------------------------------------------------------------------------------


def load(
    cls: type[ComposedReplayBuffer],
    path: str | os.PathLike[str],
    compute_reward_fn: Any = None,
) -> ComposedReplayBuffer:
    """Read a buffer written by :func:`save`; raise :class:`BufferFileError` for anything else."""
    target = os.fspath(path)
    if not os.path.exists(target):
        raise BufferFileNotFoundError(f"no buffer file at {target}")
    try:
        f = h5py.File(target, "r")
    except OSError as exc:
        raise BufferFileError(f"{target} is not a readable HDF5 file ({exc})") from None
    with f:
        try:
            file_cls, config, state = _read(cls, f, target, compute_reward_fn)
        except BufferFileError:
            raise
        except (KeyError, OSError, ValueError, TypeError, RuntimeError, AttributeError) as exc:
            raise BufferFileError(f"{target} is damaged or incomplete: {exc}") from None
        try:
            # Numeric columns are still datasets: they are read into the new buffer here.
            return file_cls.from_state(config, state)
        except OSError as exc:
            raise BufferFileError(f"{target} is damaged or incomplete: {exc}") from None
        except (ValueError, TypeError, KeyError) as exc:
            raise BufferFileError(f"{target} holds an inconsistent buffer: {exc}") from None


def _read(
    cls: type[ComposedReplayBuffer], f: h5py.File, target: str, compute_reward_fn: Any
) -> tuple[type[ComposedReplayBuffer], BufferConfig, dict[str, Any]]:
    if f.attrs.get("format") != FORMAT:
        raise BufferFileError(f"{target} is not a replaybuf buffer file (no '{FORMAT}' marker)")
    version = f.attrs.get("format_version", -1)
    if isinstance(version, np.generic):
        version = version.item()
    if isinstance(version, bool) or not isinstance(version, int):
        raise BufferFileError(f"{target} has an invalid format version {version!r}")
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
    config_group = _group(f, "config")
    attrs = {k: _plain(v) for k, v in config_group.attrs.items()}
    capacities = _numeric(config_group.get("capacities"), "config/capacities", "iu")
    if capacities.ndim != 1 or capacities.size == 0 or (capacities < 1).any():
        raise BufferFileError(f"{target}: lane capacities {capacities.tolist()} are invalid")
    maxsize = int(capacities.sum())
    state: dict[str, Any] = {
        "lanes": _part(_group(f, "lanes"), "lanes", "biuf"),
        "data": _read_tree(_group(f, "data"), maxsize, ""),
        "rng": _part(_group(f, "rng"), "rng", "uif"),
    }
    code = {"hindsight": {"compute_reward_fn": compute_reward_fn}}
    if version == 1:
        config, state["sampler"] = _config_v1(name, capacities, attrs, f, code)
    else:
        config = BufferConfig.from_attrs(capacities.tolist(), attrs, code)
        state["sampler"] = _part(_group(f, "sampler"), "sampler", "biuf")
    return file_cls, config, state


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
    f: h5py.File,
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
        extra = _group(f, "extra")
        sampler = {k: attrs[k] for k in ("beta", "max_prio", "min_prio")}
        sampler["priorities"] = _numeric(extra.get("priorities"), "extra/priorities", "biuf")
    else:
        plain["sampler"] = "uniform"
    if "horizon" in attrs:
        plain.update(transforms="hindsight", **{
            f"hindsight.{k}": attrs[k] for k in ("horizon", "future_k")
        })  # fmt: skip
    return BufferConfig.from_attrs(capacities.tolist(), plain, code), sampler


def _group(parent: h5py.Group, name: str) -> h5py.Group:
    item = parent.get(name, getlink=True)
    if item is None:
        raise KeyError(f"'{name}' is missing")
    if not isinstance(item, h5py.HardLink):
        raise BufferFileError(f"'{name}' is a link; buffer files hold only data")
    group = parent[name]
    if not isinstance(group, h5py.Group):
        raise BufferFileError(f"'{name}' should be a group")
    return group


def _part(group: h5py.Group, where: str, kinds: str) -> dict[str, Any]:
    """A state part: its numbers from the attributes, its arrays from the datasets."""
    part: dict[str, Any] = {k: _plain(v) for k, v in group.attrs.items()}
    part.update((key, _numeric(group.get(key), f"{where}/{key}", kinds)) for key in group)
    return part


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
            if item.dtype.kind not in "biufc":
                raise BufferFileError(f"'{path}' has unsupported dtype {item.dtype}")
            arr = item  # read later, straight into the buffer's column
        if len(arr.shape) == 0 or arr.shape[0] != rows:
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
