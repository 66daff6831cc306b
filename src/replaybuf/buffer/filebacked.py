"""Buffers whose arrays are files: memory-mapped (``storage="memmap"``) or shared (``"shared"``).

Such a buffer differs from a RAM one in four ways, all set up here:

- its lock is a :class:`~replaybuf.core.filebacking.ProcessLock`, held across
  processes; every outermost acquisition runs :func:`sync`, which rolls back
  an operation whose process died half-way (the undo journal,
  :mod:`replaybuf.core.journal`) and maps the arrays another process added;
- its writer keeps what it overwrites in that journal (:class:`JournaledWriter`);
- its configuration and face are kept in the directory's manifest, so
  :func:`open_buffer` (``ReplayBuffer.open``) rebuilds it;
- pickling it passes a handle (the directory), not the data: that is how a
  shared buffer reaches a spawned process.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from replaybuf.core import robustmutex
from replaybuf.core.codecs import CODECS
from replaybuf.core.commit import LockFields
from replaybuf.core.compressed import CompressedColumn
from replaybuf.core.dirfiles import pid_alive
from replaybuf.core.filebacking import FileBacking, ProcessLock
from replaybuf.core.journal import OTHER, OTHER_OPS, RESET, Journal, Recovery, SlotHooks
from replaybuf.core.processlock import MutexLock
from replaybuf.core.segtree import tree_problem
from replaybuf.errors import BufferFileError

if TYPE_CHECKING:
    from replaybuf.buffer.composed import ComposedReplayBuffer
    from replaybuf.buffer.config import BufferConfig
    from replaybuf.buffer.writing import AddResult, LaneWriter

__all__ = ["JournaledWriter", "RecoveryWarning", "open_buffer"]

_B = TypeVar("_B", bound="ComposedReplayBuffer")


class RecoveryWarning(RuntimeWarning):
    """A process died in the middle of writing a buffer; its last operation was rolled back."""


class JournaledWriter:
    """A writer whose every add is one journaled operation (rolled back if it stops half-way)."""

    def __init__(
        self, writer: LaneWriter, journal: Journal, lock: ProcessLock, backing: FileBacking
    ) -> None:
        self.inner = writer
        self.journal = journal
        writer.journal = journal
        self.lock = lock
        self.backing = backing
        self._fields: LockFields | None = None

    def try_add(self, data: Mapping[str, Any], buffer_ids: Any) -> AddResult | None:
        """An add through a compiled commit that takes the process lock itself (no Python
        lock and sync around it: ``flock``, a check that nothing needs syncing, the
        commit, its journal idle, ``flock`` again, in one call); None when it cannot,
        and the caller then adds holding the lock."""
        lock = self.lock
        fd = lock.hold_threads()
        if fd < 0:
            return None
        try:
            fields = self._fields
            backing = self.backing
            if fields is None or fields.fd != fd or fields.epoch != backing.epoch:
                fields = self._fields = LockFields(fd, backing.header, backing.epoch, lock.kind)
            return self.inner.add_locking(data, buffer_ids, fields)
        finally:
            lock.release_threads()

    def add(self, data: Mapping[str, Any], buffer_ids: Any) -> AddResult:
        journal = self.journal
        try:
            result = self.inner.add(data, buffer_ids)
        except BaseException:
            journal.abort()
            raise
        journal.done()  # the add is whole
        return result

    def add_arranged(self, keys: tuple[str, ...], lanes: Any, args: tuple[Any, ...]) -> Any:
        journal = self.journal
        try:
            result = self.inner.add_arranged(keys, lanes, args)
        except BaseException:
            journal.abort()
            raise
        journal.done()
        return result

    def extend(self, data: Mapping[str, Any], lane: Any) -> AddResult:
        with self.journal.operation():
            return self.inner.extend(data, lane)

    def end_episodes(self, buffer_ids: Any) -> Any:
        with self.journal.operation():
            return self.inner.end_episodes(buffer_ids)

    def append(self, lane: int, prepared: Mapping[str, Any], count: int) -> Any:
        with self.journal.operation():
            return self.inner.append(lane, prepared, count)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def make_lock(buf: ComposedReplayBuffer, backing: FileBacking) -> ProcessLock | MutexLock:
    """The cross-process lock of ``buf``, which syncs it on every outermost acquisition.

    A shared-memory buffer made where robust mutexes exist has one in its
    memory (``sync/mutex``, made with the buffer); every other buffer, and
    one whose maker had none, takes an ``flock`` on the directory's ``lock``.
    """
    if backing.kind == "shared":
        if MUTEX in backing:
            memory = backing[MUTEX]
            if memory.dtype != np.uint8 or memory.shape != (robustmutex.MUTEX_BYTES,):
                raise BufferFileError(
                    f"{backing.root}: '{MUTEX}' should be {robustmutex.MUTEX_BYTES} bytes of "
                    f"uint8, it is {memory.dtype} of shape {memory.shape}"
                )
            return MutexLock(memory, backing.root, lambda: sync(buf))
        if not backing.attaching and robustmutex.available():
            memory = backing.allocate(MUTEX, (robustmutex.MUTEX_BYTES,), np.uint8)
            robustmutex.init(memory)
            return MutexLock(memory, backing.root, lambda: sync(buf))
    return ProcessLock(os.path.join(backing.root, "lock"), lambda: sync(buf))


MUTEX = "sync/mutex"


def finish(buf: ComposedReplayBuffer, backing: FileBacking, face: str) -> None:
    """After the parts are built: the journal, the wrapped writer, the kept configuration."""
    state = buf.__dict__
    ctx = state["_ctx"]
    sampler = buf.sampler
    hooks = SlotHooks(sampler.slot_array, sampler.restore_slot_state, sampler.rebuild)
    journal = Journal(backing, ctx.lanes, ctx.storage, hooks)
    ctx.journal = journal
    state["_journal"] = journal
    state["_backing"] = backing
    backing.read_lock = state["_lock"]
    writer = JournaledWriter(state["_writer"], journal, state["_lock"], backing)
    state["_writer"] = writer
    state["_fast_add"] = writer.try_add
    state.setdefault("_recoveries", [])
    config = buf.config
    with backing.changes():  # a directory holds a buffer once all three are there
        backing.set_meta("capacities", list(config.capacities))
        backing.set_meta("config", config.to_attrs())
        backing.set_meta("class", face)


def sync(buf: ComposedReplayBuffer) -> None:
    """Bring ``buf`` up to date with its files (called holding the lock, first thing)."""
    state = buf.__dict__
    backing: FileBacking | None = state.get("_backing")
    journal: Journal | None = state.get("_journal")
    if backing is None or journal is None:
        return  # still being built
    if backing.closed:
        raise ValueError(f"this buffer was closed ({backing.root})")
    if backing.stale():
        backing.reload()
        state["_lanes"].rebind()
        state["_storage"].attach()
        journal._rebind()
    if journal.pending:
        _recover(buf, journal)
    for _, leaf in state["_storage"].leaves():
        if type(leaf) is CompressedColumn and leaf._moving[0]:
            leaf.finish_move()  # a writer died moving a lane's records (after any rollback)


def _recover(buf: ComposedReplayBuffer, journal: Journal) -> None:
    try:
        found = journal.recover()
    except ValueError as exc:
        backing = buf.__dict__["_backing"]
        raise BufferFileError(
            f"{backing.root}: {backing.describe('journal/head')}: {exc}"
        ) from None
    if found is None:
        return
    if found.operation == "reset":
        keep = bool(journal.head[3])
        _reset_parts(buf, keep)
        journal.done()
    buf.__dict__["_recoveries"].append(found)
    warnings.warn(
        f"a process died during {found.operation} of the buffer in "
        f"{buf.__dict__['_backing'].root}; rolled back: {found.dropped} trailing "
        f"transition(s) dropped",
        RecoveryWarning,
        stacklevel=4,
    )


def _reset_parts(buf: ComposedReplayBuffer, keep_statistics: bool) -> None:
    state = buf.__dict__
    state["_lanes"].reset(keep_statistics)
    state["_storage"].clear_rows()
    buf.sampler.on_reset()


@contextmanager
def whole_operation(buf: ComposedReplayBuffer, name: str) -> Iterator[None]:
    """Mark a whole-buffer operation (``set_batch``, ...): its interruption is reported."""
    journal: Journal | None = buf.__dict__.get("_journal")
    if journal is None:
        yield
        return
    op, detail = (RESET, 0) if name.startswith("reset") else (OTHER, OTHER_OPS.index(name))
    if name == "reset_keep":
        detail = 1
    journal.mark(op, detail)
    try:
        yield
    finally:
        journal.done()


def recoveries(buf: ComposedReplayBuffer) -> list[Recovery]:
    return list(buf.__dict__.get("_recoveries", ()))


def open_buffer(cls: type[_B], path: str, compute_reward_fn: Any = None) -> _B:
    """The buffer kept in directory ``path`` (see ``ComposedReplayBuffer.open``)."""
    from replaybuf.buffer.config import BufferConfig
    from replaybuf.io.registry import buffer_class

    target = os.fspath(path)
    backing = FileBacking.attach(target)
    try:
        name = backing.get_meta("class")
        face = buffer_class(name) if isinstance(name, str) else None
        if face is None:
            raise BufferFileError(f"{target} holds an unknown buffer class {name!r}")
        if issubclass(cls, face) and cls.__name__ == name:
            face = cls
        if not issubclass(face, cls):
            raise BufferFileError(f"{target} holds a {name}, which is not a {cls.__name__}")
        attrs, caps = backing.get_meta("config"), backing.get_meta("capacities")
        if not isinstance(attrs, dict) or not isinstance(caps, list):
            raise BufferFileError(f"{target}: the manifest lacks the buffer's configuration")
        check_meta(backing)
        _check_limiter(backing)
        code = {"hindsight": {"compute_reward_fn": compute_reward_fn}}
        try:
            config: BufferConfig = BufferConfig.from_attrs(caps, attrs, code)
        except (KeyError, TypeError, ValueError) as exc:
            raise BufferFileError(f"{target}: bad configuration: {exc}") from None
        buf = face.__new__(face)
        try:
            # Built holding the lock (taken by _build): other processes may be writing.
            buf._build(config, backing=backing)
            backing.finish_attach()
            if backing.stale():  # another process changed the manifest before the lock held
                backing.reload()
                buf._lanes.rebind()
                buf.__dict__["_journal"]._rebind()
            check_arrays(buf, backing)
            buf._storage.attach()
            sync(buf)  # rolls back what a dead process left half-way (and says so)
            check_state(buf, backing)
            _drop_leftovers(buf, backing)
        except BufferFileError:
            raise
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise BufferFileError(f"{target} holds an inconsistent buffer: {exc}") from None
    except BaseException:
        lock = buf.__dict__.get("_lock") if "buf" in locals() else None
        if lock is not None:
            lock.release_all()
            lock.close()
        backing.abandon()  # a refused directory is left as it was
        raise
    buf._lock.release()
    return buf


def _drop_leftovers(buf: ComposedReplayBuffer, backing: FileBacking) -> None:
    """Holding the lock, after recovery: forget what dead or refused writers left.

    A column an add allocated before it was refused or killed (its array named
    by the manifest, not yet in the column tree) never held a row; files the
    manifest does not name and dead processes' manifest temporaries are removed.
    """
    leaves: set[str] = set()
    for path, leaf in buf._storage.leaves():
        names = leaf.names() if type(leaf) is CompressedColumn else ["columns/" + path]
        leaves.update(names)
    unused = [n for n in backing.names() if n.startswith("columns/") and n not in leaves]
    for name in unused:  # read only after a refused or killed add of a new key
        if backing[name].any():
            raise BufferFileError(
                f"{backing.root}: column {backing.describe(name)} holds data, but the "
                "manifest's column tree lacks it"
            )
    for name in unused:
        backing.release(name)
    backing.sweep_leftovers()


def check_meta(backing: FileBacking) -> None:
    """BufferFileError unless the manifest's meta has the types a buffer reads from it."""
    root = backing.root
    rew_shape = backing.get_meta("rew_shape")
    if rew_shape is not None and not (
        isinstance(rew_shape, list)
        and len(rew_shape) <= 8
        and all(type(n) is int and 0 <= n < 1 << 20 for n in rew_shape)
    ):
        raise BufferFileError(f"{root}: the manifest's reward shape {rew_shape!r} is not a shape")
    columns = backing.get_meta("columns")
    _check_skeleton(root, {} if columns is None else columns, "")


