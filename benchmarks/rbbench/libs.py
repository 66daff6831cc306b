"""The library interface every adapter implements, and the registry of libraries.

An adapter has *builders* (make and fill a buffer, untimed) and *cases*
(return the operation to time on a built buffer). A feature the library
lacks raises :class:`~rbbench.harness.NotAvailable` with the reason, which
shows up as ``n/a`` in the tables.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from rbbench.data import Frames, Transitions
from rbbench.harness import Case, NotAvailable, Op

#: calls of every add case before any timing: more than replaybuf's COMPILE_AFTER (64)
#: planning-path adds of a layout, after which its commit is compiled (or loaded from
#: numba's cache), so that what is timed is the compiled path every later add takes
ADD_WARMUP = 200


def cycle(items: list[Any]) -> Iterator[Any]:
    """An endless iterator over ``items`` (used to feed pre-made inputs to ops)."""
    return itertools.cycle(items)


def dist_version(*names: str) -> str:
    """The installed version of the first distribution in ``names`` that is installed."""
    for name in names:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return "not installed"


def import_module(name: str) -> Any:
    """Import ``name``; the ImportError (if any) becomes the cell's error message."""
    return importlib.import_module(name)


@dataclass
class Built:
    """A filled buffer plus how it was filled (shown as a note when noteworthy)."""

    obj: Any
    note: str = ""


class Library:
    """Base adapter: every feature is missing until a subclass provides it."""

    #: name shown in tables
    name: str = "?"
    #: distributions whose versions are reported for this library
    distributions: tuple[str, ...] = ()
    #: file suffix of the library's save format
    save_suffix: str = ".bin"

    def versions(self) -> dict[str, str]:
        """``{distribution: version}`` for the report's machine table."""
        return {d: dist_version(d) for d in self.distributions}

    def _na(self, what: str) -> NotAvailable:
        return NotAvailable(what)

    # ---- builders (untimed) -------------------------------------------------
    def build_plain(self, data: Transitions) -> Built:
        """A full uniform buffer of capacity ``len(data)`` holding ``data``."""
        raise self._na("no uniform replay buffer")

    def build_vector(self, data: Transitions, n_envs: int) -> Built:
        """A full buffer with ``n_envs`` per-environment lanes, capacity ``len(data)``."""
        raise self._na("no per-environment (vector) buffer")

    def build_prio(self, data: Transitions, alpha: float, beta: float) -> Built:
        """A full prioritized buffer holding ``data`` with random priorities."""
        raise self._na("no prioritized replay buffer")

    def build_frames(self, frames: Frames, stack: int) -> Built:
        """A full buffer of ``frames`` that samples ``stack``-frame stacks."""
        raise self._na("no frame stacking in the buffer")

    def build_nstep(self, data: Transitions, n_step: int, gamma: float) -> Built:
        """A full buffer holding ``data`` that can give ``n_step`` returns with ``gamma``."""
        raise self._na("no n-step returns")

    def build_sequences(self, data: Transitions, batch_size: int, length: int) -> Built:
        """A full buffer holding ``data`` that samples sequences of ``length`` steps."""
        raise self._na("no sequence sampling")

    def build_epoch(self, data: Transitions, batch_size: int) -> Built:
        """A full buffer holding ``data`` that can be read in one epoch of batches."""
        raise self._na("no epoch iteration")

    # ---- cases (timed) ------------------------------------------------------
    def case_batch(self, pool: Transitions) -> Case:
        """Construct one transition container."""
        raise self._na("no Batch type")

    def case_add(self, buf: Built, pool: Transitions) -> Case:
        """Add one transition (constructing the input included)."""
        raise self._na("no single add")

    def case_vec_add(self, buf: Built, pool: Transitions, n_envs: int) -> Case:
        """Add one transition per environment in one call."""
        raise self._na("no vector add")

    def case_vec_add_spec(self, buf: Built, pool: Transitions, n_envs: int) -> Case:
        """The vector add with ``info`` as the spec writes it: one empty dict per row."""
        raise self._na("no Batch input (no info)")

    def case_add_call(self, buf: Built, pool: Transitions) -> Case:
        """Add one transition whose input was built beforehand: only the call is timed."""
        raise self._na("no single add")

    def case_vec_add_call(self, buf: Built, pool: Transitions, n_envs: int) -> Case:
        """One call adding one transition per environment, its input built beforehand."""
        raise self._na("no vector add")

    def extra_add(self, buf: Built, pool: Transitions) -> dict[str, Case]:
        """Other input forms of the end-to-end single add, by row label."""
        return {}

    def extra_vec_add(self, buf: Built, pool: Transitions, n_envs: int) -> dict[str, Case]:
        """Other input forms of the end-to-end vector add, by row label."""
        return {}

    def extra_add_call(self, buf: Built, pool: Transitions) -> dict[str, Case]:
        """Other input forms of the single add call, by row label."""
        return {}

    def extra_vec_add_call(self, buf: Built, pool: Transitions, n_envs: int) -> dict[str, Case]:
        """Other input forms of the vector add call, by row label."""
        return {}

    def case_sample(self, buf: Built, batch_size: int) -> Case:
        """Sample ``batch_size`` transitions uniformly."""
        raise self._na("no uniform sampling")

    def case_vec_sample(self, buf: Built, batch_size: int) -> Case:
        """Sample ``batch_size`` transitions from a vector buffer."""
        raise self._na("no vector buffer")

    def case_prio(self, buf: Built, batch_size: int, weights: list[np.ndarray]) -> Case:
        """Prioritized sample of ``batch_size`` followed by a priority update."""
        raise self._na("no prioritized replay buffer")

    def case_frames(self, buf: Built, batch_size: int) -> Case:
        """Sample ``batch_size`` stacked observations (and next observations)."""
        raise self._na("no frame stacking in the buffer")

    def case_nstep(self, buf: Built, batch_size: int, n_step: int, gamma: float) -> Case:
        """Sample ``batch_size`` transitions with their n-step returns and bootstrap obs."""
        raise self._na("no n-step returns")

    def case_sequences(self, buf: Built, batch_size: int, length: int) -> Case:
        """Sample ``batch_size`` sequences of ``length`` steps, padded past episode ends."""
        raise self._na("no sequence sampling")

    def extra_sequences(self, buf: Built, batch_size: int, length: int) -> dict[str, Case]:
        """Other settings of the sequence sample worth a row of their own, by row label."""
        return {}

    def case_epoch(self, buf: Built, batch_size: int) -> Case:
        """One epoch: every stored transition once, in shuffled batches of ``batch_size``."""
        raise self._na("no epoch iteration")

    def save_op(self, buf: Built, path: str) -> Op:
        """An op that writes ``buf`` to ``path``."""
        raise self._na("no file save/load")

    def load_op(self, path: str, capacity: int) -> Op:
        """An op that reads a buffer back from ``path``."""
        raise self._na("no file save/load")


def all_libraries() -> dict[str, Library]:
    """Every library, in table order: the project first, then the anchors."""
    from rbbench.lib_cpprb import Cpprb
    from rbbench.lib_sb3 import SB3
    from rbbench.lib_tianshou_api import TianshouAPI
    from rbbench.lib_torchrl import TorchRL

    libs: list[Library] = [
        TianshouAPI("replaybuf", "replaybuf", ("replaybuf", "numba", "h5py"), dict_rows=True),
        TianshouAPI("tianshou", "tianshou.data", ("tianshou",)),
        Cpprb(),
        SB3(),
        TorchRL(),
    ]
    return {lib.name: lib for lib in libs}


PROJECT = "replaybuf"
REFERENCE = "tianshou"
