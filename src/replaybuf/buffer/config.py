"""A buffer's whole configuration: one frozen dataclass, checked when it is made.

Everything that a buffer is built from and never changes afterwards lives
here: lane capacities, frame stacking, the sampler and transform specs, the
add layout and the storage kind. Mutable settings (``beta``, which
``set_beta`` changes) are state, kept by their component.

:meth:`BufferConfig.to_attrs` / :meth:`BufferConfig.from_attrs` flatten it
into plain numbers and strings for files (``sampler.alpha``, ...).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from replaybuf.core.compressed import parse_compress
from replaybuf.sampling import SamplerSpec, TransformSpec, Uniform, sampler_spec, transform_spec

__all__ = ["MAX_LANES", "MAX_SLOTS", "BufferConfig", "capacity", "positive_int"]

# The most transitions a buffer may hold: far beyond any machine (the slot
# generations alone would take 2 PiB) yet far from int64's end, which every
# index, the trees' ``2 * bound`` nodes and every size in bytes must fit.
MAX_SLOTS = 2**48
# The most lanes: each has a generator state of 2.5 KB (16M lanes: 40 GB).
MAX_LANES = 2**24
_FLAGS = ("ignore_obs_next", "save_only_last_obs", "sample_avail", "rows_per_lane", "cached")
_STORAGES = ("ram", "memmap", "shared")


def positive_int(value: Any, name: str) -> int:
    """``value`` as an int >= 1, or TypeError/ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < 1:
        raise ValueError(f"{name} must be at least 1, got {value}")
    return int(value)


def capacity(value: Any, name: str) -> int:
    """``value`` as a capacity in transitions (1 to :data:`MAX_SLOTS`), naming ``name`` if not."""
    n = positive_int(value, name)
    if n > MAX_SLOTS:
        raise ValueError(f"{name} must be at most 2**48 = {MAX_SLOTS} transitions, got {n}")
    return n