def _check_limiter(backing: FileBacking) -> None:
    from replaybuf.limiter import STATE_NAME, RateLimiter

    if STATE_NAME in backing:
        try:
            RateLimiter.check_array(backing[STATE_NAME])
        except ValueError as exc:
            raise BufferFileError(
                f"{backing.root}: {backing.describe(STATE_NAME)}: {exc}"
            ) from None


def _check_skeleton(root: str, node: Any, prefix: str) -> None:
    if not isinstance(node, dict):
        raise BufferFileError(f"{root}: the manifest's column tree at '{prefix}' is not a tree")
    for key, sub in node.items():
        if not key or "/" in key:
            raise BufferFileError(f"{root}: the manifest's column tree names the key {key!r}")
        if isinstance(sub, list):  # a compressed column: [codec, dtype, row shape]
            if not (
                len(sub) == 3
                and sub[0] in CODECS
                and isinstance(sub[1], str)
                and isinstance(sub[2], list)
            ):
                raise BufferFileError(
                    f"{root}: the manifest describes the compressed column '{prefix}{key}' "
                    f"as {sub!r}, not [codec, dtype, row shape]"
                )
        elif sub is not None:
            _check_skeleton(root, sub, f"{prefix}{key}/")


def _compressed_parts(node: Any, prefix: str = "") -> set[str]:
    """The backing names of the compressed columns' arrays that are not per slot."""
    out: set[str] = set()
    for key, sub in (node or {}).items():
        if isinstance(sub, list):
            out.update({f"columns/{prefix}{key}@gen", f"columns/{prefix}{key}@moving"})
            out.add(f"columns/{prefix}{key}@arena")
        elif isinstance(sub, dict):
            out |= _compressed_parts(sub, f"{prefix}{key}/")
    return out


