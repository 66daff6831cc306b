"""Rate limiters: hold the ratio of sampled to added transitions (Reverb's model).

A limiter is passed as ``rate_limiter=`` to any buffer. Then ``sample``
(``sample_indices``, ``sample_nstep``, ``sample_sequences``) waits until the
limiter allows a sample, and ``add`` waits while the learner is behind; both
take ``timeout=`` (None: wait as long as it takes; seconds: raise
``TimeoutError`` then, with nothing done).

The rules are Reverb's (``reverb.rate_limiters``):

- no sample until the buffer holds ``min_size_to_sample`` transitions; until
  then every add is allowed;
- from there on, each added row earns ``samples_per_insert`` samples, and the
  *diff* ``earned - sampled`` must stay within ``[min_diff, max_diff]``: a
  sample waits while one more sampled row would take it below ``min_diff``,
  an add waits while one more added row would take it above ``max_diff``.
  A scalar ``error_buffer`` gives the band ``offset +- error_buffer`` with
  ``offset = samples_per_insert * min_size_to_sample`` (the diff when the
  buffer first reaches its minimum size), a pair ``(min_diff, max_diff)``
  gives it as it is.

Where replaybuf differs, and why:

- A call moves many rows at once (a batch of 256). It is admitted when its
  first row would be, and counts all its rows, so the diff leaves the band by
  at most one call (``batch_size - 1`` sampled rows, or ``n - 1`` added rows'
  worth). Admitting only calls that fit whole would let a writer and a
  sampler wait for each other for ever whenever ``error_buffer`` is narrower
  than their two batches; with the first-row rule one of them can always go
  on (the band is at least ``2 * max(1, samples_per_insert)`` wide, as Reverb
  requires).
- Changing ``samples_per_insert`` while running applies to the rows added
  from then on: the samples earned so far are kept, so a change neither
  stalls the learner nor lets it run ahead (Reverb's limiters are fixed).
- Rows a buffer already holds when the limiter is bound to it (a buffer
  loaded from a file) count towards ``min_size_to_sample``, and the ratio
  starts in balance from there, as if they had just been added.
- ``reset()`` of the buffer starts the counts again (as Reverb's table
  reset does); the waiting statistics carry on.

Every mutable number of a limiter, its settings included, lives in one small
float64 array allocated through the buffer's backing (``limiter/state``), and
is read and written under the buffer's lock. So a buffer whose backing is
shared between processes shares its limiter too: a writer process and a
learner process see each other's counts, and a setting changed in one
applies in all. Waiting happens without the lock: a waiter re-checks when a
call in its own process wakes it, and at least every few milliseconds, which
is how it sees progress made by other processes.

Deadlock: a thread that both adds and samples cannot unblock itself. A
sample with ``timeout=None`` that needs more data waits for ever if no other
thread or process adds; replaybuf does not guess whether one will (a writer
thread about to start, or a process of a shared buffer, cannot be told from
none). Loops that do both in one thread pass a ``timeout`` or ask
:meth:`RateLimiter.can_sample` / :meth:`RateLimiter.can_insert` first.

A limiter is not part of a buffer's saved state: HDF5 files and pickles of
the buffer do not hold it (``load_hdf5(..., rate_limiter=...)`` binds a new
one). A memory-mapped or shared buffer's directory does hold it, as one more
array: ``open`` brings the limiter back with its settings and counts.

``iter_batches`` is not limited and not counted: an epoch reads the
transitions stored when it began, and a write during it ends it, so it
cannot wait for adds.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import numpy as np

if TYPE_CHECKING:
    from replaybuf.sampling.base import SamplerContext

__all__ = ["MinSize", "RateLimiter", "SampleToInsertRatio"]

STATE_NAME = "limiter/state"
LAYOUT = 1

# Positions in the state array. Settings first, then counts, then waiting statistics.
_FIELDS = (
    "kind",
    "layout",
    "samples_per_insert",
    "min_size_to_sample",
    "error_buffer",  # NaN when the band was given as (min_diff, max_diff)
    "min_diff",
    "max_diff",
    "offset",  # the diff the band is centred on (scalar error_buffer)
    "inserts",
    "samples",
    "earned",  # samples earned by the rows added (each at the ratio of its time)
    "insert_waits",
    "insert_wait_seconds",
    "insert_timeouts",
    "sample_waits",
    "sample_wait_seconds",
    "sample_timeouts",
)
_AT = {name: i for i, name in enumerate(_FIELDS)}
KIND, LAYOUT_AT, SPI, MIN_SIZE, ERROR_BUFFER, LOW, HIGH, OFFSET = range(8)
INSERTS, SAMPLES, EARNED = 8, 9, 10
_WAITS = {"insert": (11, 12, 13), "sample": (14, 15, 16)}
STATE_SIZE = len(_FIELDS)
_COUNTS = frozenset(
    {"min_size_to_sample", "inserts", "samples", "insert_waits", "insert_timeouts"}
    | {"sample_waits", "sample_timeouts"}
)

# A waiter sleeps at most this long before it looks at the counts again (other
# processes cannot wake it); the pause grows from the first to the last value.
_FIRST_PAUSE = 0.001
_MAX_PAUSE = 0.01

_T = TypeVar("_T")
_NOT_BOUND: AbstractContextManager[Any] = nullcontext()


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    return float(value)


def _min_size(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"min_size_to_sample must be an int, got {type(value).__name__}")
    if value < 1:
        raise ValueError(f"min_size_to_sample must be >= 1, got {value}")
    return int(value)


def timeout_seconds(value: Any) -> float | None:
    """``timeout`` checked: None, or finite seconds >= 0 (TypeError/ValueError otherwise)."""
    if value is None:
        return None
    seconds = _number(value, "timeout")
    if not (seconds >= 0 and math.isfinite(seconds)):
        raise ValueError(f"timeout must be None or finite seconds >= 0, got {value!r}")
    return seconds


class RateLimiter:
    """A buffer's rate limiter; :class:`SampleToInsertRatio` and :class:`MinSize` are its kinds.

    Made by the user with its settings, a limiter becomes the live limiter of
    the one buffer it is passed to (``buf.rate_limiter is limiter``); passing
    it to a second buffer is refused. Settings can be changed while the
    buffer is in use (by assignment or :meth:`set`), from any thread or,
    for a shared buffer, any process; waiters see the change at once.

    Counts (read at any time): ``inserts`` and ``samples`` (rows added and
    sampled through the limiter), ``insert_waits`` / ``sample_waits`` (calls
    that had to wait), ``insert_wait_seconds`` / ``sample_wait_seconds``
    (time they waited, timed-out calls included) and ``insert_timeouts`` /
    ``sample_timeouts``; :meth:`stats` gives them all at once.

    Examples
    --------
    >>> from replaybuf import MinSize, ReplayBuffer, SampleToInsertRatio
    >>> limiter = SampleToInsertRatio(samples_per_insert=2.0, min_size_to_sample=4,
    ...                               error_buffer=4.0)
    >>> isinstance(limiter, RateLimiter), isinstance(MinSize(10), RateLimiter)
    (True, True)
    >>> buf = ReplayBuffer(100, rate_limiter=limiter)
    >>> buf.rate_limiter is limiter, limiter.can_sample()
    (True, False)
    """

    kind: ClassVar[int] = 0
    # Settings set() takes (the others are fixed by the kind).
    _settings: ClassVar[tuple[str, ...]] = ()
    _by_kind: ClassVar[dict[int, type[RateLimiter]]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.kind:
            RateLimiter._by_kind[cls.kind] = cls

    def __init__(self) -> None:
        if type(self) is RateLimiter:
            raise TypeError("RateLimiter is abstract: use SampleToInsertRatio or MinSize")
        self._adopt(np.zeros(STATE_SIZE, dtype=np.float64))
        self._state[KIND] = self.kind
        self._state[LAYOUT_AT] = LAYOUT
        self._ctx: SamplerContext | None = None
        self._lock: AbstractContextManager[Any] = _NOT_BOUND
        self._cond = threading.Condition(threading.Lock())
        self._waiters = 0  # threads of this process waiting (guarded by _cond)
        self._wakeups = 0  # moved on (under the buffer's lock) by every call that may unblock one

    # -- settings -----------------------------------------------------------------------------

    @property
    def min_size_to_sample(self) -> int:
        """No sample until the buffer holds this many transitions."""
        return int(self._state[MIN_SIZE])

    @min_size_to_sample.setter
    def min_size_to_sample(self, value: int) -> None:
        self.set(min_size_to_sample=value)

    @property
    def min_diff(self) -> float:
        """Lower end of the band the diff ``earned - sampled`` is kept in."""
        return float(self._state[LOW])

    @property
    def max_diff(self) -> float:
        """Upper end of the band the diff ``earned - sampled`` is kept in."""
        return float(self._state[HIGH])

    def set(self, **settings: Any) -> None:
        """Change settings (the keyword names of the constructor), all at once.

        Everything is checked first (TypeError/ValueError naming the setting;
        nothing changes then); threads of this process waiting on the buffer
        re-check at once, those of other processes within milliseconds.
        """
        unknown = sorted(set(settings) - set(self._settings))
        if unknown:
            raise TypeError(
                f"{type(self).__name__} has no settings {unknown} (it has {list(self._settings)})"
            )
        with self._lock:
            current = {name: getattr(self, name) for name in self._settings}
            current.update(settings)
            values = self._checked(**current)
            self._check_fits(values[MIN_SIZE])
            self._write(values)
            self._wake()

    def _checked(self, **settings: Any) -> dict[int, float]:
        """The state fields of ``settings`` (checked), as ``{position: value}``."""
        raise NotImplementedError

    def _write(self, values: dict[int, float]) -> None:
        """Adopt checked settings; the band follows (see :meth:`_place_band`)."""
        state = self._state
        for at, value in values.items():
            state[at] = value
        self._place_band()

    def _place_band(self) -> None:
        """Centre a scalar ``error_buffer``'s band on the diff the buffer has when it
        reaches ``min_size_to_sample``: still to come while it is smaller, kept after."""
        state = self._state
        eb = state[ERROR_BUFFER]
        if math.isnan(eb):
            return
        size = self._size()
        if size < state[MIN_SIZE]:
            state[OFFSET] = state[EARNED] + state[SPI] * (state[MIN_SIZE] - size)
        state[LOW] = state[OFFSET] - eb
        state[HIGH] = state[OFFSET] + eb

    # -- counts -------------------------------------------------------------------------------

    @property
    def inserts(self) -> int:
        """Rows added through the limiter (since it was bound or the buffer was reset)."""
        return int(self._state[INSERTS])

    @property
    def samples(self) -> int:
        """Rows (or sequences) sampled through the limiter."""
        return int(self._state[SAMPLES])

    @property
    def insert_waits(self) -> int:
        """``add`` calls that had to wait."""
        return int(self._state[_WAITS["insert"][0]])

    @property
    def insert_wait_seconds(self) -> float:
        """Seconds ``add`` calls spent waiting (timed-out ones included)."""
        return float(self._state[_WAITS["insert"][1]])

    @property
    def insert_timeouts(self) -> int:
        """``add`` calls that raised TimeoutError."""
        return int(self._state[_WAITS["insert"][2]])

    @property
    def sample_waits(self) -> int:
        """Sampling calls that had to wait."""
        return int(self._state[_WAITS["sample"][0]])

    @property
    def sample_wait_seconds(self) -> float:
        """Seconds sampling calls spent waiting (timed-out ones included)."""
        return float(self._state[_WAITS["sample"][1]])

    @property
    def sample_timeouts(self) -> int:
        """Sampling calls that raised TimeoutError."""
        return int(self._state[_WAITS["sample"][2]])

    @property
    def diff(self) -> float:
        """Samples earned by the rows added minus rows sampled (kept in the band)."""
        with self._lock:
            return float(self._state[EARNED] - self._state[SAMPLES])

    def stats(self) -> dict[str, float | int | str]:
        """Settings, counts and waiting statistics, read at one moment (a fresh dict).

        Examples
        --------
        >>> from replaybuf import Batch, MinSize, ReplayBuffer
        >>> buf = ReplayBuffer(10, rate_limiter=MinSize(2))
        >>> for t in range(3):
        ...     _ = buf.add(Batch(obs=t, act=0, rew=0.0, terminated=False, truncated=False))
        >>> _ = buf.sample(4)
        >>> stats = buf.rate_limiter.stats()
        >>> stats["kind"], stats["inserts"], stats["samples"], stats["sample_waits"]
        ('MinSize', 3, 4, 0)
        """
        with self._lock:
            values = self._state.copy()
        out: dict[str, float | int | str] = {"kind": type(self).__name__}
        for name, value in zip(_FIELDS[2:], values[2:], strict=True):
            number = float(value)
            out[name] = int(number) if name in _COUNTS else number
        out["diff"] = float(values[EARNED] - values[SAMPLES])
        return out

    # -- queries ------------------------------------------------------------------------------

    def can_sample(self) -> bool:
        """Whether a sample would go ahead now (without waiting)."""
        with self._lock:
            return self._ctx is not None and self._may_sample()

    def can_insert(self) -> bool:
        """Whether an ``add`` would go ahead now (without waiting)."""
        with self._lock:
            return self._ctx is not None and self._may_insert()

    # The gate reads the state through ``_cells`` (Python floats, no numpy scalars) and
    # counts the stored transitions only when the ratio alone does not decide.

    def _may_sample(self) -> bool:
        cells = self._cells
        if cells[EARNED] - cells[SAMPLES] - 1.0 < cells[LOW]:
            return False
        return self._size() >= cells[MIN_SIZE]

    def _may_insert(self) -> bool:
        cells = self._cells
        if cells[EARNED] + cells[SPI] - cells[SAMPLES] <= cells[HIGH]:
            return True
        return self._size() + 1 <= cells[MIN_SIZE]  # filling up to the minimum size is free

    def _size(self) -> int:
        return 0 if self._ctx is None else len(self._ctx.lanes)

    def _adopt(self, state: np.ndarray) -> None:
        self._state = state
        # Typed Any: typeshed has a memoryview's items as ints; these are doubles.
        self._cells: Any = state.data

    # -- binding ------------------------------------------------------------------------------

    @property
    def bound(self) -> bool:
        """Whether the limiter serves a buffer."""
        return self._ctx is not None

    def bind(self, ctx: Any) -> None:
        """Become the limiter of what ``ctx`` describes: its state moves to ``ctx.backing``.

        The binding hook of whoever counts with a limiter: a buffer binds its
        :class:`~replaybuf.sampling.base.SamplerContext`; the Ray coordinator
        binds a ledger of every shard's lanes. ``ctx`` needs ``backing``
        (where the state array is allocated), ``lock`` (held around every
        admission) and ``lanes`` (``len()`` the rows held, ``total`` the
        capacity). A limiter binds once.
        """
        if self._ctx is not None:
            raise ValueError(
                f"this {type(self).__name__} already limits another buffer: make one "
                "limiter per buffer"
            )
        self._ctx = ctx
        try:
            self._check_fits(self.min_size_to_sample)
            with ctx.lock:
                state = ctx.backing.allocate(STATE_NAME, (STATE_SIZE,), np.float64)
                state[:] = self._state
                self._adopt(state)
                self._lock = ctx.lock
                self._start_counting()
        except BaseException:
            self._ctx = None
            raise

    @classmethod
    def attached(cls, ctx: SamplerContext, state: np.ndarray) -> RateLimiter:
        """The limiter whose state array ``state`` already lives in the backing of ``ctx``.

        For a backing that opens an existing buffer (shared memory, another
        process): settings and counts are those in the array.

        Examples
        --------
        >>> from replaybuf import ReplayBuffer, SampleToInsertRatio
        >>> buf = ReplayBuffer(10, rate_limiter=SampleToInsertRatio(1.0, 2, 2.0))
        >>> again = RateLimiter.attached(buf._ctx, buf._ctx.backing["limiter/state"])
        >>> type(again).__name__, again.error_buffer
        ('SampleToInsertRatio', 2.0)
        """
        kind = cls.check_array(state)
        limiter = kind.__new__(kind)
        RateLimiter.__init__(limiter)
        limiter._adopt(state)
        limiter._ctx = ctx
        limiter._lock = ctx.lock
        return limiter

    @classmethod
    def check_array(cls, state: np.ndarray) -> type[RateLimiter]:
        """The kind of limiter whose state ``state`` holds; ValueError (naming the field)
        unless it is one a limiter can have written (a file's may have been damaged)."""
        if state.shape != (STATE_SIZE,) or state.dtype != np.float64:
            raise ValueError(
                f"{STATE_NAME} must be {STATE_SIZE} float64 values, got {state.shape} {state.dtype}"
            )
        if state[LAYOUT_AT] != LAYOUT:
            raise ValueError(f"{STATE_NAME} has layout {state[LAYOUT_AT]!r}, not {LAYOUT}")
        kind = cls._by_kind.get(int(state[KIND])) if math.isfinite(state[KIND]) else None
        if kind is None or state[KIND] != kind.kind:
            raise ValueError(f"{STATE_NAME} names no known limiter kind ({state[KIND]!r})")
        values = dict(zip(_FIELDS, state.tolist(), strict=True))

        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"{STATE_NAME}: {name} is {values[name]!r}, {why}")

        for name in _FIELDS[8:]:  # counts and waiting statistics
            value = values[name]
            if not (0 <= value < 2**53):
                raise bad(name, "not a count or time >= 0")
            if name in _COUNTS and value != int(value):
                raise bad(name, "not a whole count")
        spi, min_size = values["samples_per_insert"], values["min_size_to_sample"]
        low, high, eb = values["min_diff"], values["max_diff"], values["error_buffer"]
        if not (0 < spi < math.inf):
            raise bad("samples_per_insert", "not finite and > 0")
        if not (1 <= min_size < 2**53 and min_size == int(min_size)):
            raise bad("min_size_to_sample", "not a count >= 1")
        if not math.isfinite(values["offset"]):
            raise bad("offset", "not finite")
        if math.isnan(low) or math.isnan(high) or not low <= high:
            raise bad("min_diff", f"not a band with max_diff {high!r}")
        if kind.kind == SampleToInsertRatio.kind and not (
            math.isfinite(low) and math.isfinite(high) and high - low >= 2 * max(1.0, spi)
        ):
            raise bad("min_diff", f"with max_diff {high!r} not a band 2 * max(1, ratio) wide")
        if not (math.isnan(eb) or math.isfinite(eb)):
            raise bad("error_buffer", "not finite")
        if not math.isnan(eb) and (low != values["offset"] - eb or high != values["offset"] + eb):
            raise bad("offset", f"not the centre of the band [{low!r}, {high!r}]")
        return kind

    @classmethod
    def reopened(cls, ctx: SamplerContext) -> RateLimiter | None:
        """The limiter a reopened backing already holds (a shared or memory-mapped
        buffer opened again), or None; lane views (``ctx.live``) have none."""
        backing: Any = ctx.backing  # every backing that reopens arrays indexes them by name
        if ctx.live or STATE_NAME not in backing.names():
            return None
        return cls.attached(ctx, backing[STATE_NAME])

    def _check_fits(self, min_size: float) -> None:
        ctx = self._ctx
        if ctx is not None and min_size > ctx.lanes.total:
            raise ValueError(
                f"min_size_to_sample = {int(min_size)} is more than the buffer holds "
                f"({ctx.lanes.total} transitions): no sample could ever be allowed"
            )

    def _start_counting(self) -> None:
        """Counts from zero; rows already stored have earned their samples (see the module)."""
        state = self._state
        state[INSERTS] = state[SAMPLES] = 0.0
        state[EARNED] = state[SPI] * min(self._size(), state[MIN_SIZE])
        state[OFFSET] = state[SPI] * state[MIN_SIZE]
        self._place_band()

    def on_reset(self) -> None:
        """What it counts forgot every transition (called under its lock): count afresh."""
        self._start_counting()
        self._wake()

    # -- the gate -----------------------------------------------------------------------------

    def admit_insert(self, add: Callable[..., _T], args: tuple[Any, ...], timeout: Any) -> _T:
        """``add(*args)`` (under the bound lock) once an add is allowed; counts its rows.

        ``add`` returns ``(index, ...)`` (the rows added first); ``timeout``
        seconds at most (None: as long as it takes), then TimeoutError with
        ``add`` not called.
        """
        return self._admit("insert", self._may_insert, add, args, timeout_seconds(timeout))

    def admit_sample(self, draw: Callable[..., _T], args: tuple[Any, ...], timeout: Any) -> _T:
        """``draw(*args)`` (under the bound lock) once a sample is allowed; counts its rows.

        ``draw`` returns the sampled indices, or ``(batch, indices)``;
        ``timeout`` as for :meth:`admit_insert`.
        """
        return self._admit("sample", self._may_sample, draw, args, timeout_seconds(timeout))

    def _count(self, side: str, out: Any) -> None:
        # add returns (index, ...), sample_indices the indices, sample* (batch, indices).
        rows = out if isinstance(out, np.ndarray) else out[0 if side == "insert" else 1]
        n = len(rows)
        cells = self._cells
        if side == "insert":
            cells[INSERTS] += n
            cells[EARNED] += cells[SPI] * n
        else:
            cells[SAMPLES] += n

    def _admit(
        self,
        side: str,
        allowed: Callable[[], bool],
        run: Callable[..., _T],
        args: tuple[Any, ...],
        timeout: float | None,
    ) -> _T:
        ctx = self._ctx
        assert ctx is not None, "the buffer calls only its bound limiter"
        with ctx.lock:
            if allowed():
                out = run(*args)
                self._count(side, out)
                self._wake()
                return out
        return self._wait(side, allowed, run, args, timeout)

    def _wait(
        self,
        side: str,
        allowed: Callable[[], bool],
        run: Callable[..., _T],
        args: tuple[Any, ...],
        timeout: float | None,
    ) -> _T:
        ctx = self._ctx
        assert ctx is not None
        start = time.monotonic()
        deadline = None if timeout is None else start + timeout
        pause = _FIRST_PAUSE
        cond = self._cond
        with cond:
            self._waiters += 1
        try:
            while True:
                # Peek without the lock (the counts are in the backing, so other processes'
                # progress shows there): a waiter takes the buffer's lock only to act or to
                # give up, instead of taking it from the others on every pause.
                seen = self._wakeups
                now = time.monotonic()
                if allowed() or (deadline is not None and now >= deadline):
                    with ctx.lock:
                        seen = self._wakeups
                        if allowed():
                            out = run(*args)
                            self._count(side, out)
                            self._waited(side, time.monotonic() - start, timed_out=False)
                            self._wake()
                            return out
                        now = time.monotonic()
                        if deadline is not None and now >= deadline:
                            self._waited(side, now - start, timed_out=True)
                            message = self._blocked(side, len(ctx.lanes), now - start)
                            break
                with cond:
                    if self._wakeups == seen:
                        left = pause if deadline is None else min(pause, deadline - now)
                        cond.wait(left)
                pause = min(pause * 1.5, _MAX_PAUSE)
        finally:
            with cond:
                self._waiters -= 1
        raise TimeoutError(message)

    def _waited(self, side: str, seconds: float, timed_out: bool) -> None:
        waits, total, timeouts = _WAITS[side]
        cells = self._cells
        cells[waits] += 1
        cells[total] += seconds
        if timed_out:
            cells[timeouts] += 1

    def _wake(self) -> None:
        """Tell this process's waiters the counts moved (called under the buffer's lock)."""
        if self._waiters:
            with self._cond:
                self._wakeups += 1
                self._cond.notify_all()

    def _blocked(self, side: str, size: int, seconds: float) -> str:
        """Why ``side`` was not allowed, for the TimeoutError."""
        state = self._state
        what = "add" if side == "insert" else side
        head = f"rate limiter {self!r}: no {what} allowed in {seconds:.3g} s: "
        counts = (
            f"{self.samples} rows sampled for {self.inserts} added, diff "
            f"{state[EARNED] - state[SAMPLES]:g} kept in [{state[LOW]:g}, {state[HIGH]:g}]"
        )
        if side == "sample" and size < state[MIN_SIZE]:
            return head + (
                f"the buffer holds {size} transitions, min_size_to_sample is "
                f"{self.min_size_to_sample}"
            )
        if side == "sample":
            need = math.ceil((state[LOW] + 1.0 - state[EARNED] + state[SAMPLES]) / state[SPI])
            return (
                head + f"sampling is ahead ({counts}): it waits for {max(need, 1)} more added rows"
            )
        need = math.ceil(state[EARNED] + state[SPI] - state[SAMPLES] - state[HIGH])
        return head + f"adding is ahead ({counts}): it waits for {max(need, 1)} more sampled rows"

    # -- copies -------------------------------------------------------------------------------

    def __setattr__(self, name: str, value: Any) -> None:
        # Settings are properties; anything else assigned is a typo that would do nothing.
        if not name.startswith("_") and not isinstance(getattr(type(self), name, None), property):
            raise AttributeError(
                f"{type(self).__name__} has no setting {name!r} (its settings: "
                f"{', '.join(self._settings)})"
            )
        object.__setattr__(self, name, value)

    def __reduce__(self) -> tuple[Any, ...]:
        # A copy (pickle, deepcopy) is an unbound limiter of the current settings.
        return (type(self), tuple(getattr(self, name) for name in self._settings))

    def __repr__(self) -> str:
        settings = ", ".join(f"{name}={getattr(self, name)!r}" for name in self._settings)
        return f"{type(self).__name__}({settings})"


