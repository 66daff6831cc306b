"""Adapter for TorchRL's replay buffers (torch tensors in a ``LazyTensorStorage``).

The fastest idiomatic single add measured on this machine is a plain
``ReplayBuffer(storage=LazyTensorStorage(n))`` fed a flat ``TensorDict``
(about 40 % faster than ``TensorDictReplayBuffer.add`` or adding a plain dict
or tuple), so that is what every workload uses; ``extend`` takes the rows of a
vector step. Inputs are pre-converted to tensors (a TorchRL user has tensors),
so only the ``TensorDict`` construction is timed with the add. Prioritized
sampling uses ``PrioritizedSampler`` (which needs TorchRL's C++ extension).
TorchRL has no per-environment lanes and no frame stacking inside the buffer
(it stacks with a ``CatFrames`` transform over sampled slices). Sequences are a
``SliceSampler`` over a storage in TorchRL's ``next``-nested layout; an epoch is
iterating a buffer whose sampler is ``SamplerWithoutReplacement``.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from rbbench.data import Transitions
from rbbench.harness import Case
from rbbench.libs import ADD_WARMUP, Built, Library, cycle, import_module

#: SliceSampler settings by row label: the sequence workload's main row, then its extra rows
SEQUENCE_SETTINGS: dict[str, dict[str, bool]] = {
    "torchrl": {"strict_length": False},
    "torchrl (strict_length=True)": {"strict_length": True},
    "torchrl (cache_values=True)": {"strict_length": False, "cache_values": True},
}


class TorchRL(Library):
    """TorchRL ``ReplayBuffer`` over ``LazyTensorStorage``."""

    name = "torchrl"
    distributions = ("torchrl", "tensordict", "torch")

    def __init__(self) -> None:
        self._mods: Any = None

    def _load(self) -> tuple[Any, Any, Any]:
        if self._mods is None:
            torch = import_module("torch")
            data = import_module("torchrl.data")
            td = import_module("tensordict")
            logging.getLogger("torchrl").setLevel(logging.WARNING)  # no per-storage INFO lines
            self._mods = (torch, data, td)
        return self._mods

    def _tensordict(self, data: Transitions) -> Any:
        torch, _, td = self._load()
        return td.TensorDict(
            {
                "obs": torch.from_numpy(data.obs.copy()),
                "act": torch.from_numpy(data.act.copy()),
                "rew": torch.from_numpy(data.rew.copy()),
                "done": torch.from_numpy(data.done.copy()),
                "next_obs": torch.from_numpy(data.obs_next.copy()),
            },
            batch_size=[len(data)],
        )

    def _filled(self, rb: Any, data: Transitions) -> Any:
        chunk = 1_000_000
        for start in range(0, len(data), chunk):
            rb.extend(self._tensordict(data.slice(start, min(len(data), start + chunk))))
        if len(rb) != len(data):
            raise RuntimeError(f"torchrl holds {len(rb)} of {len(data)}")
        return rb

    def build_plain(self, data: Transitions) -> Built:
        _, trl, _ = self._load()
        return Built(self._filled(trl.ReplayBuffer(storage=trl.LazyTensorStorage(len(data))), data))

    def build_vector(self, data: Transitions, n_envs: int) -> Built:
        # no lanes: a vector step is one extend() of n_envs rows into the same buffer
        return self.build_plain(data)

    def build_prio(self, data: Transitions, alpha: float, beta: float) -> Built:
        torch, trl, _ = self._load()
        from torchrl.data.replay_buffers.samplers import PrioritizedSampler

        try:
            import_module("torchrl._torchrl")
        except ImportError as exc:
            # PrioritizedSampler's segment trees live in this extension
            why = "undefined symbol" if "undefined symbol" in str(exc) else str(exc)[:40]
            raise RuntimeError(
                f"torchrl._torchrl (C++ extension) fails to load with torch "
                f"{torch.__version__} ({why}); PrioritizedSampler needs it"
            ) from exc
        n = len(data)
        rb = trl.ReplayBuffer(
            storage=trl.LazyTensorStorage(n),
            sampler=PrioritizedSampler(n, alpha=alpha, beta=beta),
        )
        self._filled(rb, data)
        rng = np.random.default_rng(7)
        rb.update_priority(torch.arange(n), torch.from_numpy(np.abs(rng.standard_normal(n)) + 1e-3))
        return Built(rb)

    def build_nstep(self, data: Transitions, n_step: int, gamma: float) -> Built:
        raise self._na(
            "n-step returns are the MultiStep post-processing of collected rollouts, "
            "applied before they are stored, not computed when sampling a replay buffer"
        )

    def _episodes(self, data: Transitions) -> Any:
        """``data`` in TorchRL's layout: the step's flags, reward and next obs under ``next``."""
        torch, _, td = self._load()
        n = len(data)

        def t(a: np.ndarray) -> Any:
            return torch.from_numpy(a.copy())

        nxt = td.TensorDict(
            {
                "obs": t(data.obs_next),
                "reward": t(data.rew),
                "done": t(data.done),
                "terminated": t(data.terminated),
                "truncated": t(data.truncated),
            },
            batch_size=[n],
        )
        return td.TensorDict({"obs": t(data.obs), "action": t(data.act), "next": nxt}, [n])

    def _slice_buffer(self, data: Transitions, batch_size: int, length: int, **kw: Any) -> Any:
        _, trl, _ = self._load()
        from torchrl.data.replay_buffers.samplers import SliceSampler

        rb = trl.ReplayBuffer(
            storage=trl.LazyTensorStorage(len(data)),
            sampler=SliceSampler(
                slice_len=length, end_key=("next", "done"), output_layout="batch_time", **kw
            ),
            batch_size=batch_size * length,
        )
        rb.extend(self._episodes(data))
        if len(rb) != len(data):
            raise RuntimeError(f"torchrl holds {len(rb)} of {len(data)}")
        return rb

    def build_sequences(self, data: Transitions, batch_size: int, length: int) -> Built:
        """One ``SliceSampler`` buffer per setting (each its own copy of the data)."""
        return Built(
            {
                label: self._slice_buffer(data, batch_size, length, **kw)
                for label, kw in SEQUENCE_SETTINGS.items()
            }
        )

    def _sequence_case(self, rb: Any, batch_size: int, length: int, label: str) -> Case:
        got = rb.sample()
        if tuple(got.batch_size) != (batch_size, length):
            raise RuntimeError(f"SliceSampler gave a batch of {tuple(got.batch_size)}")
        kw = ", ".join(f"{k}={v}" for k, v in SEQUENCE_SETTINGS[label].items())
        return Case(
            rb.sample,
            items_per_op=batch_size * length,
            note=f"SliceSampler(slice_len={length}, {kw}, output_layout='batch_time')",
        )

    def case_sequences(self, buf: Built, batch_size: int, length: int) -> Case:
        return self._sequence_case(buf.obj["torchrl"], batch_size, length, "torchrl")

    def extra_sequences(self, buf: Built, batch_size: int, length: int) -> dict[str, Case]:
        return {
            label: self._sequence_case(rb, batch_size, length, label)
            for label, rb in buf.obj.items()
            if label != "torchrl"
        }

    def build_epoch(self, data: Transitions, batch_size: int) -> Built:
        """``ReplayBuffer(sampler=SamplerWithoutReplacement(), batch_size=...)``; iterating it
        yields one epoch."""
        torch, trl, td = self._load()
        from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement

        n = len(data)
        cols = {
            "obs": data.obs,
            "act": data.act,
            "rew": data.rew,
            "terminated": data.terminated,
            "truncated": data.truncated,
            "done": data.done,
            "obs_next": data.obs_next,
        }
        rb = trl.ReplayBuffer(
            storage=trl.LazyTensorStorage(n),
            sampler=SamplerWithoutReplacement(drop_last=False, shuffle=True),
            batch_size=batch_size,
        )
        rb.extend(td.TensorDict({k: torch.from_numpy(v.copy()) for k, v in cols.items()}, [n]))
        if len(rb) != n:
            raise RuntimeError(f"torchrl holds {len(rb)} of {n}")
        return Built(rb)

    def case_epoch(self, buf: Built, batch_size: int) -> Case:
        rb = buf.obj
        n = len(rb)

        def op() -> int:
            rows = 0
            for batch in rb:
                rows += batch.batch_size[0]
            return rows

        if op() != n:
            raise RuntimeError(f"an epoch did not visit all {n} transitions")
        return Case(
            op,
            items_per_op=n,
            number=1,
            note=f"for batch in ReplayBuffer(sampler=SamplerWithoutReplacement(), "
            f"batch_size={batch_size})",
        )

    def _rows(self, pool: Transitions) -> list[tuple[Any, ...]]:
        torch, _, _ = self._load()
        return [
            (
                torch.from_numpy(pool.obs[i].copy()),
                torch.tensor(int(pool.act[i])),
                torch.tensor(float(pool.rew[i])),
                torch.tensor(bool(pool.done[i])),
                torch.from_numpy(pool.obs_next[i].copy()),
            )
            for i in range(len(pool))
        ]

    def case_add(self, buf: Built, pool: Transitions) -> Case:
        _, _, td = self._load()
        tensordict = td.TensorDict
        rows = cycle(self._rows(pool))
        add = buf.obj.add

        def op() -> Any:
            o, a, r, d, on = next(rows)
            return add(
                tensordict({"obs": o, "act": a, "rew": r, "done": d, "next_obs": on}, batch_size=[])
            )

        return Case(
            op, note="ReplayBuffer(LazyTensorStorage).add(TensorDict)", warmup_calls=ADD_WARMUP
        )

    def case_add_call(self, buf: Built, pool: Transitions) -> Case:
        _, _, td = self._load()
        tds = cycle(
            [
                td.TensorDict(
                    {"obs": o, "act": a, "rew": r, "done": d, "next_obs": on}, batch_size=[]
                )
                for o, a, r, d, on in self._rows(pool)
            ]
        )
        add = buf.obj.add
        return Case(
            lambda: add(next(tds)),
            note="add(TensorDict) built beforehand",
            warmup_calls=ADD_WARMUP,
        )

    def case_vec_add_call(self, buf: Built, pool: Transitions, n_envs: int) -> Case:
        tds = cycle(
            [
                self._tensordict(pool.slice(s, s + n_envs))
                for s in range(0, len(pool) - n_envs + 1, n_envs)
            ]
        )
        extend = buf.obj.extend
        return Case(
            lambda: extend(next(tds)),
            items_per_op=n_envs,
            note="extend(TensorDict of n_envs rows) built beforehand, no lanes",
            warmup_calls=ADD_WARMUP,
        )

    def case_vec_add(self, buf: Built, pool: Transitions, n_envs: int) -> Case:
        chunks = cycle(
            [
                self._tensordict(pool.slice(s, s + n_envs))
                for s in range(0, len(pool) - n_envs + 1, n_envs)
            ]
        )
        _, _, td = self._load()
        tensordict = td.TensorDict
        extend = buf.obj.extend

        def op() -> Any:
            c = next(chunks)
            # rebuild the TensorDict from its tensors, as a step's output would be built
            return extend(tensordict(dict(c.items()), batch_size=[n_envs]))

        return Case(
            op,
            items_per_op=n_envs,
            note="extend(TensorDict of n_envs rows), no lanes",
            warmup_calls=ADD_WARMUP,
        )

    def case_sample(self, buf: Built, batch_size: int) -> Case:
        sample = buf.obj.sample
        got = sample(batch_size)
        if got["obs"].shape[0] != batch_size:
            raise RuntimeError(f"sample returned obs of shape {tuple(got['obs'].shape)}")
        return Case(lambda: sample(batch_size), items_per_op=batch_size)

    def case_prio(self, buf: Built, batch_size: int, weights: list[np.ndarray]) -> Case:
        torch, _, _ = self._load()
        rb = buf.obj
        ws = cycle([torch.from_numpy(w) for w in weights])
        sample = rb.sample
        update = rb.update_priority

        def op() -> None:
            _, info = sample(batch_size, return_info=True)
            update(info["index"], next(ws))

        return Case(op, items_per_op=batch_size, note="PrioritizedSampler + update_priority")
