"""Property-based tests: the real buffers against the plain-Python model in ``_model.py``.

One hypothesis state machine drives a ``ReplayBuffer``, ``VectorReplayBuffer``,
``PrioritizedReplayBuffer`` or ``PrioritizedVectorReplayBuffer`` of random
size, lane count, ``stack_num`` and flags through random adds (single ones,
``buffer_ids=[0]`` ones, vector adds to random subsets and permutations of
lanes), priority updates, resets and pickle round trips, and after every
step compares everything observable with the model. The deterministic tests
after it check the sampling distributions with fixed seeds.
"""

from __future__ import annotations

import os
import pickle
import tempfile
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
)

from _model import BufferModel
from _state import assert_states_equal
from replaybuf import (
    Batch,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)

EPS = float(np.finfo(np.float32).eps)
REWARDS = st.sampled_from([-1.0, 0.0, 0.5, 1.0, 2.5])  # exact in binary: sums compare exactly
PLAIN_KINDS = ("plain", "prio")


def _transition(uid: int, lane: int, rew: float, term: bool, trunc: bool) -> dict[str, Any]:
    return {
        "obs": np.array([uid, lane], dtype=np.float32),
        "act": uid % 5,
        "rew": rew,
        "terminated": term,
        "truncated": trunc,
        "obs_next": np.array([uid + 0.5, lane], dtype=np.float32),
        "info": {"u": uid},
    }


