"""The workloads: what each library is asked to do, at which sizes.

Each workload builds (untimed) one buffer per library from the same random
data (the add workloads are in :mod:`rbbench.write_path`, the registry in
:mod:`rbbench.suite`), asks each adapter for the operation to time, and runs all libraries'
operations in alternating rounds (see :mod:`rbbench.harness`). Workloads that
need the same buffers (add and sample; vector add and vector sample;
frame-stack sample and memory) share them through the run's cache.
"""

from __future__ import annotations

import gc
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from rbbench.data import Transitions, make_frames, make_transitions, pool
from rbbench.harness import Case, Cell, NotAvailable, TimingConfig, error_cell, run_rounds
from rbbench.libs import Built, Library
from rbbench.memory import traced_build, walked_nbytes


@dataclass(frozen=True)
class Params:
    """Sizes of every workload."""

    capacity: int = 1_000_000
    n_envs: int = 8
    batch: int = 256
    alpha: float = 0.6
    beta: float = 0.4
    frame_capacity: int = 100_000
    small_frame_capacity: int = 3_000
    frame_batch: int = 32
    stack: int = 4
    hdf5_capacity: int = 1_000_000
    hdf5_rounds: int = 3
    scaling_sizes: tuple[int, ...] = (10_000, 100_000, 1_000_000)
    n_step: int = 3
    gamma: float = 0.99
    seq_batch: int = 32
    seq_len: int = 80
    epoch_batch: int = 256
    epoch_rounds: int = 5
    sb3_capacity: int = 100_000


QUICK = Params(
    capacity=100_000,
    frame_capacity=10_000,
    hdf5_capacity=100_000,
    hdf5_rounds=2,
    scaling_sizes=(10_000, 100_000),
    epoch_rounds=2,
    sb3_capacity=10_000,
)


@dataclass
class Section:
    """One results table: a workload's cells, one per library."""

    key: str
    title: str
    description: str
    cells: dict[str, Cell]
    metric: str = "time"  # "time" (µs/op), "seconds" (s/op) or "bytes" (per transition)
    extra_columns: tuple[str, ...] = ()


@dataclass
class ScalingSection:
    """µs/op of several operations at several buffer sizes."""

    key: str
    title: str
    description: str
    sizes: tuple[int, ...]
    ops: dict[str, dict[int, dict[str, Cell]]] = field(default_factory=dict)


@dataclass
class Context:
    """What a workload needs: the libraries, sizes, timing and a shared buffer cache."""

    libs: dict[str, Library]
    params: Params
    timing: TimingConfig
    log: Callable[[str], None]
    cache: dict[str, dict[str, Built | BaseException]] = field(default_factory=dict)
    memo: dict[str, Any] = field(default_factory=dict)

    def build_all(
        self, build: Callable[[Library], Built], what: str
    ) -> dict[str, Built | BaseException]:
        """Each library's filled buffer (a failed build is kept as its exception)."""
        out: dict[str, Built | BaseException] = {}
        for name, lib in self.libs.items():
            start = time.perf_counter()
            try:
                out[name] = build(lib)
            except Exception as exc:
                self.log(f"  {name:<10} {what}: {type(exc).__name__}: {str(exc)[:120]}")
                out[name] = exc
                continue
            self.log(f"  {name:<10} {what}: built in {time.perf_counter() - start:.1f} s")
        return out

    def buffers(
        self, family: str, build: Callable[[Library], Built], what: str
    ) -> dict[str, Built | BaseException]:
        """Each library's filled buffer of ``family`` (built once, then cached)."""
        if family not in self.cache:
            self.cache[family] = self.build_all(build, what)
        return self.cache[family]

    def drop(self, keep: set[str]) -> None:
        """Free cached buffer families not in ``keep``."""
        for family in list(self.cache):
            if family not in keep:
                del self.cache[family]
        for key in list(self.memo):
            if key not in keep and key.split(":")[0] not in keep:
                del self.memo[key]
        gc.collect()