def check_arrays(buf: ComposedReplayBuffer, backing: FileBacking) -> None:
    """BufferFileError (naming the array and its file) unless the columns, the lanes'
    returns and the snapshot arrays have the shapes this buffer needs."""
    root = backing.root
    rows = buf._lanes.total
    parts = _compressed_parts(backing.get_meta("columns"))
    for name in backing.names():
        shape = backing.shape_of(name) or ()
        if name in parts or name.rstrip("0123456789") in parts:
            continue  # checked by the compressed column as it attaches
        if name.startswith("columns/") and (not shape or shape[0] != rows):
            raise BufferFileError(
                f"{root}: column {backing.describe(name)} has the shape {list(shape)}, but "
                f"the buffer holds {rows} transitions (its first dimension)"
            )
    returns = backing.shape_of("lanes/returns") or ()
    rew_shape = backing.get_meta("rew_shape") or []
    width = math.prod(rew_shape) if rew_shape else 1
    if len(returns) != 2 or returns[1] != width:
        raise BufferFileError(
            f"{root}: {backing.describe('lanes/returns')} has the shape {list(returns)}, "
            f"but the reward shape {rew_shape} needs {width} column(s)"
        )
    dirty = backing.shape_of("snapshot/dirty")
    if dirty is not None and (len(dirty) != 1 or backing["snapshot/dirty"].dtype != np.uint8):
        raise BufferFileError(
            f"{root}: {backing.describe('snapshot/dirty')} is not one flag per slot"
        )


