"""Minari datasets in and out of replay buffers: :func:`from_minari` and :func:`to_minari`.

A Minari episode of ``T`` steps holds ``T + 1`` observations (the reset one
and one per step), ``T`` actions, rewards, terminations and truncations, and
infos of ``T + 1`` rows (the reset info first) when they were recorded. A
buffer holds transitions: step ``t`` is ``obs = observations[t]``,
``obs_next = observations[t + 1]``, ``info = infos[t + 1]`` (the info that
step returned, as a collector stores it).

Minari is imported only when one of the functions is called.
"""

from __future__ import annotations

import inspect
import os
import shutil
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from replaybuf.batch import Batch
from replaybuf.errors import BufferFileError
from replaybuf.io.minari_checks import (
    check_episode,
    check_hdf5_layout,
    check_space_round_trip,
    check_steps,
    check_value,
)

if TYPE_CHECKING:
    from replaybuf.buffer.composed import ComposedReplayBuffer

__all__ = ["from_minari", "to_minari"]

# Rows gathered per lane before one bulk write: bounds the extra memory of a load.
_CHUNK_ROWS = 1 << 16
_FIELDS = ("observations", "actions", "rewards", "terminations", "truncations")


def _minari() -> Any:
    try:
        import minari
    except ImportError as err:  # pragma: no cover - the test extra installs it
        raise ImportError(
            'Minari datasets need the minari package: pip install "replaybuf[minari]"'
        ) from err
    return minari


# -- loading -----------------------------------------------------------------------------------


