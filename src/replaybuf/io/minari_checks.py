"""What a Minari dataset must be for :func:`~replaybuf.from_minari` to load it, and what
:func:`~replaybuf.to_minari` must be given to write one Minari reads back.

- The layout of an HDF5 dataset (:func:`check_hdf5_layout`), read before Minari reads
  any episode: every episode the metadata counts is a group of its own, reached by a
  hard link (a soft or external link, a second name for another episode's group, a
  dataset in its place are refused), holding ``observations``, ``actions``,
  ``rewards``, ``terminations`` and ``truncations`` (``infos`` optional), every
  member a hard link to a group or dataset whose data lives in this file (no
  external or virtual storage), with the step counts its attributes declare.
- The values of every episode (:func:`check_episode`), against the dataset's spaces:
  the shape and dtype a ``Box`` declares (its bounds are not checked: a dataset may
  hold observations outside them), ``Discrete`` and ``MultiDiscrete`` values that are
  whole numbers within their bounds, ``MultiBinary`` values 0 or 1, a ``Dict``'s keys;
  finite rewards; terminations and truncations 0 or 1.

Structure is a :class:`~replaybuf.BufferFileError`, values a ``ValueError``; both name
the episode and the key.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from replaybuf.errors import BufferFileError

__all__ = [
    "check_episode",
    "check_hdf5_layout",
    "check_space_round_trip",
    "check_steps",
    "check_value",
]

_REQUIRED = ("observations", "actions", "rewards", "terminations", "truncations")


def _hdf5_file(storage: Any) -> str | None:
    """The HDF5 file of a Minari storage, or None for another format."""
    if getattr(storage, "FORMAT", None) != "hdf5":
        return None
    return os.path.join(os.fspath(storage.data_path), "main_data.hdf5")


def check_hdf5_layout(ds: Any, indices: np.ndarray, obs_space: Any, act_space: Any) -> None:
    """BufferFileError unless the HDF5 file of ``ds`` holds the episodes ``indices`` as
    the module docstring says, observations and actions laid out as their spaces are
    (a ``Dict`` space's as a group of its keys). Only the layout is read, no data."""
    path = _hdf5_file(ds.storage)
    if path is None:
        return
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise BufferFileError(f"{path}: not a readable HDF5 file ({exc})") from None
    seen: dict[Any, int] = {}
    with f:
        for i in indices.tolist():
            name = f"episode_{i}"
            where = f"{path}: episode {i}"
            link = f.get(name, getlink=True)
            if link is None:
                raise BufferFileError(f"{where} is missing (no group '{name}')")
            if not isinstance(link, h5py.HardLink):
                raise BufferFileError(
                    f"{where} is a {type(link).__name__} ('{name}'): an episode must be a "
                    "group of the file itself"
                )
            group = f.get(name)
            if not isinstance(group, h5py.Group):
                raise BufferFileError(f"{where} is stored as a {type(group).__name__}, not a group")
            if group.id in seen:
                raise BufferFileError(
                    f"{where} is a second name of episode {seen[group.id]}: each episode "
                    "must be stored once"
                )
            seen[group.id] = i
            _check_episode_group(group, where, h5py)
            _check_space_layout(group["observations"], obs_space, where, "observations", h5py)
            _check_space_layout(group["actions"], act_space, where, "actions", h5py)


def _check_episode_group(group: Any, where: str, h5py: Any) -> None:
    for key in _REQUIRED:
        if group.get(key, getlink=True) is None:
            raise BufferFileError(f"{where} has no '{key}'")
    _check_members(group, where, h5py)
    steps = _rows(group["rewards"], where, "rewards")
    declared = group.attrs.get("total_steps")
    if declared is not None and (
        np.ndim(declared) or np.asarray(declared).dtype.kind not in "iu" or int(declared) != steps
    ):
        shown = declared.tolist() if isinstance(declared, np.generic | np.ndarray) else declared
        raise BufferFileError(
            f"{where}: its 'total_steps' attribute says {shown!r}, 'rewards' holds {steps}"
        )
    for key in ("terminations", "truncations"):
        if _rows(group[key], where, key) != steps:
            raise BufferFileError(f"{where}: '{key}' has not the {steps} rows of 'rewards'")
    for key, rows in (("observations", steps + 1), ("actions", steps)):
        _check_rows(group[key], rows, where, key, h5py)


def _check_space_layout(item: Any, space: Any, where: str, key: str, h5py: Any) -> None:
    from gymnasium import spaces

    if isinstance(space, spaces.Dict):
        if not isinstance(item, h5py.Group) or set(item) != set(space.spaces):
            got = sorted(item) if isinstance(item, h5py.Group) else "a dataset"
            raise BufferFileError(
                f"{where}: '{key}' holds {got}; its Dict space the keys {sorted(space.spaces)}"
            )
        for name, sub in space.spaces.items():
            _check_space_layout(item[name], sub, where, f"{key}/{name}", h5py)
    elif not isinstance(item, h5py.Dataset):
        raise BufferFileError(f"{where}: '{key}' is a group; its {space} is stored as a dataset")


def _check_members(group: Any, where: str, h5py: Any) -> None:
    """Every member of ``group`` (recursively) a hard link to a group or to a dataset
    whose data is in this file."""
    for name in group:
        link = group.get(name, getlink=True)
        path = f"{where}: '{group.name}/{name}'"
        if not isinstance(link, h5py.HardLink):
            raise BufferFileError(f"{path} is a {type(link).__name__}: episodes hold only data")
        item = group.get(name)
        if isinstance(item, h5py.Group):
            _check_members(item, where, h5py)
        elif isinstance(item, h5py.Dataset):
            if item.is_virtual:
                raise BufferFileError(f"{path} is a virtual dataset (it reads other files)")
            if item.id.get_create_plist().get_external_count() > 0:
                raise BufferFileError(f"{path} keeps its data in external files")
        else:
            raise BufferFileError(f"{path} is neither a group nor a dataset")


def _rows(item: Any, where: str, key: str) -> int:
    import h5py

    if not isinstance(item, h5py.Dataset) or len(item.shape) != 1:
        raise BufferFileError(f"{where}: '{key}' is not a dataset of one value per step")
    return int(item.shape[0])


def _check_rows(item: Any, rows: int, where: str, key: str, h5py: Any) -> None:
    if isinstance(item, h5py.Group):
        for name in item:
            _check_rows(item[name], rows, where, f"{key}/{name}", h5py)
    elif not item.shape or item.shape[0] != rows:
        raise BufferFileError(f"{where}: '{key}' has the shape {item.shape}; {rows} rows expected")


# -- values ------------------------------------------------------------------------------------


def check_value(value: Any, space: Any, rows: int, where: str) -> Any:
    """``value`` (``rows`` rows of ``space``'s elements), checked; integral floats of a
    discrete space come back as its integers. ValueError naming ``where``."""
    from gymnasium import spaces

    if isinstance(space, spaces.Dict):
        if not isinstance(value, Mapping) or set(value) != set(space.spaces):
            got = sorted(value) if isinstance(value, Mapping) else type(value).__name__
            raise ValueError(f"{where} holds {got}, its Dict space the keys {sorted(space.spaces)}")
        return {k: check_value(value[k], space.spaces[k], rows, f"{where}/{k}") for k in value}
    if isinstance(space, spaces.Text):
        return value
    arr = np.asarray(value)
    if isinstance(space, spaces.Discrete):
        return _discrete(arr, (rows,), space.start, space.start + space.n, space.dtype, where)
    if isinstance(space, spaces.MultiDiscrete):
        shape = (rows, *space.nvec.shape)
        return _discrete(arr, shape, space.start, space.start + space.nvec, space.dtype, where)
    if isinstance(space, spaces.MultiBinary):
        shape = (rows, *np.atleast_1d(space.n).tolist())
        return _discrete(arr, shape, 0, 2, space.dtype, where)
    if isinstance(space, spaces.Box):
        want = (rows, *space.shape)
        if arr.shape != want:
            raise ValueError(f"{where} has the shape {arr.shape}, its {space} needs {want}")
        if arr.dtype.kind not in "biuf" or not np.can_cast(arr.dtype, space.dtype):
            raise ValueError(f"{where} holds {arr.dtype}, which its {space} cannot hold")
    return value


def _discrete(
    arr: np.ndarray, shape: tuple[int, ...], low: Any, high: Any, dtype: Any, where: str
) -> np.ndarray:
    if arr.shape != shape:
        raise ValueError(f"{where} has the shape {arr.shape}; {shape} expected")
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"{where} holds {arr.dtype}, not whole numbers")
    if arr.dtype.kind == "f":
        bad = ~np.isfinite(arr) | (arr != np.round(arr))
        if bad.any():
            first = int(np.flatnonzero(bad)[0])
            step = int(np.argwhere(bad)[0][0])
            raise ValueError(
                f"{where} holds {arr.flat[first].item()!r} at step {step}: a discrete space "
                "holds whole numbers"
            )
        arr = arr.astype(np.int64)
    out = (arr < low) | (arr >= high)
    if out.any():
        step = int(np.argwhere(out)[0][0])
        value = arr.flat[int(np.flatnonzero(out)[0])].item()
        raise ValueError(
            f"{where} holds {value!r} at step {step}, outside its space's [{np.min(low)}, "
            f"{np.max(high)})"
        )
    return arr.astype(dtype, copy=False)


