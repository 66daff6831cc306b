"""MixedReplay: exact per-source counts, the source field, and priority updates routed back."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from replaybuf import (
    Batch,
    MixedReplay,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
)

EPS = float(np.finfo(np.float32).eps)


def _filled(buf, n: int, tag: float, episode: int = 5):  # type: ignore[no-untyped-def]
    for t in range(n):
        buf.add(
            Batch(
                obs=np.array([tag, t]),
                act=0,
                rew=tag,
                terminated=t % episode == episode - 1,
                truncated=False,
            )
        )
    return buf


@given(
    shares=st.lists(st.floats(0.0, 10.0), min_size=1, max_size=4).filter(lambda s: sum(s) > 0),
    batch_size=st.integers(1, 300),
)
def test_counts_are_the_rounded_shares_and_add_up(shares: list[float], batch_size: int) -> None:
    sources = {f"s{k}": ReplayBuffer(4) for k in range(len(shares))}
    mix = MixedReplay(sources, ratios={f"s{k}": v for k, v in enumerate(shares)})
    counts = mix.counts(batch_size)
    exact = np.asarray(shares) / sum(shares) * batch_size
    assert counts.sum() == batch_size
    assert (np.abs(counts - exact) < 1).all()


def test_sample_has_exact_counts_source_field_and_global_indices() -> None:
    expert = _filled(ReplayBuffer(20), 20, 1.0)
    agent = _filled(PrioritizedReplayBuffer(30, alpha=0.6, beta=0.4), 30, 2.0)
    mix = MixedReplay({"expert": expert, "agent": agent}, ratios={"expert": 1, "agent": 3})
    batch, idx = mix.sample(64)
    assert np.bincount(batch.source).tolist() == [16, 48]
    assert (batch.rew[batch.source == 0] == 1.0).all() and (
        batch.rew[batch.source == 1] == 2.0
    ).all()
    assert mix.offsets.tolist() == [0, 20, 50]
    assert (idx[batch.source == 0] < 20).all() and (idx[batch.source == 1] >= 20).all()
    # Uniform rows get weight 1 beside the prioritized source's importance weights.
    assert (batch.weight[batch.source == 0] == 1.0).all()
    np.testing.assert_array_equal(
        batch.obs[:, 1], np.concatenate([expert.obs[idx[:16], 1], agent.obs[idx[16:] - 20, 1]])
    )
    assert len(mix) == 50


def test_update_weight_routes_to_the_owner_and_skips_rewritten_slots() -> None:
    a = _filled(PrioritizedReplayBuffer(10, alpha=1.0, beta=0.5), 10, 1.0)
    b = _filled(PrioritizedVectorReplayBuffer(20, 2, alpha=1.0, beta=0.5), 0, 0.0)
    for t in range(10):
        b.add(
            Batch(
                obs=np.array([[2.0, t], [3.0, t]]),
                act=[0, 0],
                rew=[2.0, 3.0],
                terminated=[False, False],
                truncated=[False, False],
            )
        )
    mix = MixedReplay({"a": a, "b": b}, ratios={"a": 0.5, "b": 0.5})
    _, idx = mix.sample(10)
    td = np.arange(10, dtype=np.float64) + 1.0
    mix.update_weight(idx, td)
    for i in idx.tolist():
        owner, slot = (a, i) if i < 10 else (b, i - 10)
        last = max(r for r, j in enumerate(idx.tolist()) if j == i)  # a repeat: last row wins
        assert owner.weight[slot] == pytest.approx(td[last] + EPS)
    # Rewrite every slot of source a: updates through the old indices are ignored there.
    _, idx = mix.sample(10)
    _filled(a, 10, 1.5)
    before = a.weight[np.arange(10)].copy()
    mix.update_weight(idx, np.full(10, 99.0))
    np.testing.assert_array_equal(a.weight[np.arange(10)], before)
    assert a.stale_updates == 5
    touched = idx[idx >= 10] - 10
    assert np.allclose(b.weight[touched], 99.0 + EPS)
    with pytest.raises(IndexError, match="out of range"):
        mix.update_weight(np.array([30]), np.array([1.0]))


def test_nstep_and_sequences_through_the_mix() -> None:
    expert = _filled(ReplayBuffer(40), 40, 1.0, episode=10)
    agent = _filled(ReplayBuffer(40, stack_num=1), 40, 2.0, episode=4)
    mix = MixedReplay({"expert": expert, "agent": agent}, ratios={"expert": 0.5, "agent": 0.5})
    batch, _ = mix.sample_nstep(32, n_step=3, gamma=1.0)
    assert np.bincount(batch.source).tolist() == [16, 16]
    assert set(batch.returns[batch.source == 0].tolist()) <= {1.0, 2.0, 3.0}
    assert set(batch.returns[batch.source == 1].tolist()) <= {2.0, 4.0, 6.0}
    seq, _ = mix.sample_sequences(8, 4, burn_in=1, pad=False)
    assert seq.obs.shape == (8, 4, 2) and seq.mask.all() and seq.burn_in[:, 0].all()
    with pytest.raises(ValueError, match=r"source 'agent': .* no stored episode has 6 steps"):
        mix.sample_sequences(8, 6, pad=False)  # agent episodes are 4 steps long


def test_bad_arguments_are_named() -> None:
    buf = _filled(ReplayBuffer(5), 5, 1.0)
    with pytest.raises(ValueError, match="exactly the sources"):
        MixedReplay({"a": buf}, ratios={"b": 1.0})
    with pytest.raises(ValueError, match="ratio of 'a' must be finite"):
        MixedReplay({"a": buf}, ratios={"a": -1.0})
    with pytest.raises(TypeError, match="must be a replay buffer"):
        MixedReplay({"a": [1, 2]}, ratios={"a": 1.0})  # type: ignore[dict-item]
    mix = MixedReplay({"a": buf, "e": ReplayBuffer(5)}, ratios={"a": 1.0, "e": 1.0})
    with pytest.raises(ValueError, match="source 'e' holds no transitions"):
        mix.sample(4)