def _cases(
    ctx: Context,
    bufs: dict[str, Built | BaseException] | None,
    make: Callable[[Library, Any], Case],
) -> dict[str, Case | BaseException]:
    """Ask each adapter for its case on its buffer (a failed build stays an exception)."""
    out: dict[str, Case | BaseException] = {}
    for name, lib in ctx.libs.items():
        buf = None if bufs is None else bufs[name]
        if isinstance(buf, BaseException):
            out[name] = buf
            continue
        try:
            out[name] = make(lib, buf)
        except Exception as exc:
            out[name] = exc
    return out


def _data(ctx: Context, n: int) -> Transitions:
    key = f"data:{n}"
    if key not in ctx.memo:
        ctx.memo[key] = make_transitions(n)
    return ctx.memo[key]


def _weights(batch: int, count: int = 64) -> list[np.ndarray]:
    rng = np.random.default_rng(11)
    return [np.abs(rng.standard_normal(batch)) + 1e-3 for _ in range(count)]


# ---- the workloads --------------------------------------------------------------------


def wl_batch(ctx: Context) -> list[Section]:
    """1. Batch construction of one transition."""
    p = pool()
    cells = run_rounds(_cases(ctx, None, lambda lib, _: lib.case_batch(p)), ctx.timing, ctx.log)
    return [
        Section(
            "batch",
            "1. Batch construction",
            "`Batch(obs=<(4,) array>, act=0, rew=1.0, terminated=False, truncated=False, "
            "obs_next=<(4,) array>, info={})`; one transition per op.",
            cells,
        )
    ]


def _plain(ctx: Context) -> dict[str, Built | BaseException]:
    n = ctx.params.capacity
    return ctx.buffers(
        "plain", lambda lib: lib.build_plain(_data(ctx, n)), f"uniform buffer ({n:,})"
    )


def _vector(ctx: Context) -> dict[str, Built | BaseException]:
    n, k = ctx.params.capacity, ctx.params.n_envs
    return ctx.buffers(
        "vector",
        lambda lib: lib.build_vector(_data(ctx, n), k),
        f"vector buffer ({n:,}, {k} lanes)",
    )


def wl_sample(ctx: Context) -> list[Section]:
    """4. Uniform sample of 256 from a full 1e6 buffer."""
    bs = ctx.params.batch
    cells = run_rounds(
        _cases(ctx, _plain(ctx), lambda lib, b: lib.case_sample(b, bs)), ctx.timing, ctx.log
    )
    return [
        Section(
            "sample",
            f"4. Uniform sample of {bs}",
            f"`sample({bs})` from a full buffer of {ctx.params.capacity:,} transitions "
            "(obs, act, rew, done, obs_next; real random data).",
            cells,
        )
    ]


def wl_vec_sample(ctx: Context) -> list[Section]:
    """5. Sample of 256 from a full vector buffer with 8 lanes."""
    bs, k = ctx.params.batch, ctx.params.n_envs
    cells = run_rounds(
        _cases(ctx, _vector(ctx), lambda lib, b: lib.case_vec_sample(b, bs)), ctx.timing, ctx.log
    )
    return [
        Section(
            "vec_sample",
            f"5. Vector sample of {bs} ({k} lanes)",
            f"`sample({bs})` from a full `VectorReplayBuffer(total_size={ctx.params.capacity:,}, "
            f"buffer_num={k})` (sb3: n_envs={k}).",
            cells,
        )
    ]


def wl_prio(ctx: Context) -> list[Section]:
    """6. Prioritized sample of 256 + priority update of the sampled indices."""
    p = ctx.params
    data = _data(ctx, p.capacity)
    bufs = ctx.build_all(
        lambda lib: lib.build_prio(data, p.alpha, p.beta), f"prioritized buffer ({p.capacity:,})"
    )
    ws = _weights(p.batch)
    cells = run_rounds(
        _cases(ctx, bufs, lambda lib, b: lib.case_prio(b, p.batch, ws)), ctx.timing, ctx.log
    )
    del bufs
    return [
        Section(
            "prio",
            f"6. Prioritized sample + update of {p.batch}",
            f"`sample({p.batch})` then `update_weight(indices, new)` (cpprb: `update_priorities`, "
            f"torchrl: `update_priority`) on a full buffer of {p.capacity:,} with random "
            f"priorities; alpha={p.alpha}, beta={p.beta}.",
            cells,
        )
    ]


