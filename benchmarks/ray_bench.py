"""replaybuf.ray on a local Ray cluster: writer throughput, learner rate, sample latency.

    benchmarks/.venv/bin/python benchmarks/ray_bench.py            # all rows, ~3 minutes
    benchmarks/.venv/bin/python benchmarks/ray_bench.py --multinode

Rows, all in one run so the ratios compare like with like:

- **writers**: 4 writer actors each add ``--steps`` steps of ``--envs`` rows
  (one environment per lane) through the handle they were given, then flush;
  transitions per second over all of them, with 1, 2 and 4 shards, and with
  TorchRL's ``RayReplayBuffer`` (one actor; its client's ``extend`` is a
  blocking call, so it is measured both per step and with the rows of
  ``--chunk`` steps batched by the writer, as replaybuf batches them);
- **learner**: ``sample(256)`` then ``update_weight`` of the sampled indices
  in a loop from a full buffer of prioritized transitions (writers idle):
  updates per second and the per-call latency of ``sample`` (p50, p90, p99),
  with 1, 2, 4 shards; the same loop from ``prefetch(256, depth=--depth)``
  (``depth`` batches' requests in flight, one call per shard and batch, or
  per ``--per-call`` batches; the latency is then how long ``next()``
  waits); and ``sample(256)`` alone from uniform buffers, the
  work TorchRL's ``RayReplayBuffer`` (one actor, ``RandomSampler``) can do
  here: its ``PrioritizedSampler`` needs a C++ extension this torchrl build
  lacks.

``--multinode`` repeats the 4-shard rows on Ray's multi-node simulation
(``ray.cluster_utils.Cluster``: one head and four worker nodes, each with its
own raylet and object store, on this machine; one shard and one writer pinned
to each node), so every sample and every add crosses object stores over
loopback as it would cross machines. It also prints the bytes each sample
moves, for the model in benchmarks/README.md.

A transition is ``obs``/``obs_next`` of ``--obs-dim`` float32, ``act``
(int64), ``rew`` (float64) and the two flags.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from functools import partial
from typing import Any

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))

import ray

from replaybuf import Batch
from replaybuf.ray import DistributedReplayBuffer


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--writers", type=int, default=4)
    p.add_argument("--envs", type=int, default=8, help="rows per add (lanes per writer)")
    p.add_argument("--steps", type=int, default=1500, help="adds per writer")
    p.add_argument("--chunk", type=int, default=8, help="steps per call when batching")
    p.add_argument("--obs-dim", type=int, default=16)
    p.add_argument("--size", type=int, default=100_000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--seconds", type=float, default=4.0, help="learner loop per row")
    p.add_argument("--shards", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--multinode", action="store_true", help="Ray's multi-node simulation")
    p.add_argument("--no-torchrl", action="store_true")
    p.add_argument("--depth", type=int, default=4, help="prefetch depth of the learner rows")
    p.add_argument("--per-call", type=int, default=4, help="batches_per_call of a prefetch row")
    p.add_argument("--learner-only", action="store_true", help="skip the writer rows")
    p.add_argument("--json", default=None, help="also write the results here")
    return p.parse_args(argv)


def rows(rng: np.random.Generator, n: int, obs_dim: int) -> dict[str, np.ndarray]:
    obs = rng.standard_normal((n, obs_dim)).astype(np.float32)
    return {
        "obs": obs,
        "act": rng.integers(0, 4, n),
        "rew": rng.standard_normal(n),
        "terminated": rng.random(n) < 0.01,
        "truncated": np.zeros(n, dtype=bool),
        "obs_next": obs + 1,
    }


@ray.remote(num_cpus=0)
def replaybuf_writer(
    buf: DistributedReplayBuffer, lanes: list[int], steps: int, dim: int
) -> tuple[int, float, float]:
    rng = np.random.default_rng(lanes[0])
    pool = [Batch(rows(rng, len(lanes), dim)) for _ in range(16)]
    ids = np.asarray(lanes)
    for t in range(16):  # warm-up: the shards' first adds load their kernels
        buf.add(pool[t], buffer_ids=ids)
    buf.flush()
    start = time.time()
    for t in range(steps):
        buf.add(pool[t % 16], buffer_ids=ids)
    buf.flush()
    return steps * len(lanes), start, time.time()


@ray.remote(num_cpus=0)
def torchrl_writer(
    client: Any, n: int, steps: int, dim: int, chunk: int
) -> tuple[int, float, float]:
    import torch
    from tensordict import TensorDict

    rng = np.random.default_rng(n)
    pool = [
        TensorDict(
            {k: torch.as_tensor(v) for k, v in rows(rng, n * chunk, dim).items()}, [n * chunk]
        )
        for _ in range(4)
    ]
    client.extend(pool[0])  # warm-up
    start = time.time()
    for t in range(steps // chunk):
        client.extend(pool[t % 4])
    return (steps // chunk) * chunk * n, start, time.time()


def writer_row(make: Any, write: Any, args: argparse.Namespace, place: Any) -> float:
    """Transitions per second of ``args.writers`` writers adding at once."""
    buf = make()
    try:
        done = ray.get([write(buf, w, place(w)) for w in range(args.writers)])
        # From the first writer's start after its warm-up to the last one's end.
        return sum(d[0] for d in done) / (max(d[2] for d in done) - min(d[1] for d in done))
    finally:
        close(buf)


def close(buf: Any) -> None:
    (buf.close if isinstance(buf, DistributedReplayBuffer) else buf.shutdown)()


def fill_replaybuf(buf: DistributedReplayBuffer, args: argparse.Namespace) -> None:
    rng = np.random.default_rng(0)
    lanes = buf.buffer_num
    per = args.size // lanes
    for _ in range(per):
        buf.add(Batch(rows(rng, lanes, args.obs_dim)), buffer_ids=np.arange(lanes))
    buf.flush()


def learner_row(buf: Any, sample: Any, update: Any, args: argparse.Namespace) -> dict[str, float]:
    """Updates per second of sample + update_weight, and sample latencies in ms."""
    for _ in range(20):  # warm-up
        update(buf, sample(buf))
    latencies, done = [], 0
    start = time.perf_counter()
    while time.perf_counter() - start < args.seconds:
        t0 = time.perf_counter()
        out = sample(buf)
        latencies.append(time.perf_counter() - t0)
        update(buf, out)
        done += 1
    elapsed = time.perf_counter() - start
    ms = np.asarray(latencies) * 1e3
    return {
        "updates_per_s": done / elapsed,
        "p50_ms": float(np.percentile(ms, 50)),
        "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
    }


def replaybuf_buffer(
    args: argparse.Namespace, shards: int, options: Any = None, prioritized: bool = True
) -> Any:
    lanes = args.writers * args.envs
    return DistributedReplayBuffer(
        args.size,
        lanes,
        shards,
        prioritized=prioritized,
        alpha=0.6 if prioritized else None,
        beta=0.4 if prioritized else None,
        shard_options=options,
        add_batch_rows=args.envs * args.chunk,
    )


def torchrl_buffer(args: argparse.Namespace) -> Any:
    # Uniform: TorchRL's PrioritizedSampler needs its C++ extension (SumSegmentTreeFp32),
    # which this build of torchrl lacks.
    from torchrl.data import LazyTensorStorage, RandomSampler
    from torchrl.data.replay_buffers.ray_buffer import RayReplayBuffer

    return RayReplayBuffer(
        storage=partial(LazyTensorStorage, args.size),
        sampler=RandomSampler,
        batch_size=args.batch,
        remote_config={"num_cpus": 0},
    )


def sample_bytes(buf: DistributedReplayBuffer, batch: int) -> int:
    """Bytes one sample moves from the shards to the learner (arrays and their framing)."""
    total = 0
    for shard in buf.shards:
        answer = ray.get(shard.sample.remote("sample", batch // buf.num_shards, {}))
        total += len(ray.cloudpickle.dumps(answer))
        total += len(ray.cloudpickle.dumps(ray.get(shard.status.remote())))
    return total


def shard_ingest(args: argparse.Namespace) -> float:
    """Rows per second one shard stores when fed 64-row calls back to back (8 in flight)."""
    buf = replaybuf_buffer(args, 1)
    try:
        rng = np.random.default_rng(1)
        lanes = np.arange(args.envs)
        chunk = [(Batch(rows(rng, args.envs, args.obs_dim)), lanes) for _ in range(8)]
        shard = buf.shards[0]
        ray.get(shard.add_many.remote(chunk))  # warm-up
        calls = max(1, args.steps // 4)
        start = time.perf_counter()
        pending = []
        for _ in range(calls):
            pending.append(shard.add_many.remote(chunk))
            if len(pending) >= 8:
                ray.get(pending.pop(0))
        ray.get(pending)
        return calls * 8 * args.envs / (time.perf_counter() - start)
    finally:
        buf.close()


def run(args: argparse.Namespace, placement: Any = None) -> dict[str, Any]:
    results: dict[str, Any] = {"writers": {}, "learner": {}}
    if placement is None:
        results["shard_ingest"] = shard_ingest(args)
        print(f"one shard's ingest, 64-row calls: {results['shard_ingest']:10.0f} rows/s")

    def place(w: int) -> dict[str, Any]:
        return {} if placement is None else placement(w)

    for shards in args.shards:

        def make(shards: int = shards) -> Any:
            if placement is None:
                return replaybuf_buffer(args, shards)
            return placed_buffer(args, shards)

        def write(buf: Any, w: int, where: dict[str, Any]) -> Any:
            lanes = list(range(w * args.envs, (w + 1) * args.envs))
            return replaybuf_writer.options(**where).remote(buf, lanes, args.steps, args.obs_dim)

        if not args.learner_only:
            rate = writer_row(make, write, args, place)
            results["writers"][f"replaybuf {shards} shard(s)"] = rate
            print(f"writers  replaybuf {shards} shard(s): {rate:10.0f} transitions/s", flush=True)

        buf = make()
        try:
            fill_replaybuf(buf, args)

            def sample(b: Any) -> Any:
                return b.sample(args.batch)

            def update(b: Any, out: Any) -> None:
                b.update_weight(out[1], np.abs(out[0].rew) + 0.1)

            row = learner_row(buf, sample, update, args)
            if placement is not None or shards == max(args.shards):
                row["bytes_per_sample"] = sample_bytes(buf, args.batch)
            ahead = {}
            for per_call in sorted({1, args.per_call}):
                prefetch = buf.prefetch(args.batch, args.depth, batches_per_call=per_call)
                with prefetch as batches:
                    ahead[per_call] = learner_row(buf, lambda b, i=batches: next(i), update, args)
        finally:
            buf.close()
        results["learner"][f"replaybuf {shards} shard(s)"] = row
        print(f"learner  replaybuf {shards} shard(s): {json.dumps(row)}", flush=True)
        for per_call, got in ahead.items():
            name = f"replaybuf {shards} shard(s), prefetch depth {args.depth}"
            name += f", {per_call} batches per call" if per_call > 1 else ""
            results["learner"][name] = got
            print(f"learner  {name}: {json.dumps(got)}", flush=True)
        if placement is None and not args.no_torchrl:  # the work TorchRL's buffer can do
            buf = replaybuf_buffer(args, shards, prioritized=False)
            try:
                fill_replaybuf(buf, args)
                row = learner_row(buf, sample, lambda b, out: None, args)
            finally:
                buf.close()
            name = f"replaybuf uniform {shards} shard(s), sample only"
            results["learner"][name] = row
            print(f"learner  {name}: {json.dumps(row)}", flush=True)

    if not args.no_torchrl and placement is None:
        import torch
        from tensordict import TensorDict

        for chunk in () if args.learner_only else (1, args.chunk):

            def twrite(buf: Any, w: int, where: dict[str, Any], chunk: int = chunk) -> Any:
                return torchrl_writer.options(**where).remote(
                    buf.client(), args.envs, args.steps, args.obs_dim, chunk
                )

            rate = writer_row(lambda: torchrl_buffer(args), twrite, args, place)
            name = f"torchrl RayReplayBuffer, extend per {chunk} step(s)"
            results["writers"][name] = rate
            print(f"writers  {name}: {rate:10.0f} transitions/s", flush=True)

        rb = torchrl_buffer(args)
        try:
            rng = np.random.default_rng(0)
            for _ in range(args.size // 4096):
                data = rows(rng, 4096, args.obs_dim)
                rb.extend(TensorDict({k: torch.as_tensor(v) for k, v in data.items()}, [4096]))

            def tsample(b: Any) -> Any:
                return b.sample()

            row = learner_row(rb, tsample, lambda b, out: None, args)
        finally:
            rb.shutdown()
        name = "torchrl RayReplayBuffer uniform, sample only"
        results["learner"][name] = row
        print(f"learner  {name}: {json.dumps(row)}", flush=True)
    return results


def placed_buffer(args: argparse.Namespace, shards: int) -> DistributedReplayBuffer:
    """Shard ``k`` on simulated node ``k % 4 + 1``."""
    where = [{"num_cpus": 0, "resources": {f"node{k % 4 + 1}": 0.01}} for k in range(shards)]
    return replaybuf_buffer(args, shards, where)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    env = {"cpus": os.cpu_count(), "ray": ray.__version__, "args": vars(args)}
    print(json.dumps(env), flush=True)
    if args.multinode:
        from ray.cluster_utils import Cluster

        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
        for n in range(1, 5):
            cluster.add_node(num_cpus=1, resources={f"node{n}": 1})
        ray.init(address=cluster.address, log_to_driver=False)
        args.shards = [4]
        try:
            results = run(args, placement=lambda w: {"resources": {f"node{w % 4 + 1}": 0.01}})
        finally:
            ray.shutdown()
            cluster.shutdown()
    else:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        try:
            results = run(args)
        finally:
            ray.shutdown()
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"env": env, "results": results}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
