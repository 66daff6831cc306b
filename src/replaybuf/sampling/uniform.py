"""Uniform sampling over every stored transition, with the reference's streams.

One lane: ``randint(0, len)`` from the buffer's generator, the stored slots
being ``[0, len)``. Several lanes: the reference first draws a lane for each
row in proportion to its fill, then a slot within it from that lane's own
generator (:meth:`replaybuf.core.generators.Streams.lanes_then_slots`), so
the spec's printed indices come out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from replaybuf.sampling.base import Sampler, SamplerContext, SamplerSpec, empty_slots

__all__ = ["Uniform", "UniformSampler"]


@dataclass(frozen=True)
class Uniform(SamplerSpec):
    """Uniform sampling with replacement (the default of every buffer).

    Examples
    --------
    >>> from replaybuf import ComposedReplayBuffer
    >>> buf = ComposedReplayBuffer([10], sampler=Uniform())
    >>> buf.sampler.uniform
    True
    """

    kind = "uniform"

    def build(self, ctx: SamplerContext) -> UniformSampler:
        """The sampler for the buffer of ``ctx``."""
        return UniformSampler(ctx)


class UniformSampler(Sampler):
    """Draws stored slots uniformly; keeps no state of its own.

    Examples
    --------
    >>> buf = ReplayBuffer(8)
    >>> type(buf.sampler).__name__, buf.sampler.state_dict()
    ('UniformSampler', {})
    """

    uniform = True

    def draw_slots(self, batch_size: int) -> np.ndarray:
        lanes = self.ctx.lanes
        if lanes.num == 1:
            n = int(lanes.lengths[0])
            if n == 0:
                return empty_slots()
            return self.ctx.streams.integers(n, batch_size, stream=0)
        if not lanes.lengths.any():
            return empty_slots()
        return self.ctx.streams.lanes_then_slots(lanes.lengths, lanes.offset, batch_size)