def from_minari(dataset: Any, buffer_cls: type | None = None, **buffer_kwargs: Any) -> Any:
    """A buffer holding every episode of a Minari dataset, step by step in dataset order.

    Parameters
    ----------
    dataset:
        A ``minari.MinariDataset``, or the id of a dataset in the local Minari
        data directory (``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``);
        nothing is downloaded.
    buffer_cls:
        The buffer face to build (default :class:`~replaybuf.ReplayBuffer`):
        any class with a ``size`` (one lane), ``total_size`` and ``buffer_num``
        (lanes), or ``capacities`` argument, or one given its parts
        (``CachedReplayBuffer(main_buffer=...)``).
    **buffer_kwargs:
        Arguments of ``buffer_cls``. A capacity left out is the dataset's size:
        ``size`` its number of steps; ``total_size`` ``buffer_num`` times the
        steps of the fullest lane. A smaller capacity keeps the newest steps,
        as adding them would.

    Returns
    -------
    ComposedReplayBuffer
        A ``buffer_cls`` holding the dataset's steps.

    Notes
    -----
    The buffer is the one that adding the steps one by one would give:

    - step ``t`` of an episode is the transition ``obs = observations[t]``,
      ``obs_next = observations[t + 1]``, ``act``, ``rew``, ``terminated``,
      ``truncated`` of step ``t``, and ``info = infos[t + 1]`` where the
      dataset recorded infos (the reset info has no transition to go with);
    - an episode whose last step is neither terminated nor truncated is
      stored as truncated there (it ends in the dataset, as Minari's
      ``DataCollector`` ends an episode cut by a reset);
    - dict observation (and action) spaces become nested Batch keys
      (``obs.observation``, ``obs.desired_goal``, ...);
    - in a many-lane buffer each episode goes whole to the lane holding the
      fewest steps so far (dataset order within a lane); a cached buffer
      gets the episodes in its main lane, as it would once they ended.

    The steps are written in bulk, many rows per write, never one ``add``
    per step.

    With ``ignore_obs_next=True`` each observation is stored once, as ``obs``;
    ``obs_next`` is then rebuilt from the next step's ``obs``, as in every such
    buffer, so the final observation of an episode is not kept: at the last
    step ``obs_next`` reads as that step's ``obs``. That is harmless where an
    episode terminated (the next value is masked out) but loses the
    bootstrap observation of a truncated one: keep the default
    (``ignore_obs_next=False``, ``obs`` and ``obs_next`` both stored) when the
    dataset's truncations matter.

    Raises
    ------
    ImportError
        Minari is not installed (the ``minari`` extra).
    FileNotFoundError
        No dataset of that id in the local Minari data directory.
    BufferFileError
        The dataset's files are damaged: its metadata, or the layout of its
        HDF5 file (:mod:`replaybuf.io.minari_checks`), naming the episode and key.
    TypeError, ValueError
        The dataset has a space a buffer cannot hold (Tuple), values outside its
        spaces (an action out of bounds, a NaN reward; naming the episode, key and
        step) or inconsistent episodes; the buffer arguments are wrong.

    Examples
    --------
    A dataset in a scratch Minari directory, written from a buffer of two
    episodes, loaded back into a two-lane buffer (a dataset id alone reads
    the local directory, as ``minari.load_dataset`` does):

    >>> import os, tempfile, warnings
    >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
    >>> buf = ReplayBuffer(10)
    >>> for t in range(5):
    ...     _ = buf.add(Batch(obs=np.full(2, t, np.float32), act=t % 2, rew=1.0,
    ...                       terminated=t == 1, truncated=t == 4,
    ...                       obs_next=np.full(2, t + 1, np.float32)))
    >>> with warnings.catch_warnings():  # Minari asks for an author, a description...
    ...     warnings.simplefilter("ignore")
    ...     _ = to_minari(buf, "toy/from-v0")
    >>> vec = from_minari("toy/from-v0", VectorReplayBuffer, buffer_num=2)
    >>> vec.subbuffer_edges.tolist(), vec.act[vec.stored_indices()].tolist()
    ([0, 3, 6], [0, 1, 0, 1, 0])
    >>> vec[vec.stored_indices()].truncated.tolist()
    [False, False, False, False, True]
    """
    from replaybuf.buffer.composed import ComposedReplayBuffer
    from replaybuf.buffer.presets import ReplayBuffer

    cls = ReplayBuffer if buffer_cls is None else buffer_cls
    if not (isinstance(cls, type) and issubclass(cls, ComposedReplayBuffer)):
        raise TypeError(f"buffer_cls must be a replaybuf buffer class, got {cls!r}")
    ds = _open(dataset)
    for what, space in (("observation", ds.observation_space), ("action", ds.action_space)):
        _check_space(space, what)
    indices, total = _counts(ds)
    check_hdf5_layout(ds, indices, ds.observation_space, ds.action_space)
    # Episode lengths (from the episodes' metadata) are read only to deal them to lanes.
    lengths: np.ndarray | None = None
    kwargs = dict(buffer_kwargs)
    params = inspect.signature(cls.__init__).parameters
    if "buffer_num" in params and "total_size" in params and "total_size" not in kwargs:
        num = kwargs.get("buffer_num")
        if isinstance(num, int | np.integer) and num > 0:
            lengths = _lengths(ds, indices)
            loads = np.bincount(_deal(lengths, int(num)), weights=lengths, minlength=int(num))
            kwargs["total_size"] = int(num) * max(int(loads.max()), 1)
    elif "size" in params and "size" not in kwargs:
        kwargs["size"] = max(total, 1)
    elif "capacities" in params and "capacities" not in kwargs:
        kwargs["capacities"] = max(total, 1)
    buf = cls(**kwargs)
    lanes = [0] if buf.config.cached else list(range(buf.buffer_num))
    if len(lanes) > 1 and lengths is None:
        lengths = _lengths(ds, indices)
    lane_of = None if lengths is None else _deal(lengths, len(lanes))
    save_obs_next = not buf.config.ignore_obs_next
    feeds = {lane: _LaneFeed(buf, lane) for lane in lanes}
    seen = 0
    spaces = (ds.observation_space, ds.action_space)
    for k, episode in enumerate(_episodes_of(ds, indices)):
        steps = len(episode.rewards)
        if lengths is not None and steps != lengths[k]:
            raise ValueError(
                f"episode {episode.id} has {steps} steps but its metadata says {lengths[k]}"
            )
        seen += steps
        if steps:
            rows = _transitions(episode, steps, save_obs_next, spaces)
            feeds[lanes[0] if lane_of is None else int(lane_of[k])].push(rows, steps)
    if seen != total:
        raise ValueError(
            f"the dataset's metadata counts {total} steps but its episodes hold {seen}"
        )
    for feed in feeds.values():
        feed.flush()
    return buf