def _frames(ctx: Context) -> dict[str, Built | BaseException]:
    """Frame-stacked buffers, built under tracemalloc so their memory is known too."""
    p = ctx.params
    if "frames" not in ctx.cache:
        frames = make_frames(p.frame_capacity)

        def build(lib: Library) -> Built:
            built, traced = traced_build(lambda: lib.build_frames(frames, p.stack))
            ctx.memo.setdefault("frames_bytes", {})[lib.name] = (traced, walked_nbytes(built.obj))
            return built

        ctx.buffers("frames", build, f"frame-stack buffer ({p.frame_capacity:,} frames)")
        del frames  # the source frames are not needed once every buffer holds its copy
        gc.collect()
    return ctx.cache["frames"]


def wl_framestack(ctx: Context) -> list[Section]:
    """7. Frame-stack-4 sample of 32 with 84×84 uint8 frames."""
    p = ctx.params
    cells = run_rounds(
        _cases(ctx, _frames(ctx), lambda lib, b: lib.case_frames(b, p.frame_batch)),
        ctx.timing,
        ctx.log,
    )
    return [
        Section(
            "framestack",
            f"7. Frame-stack-{p.stack} sample of {p.frame_batch}",
            f"`sample({p.frame_batch})` returning stacked obs and obs_next "
            f"({p.frame_batch}×{p.stack}×84×84 uint8 each) from a full buffer of "
            f"{p.frame_capacity:,} random frames in episodes of random length; replaybuf/tianshou "
            f"`ReplayBuffer(n, stack_num={p.stack}, ignore_obs_next=True)` store one frame per "
            "transition.",
            cells,
        )
    ]


def wl_framestack_small(ctx: Context) -> list[Section]:
    """7b. The frame-stack sample from a buffer of a few thousand frames (in cache)."""
    p = ctx.params
    frames = make_frames(p.small_frame_capacity)
    bufs = ctx.build_all(
        lambda lib: lib.build_frames(frames, p.stack),
        f"small frame-stack buffer ({p.small_frame_capacity:,} frames)",
    )
    cells = run_rounds(
        _cases(ctx, bufs, lambda lib, b: lib.case_frames(b, p.frame_batch)), ctx.timing, ctx.log
    )
    del bufs
    return [
        Section(
            "framestack_small",
            f"7b. Frame-stack-{p.stack} sample of {p.frame_batch}, {p.small_frame_capacity:,} "
            "frames",
            f"As workload 7, from a full buffer of only {p.small_frame_capacity:,} frames "
            f"(about {p.small_frame_capacity * 84 * 84 / 2**20:.0f} MiB, mostly in the CPU's "
            "caches), so that per-call overhead rather than memory bandwidth is measured.",
            cells,
        )
    ]


def wl_memory(ctx: Context) -> list[Section]:
    """9. Bytes per transition of the frame-stacked buffers."""
    p = ctx.params
    bufs = _frames(ctx)
    sizes = ctx.memo.get("frames_bytes", {})
    cells: dict[str, Cell] = {}
    for name in ctx.libs:
        buf = bufs[name]
        if isinstance(buf, BaseException):
            cells[name] = error_cell(name, buf)
            continue
        traced, walked = sizes[name]
        held = max(traced, walked)
        cells[name] = Cell(
            name,
            value=held / p.frame_capacity,
            note=buf.note,
            extra={
                "total MB": f"{held / 2**20:,.0f}",
                "traced_bytes": traced,
                "walked_bytes": walked,
            },
        )
    return [
        Section(
            "memory",
            "9. Memory per transition, frame-stacked 84×84",
            f"NumPy bytes the filled frame-stack buffer of {p.frame_capacity:,} holds "
            "(tracemalloc over construction and filling, cross-checked by walking its arrays), "
            "divided by capacity. One 84×84 uint8 frame is 7,056 bytes.",
            cells,
            metric="bytes",
            extra_columns=("total MB",),
        )
    ]


