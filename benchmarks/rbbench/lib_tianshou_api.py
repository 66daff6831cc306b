"""Adapter for libraries with Tianshou 2.x's buffer API: replaybuf and tianshou itself.

Both are driven through the same public calls only, so the two columns do
exactly the same work. Filling (untimed) uses the bulk paths the API has:
``ReplayBuffer.from_data`` for a uniform buffer, ``PrioritizedReplayBuffer.update``
(copy from a filled buffer) for a prioritized one, ``add`` of one row per lane
for a vector buffer and ``add`` of one frame per step for a frame-stacked one.
Where Tianshou's buffer lacks replaybuf's ``sample_nstep`` / ``iter_batches``, its
row times the path Tianshou's own algorithms take instead (see the cases).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from rbbench.data import Frames, Transitions
from rbbench.harness import Case, Op
from rbbench.libs import ADD_WARMUP, Built, Library, cycle, import_module

#: seconds a round of a fixed-count case aims at (the harness's default round)
ROUND_S = 0.2


def _rows(pool: Transitions) -> list[tuple[Any, ...]]:
    """Per-transition inputs: ``(obs, obs_next, act, rew, terminated)`` as a user passes them."""
    return list(
        zip(
            list(pool.obs),
            list(pool.obs_next),
            pool.act.tolist(),
            pool.rew.tolist(),
            pool.terminated.tolist(),
            strict=True,
        )
    )


def _chunks(pool: Transitions, n_envs: int) -> list[Transitions]:
    """The pool as consecutive steps of ``n_envs`` rows (views)."""
    return [pool.slice(s, s + n_envs) for s in range(0, len(pool) - n_envs + 1, n_envs)]


def _row_dict(c: Transitions) -> dict[str, np.ndarray]:
    """One vector step's columns as the keyword arguments of ``Batch`` (or a plain dict)."""
    return {
        "obs": c.obs,
        "act": c.act,
        "rew": c.rew,
        "terminated": c.terminated,
        "truncated": c.truncated,
        "obs_next": c.obs_next,
    }