def check_state(buf: ComposedReplayBuffer, backing: FileBacking) -> None:
    """BufferFileError (naming the array and its file) unless the lane, generator,
    sampler, journal and snapshot states make sense. Reads the small arrays and the
    trees (no column is scanned)."""
    root = backing.root

    def refuse(name: str, why: str) -> BufferFileError:
        return BufferFileError(f"{root}: {backing.describe(name)}: {why}")

    lanes = buf._lanes
    edges = np.concatenate([[0], np.cumsum(lanes.capacity)])
    if not np.array_equal(lanes.edges, edges):
        raise refuse(
            "lanes/edges", f"lane edges {lanes.edges.tolist()} differ from {edges.tolist()}"
        )
    if (lanes.clocked < 0).any():
        raise refuse("lanes/generation", "a slot generation or the write count is negative")
    state = {name: getattr(lanes, name) for name in ("cursor", "lengths", "last", "ep_len")}
    state.update(
        ep_start=lanes.ep_start,
        ep_return=lanes.ep_return,  # its shape was checked with the arrays
        capacity=lanes.capacity,
        writes=int(lanes.clock[0]),
    )
    try:
        lanes.check_state(state)
    except ValueError as exc:
        raise refuse("lanes/table", str(exc)) from None
    streams = buf._streams
    try:
        streams.check_state({"keys": streams.keys, "pos": streams.pos, "gauss": streams.gauss})
    except ValueError as exc:
        field = next((f for f in ("pos", "gauss") if f"'{f}'" in str(exc)), "keys")
        raise refuse(f"rng/{field}", str(exc)) from None
    _check_snapshot(buf._journal, refuse)
    _check_sampler(buf, backing, refuse)