def _open(dataset: Any) -> Any:
    minari = _minari()
    if isinstance(dataset, str | os.PathLike):
        try:
            return minari.load_dataset(str(dataset), download=False)
        except FileNotFoundError:
            raise
        except (AssertionError, KeyError, TypeError, ValueError, OSError) as exc:
            # Minari's own reading of a damaged metadata file: asserts, KeyErrors, JSON errors.
            raise BufferFileError(
                f"Minari dataset {str(dataset)!r} cannot be read: {type(exc).__name__}: {exc}"
            ) from None
    if not isinstance(dataset, minari.MinariDataset):
        raise TypeError(
            f"dataset must be a minari.MinariDataset or a dataset id, got {type(dataset).__name__}"
        )
    return dataset


def _counts(ds: Any) -> tuple[np.ndarray, int]:
    """The dataset's episode indices and step count (its metadata's), checked."""
    try:
        indices = np.asarray(ds.episode_indices)
        total = ds.total_steps
    except (TypeError, ValueError, KeyError, AssertionError) as exc:
        raise BufferFileError(
            f"the Minari dataset's metadata has no valid episode or step count ({exc})"
        ) from None
    if indices.ndim != 1 or (
        indices.size and (indices.dtype.kind not in "iu" or indices.min() < 0)
    ):
        raise BufferFileError(f"the Minari dataset's episode indices {indices!r} are not indices")
    if isinstance(total, bool) or not isinstance(total, int | np.integer) or total < 0:
        raise BufferFileError(f"the Minari dataset's metadata counts {total!r} steps")
    return indices.astype(np.int64), int(total)


def _episodes_of(ds: Any, indices: np.ndarray) -> Iterator[Any]:
    """Minari's episodes, its errors on a damaged file as BufferFileError naming the episode."""
    it = iter(ds.iterate_episodes(indices))
    for i in indices.tolist():
        try:
            episode = next(it)
        except StopIteration:
            return
        except (AssertionError, KeyError, TypeError, ValueError, OSError) as exc:
            raise BufferFileError(
                f"episode {i} of the Minari dataset cannot be read: {type(exc).__name__}: {exc}"
            ) from None
        yield episode


def _check_space(space: Any, what: str) -> None:
    from gymnasium import spaces

    if isinstance(space, spaces.Dict):
        for sub in space.spaces.values():
            _check_space(sub, what)
    elif isinstance(space, spaces.Tuple | spaces.Sequence | spaces.Graph | spaces.OneOf):
        raise TypeError(
            f"the dataset's {what} space is a {type(space).__name__} space, which has no "
            "Batch form (Box, Discrete, MultiDiscrete, MultiBinary, Text and Dict spaces do)"
        )


def _lengths(ds: Any, indices: np.ndarray) -> np.ndarray:
    metadata = ds.storage.get_episode_metadata(indices)
    return np.array([int(m["total_steps"]) for m in metadata], dtype=np.int64)


def _deal(lengths: np.ndarray, lanes: int) -> np.ndarray:
    """The lane of each episode: the one with the fewest steps so far (ties: the lowest)."""
    out = np.zeros(lengths.shape[0], dtype=np.int64)
    if lanes == 1:
        return out
    load = np.zeros(lanes, dtype=np.int64)
    for k, n in enumerate(lengths.tolist()):
        j = int(np.argmin(load))
        out[k] = j
        load[j] += n
    return out


def _transitions(
    episode: Any, steps: int, save_obs_next: bool, spaces: tuple[Any, Any]
) -> dict[str, Any]:
    """The buffer rows of one Minari episode (views of its arrays where possible)."""
    where = f"episode {episode.id}"
    fields = {key: getattr(episode, key) for key in _FIELDS}
    checked = check_episode(fields, steps, *spaces, where)
    observations = _tree(checked["observations"], steps + 1, f"{where}: observations")
    rows: dict[str, Any] = {"obs": _rows(observations, slice(0, steps))}
    if save_obs_next:
        rows["obs_next"] = _rows(observations, slice(1, steps + 1))
    rows["act"] = _tree(checked["actions"], steps, f"{where}: actions")
    rows["rew"] = _tree(episode.rewards, steps, f"{where}: rewards")
    flags = {}
    for key, name in (("terminated", "terminations"), ("truncated", "truncations")):
        flag = np.asarray(getattr(episode, name))
        if flag.shape != (steps,) or flag.dtype.kind not in "biu":
            raise ValueError(
                f"{where}: {name} must be {steps} bools, got {flag.dtype} {flag.shape}"
            )
        flags[key] = flag.astype(bool, copy=False)
    ended = flags["terminated"] | flags["truncated"]
    if ended[:-1].any():
        first = int(np.flatnonzero(ended)[0])
        raise ValueError(
            f"{where} ends at step {first} of {steps}: a Minari episode ends at its last step"
        )
    if not ended[-1]:
        flags["truncated"] = flags["truncated"].copy()
        flags["truncated"][-1] = True
    rows.update(flags)
    if episode.infos:
        rows["info"] = _infos(episode.infos, steps, f"{where}: infos")
    return rows


