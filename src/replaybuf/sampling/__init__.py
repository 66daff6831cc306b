"""How buffers draw transitions: sampler and transform specs, and the samplers they build.

Every buffer is configured with one sampler spec (``Uniform()`` by default,
``Prioritized(alpha, beta)``) and any number of transform specs
(``Hindsight(compute_reward_fn, horizon)``); ``sample_avail=True`` wraps the
sampler in the complete-stack filter. See :mod:`replaybuf.sampling.base`
for the seam itself.
"""

from replaybuf.sampling.available import StackAvailable
from replaybuf.sampling.base import (
    Sampler,
    SamplerContext,
    SamplerSpec,
    Transform,
    TransformSpec,
    sampler_spec,
    transform_spec,
)
from replaybuf.sampling.hindsight import Hindsight, HindsightRelabel
from replaybuf.sampling.prioritized import Prioritized, PrioritizedSampler
from replaybuf.sampling.uniform import Uniform, UniformSampler

__all__ = [
    "Hindsight",
    "HindsightRelabel",
    "Prioritized",
    "PrioritizedSampler",
    "Sampler",
    "SamplerContext",
    "SamplerSpec",
    "StackAvailable",
    "Transform",
    "TransformSpec",
    "Uniform",
    "UniformSampler",
    "sampler_spec",
    "transform_spec",
]
