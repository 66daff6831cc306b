"""Compressed columns read exactly as uncompressed ones (issue 23).

Every test builds twins: the same face with and without ``compress=``, fed
the same steps, sampled with the same seed. The twins must return the same
indices and byte-identical batches (stacks, rebuilt ``obs_next``, n-step
windows, sequences, priorities, hindsight goals, lane views), after
overwrites, episode ends, resets, cache commits and arena growth. Frames mix
a structured picture (which LZ4 compresses, and its XOR to a key frame
makes small) with noise (which does not compress and is stored raw).
"""

from __future__ import annotations

import pickle
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("lz4")

from replaybuf import (
    Batch,
    CachedReplayBuffer,
    HERVectorReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)
from replaybuf.core import compressed
from replaybuf.core.compressed import CompressedColumn

SHAPE = (12, 10)


@pytest.fixture(autouse=True)
def small_arenas(monkeypatch: pytest.MonkeyPatch) -> None:
    """Arenas start tiny, so that every test grows them many times."""
    monkeypatch.setattr(compressed, "MIN_ARENA", 16)
    monkeypatch.setattr(compressed, "FIRST_RATIO", 10**6)


def frame(
    t: int, noise: bool, rng: np.random.Generator, shape: tuple[int, int] = SHAPE
) -> np.ndarray:
    """A picture: a background, a block that moves with ``t``; or noise."""
    if noise:
        return rng.integers(0, 256, shape, dtype=np.uint8)
    out = np.full(shape, 40, dtype=np.uint8)
    out[:, t % shape[1]] = 200
    out[(t // 3) % shape[0], :] = 90 + t % 7
    return out


def assert_same(a: Any, b: Any, path: str = "") -> None:
    """Batches (or arrays) equal in keys, dtypes, shapes and every byte."""
    if isinstance(a, Batch):
        assert isinstance(b, Batch), path
        assert sorted(a.keys()) == sorted(b.keys()), path
        for key in a.keys():
            assert_same(a[key], b[key], f"{path}/{key}")
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape, (path, a.dtype, b.dtype, a.shape, b.shape)
    if a.dtype.kind == "f":
        assert np.array_equal(a, b, equal_nan=True), path
    else:
        assert np.array_equal(a, b), path


def twins(make: Any, compress: Any = "lz4") -> tuple[Any, Any]:
    plain, packed = make(None), make(compress)
    col = packed._storage.tree
    assert not col  # nothing stored yet
    return plain, packed


# -- one lane ---------------------------------------------------------------------------------

steps = st.lists(
    st.tuples(st.booleans(), st.integers(0, 9), st.integers(0, 4)), min_size=1, max_size=70
)


@settings(max_examples=25, deadline=None)
@given(steps=steps, stack=st.sampled_from([1, 2, 4]), avail=st.booleans(), seed=st.integers(0, 99))
def test_plain_twins(
    steps: list[tuple[bool, int, int]], stack: int, avail: bool, seed: int
) -> None:
    def make(compress: Any) -> ReplayBuffer:
        return ReplayBuffer(
            13,
            stack_num=stack,
            ignore_obs_next=True,
            sample_avail=avail,
            random_seed=seed,
            compress=compress,
        )

    plain, packed = twins(make)
    rng = np.random.default_rng(seed)
    for t, (noise, end, act) in enumerate(steps):
        row = {
            "obs": frame(t, noise and t % 2 == 0, rng),
            "act": act,
            "rew": float(t),
            "terminated": end == 0,
            "truncated": end == 1,
        }
        a, b = plain.add(row), packed.add(row)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
        if t % 9 == 8:
            check_reads(plain, packed)
    assert isinstance(packed._storage.tree["obs"], CompressedColumn)
    check_reads(plain, packed)


def both(plain: Any, packed: Any, call: Any) -> None:
    """``call`` on each twin: the same result, or the same error."""
    outcomes = []
    for buf in (plain, packed):
        try:
            outcomes.append(("ok", call(buf)))
        except Exception as exc:  # the twins must refuse alike
            outcomes.append(("error", f"{type(exc).__name__}: {exc}"))
    (kind_a, a), (kind_b, b) = outcomes
    assert kind_a == kind_b, outcomes
    if kind_a == "error":
        assert a == b
    elif isinstance(a, tuple):
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    else:
        assert_same(a, b)


def check_reads(plain: Any, packed: Any, lanes: bool = False) -> None:
    """Every read the twins offer gives the same answer."""
    if not len(plain):
        return
    for size in (0, 5, 17):
        both(plain, packed, lambda b, n=size: b.sample(n))
    both(plain, packed, lambda b: b[:])
    both(plain, packed, lambda b: b.get(b.stored_indices(), "obs", stack_num=3))
    both(plain, packed, lambda b: b.sample_nstep(7, 3, 0.9))
    if min(plain.config.capacities) >= 3:
        both(plain, packed, lambda b: b.sample_sequences(4, 3))
    # Stored slots only: a slot that holds nothing reads as zeros when compressed (an
    # emptied cache's stale rows are not kept), as it was in the uncompressed column.
    both(plain, packed, lambda b: b.obs[b.stored_indices()])
    if lanes:
        for u, v in zip(plain.buffers, packed.buffers, strict=True):
            if len(u):
                both(u, v, lambda b: b.sample(6))
                both(u, v, lambda b: b[:])


# -- many lanes, priorities, caches -------------------------------------------------------------

rows = st.lists(
    st.tuples(st.booleans(), st.lists(st.integers(0, 6), min_size=3, max_size=3)),
    min_size=1,
    max_size=40,
)


def vector(compress: Any) -> Any:
    return VectorReplayBuffer(21, 3, stack_num=3, ignore_obs_next=True, compress=compress)


def prio_vector(compress: Any) -> Any:
    return PrioritizedVectorReplayBuffer(
        21, 3, alpha=0.6, beta=0.4, stack_num=2, sample_avail=True, compress=compress
    )


def cached(compress: Any) -> Any:
    return CachedReplayBuffer(
        ReplayBuffer(20, stack_num=2, ignore_obs_next=True, compress=compress), 3, 6
    )


@settings(max_examples=20, deadline=None)
@given(steps=rows, face=st.sampled_from([vector, prio_vector, cached]), seed=st.integers(0, 99))
def test_lane_twins(steps: list[tuple[bool, list[int]]], face: Any, seed: int) -> None:
    plain, packed = twins(face)
    rng = np.random.default_rng(seed)
    for t, (noise, ends) in enumerate(steps):
        obs = np.stack([frame(3 * t + k, noise and k == 1, rng) for k in range(3)])
        batch = {
            "obs": obs,
            "obs_next": obs[:, ::-1].copy(),
            "act": np.arange(3) + t,
            "rew": np.full(3, float(t)),
            "terminated": np.array([e == 0 for e in ends]),
            "truncated": np.array([e == 1 for e in ends]),
        }
        a, b = plain.add(batch), packed.add(batch)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
        if hasattr(plain, "update_weight") and len(plain):
            (_, i), (_, j) = plain.sample(4), packed.sample(4)
            assert_same(i, j)
            weight = rng.uniform(0.1, 2.0, i.size)
            plain.update_weight(i, weight)
            packed.update_weight(j, weight)
    check_reads(plain, packed, lanes=True)


def test_hindsight_twins() -> None:
    def reward(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
        return -(achieved[..., 0, 0] != desired[..., 0, 0]).astype(np.float64)

    def make(compress: Any) -> Any:
        return HERVectorReplayBuffer(
            24, 2, compute_reward_fn=reward, horizon=6, future_k=2, compress=compress
        )

    plain, packed = twins(make, {"obs/observation": "lz4", "obs/achieved_goal": "lz4"})
    rng = np.random.default_rng(3)
    for t in range(40):
        obs = {
            "observation": np.stack([frame(t + k, k == 1 and t % 5 == 0, rng) for k in range(2)]),
            "achieved_goal": np.stack([frame(t, False, rng)] * 2),
            "desired_goal": np.stack([frame(7, False, rng)] * 2),
        }
        batch = Batch(
            obs=obs,
            obs_next=obs,
            act=np.zeros(2),
            rew=np.zeros(2),
            terminated=np.array([False, t % 6 == 5]),
            truncated=np.array([t % 6 == 5, False]),
        )
        plain.add(batch)
        packed.add(batch)
    tree = packed._storage.tree["obs"]
    assert isinstance(tree["observation"], CompressedColumn)
    assert isinstance(tree["desired_goal"], np.ndarray)
    for _ in range(4):
        (x, i), (y, j) = plain.sample(9), packed.sample(9)
        assert_same(i, j)
        assert_same(x, y)


def test_extend_update_reset_and_state() -> None:
    def make(compress: Any) -> ReplayBuffer:
        return ReplayBuffer(10, stack_num=3, ignore_obs_next=True, compress=compress)

    plain, packed = twins(make)
    rng = np.random.default_rng(5)
    for n in (4, 13, 7):  # 13 > capacity: only the last 10 are written
        data = {
            "obs": np.stack([frame(t, t % 4 == 1, rng) for t in range(n)]),
            "act": np.arange(n),
            "rew": np.ones(n),
            "terminated": np.arange(n) % 5 == 4,
            "truncated": np.zeros(n, dtype=bool),
        }
        for x, y in zip(plain.extend(data), packed.extend(data), strict=True):
            assert_same(x, y)
        check_reads(plain, packed)
    # The state (and a pickle) keeps the frames compressed, and loads back the same.
    state = packed.state_dict()
    assert isinstance(state["data"]["obs"], compressed.CompressedRows)
    reference = plain.state_dict()

    def plain_again() -> ReplayBuffer:
        buf = make(None)
        buf.load_state_dict(reference)
        return buf

    check_reads(plain_again(), pickle.loads(pickle.dumps(packed)))
    other = make("lz4")
    other.load_state_dict(state)
    check_reads(plain_again(), other)
    # A copied state (its arenas elsewhere in memory) decodes into an uncompressed buffer.
    decoded = make(None)
    decoded.load_state_dict(pickle.loads(pickle.dumps(state)))
    assert isinstance(decoded._storage.tree["obs"], np.ndarray)
    check_reads(plain_again(), decoded)
    # update() copies (decoded) rows in; reset clears.
    target = make("lz4")
    twin = make(None)
    assert_same(target.update(packed), twin.update(plain))
    check_reads(twin, target)
    plain.reset()
    packed.reset()
    assert not packed._storage.tree["obs"].index.any()
    for t in range(3):
        row = {
            "obs": frame(t, False, rng),
            "act": 0,
            "rew": 0.0,
            "terminated": False,
            "truncated": False,
        }
        plain.add(row)
        packed.add(row)
    check_reads(plain, packed)


def test_set_batch_and_from_state_encode_arrays() -> None:
    rng = np.random.default_rng(8)
    plain = ReplayBuffer(8, ignore_obs_next=True)
    for t in range(11):
        plain.add(
            {
                "obs": frame(t, t == 3, rng),
                "act": t,
                "rew": 1.0,
                "terminated": t == 5,
                "truncated": False,
            }
        )
    packed = ReplayBuffer(8, ignore_obs_next=True, compress={"obs": "lz4"})
    packed.load_state_dict(plain.state_dict())  # arrays in, encoded lane by lane
    check_reads(plain, packed)
    packed.set_batch(Batch(plain._storage.state_dict()))
    check_reads(plain, packed)


def test_memory_is_saved_and_noise_is_stored_raw() -> None:
    rng = np.random.default_rng(0)
    packed = ReplayBuffer(200, ignore_obs_next=True, compress="lz4")
    plain = ReplayBuffer(200, ignore_obs_next=True)

    def add_both(noise: bool) -> None:
        for t in range(200):
            row = {
                "obs": frame(t, noise, rng, (40, 36)),
                "act": 0,
                "rew": 0.0,
                "terminated": False,
                "truncated": False,
            }
            packed.add(row)
            plain.add(row)

    add_both(False)
    column = packed._storage.tree["obs"]
    assert column.nbytes < plain._storage.tree["obs"].nbytes / 4
    assert packed.nbytes < plain.nbytes
    add_both(True)  # noise: every frame raw, and still read back exactly
    assert (column.index[:, 1] == column.row_bytes).all()
    check_reads(plain, packed)


def test_compress_all_images_only() -> None:
    buf = ReplayBuffer(5, compress="lz4")
    buf.add(
        {
            "obs": np.zeros(SHAPE, np.uint8),
            "obs_next": np.zeros(SHAPE, np.float32),
            "act": 0,
            "rew": 0.0,
            "terminated": False,
            "truncated": False,
            "info": {"img": np.ones((2, 2), np.uint8), "flat": np.ones(4, np.uint8)},
        }
    )
    tree = buf._storage.tree
    assert isinstance(tree["obs"], CompressedColumn)
    assert isinstance(tree["obs_next"], np.ndarray)  # float32: not image-like
    assert isinstance(tree["info"]["img"], CompressedColumn)
    assert isinstance(tree["info"]["flat"], np.ndarray)  # one dimension per row
    assert buf.config.compress == "lz4"


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown codec 'zip'"):
        ReplayBuffer(5, compress="zip")
    with pytest.raises(ValueError, match="unknown codec"):
        ReplayBuffer(5, compress={"obs": "snappy"})
    with pytest.raises(TypeError, match="compress must be"):
        ReplayBuffer(5, compress=3)  # type: ignore[arg-type]
    buf = ReplayBuffer(5, compress={"info.text": "lz4"})
    with pytest.raises(TypeError, match=r"key 'info/text'.*not numbers"):
        buf.add(
            {
                "obs": 0,
                "act": 0,
                "rew": 0.0,
                "terminated": False,
                "truncated": False,
                "info": {"text": "hello"},
            }
        )
    assert len(buf) == 0 and not buf._storage.tree  # refused whole: nothing stored
    buf = ReplayBuffer(5, compress={"obs": "lz4"})
    buf.add(
        {
            "obs": np.zeros(SHAPE, np.uint8),
            "act": 0,
            "rew": 0.0,
            "terminated": False,
            "truncated": False,
        }
    )
    with pytest.raises(TypeError, match="compressed"):
        buf.set_array_at_key(np.zeros((5, *SHAPE), np.uint8), "obs")
    with pytest.raises(ValueError, match="shape"):
        buf.add(
            {
                "obs": np.zeros((3, 3), np.uint8),
                "act": 0,
                "rew": 0.0,
                "terminated": False,
                "truncated": False,
            }
        )
    assert len(buf) == 1


def test_compiled_path_takes_compressed_layouts(monkeypatch: pytest.MonkeyPatch) -> None:
    from replaybuf.buffer import layouts

    monkeypatch.setattr(layouts, "COMPILE_AFTER", 1)
    buf = ReplayBuffer(9, compress="lz4", ignore_obs_next=True)
    rng = np.random.default_rng(1)
    twin = ReplayBuffer(9, ignore_obs_next=True)
    for t in range(30):
        row = {
            "obs": frame(t, t % 7 == 0, rng),
            "act": t,
            "rew": 0.5,
            "terminated": t % 8 == 7,
            "truncated": False,
        }
        buf.add(row)
        twin.add(row)
    (layout,) = [v for v in buf._writer._one.values() if getattr(v, "ready", False)]
    assert layout.compressed == (buf._writer.storage.tree["obs"],)
    check_reads(twin, buf)


def test_compiled_path_encodes_nested_keys_and_vector_rows(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled commit encodes compressed values itself: a nested key, one row per lane
    (lanes in any order), noise stored raw, arenas grown (the planning path grows them when
    the commit finds no room) — the twins stay byte-identical, and the commit is taken."""
    from replaybuf.buffer import layouts

    monkeypatch.setattr(layouts, "COMPILE_AFTER", 1)
    plain = VectorReplayBuffer(24, 3, ignore_obs_next=True, stack_num=2)
    packed = VectorReplayBuffer(
        24, 3, ignore_obs_next=True, stack_num=2, compress={"obs/image": "lz4"}
    )
    rng = np.random.default_rng(5)
    orders = [np.array([0, 1, 2]), np.array([2, 0, 1]), np.array([1, 2])]
    for t in range(60):
        ids = orders[t % 3]
        rows = len(ids)
        image = np.stack([frame(t + 3 * k, (t + k) % 5 == 0, rng) for k in range(rows)])
        data = {
            "obs": {"image": image, "pos": np.arange(rows, dtype=np.float32) + t},
            "act": np.full(rows, t),
            "rew": np.full(rows, 0.25),
            "terminated": np.array([(t + k) % 9 == 8 for k in range(rows)]),
            "truncated": np.zeros(rows, dtype=bool),
        }
        plain.add(Batch(data), buffer_ids=ids)
        packed.add(Batch(data), buffer_ids=ids)
    ready = [v for v in packed._writer._rows.values() if getattr(v, "ready", False)]
    column = packed._writer.storage.tree["obs"]["image"]
    assert isinstance(column, CompressedColumn)
    assert any(layout.compressed == (column,) for layout in ready)
    assert column.gen > 60  # the commit bumped the readers' cache generation
    check_reads(plain, packed, lanes=True)


def test_a_write_whose_lanes_are_not_consecutive_is_refused_unchanged() -> None:
    buf = VectorReplayBuffer(12, 2, ignore_obs_next=True, compress="lz4")
    column = buf._storage.tree.get("obs")
    assert column is None  # made by the first add
    rng = np.random.default_rng(2)
    steps = {
        "obs": np.stack([frame(0, False, rng), frame(1, False, rng)]),
        "act": np.zeros(2),
        "rew": np.zeros(2),
        "terminated": np.zeros(2, bool),
        "truncated": np.zeros(2, bool),
    }
    buf.add(Batch(steps), buffer_ids=[0, 1])
    column = buf._storage.tree["obs"]
    index = column.index.copy()
    values = np.stack([frame(t, False, rng) for t in range(3)])
    with pytest.raises(ValueError, match="consecutive"):
        column.place(values, np.array([0, 1, 0]))
    np.testing.assert_array_equal(column.index, index)
    np.testing.assert_array_equal(buf.obs[[0, 6]], steps["obs"])