def _tree(value: Any, rows: int, where: str) -> Any:
    """Arrays of ``rows`` rows, dicts of them kept as dicts."""
    if isinstance(value, Mapping):
        return {str(k): _tree(v, rows, f"{where}/{k}") for k, v in value.items()}
    arr = np.asarray(value)
    if arr.ndim == 0 or arr.shape[0] != rows:
        raise ValueError(f"{where} has shape {arr.shape}; {rows} rows expected")
    if arr.dtype.kind in "SU":
        arr = arr.astype(str).astype(object)
    return arr


def _infos(infos: Mapping[str, Any], steps: int, where: str) -> dict[str, Any]:
    """The infos of the steps: rows 1.. of ``T + 1`` recorded rows (or all ``T``)."""
    out: dict[str, Any] = {}
    for key, value in infos.items():
        if isinstance(value, Mapping):
            out[str(key)] = _infos(value, steps, f"{where}/{key}")
            continue
        arr = np.asarray(value)
        if arr.ndim and arr.shape[0] == steps + 1:
            arr = arr[1:]
        elif arr.ndim == 0 or arr.shape[0] != steps:
            raise ValueError(f"{where}/{key} has shape {arr.shape}; {steps + 1} rows expected")
        out[str(key)] = arr.astype(str).astype(object) if arr.dtype.kind in "SU" else arr
    return out


def _rows(tree: Any, index: slice) -> Any:
    if isinstance(tree, dict):
        return {k: _rows(v, index) for k, v in tree.items()}
    return tree[index]


def _cat(parts: list[Any]) -> Any:
    if isinstance(parts[0], dict):
        return {k: _cat([p[k] for p in parts]) for k in parts[0]}
    return np.concatenate(parts)


class _LaneFeed:
    """The rows bound for one lane, written in bulk once ``_CHUNK_ROWS`` have gathered."""

    def __init__(self, buf: ComposedReplayBuffer, lane: int) -> None:
        self.buf = buf
        self.lane = lane
        self.capacity = int(buf.subbuffer_edges[lane + 1] - buf.subbuffer_edges[lane])
        self.parts: list[dict[str, Any]] = []
        self.layout: Any = None
        self.rows = 0

    def push(self, rows: dict[str, Any], n: int) -> None:
        layout = _layout(rows)
        if self.parts and layout != self.layout:
            self.flush()  # keys differ (infos of one episode only): write what came before
        self.layout = layout
        self.parts.append(rows)
        self.rows += n
        if self.rows >= _CHUNK_ROWS:
            self.flush()

    def flush(self) -> None:
        if not self.parts:
            return
        rows = self.parts[0] if len(self.parts) == 1 else _cat(self.parts)
        n, self.parts, self.rows = self.rows, [], 0
        # One write may not claim a slot twice: at most a lane's capacity at a time.
        for lo in range(0, n, self.capacity):
            hi = min(lo + self.capacity, n)
            piece = _rows(rows, slice(lo, hi)) if (lo, hi) != (0, n) else rows
            self._write(piece, hi - lo)

    def _write(self, rows: dict[str, Any], n: int) -> None:
        data = {k: Batch(v) if isinstance(v, dict) else v for k, v in rows.items()}
        self.buf.extend(data, self.lane)


def _layout(tree: Any) -> Any:
    if isinstance(tree, dict):
        return tuple((k, _layout(v)) for k, v in tree.items())
    return (tree.dtype.str, tree.shape[1:])


# -- writing -----------------------------------------------------------------------------------