class BufferMachine(RuleBasedStateMachine):
    """A buffer and the model, driven by the same operations."""

    def __init__(self) -> None:
        super().__init__()
        self.buf: Any = None
        self.model: BufferModel | None = None
        self.uid = 0

    @initialize(
        kind=st.sampled_from(["plain", "vector", "prio", "prio_vector"]),
        capacity=st.integers(1, 12),
        lanes=st.integers(1, 4),
        stack_num=st.integers(1, 4),
        ignore_obs_next=st.booleans(),
        sample_avail=st.booleans(),
        alpha=st.sampled_from([0.5, 1.0, 1.7]),
        beta=st.sampled_from([0.0, 0.4, 1.0]),
        weight_norm=st.booleans(),
        seed=st.integers(0, 2**16),
    )
    def setup(
        self,
        kind: str,
        capacity: int,
        lanes: int,
        stack_num: int,
        ignore_obs_next: bool,
        sample_avail: bool,
        alpha: float,
        beta: float,
        weight_norm: bool,
        seed: int,
    ) -> None:
        if kind in PLAIN_KINDS:
            lanes = 1
        stack_num = min(stack_num, capacity)  # a longer stack than a lane is refused
        opts = dict(
            stack_num=stack_num,
            ignore_obs_next=ignore_obs_next,
            sample_avail=sample_avail,
            random_seed=seed,
        )
        prio = dict(alpha=alpha, beta=beta, weight_norm=weight_norm)
        if kind == "plain":
            self.buf = ReplayBuffer(capacity, **opts)
        elif kind == "vector":
            self.buf = VectorReplayBuffer(capacity * lanes, lanes, **opts)
        elif kind == "prio":
            self.buf = PrioritizedReplayBuffer(capacity, **prio, **opts)
        else:
            self.buf = PrioritizedVectorReplayBuffer(capacity * lanes, lanes, **prio, **opts)
        assert self.buf.maxsize == capacity * lanes
        assert self.buf.buffer_num == lanes
        self.kind = kind
        self.n_lanes = lanes
        self.stack_num = stack_num
        self.ignore_obs_next = ignore_obs_next
        self.sample_avail = sample_avail
        self.alpha, self.beta, self.weight_norm = alpha, beta, weight_norm
        self.max_prio = 1.0
        self.model = BufferModel(capacity, lanes)

    # -- helpers ------------------------------------------------------------------------------

    @property
    def prioritized(self) -> bool:
        return self.kind.startswith("prio")

    def _book(self, lane: int, tr: dict[str, Any]) -> tuple[int, float, int, int]:
        assert self.model is not None
        result = self.model.add(lane, tr)
        if self.prioritized:
            self.model.priority[result[0]] = self.max_prio**self.alpha
        return result

    def _pool(self) -> list[int]:
        assert self.model is not None
        if self.stack_num > 1 and self.sample_avail:
            return self.model.available(self.stack_num)
        return self.model.stored()

    # -- rules --------------------------------------------------------------------------------

    @precondition(lambda self: self.kind in PLAIN_KINDS)
    @rule(
        rew=REWARDS,
        term=st.booleans(),
        trunc=st.booleans(),
        form=st.sampled_from(["batch", "dict", "ids0", "numpy_flags"]),
    )
    def add_single(self, rew: float, term: bool, trunc: bool, form: str) -> None:
        self.uid += 1
        tr = _transition(self.uid, 0, rew, term, trunc)
        if form == "batch":
            result = self.buf.add(Batch(**tr))
        elif form == "dict":
            result = self.buf.add(tr)
        elif form == "numpy_flags":
            result = self.buf.add(
                {**tr, "terminated": np.bool_(term), "truncated": np.array(trunc)}
            )
        else:  # buffer_ids=[0] with a leading batch dimension of 1
            rows = {k: np.asarray(v)[None] for k, v in tr.items() if k != "info"}
            rows["info"] = {"u": np.array([self.uid])}
            result = self.buf.add(Batch(**rows), buffer_ids=[0])
        expected = self._book(0, tr)
        self._check_result(result, [expected])

    @precondition(lambda self: self.kind not in PLAIN_KINDS)
    @rule(data=st.data())
    def add_vector(self, data: st.DataObject) -> None:
        lanes = data.draw(st.permutations(range(self.n_lanes)), label="lane order")
        k = data.draw(st.integers(1, self.n_lanes), label="rows")
        ids = list(lanes[:k])
        default_ids = k == self.n_lanes and ids == sorted(ids) and data.draw(st.booleans())
        rows = []
        for lane in ids:
            self.uid += 1
            rew = data.draw(REWARDS)
            term = data.draw(st.booleans())
            trunc = data.draw(st.floats(0, 1)) < 0.25
            rows.append(_transition(self.uid, lane, rew, term, trunc))
        batch: dict[str, Any] = {
            key: np.stack([np.asarray(r[key]) for r in rows])
            for key in ("obs", "act", "rew", "terminated", "truncated", "obs_next")
        }
        batch["info"] = {"u": np.array([r["info"]["u"] for r in rows])}
        as_batch = data.draw(st.booleans(), label="as Batch")
        payload = Batch(**batch) if as_batch else batch
        if default_ids:
            result = self.buf.add(payload)
        else:
            result = self.buf.add(payload, buffer_ids=ids)
        expected = [self._book(lane, tr) for lane, tr in zip(ids, rows, strict=True)]
        self._check_result(result, expected)

    def _check_result(self, result: Any, expected: list[tuple[int, float, int, int]]) -> None:
        idx, ep_rew, ep_len, ep_start = result
        assert idx.tolist() == [e[0] for e in expected]
        assert ep_rew.tolist() == [e[1] for e in expected]
        assert ep_len.tolist() == [e[2] for e in expected]
        assert ep_start.tolist() == [e[3] for e in expected]

    @precondition(lambda self: self.prioritized and self.model is not None and len(self.model))
    @rule(data=st.data())
    def update_weight(self, data: st.DataObject) -> None:
        assert self.model is not None
        stored = self.model.stored()
        chosen = data.draw(st.lists(st.sampled_from(stored), min_size=1, unique=True))
        values = data.draw(
            st.lists(
                st.floats(-5, 5, allow_nan=False, width=32),
                min_size=len(chosen),
                max_size=len(chosen),
            )
        )
        self.buf.update_weight(np.array(chosen), np.array(values))
        for slot, value in zip(chosen, values, strict=True):
            self.model.priority[slot] = (abs(value) + EPS) ** self.alpha
        self.max_prio = max(self.max_prio, max(abs(v) + EPS for v in values))

    @precondition(lambda self: self.prioritized)
    @rule(beta=st.sampled_from([0.0, 0.3, 1.0]))
    def set_beta(self, beta: float) -> None:
        self.buf.set_beta(beta)
        self.beta = beta
        assert self.buf.options["beta"] == beta

    @rule()
    def pickle_round_trip(self) -> None:
        self._adopt_copy(pickle.loads(pickle.dumps(self.buf)))

    @rule(compression=st.sampled_from([None, "gzip", "lzf"]))
    def hdf5_round_trip(self, compression: str | None) -> None:
        with tempfile.TemporaryDirectory() as folder:
            path = os.path.join(folder, "buf.hdf5")
            self.buf.save_hdf5(path, compression=compression)
            copy = type(self.buf).load_hdf5(path)
        assert copy.options == self.buf.options
        if self.prioritized:
            every = np.arange(self.buf.maxsize)
            np.testing.assert_array_equal(copy.weight[every], self.buf.weight[every])
        self._adopt_copy(copy)

    def _adopt_copy(self, copy: Any) -> None:
        """``copy`` equals the buffer (contents, lane state, future samples); carry on with it."""
        assert type(copy) is type(self.buf)
        assert len(copy) == len(self.buf)
        assert_states_equal(copy.state_dict(), self.buf.state_dict())
        stored = np.array(self.model.stored() if self.model else [], dtype=np.int64)
        if stored.size:
            _assert_batches_equal(copy[stored], self.buf[stored])
        # The same generator state gives the same future samples.
        for size in (1, 5, None, 0):
            np.testing.assert_array_equal(copy.sample_indices(size), self.buf.sample_indices(size))
        # Carry on with the copy: its lane state must be fully usable.
        self.buf = copy

    @rule(keep=st.booleans())
    def reset(self, keep: bool) -> None:
        assert self.model is not None
        self.buf.reset(keep_statistics=keep)
        self.model.reset(keep_statistics=keep)

    @precondition(lambda self: self.model is not None and len(self.model))
    @rule(size=st.integers(1, 9))
    def sample(self, size: int) -> None:
        batch, idx = self.buf.sample(size)
        # Prioritized sampling obeys sample_avail too (distribution checked separately).
        pool = self._pool()
        if not pool:
            assert idx.size == 0
            return
        assert idx.shape == (size,)
        assert set(idx.tolist()) <= set(pool)
        self._check_rows(batch, idx.tolist())

    # -- invariants ---------------------------------------------------------------------------

    def _check_rows(self, batch: Batch, slots: list[int]) -> None:
        m, s = self.model, self.stack_num
        assert m is not None
        obs = np.array([m.stacked("obs", i, s) if s > 1 else m.transition(i)["obs"] for i in slots])
        np.testing.assert_array_equal(batch.obs, obs)
        assert batch.obs.dtype == np.float32
        if self.ignore_obs_next:
            nxt = [
                m.rebuilt_obs_next(i, s) if s > 1 else m.rebuilt_obs_next(i, 1)[0] for i in slots
            ]
        else:
            nxt = [
                m.stacked("obs_next", i, s) if s > 1 else m.transition(i)["obs_next"] for i in slots
            ]
        np.testing.assert_array_equal(batch.obs_next, np.array(nxt))
        for key in ("act", "rew", "terminated", "truncated", "done"):
            assert batch[key].tolist() == m.column(key, slots), key
        # info is stacked with obs, frame by frame (as the reference stacks it)
        info = [
            [f["u"] for f in m.stacked("info", i, s)] if s > 1 else m.transition(i)["info"]["u"]
            for i in slots
        ]
        assert batch.info.u.tolist() == info
        if self.prioritized:
            p = np.array([m.priority[i] for i in slots])
            if self.weight_norm:
                expected = (p / p.min()) ** (-self.beta)
            else:
                expected = (p / min(m.priority[i] for i in m.stored())) ** (-self.beta)
            np.testing.assert_allclose(batch.weight, expected, rtol=1e-9)

    @invariant()
    def matches_model(self) -> None:
        buf, m, s = self.buf, self.model, self.stack_num
        if m is None:
            return
        assert len(buf) == len(m)
        stored = m.stored()
        pool = self._pool()
        assert buf.sample_indices(0).tolist() == pool
        perm = buf.sample_indices(None)
        assert sorted(perm.tolist()) == sorted(pool)
        assert buf.unfinished_index().tolist() == m.unfinished_index()
        if not stored:
            assert buf.sample_indices(3).size == 0
            return
        sl = np.array(stored, dtype=np.int64)
        # Raw columns, in insertion order.
        np.testing.assert_array_equal(buf.obs[sl], np.array(m.column("obs", stored)))
        assert buf.obs.dtype == np.float32
        for key in ("act", "rew", "terminated", "truncated", "done"):
            assert buf[key][sl].tolist() == m.column(key, stored), key
        # buf[:] is every stored transition in insertion order, stacked when stack_num > 1.
        self._check_rows(buf[:], stored)
        # Navigation over every stored slot, as arrays and as scalars.
        assert buf.prev(sl).tolist() == [m.prev(i) for i in stored]
        assert buf.next(sl).tolist() == [m.next(i) for i in stored]
        assert int(buf.prev(stored[-1])) == m.prev(stored[-1])
        assert int(buf.next(stored[0])) == m.next(stored[0])
        # Frame stacks through get(), for the buffer's stack_num and an explicit one.
        expected = np.array([m.stacked("obs", i, s) for i in stored])
        got = buf.get(sl, "obs")
        np.testing.assert_array_equal(got if s > 1 else got[:, None], expected)
        np.testing.assert_array_equal(
            buf.get(sl, "obs", stack_num=2), np.array([m.stacked("obs", i, 2) for i in stored])
        )
        # A single index gives one stack.
        one = buf.get(stored[-1], "obs")
        np.testing.assert_array_equal(one if s > 1 else one[None], expected[-1])
        if self.prioritized:
            np.testing.assert_allclose(buf.weight[sl], [m.priority[i] for i in stored], rtol=1e-12)
            empty = np.setdiff1d(np.arange(buf.maxsize), sl)
            if empty.size:
                assert (buf.weight[empty] == 0).all()