@dataclass(frozen=True)
class BufferConfig:
    """How a buffer is built.

    Attributes
    ----------
    capacities:
        Capacity of each lane (one lane for a plain buffer).
    stack_num:
        Frames stacked in sampled ``obs``/``obs_next`` (1: no stacking).
    ignore_obs_next:
        ``obs_next`` is not stored; it is rebuilt from the next transition's ``obs``.
    save_only_last_obs:
        Observations arrive stacked; only their last frame is stored.
    sample_avail:
        With ``stack_num > 1``, only transitions with a complete stack are sampled.
    random_seed:
        Seed of the sampling generators.
    sampler:
        The sampling strategy (:class:`~replaybuf.sampling.Uniform` by default).
    transforms:
        Transforms applied to every sampled batch, in order.
    rows_per_lane:
        ``add`` takes one row per lane (the many-lane faces); otherwise one
        transition, or a one-row batch with ``buffer_ids=[0]``.
    cached:
        Lane 0 is the main lane and every other lane a cache that assembles
        an episode, committed whole into lane 0 when it ends
        (:class:`~replaybuf.CachedReplayBuffer`).
    storage:
        Where the arrays live: ``"ram"``, ``"memmap"`` (files in a directory) or
        ``"shared"`` (files in ``/dev/shm``, shared by processes).
    compress:
        Which columns are kept compressed, as canonical text
        (:func:`~replaybuf.core.compressed.parse_compress`; the constructor also
        takes ``"lz4"`` or a mapping of key paths to codecs): ``""`` for none.

    Examples
    --------
    >>> BufferConfig(capacities=(25, 25), rows_per_lane=True).maxsize
    50
    """

    capacities: tuple[int, ...]
    stack_num: int = 1
    ignore_obs_next: bool = False
    save_only_last_obs: bool = False
    sample_avail: bool = False
    random_seed: int = 42
    sampler: SamplerSpec = field(default_factory=Uniform)
    transforms: tuple[TransformSpec, ...] = ()
    rows_per_lane: bool = False
    cached: bool = False
    storage: str = "ram"
    compress: str = ""

    def __post_init__(self) -> None:
        caps = self.capacities
        if isinstance(caps, int | np.integer) or not isinstance(caps, Sequence | np.ndarray):
            raise TypeError(f"capacities must be a sequence of ints, got {caps!r}")
        if len(caps) > MAX_LANES:
            raise ValueError(f"a buffer has at most {MAX_LANES} lanes, got {len(caps)}")
        # One lane of 0 is the reference's ReplayBuffer(0): it holds nothing, and add refuses.
        empty = tuple(caps) == (0,) and not isinstance(caps[0], bool)
        if not len(caps):
            raise ValueError("capacities is empty: a buffer needs at least one lane")
        # A cached buffer's main lane may hold nothing too (the reference's
        # CachedReplayBuffer(ReplayBuffer(0), ...): finished episodes are dropped).
        keeps_none = bool(self.cached) and len(caps) > 1 and _is_zero(caps[0])
        if empty:
            caps = (0,)
        elif keeps_none:
            caps = (0, *(capacity(c, "a lane capacity") for c in caps[1:]))
        else:
            caps = tuple(capacity(c, "a lane capacity") for c in caps)
        if sum(caps) > MAX_SLOTS:
            raise ValueError(
                f"the lane capacities add up to {sum(caps)} transitions, more than the "
                f"2**48 = {MAX_SLOTS} a buffer may hold"
            )
        object.__setattr__(self, "capacities", caps)
        stack_num = positive_int(self.stack_num, "stack_num")
        smallest = min(c for c in caps if c) if any(caps) else 0
        if stack_num > smallest and not empty:
            lane = caps.index(smallest)
            raise ValueError(
                f"stack_num ({stack_num}) must not exceed the smallest lane capacity "
                f"({smallest}, lane {lane}): a frame stack longer than its lane is never complete"
            )
        object.__setattr__(self, "stack_num", stack_num)
        for name in _FLAGS:
            value = getattr(self, name)
            if not isinstance(value, bool | np.bool_):
                raise TypeError(f"{name} must be a bool, got {type(value).__name__}")
            object.__setattr__(self, name, bool(value))
        seed = self.random_seed
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
            raise TypeError(f"random_seed must be an int, got {type(seed).__name__}")
        if not 0 <= seed < 2**32:
            raise ValueError(f"random_seed must lie in [0, 2**32), got {seed}")
        object.__setattr__(self, "random_seed", int(seed))
        if not isinstance(self.sampler, SamplerSpec):
            raise TypeError(f"sampler must be a sampler spec, got {type(self.sampler).__name__}")
        transforms = tuple(self.transforms)
        for spec in transforms:
            if not isinstance(spec, TransformSpec):
                raise TypeError(f"transforms must be transform specs, got {type(spec).__name__}")
            spec.check_stack_num(self.stack_num)
        object.__setattr__(self, "transforms", transforms)
        if self.cached and len(caps) < 2:
            raise ValueError("a cached buffer needs a main lane and at least one cache lane")
        if self.storage not in _STORAGES:
            raise ValueError(f"storage must be one of {list(_STORAGES)}, got {self.storage!r}")
        object.__setattr__(self, "compress", parse_compress(self.compress))

    @property
    def maxsize(self) -> int:
        """Total capacity over all lanes."""
        return sum(self.capacities)

    @property
    def lanes(self) -> int:
        """Number of lanes."""
        return len(self.capacities)

    def replace(self, **changes: Any) -> BufferConfig:
        """A copy with ``changes`` (checked like any new configuration)."""
        return dataclasses.replace(self, **changes)

    # -- files ----------------------------------------------------------------------------------

    def to_attrs(self) -> dict[str, Any]:
        """Plain values (numbers, bools, strings) that :meth:`from_attrs` reads back.

        ``capacities`` is left out: files keep it as a dataset.
        """
        attrs: dict[str, Any] = {
            "stack_num": self.stack_num,
            "ignore_obs_next": self.ignore_obs_next,
            "save_only_last_obs": self.save_only_last_obs,
            "sample_avail": self.sample_avail,
            "random_seed": self.random_seed,
            "rows_per_lane": self.rows_per_lane,
            "cached": self.cached,
            "storage": self.storage,
            "sampler": self.sampler.kind,
            "transforms": ",".join(t.kind for t in self.transforms),
        }
        if self.compress:  # only when set: other buffers' files stay as older versions read
            attrs["compress"] = self.compress
        for key, value in self.sampler.settings().items():
            attrs[f"sampler.{key}"] = value
        for spec in self.transforms:
            for key, value in spec.settings().items():
                attrs[f"{spec.kind}.{key}"] = value
        return attrs

    @classmethod
    def from_attrs(
        cls,
        capacities: Sequence[int],
        attrs: Mapping[str, Any],
        code: Mapping[str, Mapping[str, Any]] | None = None,
    ) -> BufferConfig:
        """The configuration :meth:`to_attrs` wrote (TypeError/ValueError/KeyError if bad).

        ``code`` gives per transform kind the settings a file cannot hold
        (``{"hindsight": {"compute_reward_fn": fn}}``).
        """
        known = {f.name for f in dataclasses.fields(cls)} - {"capacities", "sampler", "transforms"}
        plain = {k: _exact(attrs[k], k) for k in known if k in attrs}
        missing = [k for k in ("stack_num", "random_seed", "sampler") if k not in attrs]
        if missing:
            raise KeyError(f"configuration lacks {missing}")
        sampler_kind = _text(attrs["sampler"], "sampler")
        sampler = sampler_spec(sampler_kind, _prefixed(attrs, "sampler."))
        kinds = [k for k in _text(attrs.get("transforms", ""), "transforms").split(",") if k]
        prefixes = ("sampler.", *(kind + "." for kind in kinds))
        unknown = sorted(
            k
            for k in attrs
            if k not in known | {"sampler", "transforms"} and not k.startswith(prefixes)
        )
        if unknown:
            raise ValueError(f"unknown settings {unknown}")
        code = code or {}
        transforms = tuple(
            transform_spec(kind, _prefixed(attrs, kind + "."), code.get(kind)) for kind in kinds
        )
        return cls(
            capacities=tuple(int(c) for c in capacities),
            sampler=sampler,
            transforms=transforms,
            **plain,
        )


def _prefixed(attrs: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    return {k[len(prefix) :]: _exact(v, k) for k, v in attrs.items() if k.startswith(prefix)}


def _exact(value: Any, key: str) -> Any:
    """A value read from a file as a Python bool/int/float/str (numpy scalars unwrapped)."""
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    if isinstance(value, np.generic):
        value = value.item()
    if not isinstance(value, bool | int | float | str):
        raise TypeError(f"setting '{key}' must be a number, a bool or text, got {value!r}")
    return value


def _text(value: Any, key: str) -> str:
    value = _exact(value, key)
    if not isinstance(value, str):
        raise TypeError(f"setting '{key}' must be text, got {value!r}")
    return value


def _is_zero(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool) and value == 0