def wl_hdf5(ctx: Context) -> list[Section]:
    """8. HDF5 save and load of a full 1e6 buffer (cpprb: save/load_transitions)."""
    p = ctx.params
    n = p.hdf5_capacity
    if n == p.capacity:
        bufs = _plain(ctx)
    else:
        bufs = ctx.buffers("hdf5", lambda lib: lib.build_plain(_data(ctx, n)), f"buffer ({n:,})")
    timing = replace(ctx.timing, rounds=p.hdf5_rounds)
    with tempfile.TemporaryDirectory(prefix="replaybuf-bench-") as tmp:
        paths = {
            name: os.path.join(tmp, f"{name}{lib.save_suffix}") for name, lib in ctx.libs.items()
        }

        def save_case(lib: Library, b: Built) -> Case:
            return Case(lib.save_op(b, paths[lib.name]), items_per_op=n, number=1)

        save = run_rounds(_cases(ctx, bufs, save_case), timing, ctx.log)
        for name, cell in save.items():
            if cell.ok and os.path.exists(paths[name]):
                cell.extra["file MB"] = f"{os.path.getsize(paths[name]) / 2**20:,.1f}"

        def load_case(lib: Library, _: Built) -> Case:
            if not save[lib.name].ok:
                raise NotAvailable(save[lib.name].note or "save failed")
            return Case(lib.load_op(paths[lib.name], n), items_per_op=n, number=1)

        load = run_rounds(_cases(ctx, bufs, load_case), timing, ctx.log)
        for name, cell in load.items():
            if cell.ok:
                cell.extra["file MB"] = save[name].extra.get("file MB", "")
    for cells in (save, load):
        if cells.get("cpprb") is not None and cells["cpprb"].ok:
            cells["cpprb"].note = "save_transitions/load_transitions (.npz), nearest equivalent"
    desc = (
        f"A full buffer of {n:,} transitions (obs/obs_next (4,) float32); replaybuf/tianshou "
        "`save_hdf5(path)` (no compression) and `ReplayBuffer.load_hdf5(path)`. The file is read "
        "back right after it was written, so loads come from the page cache."
    )
    return [
        Section("hdf5_save", "8a. Save to file", desc, save, "seconds", ("file MB",)),
        Section("hdf5_load", "8b. Load from file", desc, load, "seconds", ("file MB",)),
    ]


def _scale_one(ctx: Context, sec: ScalingSection, size: int, timing: TimingConfig) -> None:
    """Measure the three scaling operations at one size (buffers freed on return)."""
    p = ctx.params
    rows, ws = pool(), _weights(p.batch)
    data = make_transitions(size, seed=size)
    bufs = ctx.build_all(lambda lib: lib.build_plain(data), f"uniform buffer ({size:,})")
    sec.ops[f"sample {p.batch}"][size] = run_rounds(
        _cases(ctx, bufs, lambda lib, b: lib.case_sample(b, p.batch)), timing, ctx.log
    )
    sec.ops["add"][size] = run_rounds(
        _cases(ctx, bufs, lambda lib, b: lib.case_add(b, rows)), timing, ctx.log
    )
    bufs.clear()
    gc.collect()
    bufs = ctx.build_all(
        lambda lib: lib.build_prio(data, p.alpha, p.beta), f"prioritized buffer ({size:,})"
    )
    sec.ops[f"prio sample+update {p.batch}"][size] = run_rounds(
        _cases(ctx, bufs, lambda lib, b: lib.case_prio(b, p.batch, ws)), timing, ctx.log
    )


