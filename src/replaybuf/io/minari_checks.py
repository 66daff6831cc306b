"""What a Minari dataset must be for :func:`~replaybuf.from_minari` to load it, and what
:func:`~replaybuf.to_minari` must be given to write one Minari reads back.

- The layout of an HDF5 dataset (:func:`check_hdf5_layout`), read before Minari reads
  any episode: every episode the metadata counts is a group of its own, reached by a
  hard link (a soft or external link, a second name for another episode's group, a
  dataset in its place are refused), holding ``observations``, ``actions``,
  ``rewards``, ``terminations`` and ``truncations`` (``infos`` optional), every
  member a hard link to a group or dataset whose data lives in this file (no
  external or virtual storage), observations and actions laid out as their spaces
  (a ``Dict``'s as a group of its keys), ``total_steps`` agreeing with the rewards.
- The values of every episode (:func:`check_episode`), against the dataset's spaces:
  row counts (``T + 1`` observations, ``T`` of the rest), the shape and dtype a
  ``Box`` declares (its bounds are not checked: a dataset may hold observations
  outside them), ``Discrete`` and ``MultiDiscrete`` values that are whole numbers
  within their bounds, ``MultiBinary`` values 0 or 1, a ``Dict``'s keys; finite
  rewards; terminations and truncations 0 or 1.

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
    (a ``Dict`` space's as a group of its keys). Only the layout is read, no data.

    One walk of the file's links (HDF5 visits an object reached by two hard links
    once, so a second name of an episode shows up as a group without members), then
    each dataset's creation properties and the ``total_steps`` attribute, through
    h5py's low-level calls (its objects cost several times more). Row counts are left
    to :func:`check_episode`, which sees the data."""
    path = _hdf5_file(ds.storage)
    if path is None:
        return
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise BufferFileError(f"{path}: not a readable HDF5 file ({exc})") from None
    with f:
        links: dict[str, int] = {}
        children: dict[str, list[str]] = {}

        def seen(name: bytes, info: Any) -> None:
            key = name.decode("utf-8", "replace")
            links[key] = info.type
            parent, _, child = key.rpartition("/")
            children.setdefault(parent, []).append(child)

        f.id.links.visit(seen, info=True)
        hard = h5py.h5l.TYPE_HARD
        names = {h5py.h5l.TYPE_SOFT: "SoftLink", h5py.h5l.TYPE_EXTERNAL: "ExternalLink"}
        for i in indices.tolist():
            name = f"episode_{i}"
            where = f"{path}: episode {i}"
            kind = links.get(name)
            if kind is None:
                raise BufferFileError(f"{where} is missing (no group '{name}')")
            if kind != hard:
                raise BufferFileError(
                    f"{where} is a {names.get(kind, 'link')} ('{name}'): an episode must be "
                    "a group of the file itself"
                )
            shapes: dict[str, tuple[int, ...]] = {}
            _check_tree(f, name, links, children, where, names, shapes)
            members = set(children.get(name, ()))
            if not members:
                raise BufferFileError(f"{where} is {_empty(f, name, indices)}")
            for key in _REQUIRED:
                if key not in members:
                    raise BufferFileError(f"{where} has no '{key}'")
            rewards = shapes.get(f"{name}/rewards")
            if rewards is None or len(rewards) != 1:
                raise BufferFileError(f"{where}: 'rewards' is not a dataset of one value per step")
            for key in ("terminations", "truncations"):
                if f"{name}/{key}" not in shapes:
                    raise BufferFileError(f"{where}: '{key}' is a group, not a dataset")
            for key, space in (("observations", obs_space), ("actions", act_space)):
                _check_layout(f"{name}/{key}", space, children, shapes, where, key)
            _check_total_steps(_attribute(f, name, "total_steps"), rewards[0], where)


def _attribute(f: Any, name: str, attr: str) -> Any:
    """Attribute ``attr`` of the object ``name`` (None if it has none), read low-level."""
    import h5py

    loc = name.encode()
    if not h5py.h5a.exists(f.id, attr.encode(), obj_name=loc):
        return None
    aid = h5py.h5a.open(f.id, attr.encode(), obj_name=loc)
    if aid.dtype.kind not in "biuf":
        return aid.dtype  # not a number: refused by the caller
    out = np.empty(aid.shape, dtype=aid.dtype)
    aid.read(out)
    return out


def _check_total_steps(declared: Any, steps: int, where: str) -> None:
    if declared is None:
        return
    value = np.asarray(declared)
    if value.ndim or value.dtype.kind not in "iu" or int(value) != steps:  # dtype: not a number
        raise BufferFileError(
            f"{where}: its 'total_steps' attribute says {value.tolist()!r}, 'rewards' holds {steps}"
        )


def _empty(f: Any, name: str, indices: np.ndarray) -> str:
    """Why the episode ``name`` has no members (an error's words: rarely called)."""
    if _is_dataset(f, name):
        return "stored as a Dataset, not a group"
    me = f[name].id
    for j in indices.tolist():
        other = f"episode_{j}"
        if other != name and other in f and f[other].id == me:
            return f"a second name of episode {j}: each episode must be stored once"
    return "an empty group"


def _is_dataset(f: Any, path: str) -> bool:
    import h5py

    try:
        h5py.h5d.open(f.id, path.encode())
    except (KeyError, ValueError, OSError):
        return False
    return True


def _check_tree(
    f: Any,
    prefix: str,
    links: dict[str, int],
    children: dict[str, list[str]],
    where: str,
    names: dict[int, str],
    shapes: dict[str, tuple[int, ...]],
) -> None:
    """Every link under ``prefix`` hard, every dataset's data in this file; the datasets'
    shapes into ``shapes``."""
    import h5py

    for child in children.get(prefix, ()):
        path = f"{prefix}/{child}"
        kind = links[path]
        if kind != h5py.h5l.TYPE_HARD:
            raise BufferFileError(
                f"{where}: '/{path}' is a {names.get(kind, 'link')}: episodes hold only data"
            )
        if path in children:
            _check_tree(f, path, links, children, where, names, shapes)
            continue
        try:
            dataset = h5py.h5d.open(f.id, path.encode())
        except (KeyError, ValueError, OSError):
            continue  # an empty group
        plist = dataset.get_create_plist()
        if plist.get_layout() == h5py.h5d.VIRTUAL:
            raise BufferFileError(f"{where}: '/{path}' is a virtual dataset (it reads other files)")
        if plist.get_external_count() > 0:
            raise BufferFileError(f"{where}: '/{path}' keeps its data in external files")
        shapes[path] = tuple(dataset.shape) if child == "rewards" else ()


def _check_layout(
    path: str,
    space: Any,
    children: dict[str, list[str]],
    shapes: dict[str, tuple[int, ...]],
    where: str,
    key: str,
) -> None:
    from gymnasium import spaces

    members = children.get(path)
    if isinstance(space, spaces.Dict):
        if members is None or set(members) != set(space.spaces):
            got = sorted(members) if members is not None else "a dataset"
            raise BufferFileError(
                f"{where}: '{key}' holds {got}; its Dict space the keys {sorted(space.spaces)}"
            )
        for name, sub in space.spaces.items():
            _check_layout(f"{path}/{name}", sub, children, shapes, where, f"{key}/{name}")
        return
    if path not in shapes:
        raise BufferFileError(f"{where}: '{key}' is a group; its {space} is stored as a dataset")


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
