"""n-step returns, sequences and epochs against the plain-Python model of ``_model.py``.

Random buffers (plain, vector, prioritized, frame-stacked, with and without
stored ``obs_next``, wrapped around) are filled with random episodes that end
in terminations, truncations or not at all; every stored slot's n-step window
and sequence is then compared with what the model computes from the
definitions of the issue: windows stay in their episode, a termination stops
bootstrapping, a truncation or the newest transition ends the window.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _model import BufferModel
from _state import assert_states_equal
from replaybuf import (
    Batch,
    CachedReplayBuffer,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)

REWARDS = st.sampled_from([-1.0, 0.0, 0.5, 1.0, 2.0])
STEP = st.tuples(st.integers(0, 3), REWARDS, st.integers(0, 9))


def _make(kind: str, capacity: int, lanes: int, **opts: Any) -> Any:
    if kind == "plain":
        return ReplayBuffer(capacity, **opts)
    if kind == "vector":
        return VectorReplayBuffer(capacity * lanes, lanes, **opts)
    if kind == "prio":
        return PrioritizedReplayBuffer(capacity, alpha=0.6, beta=0.4, **opts)
    return PrioritizedVectorReplayBuffer(capacity * lanes, lanes, alpha=0.6, beta=0.4, **opts)


def _fill(
    buf: Any,
    model: BufferModel,
    steps: list[tuple[int, float, int]],
    lanes: int,
    with_next: bool = True,
) -> None:
    for uid, (lane, rew, end) in enumerate(steps):
        lane %= lanes
        term, trunc = end == 0, end == 1  # about one step in five ends an episode
        tr = {
            "obs": np.array([uid, lane], dtype=np.float32),
            "act": uid % 3,
            "rew": rew,
            "terminated": term,
            "truncated": trunc,
            "obs_next": np.array([uid + 0.5, lane], dtype=np.float32),
        }
        model.add(lane, tr)
        if not with_next:
            del tr["obs_next"]
        if not buf.config.rows_per_lane:
            buf.add(Batch(tr))
        else:
            row = {k: np.asarray(v)[None] for k, v in tr.items()}
            buf.add(Batch(row), buffer_ids=[lane])


def _model_nstep(model: BufferModel, t: int, n: int, gamma: float) -> tuple[float, int, float]:
    ret, g, s = 0.0, 1.0, t
    for i in range(n):
        ret += g * model.transition(s)["rew"]
        g *= gamma
        nxt = model.next(s)
        if i == n - 1 or nxt == s:
            break
        s = nxt
    return ret, s, 0.0 if model.transition(s)["terminated"] else g


def _model_obs_next(model: BufferModel, slot: int, stack: int, ignore: bool) -> np.ndarray:
    frames = (
        model.rebuilt_obs_next(slot, stack) if ignore else model.stacked("obs_next", slot, stack)
    )
    return np.array(frames if stack > 1 else frames[0])


def _model_sequence(model: BufferModel, t: int, length: int) -> tuple[list[int], list[bool]]:
    slots, mask, s, real = [], [], t, True
    for _ in range(length):
        slots.append(s)
        mask.append(real)
        nxt = model.next(s)
        if real and nxt == s:
            real = False
        s = nxt
    return slots, mask


BUFFERS = dict(
    kind=st.sampled_from(["plain", "vector", "prio", "prio_vector"]),
    capacity=st.integers(1, 10),
    lanes=st.integers(1, 3),
    stack=st.integers(1, 3),
    ignore=st.booleans(),
    steps=st.lists(STEP, min_size=1, max_size=40),
)


def _setup(
    kind: str,
    capacity: int,
    lanes: int,
    stack: int,
    ignore: bool,
    steps: Any,
    with_next: bool = True,
) -> Any:
    lanes = 1 if kind in ("plain", "prio") else lanes
    stack = min(stack, capacity)
    buf = _make(kind, capacity, lanes, stack_num=stack, ignore_obs_next=ignore)
    model = BufferModel(capacity, lanes)
    _fill(buf, model, steps, lanes, with_next)
    return buf, model, stack


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(**BUFFERS, n=st.integers(1, 5), gamma=st.sampled_from([0.0, 0.5, 0.9, 1.0]))
def test_nstep_matches_model(
    kind: str, capacity: int, lanes: int, stack: int, ignore: bool, steps: Any, n: int, gamma: float
) -> None:
    buf, model, stack = _setup(kind, capacity, lanes, stack, ignore, steps)
    batch, idx = buf.sample_nstep(0, n, gamma)  # every stored slot, in order
    assert idx.tolist() == model.stored()
    for row, t in enumerate(idx.tolist()):
        ret, last, disc = _model_nstep(model, t, n, gamma)
        assert batch.returns[row] == pytest.approx(ret)
        assert batch.bootstrap_discount[row] == pytest.approx(disc)
        np.testing.assert_array_equal(
            batch.obs_next[row], _model_obs_next(model, last, stack, ignore)
        )
        # The plain sample's keys stay as they are.
        assert batch.rew[row] == model.transition(t)["rew"]
    if kind.startswith("prio"):
        assert batch.weight.shape == idx.shape
    drawn, didx = buf.sample_nstep(16, n, gamma)
    assert drawn.returns.shape == (16,) and set(didx.tolist()) <= set(model.stored())


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(**BUFFERS, n=st.integers(1, 5))
def test_nstep_without_stored_obs_next_bootstraps_from_the_next_obs(
    kind: str, capacity: int, lanes: int, stack: int, ignore: bool, steps: Any, n: int
) -> None:
    # Transitions added without obs_next (ignore_obs_next or not): the bootstrap
    # observation is the obs after the window, as ignore_obs_next rebuilds it.
    buf, model, stack = _setup(kind, capacity, lanes, stack, ignore, steps, with_next=False)
    batch, idx = buf.sample_nstep(0, n, 0.9)
    assert idx.tolist() == model.stored()
    for row, t in enumerate(idx.tolist()):
        _, last, _ = _model_nstep(model, t, n, 0.9)
        want = _model_obs_next(model, last, stack, ignore=True)
        np.testing.assert_array_equal(batch.obs_next[row], want)


def test_nstep_bootstrap_obs_is_the_same_stored_or_rebuilt() -> None:
    def filled(with_next: bool) -> ReplayBuffer:
        buf = ReplayBuffer(50)
        for t in range(30):
            row = {"obs": [t, 0.0], "act": 0, "rew": 1.0, "terminated": t % 10 == 9,
                   "truncated": False}  # fmt: skip
            if with_next:
                row["obs_next"] = [t + 1, 0.0]
            buf.add(Batch(row))
        return buf

    stored, _ = filled(True).sample_nstep(0, 3, 0.99)
    rebuilt, _ = filled(False).sample_nstep(0, 3, 0.99)
    live = stored.bootstrap_discount > 0  # only terminations end these episodes
    assert live.sum() == 21  # 7 full windows in each of the 3 episodes
    np.testing.assert_array_equal(rebuilt.obs_next[live], stored.obs_next[live])
    np.testing.assert_array_equal(rebuilt.obs_next[live, 0], rebuilt.obs[live, 0] + 3)
    np.testing.assert_array_equal(rebuilt.bootstrap_discount, stored.bootstrap_discount)


def test_own_samplers_refuse_to_answer_with_nothing() -> None:
    for empty in (ReplayBuffer(8), PrioritizedVectorReplayBuffer(8, 2, alpha=0.6, beta=0.4)):
        for size in (4, 0, None):
            with pytest.raises(ValueError, match="holds no transitions to sample from"):
                empty.sample_nstep(size, 3, 0.9)
        with pytest.raises(ValueError, match="holds no transitions to sample from"):
            empty.sample_sequences(4, 3)
        assert len(empty.sample_sequences(0, 3)[1]) == 0  # no sequence asked for
        assert len(empty.sample(4)[1]) == 0  # the reference's sample: kept
    buf = ReplayBuffer(8)
    for t in range(4):
        buf.add(Batch(obs=t, act=0, rew=1.0, terminated=t == 1, truncated=False))
    state = buf.state_dict()
    with pytest.raises(ValueError, match="batch_size must be None or an int >= 0, got -1"):
        buf.sample_nstep(-1, 3, 0.9)
    with pytest.raises(ValueError, match="no stored episode has 3 steps left"):
        buf.sample_sequences(4, 3, pad=False)  # episodes of 2 steps
    assert_states_equal(buf.state_dict(), state)  # refused: nothing drawn, nothing changed
    assert len(buf.sample(-1)[1]) == 0  # the spec: batch_size < 0 gives an empty sample
    frames = ReplayBuffer(8, stack_num=3, sample_avail=True)
    frames.add(Batch(obs=0, act=0, rew=1.0, terminated=True, truncated=False))
    with pytest.raises(ValueError, match="none has a complete frame stack"):
        frames.sample_nstep(4, 2, 0.9)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(**BUFFERS, length=st.integers(1, 5), burn_in=st.integers(0, 4))
def test_sequences_match_model(
    kind: str,
    capacity: int,
    lanes: int,
    stack: int,
    ignore: bool,
    steps: Any,
    length: int,
    burn_in: int,
) -> None:
    buf, model, stack = _setup(kind, capacity, lanes, stack, ignore, steps)
    burn_in = min(burn_in, length - 1)
    # stride=1 without shuffling: one sequence per stored slot, in order.
    rows = list(buf.iter_batches(64, shuffle=False, length=length, burn_in=burn_in, stride=1))
    starts = np.concatenate([i for _, i in rows])
    assert starts.tolist() == model.stored()
    seq = Batch.cat([b for b, _ in rows])
    assert seq.obs.shape[:2] == (len(starts), length)
    assert seq.burn_in[:, :burn_in].all() and not seq.burn_in[:, burn_in:].any()
    for row, t in enumerate(starts.tolist()):
        slots, mask = _model_sequence(model, t, length)
        assert seq.mask[row].tolist() == mask
        for s, (slot, real) in enumerate(zip(slots, mask, strict=True)):
            if not real:  # padding is zero everywhere
                assert not seq.obs[row, s].any() and seq.rew[row, s] == 0
                assert not seq.done[row, s] and not seq.obs_next[row, s].any()
                continue
            frames = model.stacked("obs", slot, stack)
            np.testing.assert_array_equal(
                seq.obs[row, s], np.array(frames if stack > 1 else frames[0])
            )
            np.testing.assert_array_equal(
                seq.obs_next[row, s], _model_obs_next(model, slot, stack, ignore)
            )
            assert seq.rew[row, s] == model.transition(slot)["rew"]
    # pad=False draws only starts with `length` steps left in their episode.
    full = [t for t in model.stored() if all(_model_sequence(model, t, length)[1])]
    if full:
        drawn, dstarts = buf.sample_sequences(32, length, burn_in=burn_in, pad=False)
        assert dstarts.shape == (32,) and set(dstarts.tolist()) <= set(full)
        assert drawn.mask.all()
    else:
        with pytest.raises(ValueError, match=f"no stored episode has {length} steps left"):
            buf.sample_sequences(32, length, burn_in=burn_in, pad=False)
    # pad=True may start anywhere, padding where the episode ends early.
    _, pstarts = buf.sample_sequences(32, length, burn_in=burn_in)
    assert set(pstarts.tolist()) <= set(model.stored())


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(**BUFFERS, batch=st.integers(1, 7), drop_last=st.booleans(), seed=st.integers(0, 99))
def test_epoch_visits_every_transition_once(
    kind: str,
    capacity: int,
    lanes: int,
    stack: int,
    ignore: bool,
    steps: Any,
    batch: int,
    drop_last: bool,
    seed: int,
) -> None:
    buf, model, _ = _setup(kind, capacity, lanes, stack, ignore, steps)
    seen = [i for _, idx in buf.iter_batches(batch, drop_last=drop_last) for i in idx.tolist()]
    stored = model.stored()
    if drop_last:
        assert len(seen) == len(stored) - len(stored) % batch
        assert len(set(seen)) == len(seen) and set(seen) <= set(stored)
    else:
        assert sorted(seen) == sorted(stored)
    # Sequence epochs with the default stride: every transition is a real step of one sequence.
    length = 3
    rows = list(buf.iter_batches(batch, length=length))
    real = [
        int(s)
        for b, idx in rows
        for r, t in enumerate(idx.tolist())
        for s in _model_sequence(model, t, length)[0][: int(b.mask[r].sum())]
    ]
    assert sorted(real) == sorted(stored)


def test_epoch_reproduces_from_the_seed_and_refuses_writes_during_it() -> None:
    def order(seed: int) -> list[int]:
        buf = ReplayBuffer(50, random_seed=seed)
        for t in range(40):
            buf.add(Batch(obs=t, act=0, rew=0.0, terminated=t % 7 == 6, truncated=False))
        return [i for _, idx in buf.iter_batches(8) for i in idx.tolist()]

    assert order(3) == order(3)
    assert order(3) != order(4)
    assert sorted(order(3)) == list(range(40))
    buf = ReplayBuffer(10)
    for t in range(10):
        buf.add(Batch(obs=t, act=0, rew=0.0, terminated=False, truncated=False))
    epoch = buf.iter_batches(4, shuffle=False)
    first, _ = next(epoch)
    assert first.obs.tolist() == [0, 1, 2, 3]
    buf.add(Batch(obs=10, act=0, rew=0.0, terminated=False, truncated=False))
    with pytest.raises(RuntimeError, match="written during an epoch"):
        next(epoch)


def test_nstep_epoch_and_bad_arguments() -> None:
    buf = ReplayBuffer(10)
    for t in range(6):
        buf.add(Batch(obs=t, act=0, rew=1.0, terminated=t == 5, truncated=False))
    out = Batch.cat([b for b, _ in buf.iter_batches(4, shuffle=False, n_step=3, gamma=0.5)])
    assert out.returns.tolist() == [1.75, 1.75, 1.75, 1.75, 1.5, 1.0]
    assert out.bootstrap_discount.tolist() == [0.125, 0.125, 0.125, 0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="n_step must be >= 1"):
        buf.sample_nstep(4, 0, 0.9)
    with pytest.raises(ValueError, match="gamma must lie in"):
        buf.sample_nstep(4, 3, 1.5)
    with pytest.raises(TypeError, match="n_step must be an int"):
        buf.sample_nstep(4, 2.0, 0.9)
    with pytest.raises(ValueError, match="burn_in must lie in"):
        buf.sample_sequences(4, 3, burn_in=3)
    with pytest.raises(ValueError, match="not both"):
        buf.iter_batches(4, n_step=2, length=3)
    with pytest.raises(ValueError, match="batch_size must be an int >= 1"):
        buf.iter_batches(0)
    with pytest.raises(ValueError, match="stride applies"):
        buf.iter_batches(4, stride=2)


def test_prioritized_sequences_use_r2d2_priority_and_skip_stale_starts() -> None:
    buf = PrioritizedReplayBuffer(20, alpha=1.0, beta=0.5)
    for t in range(12):
        buf.add(Batch(obs=t, act=0, rew=0.0, terminated=t in (4, 11), truncated=False))
    seq, starts = buf.sample_sequences(6, 4)
    assert seq.weight.shape == (6,)
    td = np.arange(24, dtype=np.float64).reshape(6, 4) - 10.0
    buf.update_weight(starts, td, eta=0.9)
    expected = {}  # a start drawn twice keeps the later row's priority
    for row, s in enumerate(starts.tolist()):
        real = np.abs(td[row][seq.mask[row]])
        expected[s] = 0.9 * real.max() + 0.1 * real.mean() + float(np.finfo(np.float32).eps)
    for s, prio in expected.items():
        assert buf.weight[s] == pytest.approx(prio)
    # A start rewritten since the sample keeps the priority new transitions get.
    seq, starts = buf.sample_sequences(3, 2)
    for t in range(20):
        buf.add(Batch(obs=t, act=0, rew=0.0, terminated=False, truncated=False))
    before = buf.weight[starts].copy()
    buf.update_weight(starts, np.ones((3, 2)))
    np.testing.assert_array_equal(buf.weight[starts], before)
    assert buf.stale_updates == 3
    with pytest.raises(ValueError, match="TD errors of shape"):
        buf.update_weight(starts, np.ones((2, 2)))


def test_prioritized_pad_false_follows_priorities_among_valid_starts() -> None:
    buf = PrioritizedReplayBuffer(64, alpha=1.0, beta=0.0, random_seed=1)
    for t in range(40):
        buf.add(Batch(obs=t, act=0, rew=0.0, terminated=t % 10 == 9, truncated=False))
    # Starts with 8 steps left in their episode: positions 0..2 of each of the 4 episodes.
    valid = [e * 10 + p for e in range(4) for p in range(3)]
    prio = np.ones(40)
    prio[valid] = np.arange(1, 13, dtype=np.float64)
    buf.update_weight(np.arange(40), prio)
    _, starts = buf.sample_sequences(60000, 8, pad=False)
    counts = np.bincount(starts, minlength=40)
    assert counts[[t for t in range(40) if t not in valid]].sum() == 0
    expected = prio[valid] / prio[valid].sum()
    np.testing.assert_allclose(counts[valid] / 60000, expected, atol=0.006)


def test_cached_and_frame_stacked_buffers() -> None:
    buf = CachedReplayBuffer(ReplayBuffer(30, stack_num=2), 2, 10)
    for t in range(8):
        end = t % 4 == 3
        buf.add(
            Batch(
                obs=np.array([[t, 0], [t, 1]], dtype=np.float32),
                act=[0, 0],
                rew=[1.0, 2.0],
                terminated=[end, False],
                truncated=[False, False],
                obs_next=np.array([[t + 1, 0], [t + 1, 1]], dtype=np.float32),
            )
        )
    batch, idx = buf.sample_nstep(0, 3, 1.0)
    main = idx < 30  # committed episodes (lane 0), then the running one in its cache lane
    assert batch.returns[main].tolist() == [3.0, 3.0, 2.0, 1.0] * 2
    assert batch.bootstrap_discount[main].tolist() == [1.0, 0.0, 0.0, 0.0] * 2
    assert batch.obs.shape[1:] == (2, 2)  # frame stacks of 2
    cache = ~main
    assert batch.returns[cache].tolist() == [6.0] * 6 + [4.0, 2.0]  # 8 steps, unfinished
    seq, starts = buf.sample_sequences(4, 5, pad=False)
    assert starts.size == 4 and np.isin(starts, idx[cache]).all()
    assert seq.obs.shape == (4, 5, 2, 2)


def test_hindsight_buffers_refuse_windows_clearly() -> None:
    from replaybuf import HERReplayBuffer

    buf = HERReplayBuffer(10, compute_reward_fn=lambda a, g: np.zeros(len(a)), horizon=3)
    with pytest.raises(NotImplementedError, match="batch transforms"):
        buf.sample_nstep(2, 3, 0.9)