def wl_scaling(ctx: Context) -> list[ScalingSection]:
    """10. Add, uniform sample and prioritized sample+update at several buffer sizes."""
    p = ctx.params
    sec = ScalingSection(
        "scaling",
        "10. Scaling with buffer size (µs/op; in brackets: speed relative to tianshou)",
        f"Single add, uniform sample of {p.batch} and prioritized sample+update of {p.batch} "
        "in full buffers of each size (obs (4,) float32); 3 rounds of half the usual length.",
        p.scaling_sizes,
        {"add": {}, f"sample {p.batch}": {}, f"prio sample+update {p.batch}": {}},
    )
    timing = replace(ctx.timing, rounds=min(3, ctx.timing.rounds), target_s=ctx.timing.target_s / 2)
    for size in p.scaling_sizes:
        ctx.log(f"  size {size:,}")
        _scale_one(ctx, sec, size, timing)
        gc.collect()
    return [sec]


def wl_nstep(ctx: Context) -> list[Section]:
    """11. n-step sample: 256 transitions with 3-step returns from a full 1e6 buffer."""
    p = ctx.params
    data = _data(ctx, p.capacity)
    bufs = ctx.build_all(
        lambda lib: lib.build_nstep(data, p.n_step, p.gamma),
        f"n-step buffer ({p.capacity:,}, n={p.n_step})",
    )
    cells = run_rounds(
        _cases(ctx, bufs, lambda lib, b: lib.case_nstep(b, p.batch, p.n_step, p.gamma)),
        ctx.timing,
        ctx.log,
    )
    del bufs
    return [
        Section(
            "nstep",
            f"11. n-step sample of {p.batch} (n={p.n_step})",
            f"{p.batch} transitions with their {p.n_step}-step discounted return "
            f"(gamma={p.gamma}, cut at the episode's end), the bootstrap discount and the "
            f"observation to bootstrap from, from a full buffer of {p.capacity:,} in episodes "
            "of random length with terminations and truncations. replaybuf: "
            f"`sample_nstep({p.batch}, {p.n_step}, {p.gamma})`; sb3: `NStepReplayBuffer"
            f"(n_steps={p.n_step}).sample({p.batch})` (both compute at sample time); cpprb: "
            f"`sample({p.batch})` of a buffer with `Nstep=...`, which computed the returns "
            "when the rows were added (untimed), so its sample is a plain gather; tianshou has no "
            "n-step sample in its buffer: its row is what its DQN-family algorithms run, "
            f"`sample({p.batch})` then `Algorithm.compute_nstep_return` (with a target-Q "
            "function that reads `buffer[indices].obs_next` as DQN's does but returns ones "
            "instead of running a network); torchrl applies n-step (`MultiStep`) to "
            "collected rollouts before storing them, so it has nothing to time here.",
            cells,
        )
    ]


def wl_sequences(ctx: Context) -> list[Section]:
    """12. Sequence sample: 32 sequences of 80 steps from a full 1e6 buffer."""
    p = ctx.params
    data = _data(ctx, p.capacity)
    bufs = ctx.build_all(
        lambda lib: lib.build_sequences(data, p.seq_batch, p.seq_len),
        f"sequence buffer ({p.capacity:,})",
    )
    cases: dict[str, Case | BaseException] = {}
    for name, case in _cases(
        ctx, bufs, lambda lib, b: lib.case_sequences(b, p.seq_batch, p.seq_len)
    ).items():
        cases[name] = case
        buf = bufs[name]
        if isinstance(case, Case) and not isinstance(buf, BaseException):
            try:
                cases.update(ctx.libs[name].extra_sequences(buf, p.seq_batch, p.seq_len))
            except Exception as exc:
                cases[f"{name} (other settings)"] = exc
    cells = run_rounds(cases, ctx.timing, ctx.log)
    del bufs
    return [
        Section(
            "sequences",
            f"12. Sequence sample of {p.seq_batch}×{p.seq_len}",
            f"{p.seq_batch} sequences of {p.seq_len} consecutive steps, each within one episode, "
            f"from a full buffer of {p.capacity:,} in episodes of random length (20–400 steps), "
            f"as arrays of shape ({p.seq_batch}, {p.seq_len}, ...) with a mask of the real steps. "
            f"replaybuf: `sample_sequences({p.seq_batch}, {p.seq_len})` (pad=True: any step may "
            "start a sequence, the steps past its episode's end are zero padding); torchrl: "
            f"`ReplayBuffer(LazyTensorStorage, SliceSampler(slice_len={p.seq_len}, "
            "end_key=('next', 'done'), strict_length=False, output_layout='batch_time'), "
            f"batch_size={p.seq_batch * p.seq_len}).sample()` (short slices padded by repeating "
            "the last step). The extra rows: `pad=False` and `strict_length=True` draw only "
            "sequences that fit in their episode; `cache_values=True` keeps TorchRL's episode "
            "boundaries between samples, valid only while nothing is written to the buffer. "
            "cpprb, sb3 and tianshou sample no sequences (tianshou's `stack_num` stacks one "
            "key's past frames).",
            cells,
        )
    ]


