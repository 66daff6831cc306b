"""``prefetch``: batches prepared in a background thread while the learner trains.

A learner's step is "sample, then train"; a :class:`Prefetcher` takes the
sampling out of that step. It is a consumer of the buffer's sampler, not a
sampler: every batch is drawn by the same code as a plain ``sample`` call,
in two halves that it runs apart:

- the **draw** (the sampler's index draw, the rate limiter's admission) runs
  in the consumer's thread, inside ``next()``, in order: the draw of batch
  ``k + depth`` happens when batch ``k`` is handed out (the first ``depth``
  when the prefetcher is made). So the sequence of draws is exactly the one a
  plain loop would make that samples at those moments, and a priority update
  the consumer makes before a draw applies to it;
- the **gather** (copying the rows, stacking frames, n-step windows,
  sequences) runs in one worker thread, in order, and holds the buffer's lock
  as ``sample`` does. The compiled kernels release the GIL while they copy,
  and so does NumPy, so it overlaps the consumer's training. Before a gather
  the worker asks for the pages of memory-mapped rows of every batch it has
  been given (:mod:`replaybuf.core.readahead`), so a buffer on disk reads
  them together, batches ahead.

A batch whose buffer was written between its draw and its gather is drawn
again, and gathered in the same hold of the lock: every batch sees the buffer
as it was between two writes, as a plain ``sample`` does. One worker is
enough: gathers hold the buffer's lock, so a second would only take turns.

The plan protocol (what a buffer gives its prefetcher): ``draw(wait)`` in
the consumer's thread, returning a token (or None where ``wait`` is False and
the rate limiter would make it wait); ``hint(token)`` and ``gather(token)``
in the worker, the latter returning ``(batch, indices)``. Buffers
(:mod:`replaybuf.buffer.plans`) and the Ray buffer each have one.
"""

from __future__ import annotations

import itertools
import queue
import threading
import weakref
from collections import deque
from collections.abc import Iterator
from typing import Any, Protocol

import numpy as np

from replaybuf.batch import Batch

__all__ = ["Plan", "Prefetcher", "check_depth"]

_names = itertools.count()


class Plan(Protocol):
    """How one kind of buffer draws and gathers the batches of a prefetcher."""

    def draw(self, wait: bool) -> Any:
        """A batch's draw (consumer thread); None if it would wait and ``wait`` is False."""

    def hint(self, token: Any) -> None:
        """Ask for what the gather of ``token`` will read (worker, no lock)."""

    def gather(self, token: Any) -> tuple[Batch, np.ndarray]:
        """The batch of ``token`` (worker thread)."""


class _Closed(Exception):
    """A job given up by ``close()``: the consumer waiting on it stops iterating."""


class _Job:
    """One batch on its way: the token of its draw, then its result."""

    __slots__ = ("_done", "error", "token", "value")

    def __init__(self, token: Any) -> None:
        self.token = token
        self.value: tuple[Batch, np.ndarray] | None = None
        self.error: BaseException | None = None
        self._done = threading.Event()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def finish(self, value: tuple[Batch, np.ndarray] | None, error: BaseException | None) -> None:
        if self._done.is_set():  # given up by close() meanwhile
            return
        self.value, self.error = value, error
        self.token = None  # the draw's arrays are not needed any more
        self._done.set()

    def result(self) -> tuple[Batch, np.ndarray]:
        self._done.wait()
        if self.error is not None:
            raise self.error
        assert self.value is not None
        return self.value


def check_depth(depth: Any) -> int:
    """``depth`` validated: an int >= 1 (batches prepared ahead)."""
    if isinstance(depth, bool) or not isinstance(depth, int | np.integer):
        raise TypeError(f"depth must be an int, got {type(depth).__name__}")
    if depth < 1:
        raise ValueError(f"depth must be >= 1 (batches prepared ahead), got {depth}")
    return int(depth)