def _check_snapshot(journal: Journal, refuse: Any) -> None:
    owner, void = int(journal.snap[0]), int(journal.snap[1])
    if owner < 0 or void not in (0, 1):
        raise refuse("snapshot/state", f"[{owner}, {void}] is not a snapshot state")
    if owner and not pid_alive(owner):
        journal.snap[0] = 0  # the process taking it died: no snapshot is under way
    elif owner:
        dirty = journal.backing.shape_of("snapshot/dirty")
        if dirty != (journal.lanes.total,):
            raise refuse("snapshot/state", f"process {owner} takes a snapshot without flags")


def _check_sampler(buf: ComposedReplayBuffer, backing: FileBacking, refuse: Any) -> None:
    size = buf._lanes.total
    for name in backing.names():
        if name.startswith("sampler/") and name.endswith("/sum"):
            sums = backing[name]
            mins_name = name[: -len("sum")] + "min"
            mins = backing[mins_name] if mins_name in backing else None
            problem = tree_problem(sums, mins, max(size, 1))
            if problem is not None:
                raise refuse(name, f"the sum tree is damaged ({problem})")
    if "sampler/priority/scalars" in backing:
        beta, max_prio, min_prio, stale = backing["sampler/priority/scalars"].tolist()
        if not (0 <= beta < math.inf):
            raise refuse("sampler/priority/scalars", f"beta is {beta!r}, not a number >= 0")
        for key, value in (("max_prio", max_prio), ("min_prio", min_prio)):
            if not 0 < value < math.inf:
                raise refuse("sampler/priority/scalars", f"{key} is {value!r}, not positive")
        if not (0 <= stale < 2**53 and stale == int(stale)):
            raise refuse("sampler/priority/scalars", f"stale_updates is {stale!r}, not a count")
    sampler = buf.sampler
    try:
        sampler.check_state(sampler.state_dict())
        sampler.check_loaded()
    except (TypeError, ValueError) as exc:
        first = next((n for n in backing.names() if n.startswith("sampler/")), "sampler")
        raise refuse(first, str(exc)) from None


def handle_state(buf: ComposedReplayBuffer) -> dict[str, Any]:
    """What pickling a file-backed buffer carries: where it lives, not its data."""
    backing: FileBacking = buf.__dict__["_backing"]
    if backing.closed:
        raise ValueError("a closed buffer cannot be passed on")
    fn = None
    for transform in buf._transforms:
        fn = getattr(transform, "_fn", fn)
    return {"attach": backing.root, "compute_reward_fn": fn}


def from_handle(buf: ComposedReplayBuffer, saved: Mapping[str, Any]) -> None:
    """Make ``buf`` (unpickled) a new handle of the directory in ``saved``."""
    opened = open_buffer(type(buf), saved["attach"], saved.get("compute_reward_fn"))
    buf.__dict__.update(opened.__dict__)
    # The lock's sync must see this object, not the one open_buffer made.
    buf._lock.on_acquire = lambda: sync(buf)


def config_for(config: BufferConfig, kind: str) -> BufferConfig:
    return config if config.storage == kind else config.replace(storage=kind)
