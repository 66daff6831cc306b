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

import os
import warnings
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, TypeVar

from replaybuf.core.filebacking import FileBacking, ProcessLock
from replaybuf.core.journal import OTHER, OTHER_OPS, RESET, Journal, Recovery, SlotHooks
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

    def __init__(self, writer: LaneWriter, journal: Journal) -> None:
        self.inner = writer
        self.journal = journal
        writer.journal = journal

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


def make_lock(buf: ComposedReplayBuffer, backing: FileBacking) -> ProcessLock:
    """The cross-process lock of ``buf``, which syncs it on every outermost acquisition."""
    return ProcessLock(os.path.join(backing.root, "lock"), lambda: sync(buf))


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
    state["_writer"] = JournaledWriter(state["_writer"], journal)
    state.setdefault("_recoveries", [])
    config = buf.config
    backing.set_meta("class", face)
    backing.set_meta("capacities", list(config.capacities))
    backing.set_meta("config", config.to_attrs())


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


def _recover(buf: ComposedReplayBuffer, journal: Journal) -> None:
    try:
        found = journal.recover()
    except ValueError as exc:
        raise BufferFileError(f"{buf.__dict__['_backing'].root}: {exc}") from None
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
            buf._storage.attach()
            sync(buf)  # rolls back what a dead process left half-way (and says so)
            _check_small_state(buf)
            buf.sampler.check_loaded()
        except (KeyError, TypeError, ValueError) as exc:
            raise BufferFileError(f"{target} holds an inconsistent buffer: {exc}") from None
    except BaseException:
        lock = buf.__dict__.get("_lock") if "buf" in locals() else None
        if lock is not None:
            lock.close()  # closing its file lets go of the lock
        backing.close()
        raise
    buf._lock.release()
    return buf


def _check_small_state(buf: ComposedReplayBuffer) -> None:
    """ValueError (naming the field) unless the lane and generator states make sense;
    reads only the small arrays (no slot is scanned)."""
    lanes = buf._lanes
    state = {name: getattr(lanes, name) for name in ("cursor", "lengths", "last", "ep_len")}
    state.update(
        ep_start=lanes.ep_start,
        ep_return=lanes.ep_return,
        capacity=lanes.capacity,
        writes=int(lanes.clock[0]),
    )
    lanes.check_state(state)
    buf._streams.check_state(
        {"keys": buf._streams.keys, "pos": buf._streams.pos, "gauss": buf._streams.gauss}
    )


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