def to_minari(
    buffer: ComposedReplayBuffer,
    dataset_id: str,
    *,
    env: Any = None,
    observation_space: Any = None,
    action_space: Any = None,
    **minari_kwargs: Any,
) -> Any:
    """Write a buffer's complete episodes as a new local Minari dataset; return it.

    Parameters
    ----------
    buffer:
        Any replaybuf buffer. Its episodes that end in it (terminated or
        truncated) and whose first step it still holds are written, lane by
        lane, oldest first; the running episodes, and the oldest episode of a
        lane that has overwritten transitions, are left out.
    dataset_id:
        The new dataset's id, ``(namespace/)(env_name/)dataset_name-v(version)``,
        created in the local Minari data directory; it must not exist yet.
    env:
        The environment (a ``gymnasium.Env``, an id or an ``EnvSpec``) the
        data comes from: its spaces and spec are recorded.
    observation_space, action_space:
        The spaces to record (default: the environment's, else read from the
        data: ``Box`` for floats, ``Discrete``/``MultiDiscrete`` for
        non-negative integers, ``MultiBinary`` for bools, ``Dict`` for
        nested keys).
    **minari_kwargs:
        Passed to ``minari.create_dataset_from_buffers`` (``author``,
        ``algorithm_name``, ``description``, ``data_format``, ...). Images
        are stored as they are (``jpeg_encoding=False``) unless asked.

    Returns
    -------
    minari.MinariDataset
        The new dataset, as ``minari.load_dataset(dataset_id)`` reads it.

    Notes
    -----
    Each episode gets ``T + 1`` observations: its steps' ``obs`` and the last
    step's ``obs_next`` (its ``obs`` where the buffer keeps no ``obs_next``).
    Stored infos become Minari infos of ``T + 1`` rows; the buffer holds no
    reset info, so the first row is zeros (empty strings for text).

    Raises
    ------
    ValueError
        The buffer holds no complete episode, the dataset exists, a space does
        not hold the data (every row is checked as ``from_minari`` checks it),
        a reward is NaN or infinite, or Minari cannot record a space. Nothing
        is left behind by a failed call.

    Examples
    --------
    Two episodes, the second still running, written to a scratch Minari
    directory (by default Minari's, ``~/.minari/datasets``):

    >>> import os, tempfile, warnings
    >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
    >>> buf = ReplayBuffer(10)
    >>> for t in range(6):
    ...     _ = buf.add(Batch(obs=np.full(2, t, np.float32), act=t % 2, rew=1.0,
    ...                       terminated=t == 2, truncated=False,
    ...                       obs_next=np.full(2, t + 1, np.float32)))
    >>> with warnings.catch_warnings():  # Minari asks for an author, a description...
    ...     warnings.simplefilter("ignore")
    ...     ds = to_minari(buf, "toy/to-v0", algorithm_name="doctest")
    >>> ds.total_episodes, ds.total_steps, ds.action_space
    (1, 3, Discrete(2))
    >>> next(iter(ds)).observations[:, 0].tolist()
    [0.0, 1.0, 2.0, 3.0]
    """
    from replaybuf.buffer.composed import ComposedReplayBuffer

    minari = _minari()
    from minari.data_collector import EpisodeBuffer
    from minari.storage.datasets_root_dir import get_dataset_path

    if not isinstance(buffer, ComposedReplayBuffer):
        raise TypeError(f"to_minari() takes a replaybuf buffer, got {type(buffer).__name__}")
    if not isinstance(dataset_id, str):
        raise TypeError(f"dataset_id must be a str, got {type(dataset_id).__name__}")
    path = get_dataset_path(dataset_id)
    if os.path.exists(path):
        raise ValueError(f"a Minari dataset {dataset_id!r} already exists at {path}")
    episodes = list(_episodes(buffer))
    if not episodes:
        raise ValueError("the buffer holds no complete episode to write")
    if env is not None and (observation_space is None or action_space is None):
        import gymnasium as gym

        made = env if isinstance(env, gym.Env) else gym.make(env)
        observation_space = observation_space or made.observation_space
        action_space = action_space or made.action_space
    if observation_space is None:
        observation_space = _space([e["observations"] for e in episodes])
    if action_space is None:
        action_space = _space([e["actions"] for e in episodes])
    for what, space in (("observation", observation_space), ("action", action_space)):
        _check_space(space, what)
        check_space_round_trip(space, what)
    # Every episode as from_minari checks it when it loads the dataset back.
    for k, e in enumerate(episodes):
        steps = len(e["rewards"])
        for what, space, key, rows in (
            ("observation", observation_space, "observations", steps + 1),
            ("action", action_space, "actions", steps),
        ):
            try:
                check_value(e[key], space, rows, f"episode {k}: {key}")
            except ValueError as exc:
                raise ValueError(
                    f"the {what} space {space} does not hold the buffer's {what}s ({exc})"
                ) from None
        check_steps(e, steps, f"the buffer's episode {k}")
    buffers = [EpisodeBuffer(id=k, **e) for k, e in enumerate(episodes)]
    kwargs = {"jpeg_encoding": False, **minari_kwargs}
    try:
        return minari.create_dataset_from_buffers(
            dataset_id,
            buffers,
            env=env,
            observation_space=observation_space,
            action_space=action_space,
            **kwargs,
        )
    except BaseException:
        shutil.rmtree(path, ignore_errors=True)
        raise


