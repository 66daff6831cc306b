"""A handle's timer: buffered adds are sent once they have waited ``max_add_delay``.

A writer's handle buffers rows per shard until ``add_batch_rows`` are waiting (one
remote call for many rows). A writer that adds a few rows and then waits (an actor
between episodes, a slow environment) would keep them there until its next add or
``flush``; as a streaming producer's ``linger`` bounds how long a record waits for its
batch, the timer sends every shard's rows once the oldest of them has waited the
delay.

One timer per handle and process, started by the first row buffered (a handle
passed to another actor gets its own there). It is a daemon thread holding only a
weak reference to its handle, so it never keeps a process alive nor a handle
collected; it ends with :meth:`Linger.stop` (the handle's ``close``), when its
handle is collected, or in a forked child (which starts its own).
"""

from __future__ import annotations

import os
import threading
import time
import weakref
from typing import Any

__all__ = ["Linger"]

# How long an idle timer sleeps before it looks whether its handle still exists.
_IDLE = 1.0


class Linger:
    """The timer thread of one handle (see the module docstring).

    The handle provides ``_send_overdue(delay) -> float | None``: send what has
    waited ``delay`` seconds, return when the next buffered rows fall due (None:
    nothing is buffered). It runs holding the handle's lock.
    """

    def __init__(self, handle: Any, delay: float) -> None:
        self._ref = weakref.ref(handle)
        self._delay = delay
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._pid = os.getpid()
        self._thread = threading.Thread(
            target=self._run, name="replaybuf-ray-max-add-delay", daemon=True
        )
        self._thread.start()

    @property
    def alive(self) -> bool:
        """Whether this timer runs for this process (a forked child needs its own)."""
        return self._pid == os.getpid() and self._thread.is_alive() and not self._stop.is_set()

    def poke(self) -> None:
        """Rows were buffered where none waited: look at them (after the delay)."""
        self._wake.set()

    def stop(self, wait: float = 1.0) -> None:
        """End the thread (at once if it is idle; within ``wait`` s if it is sending)."""
        self._stop.set()
        self._wake.set()
        if threading.current_thread() is not self._thread and self._pid == os.getpid():
            self._thread.join(wait)

    def _run(self) -> None:
        while not self._stop.is_set():
            handle = self._ref()
            if handle is None:
                return
            due = handle._send_overdue(self._delay)
            del handle  # held only while sending: the handle may be collected meanwhile
            wait = _IDLE if due is None else min(_IDLE, max(0.0, due - time.monotonic()))
            if self._wake.wait(wait):
                self._wake.clear()