def _assert_batches_equal(a: Batch, b: Batch) -> None:
    assert sorted(a.keys()) == sorted(b.keys())
    for key in a.keys():
        if isinstance(a[key], Batch):
            _assert_batches_equal(a[key], b[key])
        else:
            np.testing.assert_array_equal(a[key], b[key])


BufferMachine.TestCase.settings = settings(
    max_examples=250,
    stateful_step_count=30,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
TestBufferModel = BufferMachine.TestCase


# -- the model itself ------------------------------------------------------------------------


def test_model_reproduces_spec_examples() -> None:
    """The model agrees with the spec's printed examples (so it is a fair yardstick)."""
    m = BufferModel(20)
    for i in range(5):
        m.add(0, dict(obs=i, rew=1.0, terminated=i == 4, truncated=False))
    for i in range(5, 10):
        m.add(0, dict(obs=i, rew=1.0, terminated=i == 9, truncated=False))
    assert m.column("obs", m.stack(6, 4)) == [5, 5, 5, 6]
    m = BufferModel(8)
    results = [
        m.add(0, dict(obs=i, rew=1.0, terminated=i == 11, truncated=False)) for i in range(12)
    ]
    assert results[7][0] == 7 and results[11] == (3, 12.0, 12, 0)
    assert m.column("obs", sorted(m.stored())) == [8, 9, 10, 11, 4, 5, 6, 7]
    m = BufferModel(10, 2)
    for i in range(12):
        m.add(0, dict(obs=i, rew=1.0, terminated=i == 11, truncated=False))
    assert m.stored()[:3] == [2, 3, 4]


# -- keys that come and go -------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    capacity=st.integers(1, 6),
    steps=st.lists(
        st.dictionaries(st.sampled_from(["a", "b", "c"]), st.integers(1, 99)),
        min_size=1,
        max_size=15,
    ),
)
def test_info_keys_that_come_and_go(capacity: int, steps: list[dict[str, int]]) -> None:
    """A key is allocated when it first appears; every row without it reads 0, never stale."""
    buf = ReplayBuffer(capacity)
    seen: set[str] = set()
    for t, info in enumerate(steps):
        buf.add(dict(obs=t, act=0, rew=0.0, terminated=False, truncated=False, info=info))
        seen |= set(info)
    kept = steps[-capacity:]
    assert buf[:].obs.tolist() == list(range(len(steps)))[-capacity:]
    assert set(buf[:].info.keys()) == seen
    for key in seen:
        assert buf[:].info[key].tolist() == [step.get(key, 0) for step in kept], key