def _episodes(buf: ComposedReplayBuffer) -> Iterator[dict[str, Any]]:
    """Minari episode fields of each complete episode of ``buf``, lane by lane."""
    with buf._lock:
        edges = buf.subbuffer_edges
        order = buf.stored_indices()
        if order.size == 0:
            return
        done = buf.done
        keys = set(buf._storage.keys())
        for lane in range(buf.buffer_num):
            lo, hi = int(edges[lane]), int(edges[lane + 1])
            slots = order[(order >= lo) & (order < hi)]
            if slots.size == 0:
                continue
            ends = np.flatnonzero(done[slots])
            starts = np.concatenate(([0], ends + 1))[: ends.size]
            if slots.size == hi - lo and (buf.generations(slots) > 1).any():
                # The lane has overwritten transitions: its oldest episode may be cut.
                starts, ends = starts[1:], ends[1:]
            for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
                yield _episode(buf, slots[a : b + 1], keys)


def _episode(buf: ComposedReplayBuffer, slots: np.ndarray, keys: set[str]) -> dict[str, Any]:
    obs = _plain(buf.get(slots, "obs", stack_num=1))
    last = slots[-1:]
    final = _plain(buf.get(last, "obs_next" if "obs_next" in keys else "obs", stack_num=1))
    out: dict[str, Any] = {
        "observations": _cat([obs, final]),
        "actions": _plain(buf.get(slots, "act", stack_num=1)),
        "rewards": np.asarray(buf.get(slots, "rew", stack_num=1)),
        "terminations": np.asarray(buf.get(slots, "terminated", stack_num=1)),
        "truncations": np.asarray(buf.get(slots, "truncated", stack_num=1)),
    }
    if "info" in keys:
        info = _plain(buf.get(slots, "info", stack_num=1))
        if info:
            out["infos"] = _with_reset_row(info)
    return out


def _plain(value: Any) -> Any:
    """Batches as dicts of arrays (what Minari writes), text as str."""
    if isinstance(value, Batch):
        return {k: _plain(v) for k, v in value.__dict__.items()}
    arr = np.asarray(value)
    if arr.dtype.kind == "O":
        return np.array(["" if x is None else str(x) for x in arr.reshape(-1)]).reshape(arr.shape)
    return arr


def _with_reset_row(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {k: _with_reset_row(v) for k, v in tree.items()}
    reset = np.zeros_like(tree[:1]) if tree.dtype.kind != "U" else np.full(1, "", tree.dtype)
    return np.concatenate([reset, tree])


def _space(trees: list[Any]) -> Any:
    """A Gymnasium space holding every row of ``trees`` (one per episode)."""
    from gymnasium import spaces

    if isinstance(trees[0], dict):
        return spaces.Dict({k: _space([t[k] for t in trees]) for k in trees[0]})
    arr = np.concatenate(trees)
    shape = arr.shape[1:]
    if arr.dtype == np.bool_:
        return spaces.MultiBinary(list(shape) if shape else 1)
    if arr.dtype.kind in "iu" and arr.size and arr.min() >= 0:
        top = arr.max(axis=0) + 1
        if not shape:
            return spaces.Discrete(int(top))
        return spaces.MultiDiscrete(top.astype(np.int64), dtype=arr.dtype)
    if arr.dtype.kind in "iu":
        info = np.iinfo(arr.dtype)
        return spaces.Box(info.min, info.max, shape=shape, dtype=arr.dtype)
    if arr.dtype.kind == "f":
        return spaces.Box(-np.inf, np.inf, shape=shape, dtype=arr.dtype)
    if arr.dtype.kind == "U":
        return spaces.Text(max_length=max(1, max(len(s) for s in arr.reshape(-1))))
    raise TypeError(f"no Gymnasium space holds data of dtype {arr.dtype}: pass the space")