class TianshouAPI(Library):
    """Adapter over a module exposing ``Batch``, ``ReplayBuffer``, ``VectorReplayBuffer``..."""

    save_suffix = ".hdf5"

    def __init__(
        self, name: str, module: str, distributions: tuple[str, ...], dict_rows: bool = False
    ) -> None:
        self.name = name
        self.module = module
        self.distributions = distributions
        # Whether the add workloads get a row with a plain dict as the input (replaybuf
        # takes one; Tianshou's add reads Batch attributes, so a dict is not its input).
        self.dict_rows = dict_rows
        self._mod: Any = None

    def versions(self) -> dict[str, str]:
        out = super().versions()
        name = self.distributions[0]
        if out.get(name) == "not installed":
            try:
                out[name] = f"{self.mod.__version__} (from src/, not installed)"
            except Exception:
                pass
        return out

    @property
    def mod(self) -> Any:
        """The imported module (raises the ImportError into the cell if it fails)."""
        if self._mod is None:
            self._mod = import_module(self.module)
        return self._mod

    # ---- builders -----------------------------------------------------------
    def _add_each(self, buf: Any, data: Transitions) -> None:
        """Fill ``buf`` by one public ``add`` per transition (the slow, always-valid path)."""
        batch_cls = self.mod.Batch
        for o, on, a, r, t, tr in zip(
            list(data.obs),
            list(data.obs_next),
            data.act.tolist(),
            data.rew.tolist(),
            data.terminated.tolist(),
            data.truncated.tolist(),
            strict=True,
        ):
            buf.add(batch_cls(obs=o, act=a, rew=r, terminated=t, truncated=tr, obs_next=on))

    def build_plain(self, data: Transitions) -> Built:
        """``ReplayBuffer.from_data`` on fresh copies of the columns."""
        n = len(data)
        d = data.copy()
        note = ""
        try:
            buf = self.mod.ReplayBuffer.from_data(
                obs=d.obs,
                act=d.act,
                rew=d.rew,
                terminated=d.terminated,
                truncated=d.truncated,
                done=d.done,
                obs_next=d.obs_next,
            )
        except (AttributeError, NotImplementedError, TypeError) as exc:
            buf = self.mod.ReplayBuffer(n)
            self._add_each(buf, d)
            note = f"filled by add() (from_data failed: {type(exc).__name__})"
        if len(buf) != n:
            raise RuntimeError(f"buffer holds {len(buf)} transitions after filling {n}")
        return Built(buf, note)

    def build_vector(self, data: Transitions, n_envs: int) -> Built:
        """``VectorReplayBuffer(total_size=n, buffer_num=n_envs)``, one row per lane per add."""
        n = len(data)
        buf = self.mod.VectorReplayBuffer(total_size=n, buffer_num=n_envs)
        batch_cls = self.mod.Batch
        ids = np.arange(n_envs)
        for start in range(0, n - n % n_envs, n_envs):
            c = data.slice(start, start + n_envs)
            buf.add(
                batch_cls(
                    obs=c.obs,
                    act=c.act,
                    rew=c.rew,
                    terminated=c.terminated,
                    truncated=c.truncated,
                    obs_next=c.obs_next,
                ),
                buffer_ids=ids,
            )
        if len(buf) != n - n % n_envs:
            raise RuntimeError(f"vector buffer holds {len(buf)} transitions after filling {n}")
        return Built(buf)

    def build_prio(self, data: Transitions, alpha: float, beta: float) -> Built:
        """``PrioritizedReplayBuffer.update(filled buffer)``, then random priorities for all."""
        n = len(data)
        buf = self.mod.PrioritizedReplayBuffer(n, alpha=alpha, beta=beta)
        note = ""
        try:
            buf.update(self.build_plain(data).obj)
        except (AttributeError, NotImplementedError, TypeError) as exc:
            buf = self.mod.PrioritizedReplayBuffer(n, alpha=alpha, beta=beta)
            self._add_each(buf, data.copy())
            note = f"filled by add() (update failed: {type(exc).__name__})"
        if len(buf) != n:
            raise RuntimeError(f"buffer holds {len(buf)} transitions after filling {n}")
        rng = np.random.default_rng(7)
        buf.update_weight(np.arange(n), np.abs(rng.standard_normal(n)) + 1e-3)
        return Built(buf, note)

    def build_frames(self, frames: Frames, stack: int) -> Built:
        """``ReplayBuffer(n, stack_num=stack, ignore_obs_next=True)``: one frame per add."""
        n = len(frames)
        buf = self.mod.ReplayBuffer(n, stack_num=stack, ignore_obs_next=True)
        batch_cls = self.mod.Batch
        for f, a, r, d in zip(
            list(frames.frames),
            frames.act.tolist(),
            frames.rew.tolist(),
            frames.done.tolist(),
            strict=True,
        ):
            buf.add(batch_cls(obs=f, act=a, rew=r, terminated=d, truncated=False))
        if len(buf) != n:
            raise RuntimeError(f"buffer holds {len(buf)} transitions after filling {n}")
        return Built(buf)

    def build_nstep(self, data: Transitions, n_step: int, gamma: float) -> Built:
        """A plain buffer: n-step returns are computed at sample time from its columns."""
        return self.build_plain(data)

    def build_sequences(self, data: Transitions, batch_size: int, length: int) -> Built:
        """A plain buffer, if the API has ``sample_sequences`` (Tianshou's has not)."""
        if not hasattr(self.mod.ReplayBuffer, "sample_sequences"):
            raise self._na(
                "no sequence sampling in the buffer (stack_num stacks one key's frames, "
                "padding with the first frame; it gives no sequences of whole transitions)"
            )
        return self.build_plain(data)

    def build_epoch(self, data: Transitions, batch_size: int) -> Built:
        """A plain buffer."""
        return self.build_plain(data)

    # ---- cases ----------------------------------------------------------------
    def case_batch(self, pool: Transitions) -> Case:
        batch_cls = self.mod.Batch
        rows = cycle(_rows(pool))

        def op() -> Any:
            o, on, a, r, t = next(rows)
            return batch_cls(
                obs=o, act=a, rew=r, terminated=t, truncated=False, obs_next=on, info={}
            )

        return Case(op)

    def case_add(self, buf: Built, pool: Transitions) -> Case:
        batch_cls = self.mod.Batch
        rows = cycle(_rows(pool))
        add = buf.obj.add

        def op() -> Any:
            o, on, a, r, t = next(rows)
            return add(
                batch_cls(obs=o, act=a, rew=r, terminated=t, truncated=False, obs_next=on, info={})
            )

        return Case(op, note=buf.note, warmup_calls=ADD_WARMUP)

    def extra_add(self, buf: Built, pool: Transitions) -> dict[str, Case]:
        if not self.dict_rows:
            return {}
        rows = cycle(_rows(pool))
        add = buf.obj.add

        def op() -> Any:
            o, on, a, r, t = next(rows)
            return add(
                {"obs": o, "act": a, "rew": r, "terminated": t, "truncated": False, "obs_next": on}
            )

        return {
            f"{self.name} (dict)": Case(
                op, note="a plain dict built in the loop", warmup_calls=ADD_WARMUP
            )
        }

    def case_add_call(self, buf: Built, pool: Transitions) -> Case:
        # The spec's Batch of one transition, built beforehand: only add() is timed.
        batch_cls = self.mod.Batch
        batches = cycle(
            [
                batch_cls(obs=o, act=a, rew=r, terminated=t, truncated=False, obs_next=on, info={})
                for o, on, a, r, t in _rows(pool)
            ]
        )
        add = buf.obj.add
        return Case(
            lambda: add(next(batches)),
            note="Batch(..., info={}) built beforehand",
            warmup_calls=ADD_WARMUP,
        )

    def extra_add_call(self, buf: Built, pool: Transitions) -> dict[str, Case]:
        if not self.dict_rows:
            return {}
        dicts = cycle(
            [
                {"obs": o, "act": a, "rew": r, "terminated": t, "truncated": False, "obs_next": on}
                for o, on, a, r, t in _rows(pool)
            ]
        )
        add = buf.obj.add
        return {
            f"{self.name} (dict)": Case(
                lambda: add(next(dicts)),
                note="a plain dict built beforehand",
                warmup_calls=ADD_WARMUP,
            )
        }

    def case_vec_add(self, buf: Built, pool: Transitions, n_envs: int) -> Case:
        return self._vec_add(buf, pool, n_envs, lambda: {})

    def case_vec_add_spec(self, buf: Built, pool: Transitions, n_envs: int) -> Case:
        # The spec's examples build info like this, a fresh array every step.
        return self._vec_add(buf, pool, n_envs, lambda: np.array([{}] * n_envs, dtype=object))

    def _vec_add(self, buf: Built, pool: Transitions, n_envs: int, info: Callable[[], Any]) -> Case:
        batch_cls = self.mod.Batch
        chunks = cycle(_chunks(pool, n_envs))
        ids = np.arange(n_envs)
        add = buf.obj.add

        def op() -> Any:
            c = next(chunks)
            return add(
                batch_cls(
                    obs=c.obs,
                    act=c.act,
                    rew=c.rew,
                    terminated=c.terminated,
                    truncated=c.truncated,
                    obs_next=c.obs_next,
                    info=info(),
                ),
                buffer_ids=ids,
            )

        return Case(op, items_per_op=n_envs, note=buf.note, warmup_calls=ADD_WARMUP)

    def extra_vec_add(self, buf: Built, pool: Transitions, n_envs: int) -> dict[str, Case]:
        if not self.dict_rows:
            return {}
        chunks = cycle(_chunks(pool, n_envs))
        ids = np.arange(n_envs)
        add = buf.obj.add

        def op() -> Any:
            c = next(chunks)
            return add(_row_dict(c), buffer_ids=ids)

        return {
            f"{self.name} (dict)": Case(
                op,
                items_per_op=n_envs,
                note="a plain dict of the step's arrays built in the loop",
                warmup_calls=ADD_WARMUP,
            )
        }

    def case_vec_add_call(self, buf: Built, pool: Transitions, n_envs: int) -> Case:
        # The spec's form, built beforehand: info an object array of one empty dict per row.
        batch_cls = self.mod.Batch
        batches = cycle(
            [
                batch_cls(**_row_dict(c), info=np.array([{}] * n_envs, dtype=object))
                for c in _chunks(pool, n_envs)
            ]
        )
        ids = np.arange(n_envs)
        add = buf.obj.add
        return Case(
            lambda: add(next(batches), buffer_ids=ids),
            items_per_op=n_envs,
            note=f"Batch(..., info=np.array([{{}}] * {n_envs}, dtype=object)) built beforehand",
            warmup_calls=ADD_WARMUP,
        )

    def extra_vec_add_call(self, buf: Built, pool: Transitions, n_envs: int) -> dict[str, Case]:
        if not self.dict_rows:
            return {}
        dicts = cycle([_row_dict(c) for c in _chunks(pool, n_envs)])
        ids = np.arange(n_envs)
        add = buf.obj.add
        return {
            f"{self.name} (dict)": Case(
                lambda: add(next(dicts), buffer_ids=ids),
                items_per_op=n_envs,
                note="a plain dict of the step's arrays built beforehand",
                warmup_calls=ADD_WARMUP,
            )
        }

    def case_sample(self, buf: Built, batch_size: int) -> Case:
        sample = buf.obj.sample
        batch, _ = sample(batch_size)
        if batch.obs.shape[0] != batch_size:
            raise RuntimeError(f"sample returned obs of shape {batch.obs.shape}")
        return Case(lambda: sample(batch_size), items_per_op=batch_size, note=buf.note)

    def case_vec_sample(self, buf: Built, batch_size: int) -> Case:
        return self.case_sample(buf, batch_size)

    def case_prio(self, buf: Built, batch_size: int, weights: list[np.ndarray]) -> Case:
        b = buf.obj
        ws = cycle(weights)
        batch, _ = b.sample(batch_size)
        if batch.weight.shape != (batch_size,):
            raise RuntimeError(f"prioritized sample returned weight of shape {batch.weight.shape}")

        def op() -> None:
            _, idx = b.sample(batch_size)
            b.update_weight(idx, next(ws))

        return Case(op, items_per_op=batch_size, note=buf.note)

    def case_frames(self, buf: Built, batch_size: int) -> Case:
        sample = buf.obj.sample
        batch, _ = sample(batch_size)
        stack = buf.obj.stack_num
        if batch.obs.shape[:2] != (batch_size, stack) or batch.obs_next.shape != batch.obs.shape:
            raise RuntimeError(
                f"stacked sample has obs {batch.obs.shape}, obs_next {batch.obs_next.shape}"
            )
        return Case(lambda: sample(batch_size), items_per_op=batch_size, note=buf.note)

    def case_nstep(self, buf: Built, batch_size: int, n_step: int, gamma: float) -> Case:
        b = buf.obj
        if hasattr(b, "sample_nstep"):
            batch, _ = b.sample_nstep(batch_size, n_step, gamma)
            if batch.returns.shape != (batch_size,) or batch.obs_next.shape[0] != batch_size:
                raise RuntimeError(f"sample_nstep returned returns {batch.returns.shape}")
            return Case(
                lambda: b.sample_nstep(batch_size, n_step, gamma),
                items_per_op=batch_size,
                note=f"sample_nstep({batch_size}, {n_step}, {gamma})",
            )
        return self._algorithm_nstep(b, batch_size, n_step, gamma)

    def _algorithm_nstep(self, b: Any, batch_size: int, n_step: int, gamma: float) -> Case:
        """Tianshou's own path: ``sample`` then ``Algorithm.compute_nstep_return``.

        That is what its DQN-family algorithms run before every update; the
        target-Q function reads the bootstrap ``obs_next`` as DQN's does
        (``buffer[indices].obs_next``) and returns ones instead of running a
        network, so the returns come out with the discount folded in.
        """
        torch = import_module("torch")
        algorithm = import_module("tianshou.algorithm.algorithm_base").Algorithm

        def target_q(buffer: Any, indices: np.ndarray) -> Any:
            obs_next = buffer[indices].obs_next
            return torch.ones(len(obs_next))

        def op() -> Any:
            batch, indices = b.sample(batch_size)
            return algorithm.compute_nstep_return(batch, b, indices, target_q, gamma, n_step)

        got = op()
        if tuple(got.returns.shape) != (batch_size, 1):
            raise RuntimeError(f"compute_nstep_return gave returns {tuple(got.returns.shape)}")
        return Case(
            op,
            items_per_op=batch_size,
            note="sample + Algorithm.compute_nstep_return (no n-step in the buffer)",
        )

    def case_sequences(self, buf: Built, batch_size: int, length: int) -> Case:
        return self._sequences(buf.obj, batch_size, length, pad=True)

    def extra_sequences(self, buf: Built, batch_size: int, length: int) -> dict[str, Case]:
        return {f"{self.name} (pad=False)": self._sequences(buf.obj, batch_size, length, False)}

    def _sequences(self, b: Any, batch_size: int, length: int, pad: bool) -> Case:
        seq, _ = b.sample_sequences(batch_size, length, pad=pad)
        if seq.obs.shape[:2] != (batch_size, length) or seq.mask.shape != (batch_size, length):
            raise RuntimeError(f"sample_sequences returned obs {seq.obs.shape}")
        # With pad=False some calls redraw over the whole buffer and take far longer than
        # the rest: a round of at least 10 calls, sized from their mean, keeps the best
        # round an average instead of one lucky call.
        calls = 10
        start = time.perf_counter()
        for _ in range(calls):
            b.sample_sequences(batch_size, length, pad=pad)
        mean = (time.perf_counter() - start) / calls
        return Case(
            lambda: b.sample_sequences(batch_size, length, pad=pad),
            items_per_op=batch_size * length,
            number=max(calls, round(ROUND_S / mean)),
            note=f"sample_sequences({batch_size}, {length}, pad={pad})",
        )

    def case_epoch(self, buf: Built, batch_size: int) -> Case:
        b = buf.obj
        n = len(b)
        if hasattr(b, "iter_batches"):

            def op() -> int:
                rows = 0
                for batch, _ in b.iter_batches(batch_size, shuffle=True):
                    rows += len(batch)
                return rows

            note = f"for batch, idx in iter_batches({batch_size})"
        else:
            # Tianshou's on-policy algorithms read an epoch like this: the whole buffer,
            # then shuffled minibatches split off it.
            def op() -> int:
                rows = 0
                whole, _ = b.sample(0)
                for batch in whole.split(batch_size, shuffle=True):
                    rows += len(batch)
                return rows

            note = f"sample(0), then Batch.split({batch_size}, shuffle=True)"
        if op() != n:
            raise RuntimeError(f"an epoch did not visit all {n} transitions")
        return Case(op, items_per_op=n, number=1, note=note)

    def save_op(self, buf: Built, path: str) -> Op:
        b = buf.obj
        return lambda: b.save_hdf5(path)

    def load_op(self, path: str, capacity: int) -> Op:
        cls = self.mod.ReplayBuffer

        def op() -> Any:
            loaded = cls.load_hdf5(path)
            if len(loaded) != capacity:
                raise RuntimeError(f"loaded {len(loaded)} transitions, expected {capacity}")
            return loaded

        return op