# -- episode statistics across overflow -------------------------------------------------------


@pytest.mark.parametrize("lanes", [1, 3])
def test_episode_statistics_survive_many_overflows(lanes: int) -> None:
    """A 50-step episode in 4-slot lanes reports its full return, length and first slot."""
    buf = VectorReplayBuffer(4 * lanes, lanes) if lanes > 1 else ReplayBuffer(4)
    for t in range(50):
        done = t == 49
        batch = Batch(
            obs=np.full((lanes, 1), t),
            act=np.zeros(lanes, dtype=np.int64),
            rew=np.arange(1, lanes + 1, dtype=np.float64),
            terminated=np.full(lanes, done),
            truncated=np.zeros(lanes, dtype=bool),
        )
        idx, ep_rew, ep_len, ep_start = buf.add(batch, buffer_ids=list(range(lanes)))
        assert idx.tolist() == [4 * j + t % 4 for j in range(lanes)]
        assert ep_start.tolist() == [4 * j for j in range(lanes)]
        if done:
            assert ep_rew.tolist() == [50.0 * (j + 1) for j in range(lanes)]
            assert ep_len.tolist() == [50] * lanes
        else:
            assert ep_rew.tolist() == [0.0] * lanes and ep_len.tolist() == [0] * lanes
    # The next episode starts where the cursor is.
    _, _, _, ep_start = buf.add(
        Batch(
            obs=np.zeros((lanes, 1), dtype=np.int64),
            act=np.zeros(lanes, dtype=np.int64),
            rew=np.ones(lanes),
            terminated=np.zeros(lanes, dtype=bool),
            truncated=np.zeros(lanes, dtype=bool),
        ),
        buffer_ids=list(range(lanes)),
    )
    assert ep_start.tolist() == [4 * j + 2 for j in range(lanes)]