class SampleToInsertRatio(RateLimiter):
    """Keep ``samples_per_insert`` rows sampled per row added, within ``error_buffer``.

    Parameters
    ----------
    samples_per_insert:
        How many times, on average, each added row is sampled (> 0).
    min_size_to_sample:
        No sample until the buffer holds this many transitions (>= 1);
        until then adds are never held back.
    error_buffer:
        How far the diff ``earned - sampled`` may stray from the ratio before
        calls wait: a number ``e`` gives the band ``offset +- e``
        (``offset = samples_per_insert * min_size_to_sample``), a pair
        ``(min_diff, max_diff)`` the band itself. It must be at least
        ``2 * max(1, samples_per_insert)`` wide, and a pair's ``min_diff``
        at most ``offset`` (else no sample would ever be allowed), as in Reverb.

    Notes
    -----
    See :mod:`replaybuf.limiter` for the rules, how a call of many rows is
    admitted and what changing settings while running does.

    Examples
    --------
    A writer thread and a learner thread keep 2 samples per added row:

    >>> import threading
    >>> from replaybuf import Batch, ReplayBuffer, SampleToInsertRatio
    >>> buf = ReplayBuffer(1000, rate_limiter=SampleToInsertRatio(2.0, 10, error_buffer=8.0))
    >>> def write():
    ...     for t in range(200):
    ...         buf.add(Batch(obs=t, act=0, rew=0.0, terminated=False, truncated=False))
    >>> writer = threading.Thread(target=write)
    >>> writer.start()
    >>> for _ in range(95):
    ...     batch, idx = buf.sample(4)
    >>> writer.join()
    >>> limiter = buf.rate_limiter
    >>> limiter.inserts, limiter.samples, limiter.min_diff <= limiter.diff <= limiter.max_diff
    (200, 380, True)
    >>> limiter.samples_per_insert = 4.0  # from now on, 4 samples per added row
    """

    kind = 1
    _settings = ("samples_per_insert", "min_size_to_sample", "error_buffer")

    def __init__(
        self,
        samples_per_insert: float,
        min_size_to_sample: int,
        error_buffer: float | tuple[float, float],
    ) -> None:
        values = self._checked(samples_per_insert, min_size_to_sample, error_buffer)
        super().__init__()
        self._write(values)
        self._start_counting()

    @property
    def samples_per_insert(self) -> float:
        """Rows sampled per row added (the ratio held)."""
        return float(self._state[SPI])

    @samples_per_insert.setter
    def samples_per_insert(self, value: float) -> None:
        self.set(samples_per_insert=value)

    @property
    def error_buffer(self) -> float | tuple[float, float]:
        """The band: a number (around the offset) or ``(min_diff, max_diff)``."""
        eb = float(self._state[ERROR_BUFFER])
        return (self.min_diff, self.max_diff) if math.isnan(eb) else eb

    @error_buffer.setter
    def error_buffer(self, value: float | tuple[float, float]) -> None:
        self.set(error_buffer=value)

    def _checked(  # type: ignore[override]
        self, samples_per_insert: Any, min_size_to_sample: Any, error_buffer: Any
    ) -> dict[int, float]:
        spi = _number(samples_per_insert, "samples_per_insert")
        if not (spi > 0 and math.isfinite(spi)):
            raise ValueError(
                f"samples_per_insert must be finite and > 0, got {samples_per_insert!r}"
            )
        min_size = _min_size(min_size_to_sample)
        offset = spi * min_size
        if isinstance(error_buffer, tuple | list):
            if len(error_buffer) != 2:
                raise ValueError(
                    f"error_buffer must be a number or (min_diff, max_diff), got {error_buffer!r}"
                )
            low = _number(error_buffer[0], "error_buffer[0] (min_diff)")
            high = _number(error_buffer[1], "error_buffer[1] (max_diff)")
            eb = math.nan
            if math.isnan(low) or math.isnan(high):
                raise ValueError(f"error_buffer must not hold NaN, got {error_buffer!r}")
            if low > offset:
                raise ValueError(
                    f"error_buffer's min_diff {low:g} is above samples_per_insert * "
                    f"min_size_to_sample = {offset:g}: no sample would ever be allowed"
                )
        else:
            eb = _number(error_buffer, "error_buffer")
            if not math.isfinite(eb):
                raise ValueError(f"error_buffer must be finite, got {error_buffer!r}")
            low, high = offset - eb, offset + eb
        if not high - low >= 2 * max(1.0, spi):
            raise ValueError(
                f"error_buffer must span at least 2 * max(1, samples_per_insert) = "
                f"{2 * max(1.0, spi):g} (got [{low:g}, {high:g}]): a narrower band could "
                "hold back samples or adds for ever"
            )
        return {SPI: spi, MIN_SIZE: float(min_size), ERROR_BUFFER: eb, LOW: low, HIGH: high}