class Prefetcher(Iterator[tuple[Batch, np.ndarray]]):
    """An endless iterator of prepared ``(batch, indices)`` pairs (``buf.prefetch(...)``).

    Use it in a ``with`` block, or call :meth:`close`; a prefetcher that is
    dropped stops its thread when it is collected. After ``close()``
    iteration stops (``StopIteration``). ``next()`` raises what the sample
    raised, whether in its draw (here) or its gather (in the worker); after
    an error the prefetcher goes on with the next batch. A ``TimeoutError``
    of the rate limiter leaves it as it was: ``next()`` may be called again.

    One thread at a time may call ``next()`` (as for any iterator); ``close()``
    may come from any thread, and wakes a ``next()`` that waits.

    Attributes
    ----------
    depth:
        Batches prepared ahead of the one handed out.

    Examples
    --------
    >>> buf = ReplayBuffer(20, random_seed=0)
    >>> for t in range(8):
    ...     _ = buf.add(Batch(obs=t, act=0, rew=1.0, terminated=False, truncated=False))
    >>> batches = buf.prefetch(4, depth=2)
    >>> batch, indices = next(batches)
    >>> batch.obs.shape, batches
    ((4,), <Prefetcher depth=2, 2 under way>)
    >>> batches.close()
    >>> next(batches, "stopped"), batches.closed
    ('stopped', True)
    """

    def __init__(self, plan: Plan, depth: int, what: str = "prefetch") -> None:
        self.depth = depth
        self._plan = plan
        self._jobs: deque[_Job] = deque()
        self._state = threading.Lock()  # guards _jobs and _closed against close()
        self._consumer = threading.Lock()  # one next() at a time
        self._closed = False
        self._queue: queue.SimpleQueue[_Job | None] = queue.SimpleQueue()
        self._thread = threading.Thread(
            target=_work,
            args=(self._queue, plan),
            name=f"replaybuf-{what}-{next(_names)}",
            daemon=True,  # a backstop: close() and collection stop it first
        )
        self._thread.start()
        # Collection stops the worker; the worker holds no reference to this object.
        self._finalizer = weakref.finalize(self, self._queue.put, None)
        self._top_up(depth)

    def __iter__(self) -> Prefetcher:
        return self

    def __next__(self) -> tuple[Batch, np.ndarray]:
        with self._consumer:
            if self._closed:
                raise StopIteration
            if not self._jobs:
                token = self._plan.draw(True)  # waits for the rate limiter; may raise
                if not self._submit(token):
                    raise StopIteration
            self._top_up(self.depth + 1)
            head = self._jobs[0]
        try:
            value = head.result()
        except _Closed:
            raise StopIteration from None
        finally:
            with self._state:
                if self._jobs and self._jobs[0] is head:
                    self._jobs.popleft()
        return value

    def _top_up(self, target: int) -> None:
        """Draw until ``target`` jobs are under way, as long as nothing has to wait.

        A draw that fails is dropped (its generator and counts are left as a
        refused sample leaves them): the ``next()`` that needs it draws again,
        and raises then if it fails again.
        """
        while len(self._jobs) < target:
            try:
                token = self._plan.draw(False)
            except Exception:
                return
            if token is None or not self._submit(token):
                return

    def _submit(self, token: Any) -> bool:
        job = _Job(token)
        with self._state:
            if self._closed:
                return False
            self._jobs.append(job)
        self._queue.put(job)
        return True

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    def close(self) -> None:
        """Stop the worker and drop the batches prepared ahead (idempotent).

        Returns once the worker thread has ended (a gather under way is
        finished first). Batches drawn but never handed out count as sampled
        for a rate limiter, as in-flight samples do in Reverb.
        """
        with self._state:
            if self._closed:
                return
            self._closed = True
            jobs = list(self._jobs)
            self._jobs.clear()
        self._finalizer.detach()
        self._queue.put(None)
        if threading.current_thread() is not self._thread:
            self._thread.join()
        for job in jobs:
            job.finish(None, _Closed())

    def __enter__(self) -> Prefetcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"{len(self._jobs)} under way"
        return f"<{type(self).__name__} depth={self.depth}, {state}>"


def _work(jobs: queue.SimpleQueue[_Job | None], plan: Plan) -> None:
    """The worker: gather the jobs in order; hint every job as soon as it arrives."""
    ahead: deque[_Job] = deque()
    while True:
        block = not ahead
        while True:  # take whatever has arrived, and at least one job
            try:
                job = jobs.get(block=block)
            except queue.Empty:
                break
            if job is None:
                return
            ahead.append(job)
            try:
                plan.hint(job.token)
            except Exception:  # a hint only speeds the gather up
                pass
            block = False
        job = ahead.popleft()
        if not job.done:
            try:
                value = plan.gather(job.token)
            except BaseException as exc:  # re-raised by the consumer's next()
                job.finish(None, exc)
            else:
                job.finish(value, None)
                del value
        del job  # the batch is the consumer's: not kept alive while waiting for work