def check_episode(
    fields: Mapping[str, Any], steps: int, obs_space: Any, act_space: Any, where: str
) -> dict[str, Any]:
    """The episode's observations and actions checked against the spaces, its rewards
    finite, its flags 0 or 1 (ValueError naming ``where`` and the key)."""
    out = {
        "observations": check_value(
            fields["observations"], obs_space, steps + 1, f"{where}: observations"
        ),
        "actions": check_value(fields["actions"], act_space, steps, f"{where}: actions"),
    }
    check_steps(fields, steps, where)
    return out


def check_steps(fields: Mapping[str, Any], steps: int, where: str) -> None:
    """ValueError unless the rewards are ``steps`` finite numbers and the terminations
    and truncations ``steps`` flags."""
    rew = np.asarray(fields["rewards"])
    if rew.shape != (steps,) or rew.dtype.kind not in "biuf":
        raise ValueError(f"{where}: rewards must be {steps} numbers, got {rew.dtype} {rew.shape}")
    bad = ~np.isfinite(rew)
    if bad.any():
        step = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{where}: rewards hold {rew[step].item()!r} at step {step}; rewards are finite"
        )
    for name in ("terminations", "truncations"):
        flag = np.asarray(fields[name])
        if (
            flag.shape != (steps,)
            or flag.dtype.kind not in "biu"
            or ((flag != 0) & (flag != 1)).any()
        ):
            raise ValueError(
                f"{where}: {name} must be {steps} flags (0 or 1), got {flag.dtype} {flag.shape}"
            )


def check_space_round_trip(space: Any, what: str) -> None:
    """ValueError unless Minari can record ``space`` and read it back as it was."""
    from minari.serialization import deserialize_space, serialize_space

    try:
        back = deserialize_space(serialize_space(space))
    except Exception as exc:  # Minari raises what its serializer meets
        raise ValueError(f"Minari cannot record the {what} space {space}: {exc}") from None
    if back != space:
        raise ValueError(f"Minari records the {what} space {space} as {back}")
