"""Writes the format-1 fixtures and expected.json.

Needs replaybuf 0.1.0 (file format 1, commit 2c8794a): later versions write format 2.
"""

import json

import numpy as np

from replaybuf import (
    Batch,
    CachedReplayBuffer,
    HERReplayBuffer,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)

out = "tests/data/format_v1/"


def fill(buf, n, vec=0):
    for t in range(n):
        if vec:
            ids = np.arange(vec)
            ts = t * 10 + ids
            buf.add(
                Batch(
                    obs=np.stack([ts, -ts], 1).astype(np.float32),
                    act=ts % 3,
                    rew=ts.astype(float),
                    terminated=ts % 4 == 3,
                    truncated=ts % 7 == 5,
                    obs_next=np.stack([ts + 1, -ts - 1], 1).astype(np.float32),
                    info={"t": ts, "tag": np.array([f"a{x}" for x in ts], dtype=object)},
                ),
                buffer_ids=ids,
            )
        else:
            buf.add(
                Batch(
                    obs=np.array([t, -t], np.float32),
                    act=t % 3,
                    rew=float(t),
                    terminated=t % 4 == 3,
                    truncated=t % 7 == 5,
                    obs_next=np.array([t + 1, -t - 1], np.float32),
                    info={"t": t, "tag": f"s{t}"},
                )
            )
    return buf


bufs = {
    "plain": fill(ReplayBuffer(7, stack_num=2, random_seed=5), 10),
    "vector": fill(VectorReplayBuffer(12, 3, ignore_obs_next=True, random_seed=6), 6, 3),
    "prio_vector": fill(
        PrioritizedVectorReplayBuffer(
            12,
            3,
            alpha=0.6,
            beta=0.4,
            weight_norm=False,
            stack_num=2,
            sample_avail=True,
            random_seed=7,
        ),
        5,
        3,
    ),
    "prio": fill(PrioritizedReplayBuffer(8, alpha=0.5, beta=0.3, random_seed=8), 11),
    "cached": fill(CachedReplayBuffer(ReplayBuffer(9, random_seed=9), 3, 4), 6, 3),
}
her = HERReplayBuffer(
    10, lambda ag, g: -(np.abs(ag - g).sum(-1) > 0).astype(float), horizon=4, random_seed=10
)


def ob(s):
    return {"observation": [s, 2 * s], "achieved_goal": [s % 5], "desired_goal": [3]}


for t in range(13):
    her.add(
        Batch(
            obs=ob(t),
            act=t % 2,
            rew=-1.0,
            terminated=t % 5 == 4,
            truncated=False,
            obs_next=ob(t + 1),
        )
    )
bufs["her"] = her
p = bufs["prio"]
p.update_weight(np.array([1, 4, 6]), np.array([0.5, 3.0, 1.5]))
p.set_beta(0.7)
pv = bufs["prio_vector"]
pv.update_weight(np.array([0, 5, 9]), np.array([2.0, 0.1, 1.0]))
for k in bufs:
    b = bufs[k]
    b.sample(3)  # advance the generators before saving
    b.save_hdf5(out + k + ".h5")


def _obs(obs):
    return obs.observation.tolist() if isinstance(obs, Batch) else obs.tolist()


expect = {}
for k, b in bufs.items():
    batch, idx = b.sample(5)
    expect[k] = {
        "len": len(b),
        "order": b.sample_indices(0).tolist(),
        "sample": idx.tolist(),
        "obs": _obs(b[b.sample_indices(0)].obs),
        "cursor": b._lanes.cursor.tolist(),
        "lengths": b._lanes.lengths.tolist(),
        "ep_len": b._lanes.ep_len.tolist(),
        "ep_start": b._lanes.ep_start.tolist(),
        "ep_return": b._lanes.ep_return.tolist(),
        "options": b.options,
    }
    if hasattr(b, "weight"):
        expect[k]["prio"] = b.weight[np.arange(b.maxsize)].tolist()
        expect[k]["w"] = batch.weight.tolist()
with open(out + "expected.json", "w") as fh:
    json.dump(expect, fh, indent=1)
    fh.write("\n")