# -- sampling distributions (fixed seeds: deterministic, cannot flake) -----------------------

# Upper 1e-6 quantiles of the chi-square distribution, by degrees of freedom.
CHI2_1E6 = {3: 30.66, 4: 33.38, 5: 35.89, 6: 38.26, 7: 40.52, 9: 44.81}


def _chi_square(counts: np.ndarray, probs: np.ndarray) -> float:
    expected = probs * counts.sum()
    return float(((counts - expected) ** 2 / expected).sum())


def _filled(buf: Any, n: int, lanes: int = 1) -> Any:
    for t in range(n):
        if lanes == 1:
            buf.add(Batch(obs=t, act=0, rew=0.0, terminated=False, truncated=False))
        else:
            buf.add(
                Batch(
                    obs=np.full(lanes, t),
                    act=np.zeros(lanes, dtype=np.int64),
                    rew=np.zeros(lanes),
                    terminated=np.zeros(lanes, dtype=bool),
                    truncated=np.zeros(lanes, dtype=bool),
                )
            )
    return buf


@pytest.mark.parametrize("seed", [0, 7])
@pytest.mark.parametrize("alpha", [0.6, 1.0])
def test_prioritized_frequencies_follow_priority_power_alpha(seed: int, alpha: float) -> None:
    buf = _filled(PrioritizedReplayBuffer(6, alpha=alpha, beta=0.4, random_seed=seed), 6)
    # Fresh transitions carry the maximum priority (1 ** alpha).
    np.testing.assert_allclose(buf.weight[np.arange(6)], np.ones(6))
    td = np.array([0.1, 0.5, 1.0, 2.0, 4.0, 0.25])
    buf.update_weight(np.arange(6), td)
    prio = (np.abs(td) + EPS) ** alpha
    np.testing.assert_allclose(buf.weight[np.arange(6)], prio, rtol=1e-12)
    idx = buf.sample_indices(20_000)
    assert idx.min() >= 0 and idx.max() < 6
    counts = np.bincount(idx, minlength=6)
    assert _chi_square(counts, prio / prio.sum()) < CHI2_1E6[5]
    # And an update changes the distribution: the smallest becomes the largest.
    buf.update_weight(np.array([0]), np.array([8.0]))
    counts = np.bincount(buf.sample_indices(20_000), minlength=6)
    assert counts.argmax() == 0


def test_prioritized_vector_frequencies_span_lanes() -> None:
    buf = _filled(PrioritizedVectorReplayBuffer(8, 2, alpha=1.0, beta=0.5, random_seed=3), 3, 2)
    stored = np.array([0, 1, 2, 4, 5, 6])
    td = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    buf.update_weight(stored, td)
    idx = buf.sample_indices(20_000)
    assert set(idx.tolist()) <= set(stored.tolist())
    counts = np.bincount(idx, minlength=8)[stored]
    prio = td + EPS
    assert _chi_square(counts, prio / prio.sum()) < CHI2_1E6[5]
    batch, idx = buf.sample(64)
    w = (buf.weight[idx] / buf.weight[idx].min()) ** -0.5
    np.testing.assert_allclose(batch.weight, w, rtol=1e-12)
    assert batch.weight.max() == pytest.approx(1.0)