def _numpy_epoch(data: Transitions, batch_size: int) -> Case:
    """The plain NumPy epoch: a permutation, then ``np.take`` of every column per batch."""
    d = data.copy()
    obs, act, rew, term, trunc, done, obs_next = (
        d.obs,
        d.act,
        d.rew,
        d.terminated,
        d.truncated,
        d.done,
        d.obs_next,
    )
    n = len(d)
    rng = np.random.default_rng(3)
    take = np.take

    def op() -> int:
        perm = rng.permutation(n)
        rows = 0
        for lo in range(0, n, batch_size):
            idx = perm[lo : lo + batch_size]
            batch = {
                "obs": take(obs, idx, axis=0),
                "act": take(act, idx, axis=0),
                "rew": take(rew, idx, axis=0),
                "terminated": take(term, idx, axis=0),
                "truncated": take(trunc, idx, axis=0),
                "done": take(done, idx, axis=0),
                "obs_next": take(obs_next, idx, axis=0),
            }
            rows += len(batch["obs"])
        return rows

    return Case(
        op,
        items_per_op=n,
        number=1,
        note="rng.permutation(n), then np.take(column, idx, axis=0) of 7 columns per batch",
        keep=d,
    )


def wl_epoch(ctx: Context) -> list[Section]:
    """13. One shuffled epoch of a full 1e6 buffer in batches of 256."""
    p = ctx.params
    data = _data(ctx, p.capacity)
    bufs = ctx.build_all(
        lambda lib: lib.build_epoch(data, p.epoch_batch), f"epoch buffer ({p.capacity:,})"
    )
    cases = _cases(ctx, bufs, lambda lib, b: lib.case_epoch(b, p.epoch_batch))
    try:
        cases["numpy"] = _numpy_epoch(data, p.epoch_batch)
    except Exception as exc:
        cases["numpy"] = exc
    timing = replace(ctx.timing, rounds=p.epoch_rounds)
    cells = run_rounds(cases, timing, ctx.log)
    del bufs
    n_batches = -(-p.capacity // p.epoch_batch)
    return [
        Section(
            "epoch",
            f"13. Epoch of {p.capacity:,} in batches of {p.epoch_batch} (anchors include NumPy)",
            f"Every transition of a full buffer of {p.capacity:,} once, in {n_batches:,} "
            f"shuffled batches of {p.epoch_batch} (obs, act, rew, terminated, truncated, done, "
            "obs_next); seconds per epoch, one epoch per round. replaybuf: `for batch, indices "
            f"in iter_batches({p.epoch_batch})`; numpy (no library: the floor a hand-written "
            "loop over the same seven arrays reaches, counted as an anchor): "
            "`rng.permutation(n)`, then `np.take(column, idx, axis=0)` per column and batch; "
            "tianshou has no epoch iterator in the buffer: its row is what its on-policy "
            f"algorithms do, `sample(0)` (the whole buffer) then `Batch.split({p.epoch_batch}, "
            "shuffle=True)`; torchrl: iterating a `ReplayBuffer(sampler="
            f"SamplerWithoutReplacement(), batch_size={p.epoch_batch})` yields one epoch. "
            "cpprb and sb3 have no epoch iteration of a replay buffer.",
            cells,
            metric="seconds",
        )
    ]