class MinSize(RateLimiter):
    """No sample until the buffer holds ``n`` transitions; adds are never held back.

    Parameters
    ----------
    n:
        The minimum number of stored transitions (>= 1), also readable and
        settable as ``min_size_to_sample``.

    Examples
    --------
    >>> from replaybuf import Batch, MinSize, ReplayBuffer
    >>> buf = ReplayBuffer(10, rate_limiter=MinSize(3))
    >>> _ = buf.add(Batch(obs=0, act=0, rew=0.0, terminated=False, truncated=False))
    >>> buf.sample(2, timeout=0.01)
    Traceback (most recent call last):
    ...
    TimeoutError: rate limiter MinSize(n=3): no sample allowed in ...
    >>> buf.rate_limiter.n = 1
    >>> len(buf.sample(2)[1])
    2
    """

    kind = 2
    _settings = ("n",)

    def __init__(self, n: int) -> None:
        values = self._checked(n)
        super().__init__()
        self._write(values)
        self._start_counting()

    @property
    def n(self) -> int:
        """The minimum number of stored transitions before a sample."""
        return self.min_size_to_sample

    @n.setter
    def n(self, value: int) -> None:
        self.set(n=value)

    def set(self, **settings: Any) -> None:
        """Change ``n`` (``min_size_to_sample`` is the same setting)."""
        if "min_size_to_sample" in settings:
            if "n" in settings:
                raise TypeError("give n or min_size_to_sample, not both")
            settings["n"] = settings.pop("min_size_to_sample")
        super().set(**settings)

    def _checked(self, n: Any) -> dict[int, float]:  # type: ignore[override]
        try:
            size = _min_size(n)
        except (TypeError, ValueError) as exc:
            raise type(exc)(str(exc).replace("min_size_to_sample", "n")) from None
        return {
            SPI: 1.0,
            MIN_SIZE: float(size),
            ERROR_BUFFER: math.nan,
            LOW: -math.inf,
            HIGH: math.inf,
        }
