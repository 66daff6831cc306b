"""``MixedReplay``: batches drawn from several buffers at fixed ratios (expert + agent data).

Each batch holds exactly the rounded share of every source (largest
remainders, so the counts always add up to the batch size), drawn by that
source's own sampler: uniform, prioritized, frame-stacked, n-step or
sequences, as the source buffer does them. Rows are grouped by source, in
the order the sources were given, with a ``source`` field holding the
source's position.

Indices are global: source ``k``'s slot ``s`` is ``offsets[k] + s``, so one
int array names every row. ``update_weight`` splits them back, and passes
each prioritized source its rows with the generations they had when
sampled, so an update for a slot rewritten since is ignored there, as in
one buffer. Rows of a source without priorities are left alone.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from replaybuf.batch import Batch
from replaybuf.batch._convert import tensor_to_numpy
from replaybuf.buffer.composed import ComposedReplayBuffer
from replaybuf.sampling.stamps import stamp_of, stamped

if TYPE_CHECKING:
    from replaybuf.buffer.prefetch import Prefetcher

__all__ = ["MixedReplay"]


class MixedReplay:
    """Sample from several buffers at once, with an exact count per source in every batch.

    Parameters
    ----------
    sources:
        Named buffers (any face), e.g. ``{"expert": demos, "agent": replay}``.
    ratios:
        Share of each batch per source (positive numbers, normalised to sum 1;
        every source needs one).

    Examples
    --------
    >>> import numpy as np
    >>> from replaybuf import Batch, MixedReplay, ReplayBuffer
    >>> expert, agent = ReplayBuffer(10), ReplayBuffer(10)
    >>> for t in range(5):
    ...     for buf in (expert, agent):
    ...         _ = buf.add(Batch(obs=t, act=0, rew=1.0, terminated=False, truncated=False))
    >>> sources = {"expert": expert, "agent": agent}
    >>> mix = MixedReplay(sources, ratios={"expert": 0.25, "agent": 0.75})
    >>> batch, indices = mix.sample(8)
    >>> np.bincount(batch.source).tolist(), mix.source_names
    ([2, 6], ('expert', 'agent'))
    """

    def __init__(
        self, sources: Mapping[str, ComposedReplayBuffer], ratios: Mapping[str, float]
    ) -> None:
        if not isinstance(sources, Mapping) or not sources:
            raise TypeError("sources must be a non-empty mapping of names to buffers")
        for name, buf in sources.items():
            if not isinstance(name, str):
                raise TypeError(f"source names must be strings, got {name!r}")
            if not isinstance(buf, ComposedReplayBuffer):
                raise TypeError(
                    f"source '{name}' must be a replay buffer, got {type(buf).__name__}"
                )
        if not isinstance(ratios, Mapping) or set(ratios) != set(sources):
            raise ValueError(
                f"ratios must name exactly the sources {sorted(sources)}, got "
                f"{sorted(ratios) if isinstance(ratios, Mapping) else ratios!r}"
            )
        shares = []
        for name in sources:
            value = ratios[name]
            if isinstance(value, bool) or not isinstance(value, int | float | np.number):
                raise TypeError(f"ratio of '{name}' must be a number, got {value!r}")
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"ratio of '{name}' must be finite and >= 0, got {value!r}")
            shares.append(float(value))
        total = sum(shares)
        if not total > 0:
            raise ValueError("ratios must not all be 0")
        self._names = tuple(sources)
        self._buffers = tuple(sources.values())
        self._shares = np.asarray(shares) / total
        sizes = [buf.maxsize for buf in self._buffers]
        self._offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)

    @property
    def source_names(self) -> tuple[str, ...]:
        """Source names in order: ``batch.source`` holds positions in this tuple."""
        return self._names

    @property
    def sources(self) -> dict[str, ComposedReplayBuffer]:
        """The source buffers by name."""
        return dict(zip(self._names, self._buffers, strict=True))

    @property
    def ratios(self) -> dict[str, float]:
        """Each source's share of a batch (normalised)."""
        return {n: float(s) for n, s in zip(self._names, self._shares, strict=True)}

    @property
    def offsets(self) -> np.ndarray:
        """Start of each source's slots in the global indices (and the total at the end)."""
        return self._offsets.copy()

    def __len__(self) -> int:
        return sum(len(buf) for buf in self._buffers)

    def counts(self, batch_size: int) -> np.ndarray:
        """Rows per source in a batch of ``batch_size``: shares rounded by largest remainder."""
        exact = self._shares * batch_size
        counts = np.floor(exact).astype(np.int64)
        short = batch_size - int(counts.sum())
        if short:  # the largest remainders get one more; ties go to the earlier source
            order = np.argsort(-(exact - counts), kind="stable")
            counts[order[:short]] += 1
        return counts

    # -- sampling -----------------------------------------------------------------------------

    def sample(self, batch_size: int) -> tuple[Batch, np.ndarray]:
        """``(batch, indices)``: each source's count of rows from its ``sample``."""
        return self._mixed(batch_size, lambda buf, n: buf.sample(n))

    def sample_nstep(self, batch_size: int, n_step: int, gamma: float) -> tuple[Batch, np.ndarray]:
        """``(batch, indices)`` from each source's ``sample_nstep``."""
        return self._mixed(batch_size, lambda buf, n: buf.sample_nstep(n, n_step, gamma))

    def sample_sequences(
        self, batch_size: int, length: int, burn_in: int = 0, pad: bool = True
    ) -> tuple[Batch, np.ndarray]:
        """``(seq, starts)`` from each source's ``sample_sequences``."""
        return self._mixed(
            batch_size, lambda buf, n: buf.sample_sequences(n, length, burn_in=burn_in, pad=pad)
        )

    def _mixed(
        self,
        batch_size: Any,
        draw: Callable[[ComposedReplayBuffer, int], tuple[Batch, np.ndarray]],
    ) -> tuple[Batch, np.ndarray]:
        if isinstance(batch_size, bool) or not isinstance(batch_size, int | np.integer):
            raise TypeError(f"batch_size must be an int, got {type(batch_size).__name__}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        counts = self.counts(int(batch_size))
        for name, buf, count in zip(self._names, self._buffers, counts, strict=True):
            if count and len(buf) == 0:
                raise ValueError(f"source '{name}' holds no transitions to sample {count} from")
        pieces = []
        for k, (buf, count) in enumerate(zip(self._buffers, counts, strict=True)):
            if not count:
                continue
            try:
                part, idx = draw(buf, int(count))
            except ValueError as err:  # e.g. no sequence start of that length
                raise ValueError(f"source '{self._names[k]}': {err}") from err
            self._check_count(k, idx, int(count))  # before the next source is drawn from
            # Only sources that take priority updates need the generations back.
            updates = hasattr(buf, "update_weight")
            pieces.append((k, part, idx, buf.generations(idx) if updates else None))
        return self._assemble(int(batch_size), pieces)

    def _assemble(
        self, batch_size: int, pieces: list[tuple[int, Batch, np.ndarray, np.ndarray | None]]
    ) -> tuple[Batch, np.ndarray]:
        """One batch of the sources' parts ``(source, batch, slots, generations or None)``:
        rows by source, ``source`` codes, global indices that carry the generations."""
        parts, slots, generations, codes = [], [], [], []
        weighted = any(hasattr(buf, "update_weight") for buf in self._buffers)
        counts = self.counts(batch_size)
        for k, part, idx, gens in pieces:
            count = int(counts[k])
            self._check_count(k, idx, count)
            if weighted and "weight" not in part.__dict__:
                part.__dict__["weight"] = np.ones(count)
            parts.append(part)
            slots.append(np.asarray(idx, dtype=np.int64) + self._offsets[k])
            generations.append(np.full(count, -1) if gens is None else gens)
            codes.append(np.full(count, k, dtype=np.int64))
        batch = Batch.cat(parts)
        batch.__dict__["source"] = np.concatenate(codes)
        indices, stamp = stamped(batch_size, -1)  # clock -1: always compare generations
        np.concatenate(slots, out=indices)
        np.concatenate(generations, out=stamp)
        return batch, indices

    def _check_count(self, k: int, idx: np.ndarray, count: int) -> None:
        if len(idx) != count:  # e.g. no sequence start of that length
            raise ValueError(
                f"source '{self._names[k]}' gave {len(idx)} rows, not {count}: it has "
                "nothing of that kind to sample"
            )

    def prefetch(
        self, batch_size: int, depth: int = 2, *, method: str = "sample", **kwargs: Any
    ) -> Prefetcher:
        """An iterator of mixed ``(batch, indices)`` prepared ``depth`` ahead in a thread.

        As :meth:`ComposedReplayBuffer.prefetch <replaybuf.ComposedReplayBuffer.prefetch>`,
        with ``method`` one of ``"sample"``, ``"sample_nstep"``, ``"sample_sequences"``
        and its keyword arguments. Each batch is drawn source by source, in the
        order of the sources, each source's draw as its own prefetch would make it;
        a source with a rate limiter waits as its ``sample`` does (``timeout=``
        applies to each source). ``update_weight(indices, td)`` with the indices of a
        prefetched batch routes to the sources as for :meth:`sample`.

        Examples
        --------
        >>> import numpy as np
        >>> from replaybuf import Batch, MixedReplay, ReplayBuffer
        >>> expert, agent = ReplayBuffer(10), ReplayBuffer(10)
        >>> for t in range(5):
        ...     for buf in (expert, agent):
        ...         _ = buf.add(Batch(obs=t, act=0, rew=1.0, terminated=False, truncated=False))
        >>> mix = MixedReplay({"expert": expert, "agent": agent}, {"expert": 1, "agent": 3})
        >>> with mix.prefetch(8, depth=2) as batches:
        ...     batch, indices = next(batches)
        >>> np.bincount(batch.source).tolist()
        [2, 6]
        """
        from replaybuf.buffer import plans
        from replaybuf.buffer.prefetch import Prefetcher, check_depth

        size, method, args, timeout = plans.check_request(batch_size, method, kwargs)
        depth = check_depth(depth)
        return Prefetcher(plans.MixedPlan(self, size, method, args, timeout), depth)

    # -- priorities ---------------------------------------------------------------------------

    def update_weight(self, index: Any, new_weight: Any, eta: float = 0.9) -> None:
        """Route priority updates to the sources the global ``index`` belongs to.

        ``new_weight`` has one TD error per index (or, for sequences, one row
        per start; see the buffers' ``update_weight``). With the very indices
        a ``sample*`` call returned, a slot rewritten since is ignored;
        indices of sources without priorities are skipped. Every index is
        checked (range) before any source is updated.
        """
        idx = np.asarray(index)
        if idx.dtype.kind not in "iu":
            raise TypeError(f"index must hold integers, got dtype {idx.dtype}")
        idx = idx.astype(np.int64).reshape(-1)
        torch = sys.modules.get("torch")
        if torch is not None and isinstance(new_weight, torch.Tensor):
            new_weight = tensor_to_numpy(new_weight, "new_weight")
        errors = np.asarray(new_weight)
        if errors.shape[:1] != idx.shape:
            raise ValueError(f"got {errors.shape[:1]} weights for {idx.size} indices")
        if idx.size and (idx.min() < 0 or idx.max() >= self._offsets[-1]):
            raise IndexError(f"indices out of range [0, {int(self._offsets[-1])})")
        holder = stamp_of(index)
        known = holder.generation if holder is not None else None
        owner = np.searchsorted(self._offsets, idx, side="right") - 1
        for k, buf in enumerate(self._buffers):
            rows = np.flatnonzero(owner == k)
            if rows.size == 0 or not hasattr(buf, "update_weight"):
                continue
            slots = idx[rows] - self._offsets[k]
            generation = None if known is None else known[rows]
            buf.update_weight(slots, errors[rows], generation=generation, eta=eta)