def test_prioritized_weights_without_normalisation() -> None:
    buf = _filled(PrioritizedReplayBuffer(8, alpha=0.5, beta=0.7, weight_norm=False), 5)
    buf.update_weight(np.arange(5), np.array([1.0, 4.0, 9.0, 0.0, 16.0]))
    p = buf.weight[np.arange(5)]
    batch, idx = buf.sample(200)
    np.testing.assert_allclose(batch.weight, (p[idx] / p.min()) ** -0.7, rtol=1e-12)
    np.testing.assert_allclose(buf.get_weight(idx), batch.weight, rtol=1e-12)
    # The slot with TD error 0 has the smallest priority, hence weight exactly 1.
    assert buf.get_weight(np.array([3]))[0] == pytest.approx(1.0)


def test_new_transitions_get_the_maximum_priority() -> None:
    buf = _filled(PrioritizedReplayBuffer(4, alpha=0.5, beta=0.4), 2)
    buf.update_weight(np.array([0, 1]), np.array([9.0, 0.5]))
    _filled(buf, 1)
    assert buf.weight[2] == pytest.approx((9.0 + EPS) ** 0.5)
    # A smaller update later does not lower the maximum.
    buf.update_weight(np.array([2]), np.array([0.1]))
    _filled(buf, 1)
    assert buf.weight[3] == pytest.approx((9.0 + EPS) ** 0.5)


def test_prioritized_sampling_uses_the_buffers_own_generator() -> None:
    a = _filled(PrioritizedReplayBuffer(10, alpha=0.6, beta=0.4, random_seed=5), 10)
    b = _filled(PrioritizedReplayBuffer(10, alpha=0.6, beta=0.4, random_seed=5), 10)
    np.random.seed(1)
    first = a.sample_indices(50)
    np.random.seed(2)
    second = b.sample_indices(50)
    np.testing.assert_array_equal(first, second)
    c = _filled(PrioritizedReplayBuffer(10, alpha=0.6, beta=0.4, random_seed=6), 10)
    assert not np.array_equal(c.sample_indices(50), first)


def test_prioritized_sample_avail_only_samples_full_stacks() -> None:
    """The spec: sample_avail with stack_num > 1 samples only indices with a complete stack."""
    buf = PrioritizedReplayBuffer(20, alpha=0.6, beta=0.4, stack_num=4, sample_avail=True)
    for i in range(10):
        buf.add(Batch(obs=np.array([i]), act=0, rew=1.0, terminated=i == 9, truncated=False))
    idx = buf.sample_indices(500)
    assert idx.size == 500
    assert set(idx.tolist()) <= set(range(3, 10))


@pytest.mark.parametrize("lanes", [1, 3])
def test_uniform_sampling_is_uniform_over_stored(lanes: int) -> None:
    if lanes == 1:
        buf = _filled(ReplayBuffer(12, random_seed=11), 5)
        stored = np.arange(5)
    else:
        # Lanes filled unevenly: 2, 4 and 1 transitions; sampling is uniform per transition.
        buf = VectorReplayBuffer(15, 3, random_seed=11)
        for lane, n in enumerate([2, 4, 1]):
            for t in range(n):
                buf.add(
                    Batch(
                        obs=np.array([t]),
                        act=np.array([0]),
                        rew=np.array([0.0]),
                        terminated=np.array([False]),
                        truncated=np.array([False]),
                    ),
                    buffer_ids=[lane],
                )
        stored = np.array([0, 1, 5, 6, 7, 8, 10])
    idx = buf.sample_indices(20_000)
    assert set(idx.tolist()) <= set(stored.tolist())
    counts = np.bincount(idx, minlength=buf.maxsize)[stored]
    df = stored.size - 1
    assert _chi_square(counts, np.full(stored.size, 1 / stored.size)) < CHI2_1E6[df]


def test_sample_none_is_a_permutation_without_replacement() -> None:
    buf = _filled(VectorReplayBuffer(12, 3, random_seed=4), 3, 3)
    seen = set()
    for _ in range(5):
        perm = buf.sample_indices(None)
        assert sorted(perm.tolist()) == buf.sample_indices(0).tolist()
        seen.add(tuple(perm.tolist()))
    assert len(seen) > 1  # random order, not always the insertion order
    batch, idx = buf.sample(None)
    assert len(batch) == 9 and sorted(idx.tolist()) == [0, 1, 2, 4, 5, 6, 8, 9, 10]
