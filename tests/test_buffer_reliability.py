"""Reliability: bad input is refused without side effects, and the edge cases behave.

The central check is *validate, then mutate*: for every kind of bad ``add``
the buffer afterwards is exactly as before. That is asserted three ways
against an untouched twin built by the same operations: a deep snapshot of
every column and of the lane state, the result of a subsequent identical
good add, and the samples drawn after it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from _state import assert_states_equal
from replaybuf import (
    Batch,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)

EPS = float(np.finfo(np.float32).eps)

# -- buffers and payloads ----------------------------------------------------------------------

FACTORIES: dict[str, Callable[[], Any]] = {
    "plain": lambda: ReplayBuffer(6, stack_num=2, random_seed=3),
    "vector": lambda: VectorReplayBuffer(9, 3, stack_num=2, random_seed=3),
    "prio": lambda: PrioritizedReplayBuffer(6, alpha=0.6, beta=0.4, stack_num=2, random_seed=3),
    "prio_vector": lambda: PrioritizedVectorReplayBuffer(
        9, 3, alpha=0.6, beta=0.4, stack_num=2, random_seed=3
    ),
}
KINDS = list(FACTORIES)


def is_vector(kind: str) -> bool:
    return kind.endswith("vector")


def payload(kind: str, t: int) -> tuple[dict[str, Any], list[int] | None]:
    """A valid add for ``kind`` (two rows, to lanes 2 and 0, for the vector kinds)."""
    if not is_vector(kind):
        return (
            {
                "obs": np.array([t, -t], dtype=np.float32),
                "act": t % 3,
                "rew": float(t),
                "terminated": t % 4 == 3,
                "truncated": False,
                "obs_next": np.array([t + 1, -t - 1], dtype=np.float32),
                "info": {"t": t},
            },
            None,
        )
    ts = np.array([t, t + 100])
    return (
        {
            "obs": np.stack([ts, -ts], axis=1).astype(np.float32),
            "act": ts % 3,
            "rew": ts.astype(np.float64),
            "terminated": ts % 4 == 3,
            "truncated": np.zeros(2, dtype=bool),
            "obs_next": np.stack([ts + 1, -ts - 1], axis=1).astype(np.float32),
            "info": {"t": ts},
        },
        [2, 0],
    )


def make(kind: str) -> Any:
    """A buffer of ``kind`` after a fixed history (overflowing, with priorities updated)."""
    buf = FACTORIES[kind]()
    for t in range(8):
        data, ids = payload(kind, t)
        buf.add(Batch(**data), buffer_ids=ids)
    if kind.startswith("prio"):
        stored = buf.sample_indices(0)
        buf.update_weight(stored[:3], np.array([0.5, 3.0, 1.5]))
    return buf


def snapshot(buf: Any) -> dict[str, Any]:
    """The whole state: every column and row, lane state, generators, priorities."""
    return {"len": len(buf), **buf.state_dict()}


def assert_snapshots_equal(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert_states_equal(a, b)


def assert_batches_equal(a: Batch, b: Batch) -> None:
    assert sorted(a.keys()) == sorted(b.keys())
    for key in a.keys():
        if isinstance(a[key], Batch):
            assert_batches_equal(a[key], b[key])
        else:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def assert_like_twin(
    buf: Any, twin: Any, kind: str, good: tuple[dict[str, Any], Any] | None = None
) -> None:
    """``buf`` is indistinguishable from ``twin``: now, after the same good add, and in sampling."""
    assert_snapshots_equal(snapshot(buf), snapshot(twin))
    data, ids = payload(kind, 50) if good is None else good
    results = buf.add(Batch(**data), buffer_ids=ids)
    expected = twin.add(Batch(**data), buffer_ids=ids)
    for got, want in zip(results, expected, strict=True):
        np.testing.assert_array_equal(got, want)
    assert_batches_equal(buf[:], twin[:])
    np.testing.assert_array_equal(buf.sample_indices(8), twin.sample_indices(8))
    batch, idx = buf.sample(5)
    twin_batch, twin_idx = twin.sample(5)
    np.testing.assert_array_equal(idx, twin_idx)
    assert_batches_equal(batch, twin_batch)


# -- validate, then mutate ---------------------------------------------------------------------


def _missing(key: str) -> Callable[[dict[str, Any], str], None]:
    def edit(data: dict[str, Any], kind: str) -> None:
        del data[key]

    return edit


def _set(key: str, plain: Any, vector: Any) -> Callable[[dict[str, Any], str], None]:
    def edit(data: dict[str, Any], kind: str) -> None:
        data[key] = vector if is_vector(kind) else plain

    return edit


def _new_columns_then_bad(data: dict[str, Any], kind: str) -> None:
    # New columns (info/new, policy/logits) come before the bad value: none may be allocated.
    rows = (2,) if is_vector(kind) else ()
    data["info"] = {"t": data["info"]["t"], "new": np.ones(rows), "bad": b"bytes"}
    data["policy"] = {"logits": np.zeros((*rows, 3))}


def _new_policy_then_bad_act(data: dict[str, Any], kind: str) -> None:
    rows = (2,) if is_vector(kind) else ()
    data["policy"] = {"logits": np.zeros((*rows, 3))}
    data["act"] = np.full(rows, 0.5)


OBJ = np.empty(2, dtype=object)
OBJ[:] = [object(), object()]
OBJ2 = np.empty((2, 2), dtype=object)
OBJ2[:] = [[object(), object()], [object(), object()]]

BAD_EDITS: dict[str, tuple[Callable[[dict[str, Any], str], None], Any, str]] = {
    "missing obs": (_missing("obs"), ValueError, "obs"),
    "missing act": (_missing("act"), ValueError, "act"),
    "missing rew": (_missing("rew"), ValueError, "rew"),
    "missing terminated": (_missing("terminated"), ValueError, "terminated"),
    "missing truncated": (_missing("truncated"), ValueError, "truncated"),
    "obs shape": (
        _set("obs", np.zeros(3, np.float32), np.zeros((2, 3), np.float32)),
        ValueError,
        "obs",
    ),
    "obs rank": (
        _set("obs", np.zeros((2, 1), np.float32), np.zeros((2, 2, 1), np.float32)),
        ValueError,
        "obs",
    ),
    "obs_next shape": (
        _set("obs_next", np.zeros(1, np.float32), np.zeros((2, 1), np.float32)),
        ValueError,
        "obs_next",
    ),
    "float act into int column": (_set("act", 1.5, np.array([1.5, 2.5])), TypeError, "act"),
    "object obs into float column": (_set("obs", OBJ, OBJ2), TypeError, "obs"),
    "object act into int column": (
        _set("act", np.array(object()), OBJ),
        TypeError,
        "act",
    ),
    "complex obs into float column": (
        _set("obs", np.zeros(2, complex), np.zeros((2, 2), complex)),
        TypeError,
        "obs",
    ),
    "string rew": (_set("rew", "a", np.array(["a", "b"])), TypeError, "rew"),
    "terminated string": (
        _set("terminated", "yes", np.array(["yes", "no"])),
        (TypeError, ValueError),
        "terminated",
    ),
    "terminated float": (
        _set("terminated", 0.5, np.array([0.5, 0.0])),
        (TypeError, ValueError),
        "terminated",
    ),
    "terminated None": (
        _set("terminated", None, np.array([None, None])),
        (TypeError, ValueError),
        "terminated",
    ),
    "truncated shape": (
        _set("truncated", np.array([True, False]), np.zeros(3, dtype=bool)),
        ValueError,
        "truncated",
    ),
    "ragged obs": (
        _set("obs", [[1.0, 2.0], [3.0]], [[[1.0, 2.0], [3.0]], [[1.0, 2.0], [3.0, 4.0]]]),
        (TypeError, ValueError),  # kept as objects, which a float column cannot take
        "obs",
    ),
    "nested info object": (_new_columns_then_bad, TypeError, "info"),
    "new policy then float act": (_new_policy_then_bad_act, TypeError, "act"),
    "obs is nested but stored flat": (
        _set("obs", {"a": np.zeros(2)}, {"a": np.zeros((2, 2))}),
        TypeError,
        "obs",
    ),
    "info is flat but stored nested": (_set("info", 1, np.ones(2)), TypeError, "info"),
}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("case", list(BAD_EDITS))
def test_bad_add_changes_nothing(kind: str, case: str) -> None:
    edit, exc, needle = BAD_EDITS[case]
    buf, twin = make(kind), make(kind)
    data, ids = payload(kind, 20)
    edit(data, kind)
    with pytest.raises(exc) as info:
        buf.add(data, buffer_ids=ids)
    assert needle in str(info.value)
    assert_like_twin(buf, twin, kind)


BAD_IDS_PLAIN: list[tuple[Any, Any]] = [
    ([1], IndexError),  # out of range
    ([0, 0], ValueError),
    ([-1], IndexError),
    ([0.0], (ValueError, TypeError)),
    ([], ValueError),
    ([[0]], ValueError),
]
BAD_IDS_VECTOR: list[tuple[Any, Any]] = [
    ([3, 0], IndexError),  # out of range
    ([-1, 0], IndexError),  # negative
    ([1, 1], ValueError),  # duplicate
    ([0, 1, 2], IndexError),  # length mismatch with the batch (the spec: IndexError)
    ([0], IndexError),
    ([0.5, 1.0], (ValueError, TypeError)),
    ([], ValueError),
    ([[2, 0]], ValueError),
]


@pytest.mark.parametrize("kind", ["plain", "prio"])
@pytest.mark.parametrize(("ids", "exc"), BAD_IDS_PLAIN)
def test_bad_buffer_ids_on_a_plain_buffer(kind: str, ids: Any, exc: Any) -> None:
    buf, twin = make(kind), make(kind)
    data, _ = payload(kind, 20)
    rows = {k: np.asarray(v)[None] for k, v in data.items() if k != "info"}
    with pytest.raises(exc):
        buf.add(rows, buffer_ids=ids)
    with pytest.raises(exc):
        buf.add(data, buffer_ids=ids)
    assert_like_twin(buf, twin, kind)


@pytest.mark.parametrize("kind", ["vector", "prio_vector"])
@pytest.mark.parametrize(("ids", "exc"), BAD_IDS_VECTOR)
def test_bad_buffer_ids_on_a_vector_buffer(kind: str, ids: Any, exc: Any) -> None:
    buf, twin = make(kind), make(kind)
    data, _ = payload(kind, 20)
    with pytest.raises(exc):
        buf.add(data, buffer_ids=ids)
    assert_like_twin(buf, twin, kind)


def test_spec_length_mismatch_is_an_index_error() -> None:
    """Section 11.1: two transitions with four buffer_ids."""
    buf = VectorReplayBuffer(total_size=100, buffer_num=4)
    wrong = Batch(
        obs=np.random.randn(2, 2),
        act=np.array([0, 1]),
        rew=np.array([1.0, 2.0]),
        terminated=np.array([False, False]),
        truncated=np.array([False, False]),
        obs_next=np.random.randn(2, 2),
        info=np.array([{}, {}], dtype=object),
    )
    with pytest.raises(IndexError):
        buf.add(wrong, buffer_ids=[0, 1, 2, 3])
    assert len(buf) == 0
    assert buf.state_dict()["lanes"]["cursor"].tolist() == [0, 0, 0, 0]


@pytest.mark.parametrize("kind", ["plain", "prio"])
def test_buffer_ids_zero_needs_a_leading_dimension_of_one(kind: str) -> None:
    buf, twin = make(kind), make(kind)
    data, _ = payload(kind, 20)
    two = {k: np.stack([np.asarray(v)] * 2) for k, v in data.items() if k != "info"}
    with pytest.raises((ValueError, IndexError)):
        buf.add(two, buffer_ids=[0])
    assert_like_twin(buf, twin, kind)


def _small_int_payload(kind: str, t: int) -> tuple[dict[str, Any], Any]:
    data, ids = payload(kind, t)
    data["act"] = np.asarray(data["act"]).astype(np.uint8)
    data["info"] = {"t": np.asarray(data["info"]["t"]).astype(np.int8)}
    return data, ids


def _small_int_buffer(kind: str) -> Any:
    buf = FACTORIES[kind]()
    for t in range(8):  # overflows: the next add overwrites a stored transition
        data, ids = _small_int_payload(kind, t)
        buf.add(data, buffer_ids=ids)
    assert buf.act.dtype == np.uint8 and buf.info.t.dtype == np.int8
    return buf


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("act", 300),
        ("act", -1),
        ("act", 2**40),
        ("act", np.int64(300)),
        ("act", np.array(256)),
        ("info", {"t": 200}),
        ("info", {"t": np.int64(-129)}),
    ],
    ids=repr,
)
def test_integer_that_does_not_fit_its_column_is_refused(kind: str, key: str, value: Any) -> None:
    """A value outside the column's integer range is an error, never a partial or wrapped write."""
    buf, twin = _small_int_buffer(kind), _small_int_buffer(kind)
    data, ids = _small_int_payload(kind, 20)
    if is_vector(kind):
        if isinstance(value, dict):
            value = {"t": [value["t"], 1]}
        else:
            value = [value, 1] if not isinstance(value, np.ndarray) else np.array([value, 1])
    data[key] = value
    with pytest.raises((ValueError, TypeError, OverflowError)):
        buf.add(data, buffer_ids=ids)
    assert_like_twin(buf, twin, kind, good=_small_int_payload(kind, 50))


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("bad", [None, 42, "obs", [1, 2], (1,), np.zeros(3)], ids=repr)
def test_add_refuses_what_is_not_a_batch_or_dict(kind: str, bad: Any) -> None:
    buf, twin = make(kind), make(kind)
    with pytest.raises(TypeError):
        buf.add(bad)
    assert_like_twin(buf, twin, kind)


@pytest.mark.parametrize("kind", KINDS)
def test_list_of_a_good_dict_is_refused(kind: str) -> None:
    buf, twin = make(kind), make(kind)
    data, ids = payload(kind, 20)
    with pytest.raises(TypeError):
        buf.add([data], buffer_ids=ids)
    assert_like_twin(buf, twin, kind)


def test_failed_add_into_an_empty_buffer_allocates_nothing() -> None:
    buf = ReplayBuffer(4)
    with pytest.raises(TypeError):
        buf.add(dict(obs=np.zeros(2), act=0, rew="x", terminated=False, truncated=False))
    assert len(buf) == 0
    assert buf.columns() == []
    # A later good add allocates from its own dtypes, not from the refused one.
    buf.add(dict(obs=np.zeros(2, np.uint8), act=1, rew=1.0, terminated=False, truncated=False))
    assert buf.obs.dtype == np.uint8 and buf.rew.dtype.kind == "f"


# -- constructors ------------------------------------------------------------------------------

CTOR_CASES: list[tuple[Callable[[], Any], str]] = [
    (lambda: ReplayBuffer(-1), "size"),  # ReplayBuffer(0) exists, as in the reference
    (lambda: ReplayBuffer(2.5), "size"),  # type: ignore[arg-type]
    (lambda: ReplayBuffer(True), "size"),
    (lambda: ReplayBuffer("3"), "size"),  # type: ignore[arg-type]
    (lambda: ReplayBuffer(None), "size"),  # type: ignore[arg-type]
    (lambda: ReplayBuffer(5, stack_num=0), "stack_num"),
    (lambda: ReplayBuffer(5, stack_num=-2), "stack_num"),
    (lambda: ReplayBuffer(5, stack_num=1.5), "stack_num"),  # type: ignore[arg-type]
    (lambda: ReplayBuffer(5, ignore_obs_next=1), "ignore_obs_next"),  # type: ignore[arg-type]
    (lambda: ReplayBuffer(5, ignore_obs_next="no"), "ignore_obs_next"),  # type: ignore[arg-type]
    (lambda: ReplayBuffer(5, save_only_last_obs=None), "save_only_last_obs"),  # type: ignore[arg-type]
    (lambda: ReplayBuffer(5, sample_avail=1), "sample_avail"),  # type: ignore[arg-type]
    (lambda: ReplayBuffer(5, random_seed=-1), "random_seed"),
    (lambda: ReplayBuffer(5, random_seed=1.5), "random_seed"),  # type: ignore[arg-type]
    (lambda: ReplayBuffer(5, sizee=3), "sizee"),  # type: ignore[call-arg]
    (lambda: VectorReplayBuffer(0, 2), "total_size"),
    (lambda: VectorReplayBuffer(10, 0), "buffer_num"),
    (lambda: VectorReplayBuffer(10, -1), "buffer_num"),
    (lambda: VectorReplayBuffer(10, 2.0), "buffer_num"),  # type: ignore[arg-type]
    (lambda: VectorReplayBuffer(10, 2, stack_num=0), "stack_num"),
    (lambda: VectorReplayBuffer(10, 2, sample_avail="yes"), "sample_avail"),
    (lambda: VectorReplayBuffer(10, 2, buffer_size=3), "buffer_size"),
    (lambda: PrioritizedReplayBuffer(5, alpha=0, beta=0.4), "alpha"),
    (lambda: PrioritizedReplayBuffer(5, alpha=-0.5, beta=0.4), "alpha"),
    (lambda: PrioritizedReplayBuffer(5, alpha=float("nan"), beta=0.4), "alpha"),
    (lambda: PrioritizedReplayBuffer(5, alpha=0.6, beta=-0.1), "beta"),
    (lambda: PrioritizedReplayBuffer(5, alpha=0.6, beta=float("inf")), "beta"),
    (lambda: PrioritizedReplayBuffer(5, alpha="0.6", beta=0.4), "alpha"),  # type: ignore[arg-type]
    (lambda: PrioritizedReplayBuffer(5, alpha=0.6, beta=0.4, weight_norm=1), "weight_norm"),  # type: ignore[arg-type]
    (lambda: PrioritizedReplayBuffer(0, alpha=0.6, beta=0.4), "size"),
    (lambda: PrioritizedReplayBuffer(5, alpha=0.6, beta=0.4, stack_num=0), "stack_num"),
    (lambda: PrioritizedReplayBuffer(5, alpha=0.6, beta=0.4, eps=1.0), "eps"),  # type: ignore[call-arg]
    (lambda: PrioritizedVectorReplayBuffer(0, 2, alpha=0.6, beta=0.4), "total_size"),
    (lambda: PrioritizedVectorReplayBuffer(10, 0, alpha=0.6, beta=0.4), "buffer_num"),
    (lambda: PrioritizedVectorReplayBuffer(10, 2, alpha=0.0, beta=0.4), "alpha"),
    (lambda: PrioritizedVectorReplayBuffer(10, 2, alpha=0.6, beta=-1.0), "beta"),
    (lambda: PrioritizedVectorReplayBuffer(10, 2, 0.6, 0.4, weight_norm="x"), "weight_norm"),  # type: ignore[arg-type]
    (lambda: PrioritizedVectorReplayBuffer(10, 2, 0.6, 0.4, ignore_obs_next=0), "ignore_obs_next"),  # type: ignore[arg-type]
    (lambda: PrioritizedVectorReplayBuffer(10, 2, 0.6, 0.4, colour=1), "colour"),  # type: ignore[call-arg]
]


@pytest.mark.parametrize(("make_buffer", "name"), CTOR_CASES)
def test_bad_constructor_arguments_are_named(make_buffer: Callable[[], Any], name: str) -> None:
    with pytest.raises((ValueError, TypeError)) as info:
        make_buffer()
    assert name in str(info.value)


def test_good_constructor_arguments_are_accepted() -> None:
    assert (
        ReplayBuffer(np.int64(3), stack_num=np.int32(2), sample_avail=np.bool_(True)).maxsize == 3
    )
    assert VectorReplayBuffer(10, 3).maxsize == 12  # rounded up to a multiple of buffer_num
    buf = PrioritizedReplayBuffer(4, alpha=1, beta=0)
    assert buf.options["alpha"] == 1.0 and buf.options["beta"] == 0.0
    with pytest.raises(ValueError, match="beta"):
        buf.set_beta(-0.5)
    assert buf.options["beta"] == 0.0
    buf.set_beta(0.6)
    assert buf.options["beta"] == 0.6


# -- keys that appear mid-stream ---------------------------------------------------------------


def test_info_key_appearing_mid_stream_reads_zeros_elsewhere() -> None:
    buf = ReplayBuffer(5)
    for t in range(8):
        info = {"seen": t} if t in (2, 6) else {}
        buf.add(dict(obs=t, act=0, rew=0.0, terminated=False, truncated=False, info=info))
    # Stored in insertion order: steps 3..7. Step 2 (with the key) was overwritten by step 7.
    assert buf[:].obs.tolist() == [3, 4, 5, 6, 7]
    assert buf[:].info.seen.tolist() == [0, 0, 0, 6, 0]
    # Every slot was written after allocation or is zero: nothing stale (step 2's 2 is gone).
    assert 2 not in buf.info.seen.tolist()


def test_info_key_appearing_mid_stream_in_a_vector_buffer() -> None:
    buf = VectorReplayBuffer(6, 2)
    for t in range(5):
        info = {"x": np.array([t + 1.5, t + 2.5])} if t == 1 else {}
        buf.add(
            dict(
                obs=np.array([t, t]),
                act=np.zeros(2, dtype=np.int64),
                rew=np.zeros(2),
                terminated=np.zeros(2, dtype=bool),
                truncated=np.zeros(2, dtype=bool),
                info=info,
            )
        )
    # Each lane holds steps 2, 3, 4: the step that carried x was overwritten by step 4.
    assert buf[:].obs.tolist() == [2, 3, 4, 2, 3, 4]
    assert buf[:].info.x.tolist() == [0.0] * 6
    buf.add(
        dict(
            obs=np.array([9]),
            act=np.zeros(1, dtype=np.int64),
            rew=np.zeros(1),
            terminated=np.zeros(1, dtype=bool),
            truncated=np.zeros(1, dtype=bool),
            info={"x": np.array([7.0])},
        ),
        buffer_ids=[1],
    )
    assert buf[:].info.x.tolist() == [0.0, 0.0, 0.0, 0.0, 0.0, 7.0]


def test_nested_key_appearing_mid_stream_in_obs_dict() -> None:
    buf = ReplayBuffer(4)
    buf.add(dict(obs={"a": np.ones(2)}, act=0, rew=0.0, terminated=False, truncated=False))
    buf.add(dict(obs={"a": np.ones(2), "b": 5}, act=0, rew=0.0, terminated=False, truncated=False))
    buf.add(dict(obs={"a": np.ones(2)}, act=0, rew=0.0, terminated=False, truncated=False))
    assert buf[:].obs.b.tolist() == [0, 5, 0]


# -- dtypes, dicts, buffer_ids=[0] -------------------------------------------------------------


@pytest.mark.parametrize("stack_num", [1, 4])
@pytest.mark.parametrize("dtype", [np.uint8, np.float32, np.int16, np.float16])
def test_dtypes_are_kept(stack_num: int, dtype: Any) -> None:
    buf = VectorReplayBuffer(8, 2, stack_num=stack_num, ignore_obs_next=stack_num > 1)
    for t in range(5):
        frames = np.full((2, 3, 3), t, dtype=dtype)
        buf.add(
            Batch(
                obs=frames,
                act=np.zeros(2, dtype=np.int64),
                rew=np.zeros(2, dtype=np.float32),
                terminated=np.zeros(2, dtype=bool),
                truncated=np.zeros(2, dtype=bool),
                obs_next=frames + 1,
            )
        )
    assert buf.obs.dtype == dtype
    batch, _ = buf.sample(4)
    assert batch.obs.dtype == dtype and batch.obs_next.dtype == dtype
    assert batch.obs.shape == ((4, stack_num, 3, 3) if stack_num > 1 else (4, 3, 3))
    assert buf.get(np.array([0, 1]), "obs").dtype == dtype
    assert buf[:].obs.dtype == dtype
    assert buf.terminated.dtype == bool and buf.done.dtype == bool


def test_strings_longer_than_the_first_are_kept_whole() -> None:
    """The reference keeps every string; a fixed-width column must not cut later ones."""
    buf = ReplayBuffer(4)
    for name in ("abc", "abcdef", "a"):
        buf.add(dict(obs=0, act=0, rew=0.0, terminated=False, truncated=False, info={"name": name}))
    assert buf[:].info.name.tolist() == ["abc", "abcdef", "a"]
    vec = VectorReplayBuffer(4, 2)
    for names in (["ab", "cd"], ["abcdef", "c"]):
        vec.add(
            dict(
                obs=np.zeros(2),
                act=np.zeros(2, dtype=np.int64),
                rew=np.zeros(2),
                terminated=np.zeros(2, dtype=bool),
                truncated=np.zeros(2, dtype=bool),
                info={"name": np.array(names)},
            )
        )
    assert vec[:].info.name.tolist() == ["ab", "abcdef", "cd", "c"]


def test_zero_d_object_array_is_stored_as_its_element() -> None:
    """A 0-d array is one value, for object columns as for numeric ones."""
    buf = ReplayBuffer(3)
    for t in range(2):
        buf.add(
            dict(
                obs=t,
                act=0,
                rew=0.0,
                terminated=False,
                truncated=False,
                info={"tag": np.array(f"s{t}", dtype=object)},
            )
        )
    assert buf[:].info.tag.tolist() == ["s0", "s1"]
    assert all(type(v) is str for v in buf[:].info.tag)


@pytest.mark.parametrize("kind", KINDS)
def test_plain_dicts_work_wherever_batches_do(kind: str) -> None:
    a, b = FACTORIES[kind](), FACTORIES[kind]()
    for t in range(8):
        data, ids = payload(kind, t)
        ra = a.add(data, buffer_ids=ids)
        rb = b.add(Batch(**data), buffer_ids=ids)
        for x, y in zip(ra, rb, strict=True):
            np.testing.assert_array_equal(x, y)
    assert_batches_equal(a[:], b[:])
    assert a[:].info.t.tolist() == b[:].info.t.tolist()


def test_set_batch_accepts_a_plain_dict() -> None:
    buf = make("plain")
    buf.set_batch(
        {
            "obs": np.zeros((6, 2), np.float32),
            "act": np.arange(6),
            "rew": np.ones(6),
            "terminated": np.zeros(6, bool),
            "truncated": np.zeros(6, bool),
            "done": np.zeros(6, bool),
        }
    )
    assert buf.act.tolist() == list(range(6))


@pytest.mark.parametrize("kind", ["plain", "prio"])
def test_buffer_ids_zero_with_leading_dimension_one(kind: str) -> None:
    a, b = FACTORIES[kind](), FACTORIES[kind]()
    for t in range(8):
        data, _ = payload(kind, t)
        rows = {k: np.asarray(v)[None] for k, v in data.items() if k != "info"}
        rows["info"] = {"t": np.array([t])}
        ra = a.add(Batch(**rows), buffer_ids=[0])
        rb = b.add(Batch(**data))
        for x, y in zip(ra, rb, strict=True):
            np.testing.assert_array_equal(x, y)
            assert x.shape == (1,)
    assert_batches_equal(a[:], b[:])
    assert a.obs.shape == (6, 2)
    # numpy ids work too
    a.add(Batch(**rows), buffer_ids=np.array([0]))
    assert len(a) == 6


def test_one_lane_vector_buffer_defaults_buffer_ids_to_lane_zero() -> None:
    """VectorReplayBuffer(n, 1).add(batch) means buffer_ids=[0], as for any buffer_num."""
    buf = VectorReplayBuffer(3, 1)
    result = buf.add(
        Batch(
            obs=np.array([[1.0, 2.0]]),
            act=np.array([0]),
            rew=np.array([1.0]),
            terminated=np.array([False]),
            truncated=np.array([False]),
        )
    )
    assert [r.tolist() for r in result] == [[0], [0.0], [0], [0]]
    assert buf[:].obs.tolist() == [[1.0, 2.0]]
    prio = PrioritizedVectorReplayBuffer(3, 1, alpha=0.5, beta=0.5)
    prio.add(
        dict(
            obs=np.array([[1.0]]),
            act=np.array([0]),
            rew=np.array([1.0]),
            terminated=np.array([True]),
            truncated=np.array([False]),
        )
    )
    assert prio[:].obs.tolist() == [[1.0]]


# -- update_weight -----------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["prio", "prio_vector"])
@pytest.mark.parametrize(
    "case",
    [
        "nan",
        "inf",
        "short",
        "long",
        "past end",
        "negative",
        "unstored",
        "float index",
        "2-d rows",
        "2-d nan",
    ],
)
def test_bad_update_weight_changes_no_priority(kind: str, case: str) -> None:
    buf, twin = make(kind), make(kind)
    if kind == "prio":
        buf.reset()  # a non-full plain buffer, so that there are unstored slots
        twin.reset()
        for t in range(3):
            for b in (buf, twin):
                data, _ = payload(kind, t)
                b.add(data)
    stored = buf.sample_indices(0)
    unstored = np.setdiff1d(np.arange(buf.maxsize), stored)
    assert unstored.size
    idx, w = stored[:2], np.array([2.0, 3.0])
    if case == "nan":
        w = np.array([2.0, np.nan])
    elif case == "inf":
        w = np.array([np.inf, 1.0])
    elif case == "short":
        w = np.array([2.0])
    elif case == "long":
        w = np.array([2.0, 3.0, 4.0])
    elif case == "past end":
        idx = np.array([stored[0], buf.maxsize])
    elif case == "negative":
        idx = np.array([stored[0], -buf.maxsize - 1])
    elif case == "unstored":
        idx = np.array([stored[0], unstored[0]])
    elif case == "float index":
        idx = idx.astype(float)
    elif case == "2-d rows":  # sequence TD errors: one row per index
        w = np.array([[2.0, 3.0], [4.0, 5.0], [6.0, 7.0]])
    elif case == "2-d nan":
        w = np.array([[2.0, np.nan], [4.0, 5.0]])
    with pytest.raises((ValueError, IndexError, TypeError)):
        buf.update_weight(idx, w)
    assert_snapshots_equal(snapshot(buf), snapshot(twin))
    # The maximum priority did not move either: the next transition gets the twin's.
    data, ids = payload(kind, 60)
    slot = buf.add(data, buffer_ids=ids)[0]
    twin.add(data, buffer_ids=ids)
    np.testing.assert_array_equal(buf.weight[slot], twin.weight[slot])
    assert_like_twin(buf, twin, kind)


def test_update_weight_accepts_lists() -> None:
    buf = make("prio")
    buf.update_weight([0, 1], [4.0, -4.0])
    np.testing.assert_allclose(buf.weight[np.array([0, 1])], (4.0 + EPS) ** 0.6)


# -- indexing ----------------------------------------------------------------------------------


def test_indexing_past_the_stored_transitions() -> None:
    buf = ReplayBuffer(10)
    for t in range(4):
        buf.add(dict(obs=t, act=0, rew=0.0, terminated=False, truncated=False))
    assert int(buf[3].obs) == 3 and int(buf[-1].obs) == 3 and int(buf[-4].obs) == 0
    for bad in (4, 9, 10, -5):
        with pytest.raises(IndexError):
            buf[bad]
    with pytest.raises(IndexError):
        buf[np.array([0, 4])]
    with pytest.raises(IndexError):
        buf.get(4, "obs")
    assert buf[:].obs.tolist() == [0, 1, 2, 3]


def test_vector_buffer_index_of_an_unstored_slot() -> None:
    buf = VectorReplayBuffer(8, 2)
    for _ in range(2):
        buf.add(
            dict(
                obs=np.array([1, 2]),
                act=np.zeros(2, dtype=np.int64),
                rew=np.zeros(2),
                terminated=np.zeros(2, dtype=bool),
                truncated=np.zeros(2, dtype=bool),
            ),
            buffer_ids=[0, 1],
        )
    assert buf[np.array([0, 1, 4, 5])].obs.tolist() == [1, 1, 2, 2]
    for bad in (2, 3, 6, 7, 8):
        with pytest.raises(IndexError):
            buf[bad]
    with pytest.raises(IndexError):
        buf[np.array([0, 6])]
    with pytest.raises(IndexError):
        buf.get(np.array([3]), "obs")


# -- get_buffer_indices ------------------------------------------------------------------------


def _lane_steps(buf: Any, lane: int, n: int, done_at: tuple[int, ...] = ()) -> None:
    for i in range(n):
        buf.add(
            Batch(
                obs=np.array([[i]]),
                act=np.array([0]),
                rew=np.array([1.0]),
                terminated=np.array([i in done_at]),
                truncated=np.array([False]),
            ),
            buffer_ids=[lane],
        )


def test_get_buffer_indices_wraps_around_within_a_lane() -> None:
    buf = VectorReplayBuffer(total_size=20, buffer_num=2)
    _lane_steps(buf, 0, 12, done_at=(11,))
    _lane_steps(buf, 1, 4)
    assert buf.get_buffer_indices(start=8, stop=2).tolist() == [8, 9, 0, 1]
    assert buf.get_buffer_indices(start=2, stop=5).tolist() == [2, 3, 4]
    assert buf.get_buffer_indices(start=10, stop=14).tolist() == [10, 11, 12, 13]
    plain = ReplayBuffer(5)
    for i in range(7):
        plain.add(dict(obs=i, act=0, rew=0.0, terminated=False, truncated=False))
    assert plain.get_buffer_indices(3, 2).tolist() == [3, 4, 0, 1]


def test_get_buffer_indices_refuses_ranges_across_lanes() -> None:
    buf = VectorReplayBuffer(total_size=20, buffer_num=2)
    _lane_steps(buf, 0, 10)
    _lane_steps(buf, 1, 10)
    with pytest.raises(ValueError):
        buf.get_buffer_indices(start=8, stop=12)
    with pytest.raises(ValueError):
        buf.get_buffer_indices(start=12, stop=5)


def test_get_buffer_indices_refuses_ranges_with_an_episode_end_inside() -> None:
    buf = ReplayBuffer(10)
    for i in range(10):
        buf.add(dict(obs=i, act=0, rew=0.0, terminated=i == 4, truncated=False))
    assert buf.get_buffer_indices(2, 5).tolist() == [2, 3, 4]  # ends on the episode end: fine
    assert buf.get_buffer_indices(5, 10).tolist() == [5, 6, 7, 8, 9]
    with pytest.raises(ValueError):
        buf.get_buffer_indices(2, 8)


def test_get_buffer_indices_refuses_unstored_slots() -> None:
    buf = ReplayBuffer(10)
    for i in range(5):
        buf.add(dict(obs=i, act=0, rew=0.0, terminated=False, truncated=False))
    with pytest.raises(ValueError):
        buf.get_buffer_indices(3, 8)
    with pytest.raises(ValueError):
        buf.get_buffer_indices(4, 2)  # wraps through slots 5..9, which hold nothing
    with pytest.raises(ValueError):
        buf.get_buffer_indices(0, 11)
    vec = VectorReplayBuffer(20, 2)
    _lane_steps(vec, 1, 3)
    with pytest.raises(ValueError):
        vec.get_buffer_indices(0, 2)  # lane 0 is empty
    assert vec.get_buffer_indices(10, 13).tolist() == [10, 11, 12]


# -- reset, update, set_batch, from_data -------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_reset_then_add(kind: str) -> None:
    buf = make(kind)
    buf.reset()
    assert len(buf) == 0
    assert buf.sample_indices(0).size == 0 and buf.sample_indices(4).size == 0
    assert buf.unfinished_index().size == 0
    data, ids = payload(kind, 1)
    idx, ep_rew, ep_len, ep_start = buf.add(data, buffer_ids=ids)
    expect = [0] if not is_vector(kind) else [6, 0]
    assert idx.tolist() == expect and ep_start.tolist() == expect
    assert len(buf) == len(expect)
    # info is stacked with obs (stack_num=2); a transition's own value is the last frame
    assert buf[:].info.t[:, -1].tolist() == ([1] if not is_vector(kind) else [101, 1])
    # Stale rows are not visible through navigation or stacks.
    assert buf.prev(idx).tolist() == expect and buf.next(idx).tolist() == expect
    stack = buf.get(idx, "obs")
    np.testing.assert_array_equal(stack[:, 0], stack[:, 1])
    if kind.startswith("prio"):
        assert set(buf.sample_indices(50).tolist()) == set(expect)
        others = np.setdiff1d(np.arange(buf.maxsize), idx)
        assert (buf.weight[others] == 0).all()
    # The episode statistics were reset: a terminating step reports only the new episode.
    done = dict(data)
    done["terminated"] = np.ones(2, bool) if is_vector(kind) else True
    _, ep_rew, ep_len, _ = buf.add(done, buffer_ids=ids)
    assert ep_len.tolist() == [2] * len(expect)
    rew = np.atleast_1d(data["rew"])
    assert ep_rew.tolist() == (2 * rew).tolist()


@pytest.mark.parametrize("lanes", [1, 2])
def test_reset_keep_statistics_keeps_the_running_return(lanes: int) -> None:
    buf = ReplayBuffer(5) if lanes == 1 else VectorReplayBuffer(10, 2)

    def step(rew: float, done: bool) -> tuple[np.ndarray, ...]:
        return buf.add(
            dict(
                obs=np.zeros(lanes),
                act=np.zeros(lanes, dtype=np.int64),
                rew=np.full(lanes, rew),
                terminated=np.full(lanes, done),
                truncated=np.zeros(lanes, dtype=bool),
            ),
            buffer_ids=list(range(lanes)),
        )

    for _ in range(3):
        step(1.0, False)
    buf.reset(keep_statistics=True)
    assert len(buf) == 0
    _, ep_rew, ep_len, _ = step(2.0, True)
    assert ep_rew.tolist() == [5.0] * lanes and ep_len.tolist() == [4] * lanes
    for _ in range(3):
        step(1.0, False)
    buf.reset()
    _, ep_rew, ep_len, _ = step(2.0, True)
    assert ep_rew.tolist() == [2.0] * lanes and ep_len.tolist() == [1] * lanes


def test_update_appends_in_insertion_order() -> None:
    src = ReplayBuffer(4)
    for t in range(6):  # wraps: stores 2, 3, 4, 5 with the oldest at slot 2
        src.add(dict(obs=t, act=t, rew=1.0, terminated=t == 3, truncated=False, info={"t": t}))
    dst = ReplayBuffer(6)
    for t in range(3):
        dst.add(dict(obs=-t, act=0, rew=0.0, terminated=False, truncated=False, info={"t": -t}))
    slots = dst.update(src)
    assert slots.tolist() == [3, 4, 5, 0]
    assert len(dst) == 6
    assert dst[:].obs.tolist() == [-1, -2, 2, 3, 4, 5]
    assert dst[:].info.t.tolist() == [-1, -2, 2, 3, 4, 5]
    assert dst[:].done.tolist() == [False, False, False, True, False, False]
    # Navigation sees the copied episode boundary.
    assert dst.next(np.array([4])).tolist() == [4] and dst.prev(np.array([5])).tolist() == [5]
    assert dst.unfinished_index().tolist() == [0]


def test_update_keeps_only_the_newest_when_the_source_is_larger() -> None:
    src = VectorReplayBuffer(10, 2)
    for t in range(4):
        src.add(
            dict(
                obs=np.array([t, 10 + t]),
                act=np.zeros(2, dtype=np.int64),
                rew=np.zeros(2),
                terminated=np.zeros(2, dtype=bool),
                truncated=np.zeros(2, dtype=bool),
            )
        )
    dst = ReplayBuffer(3)
    slots = dst.update(src)
    assert slots.size == 3 and len(dst) == 3
    # The source's insertion order is lane by lane: 0 1 2 3 10 11 12 13; the last 3 survive.
    assert dst[:].obs.tolist() == [11, 12, 13]


def test_update_that_cannot_fit_changes_nothing() -> None:
    src = ReplayBuffer(3)
    src.add(dict(obs=np.zeros(5), act=0, rew=0.0, terminated=False, truncated=False))
    dst, twin = make("plain"), make("plain")
    with pytest.raises((ValueError, TypeError)):
        dst.update(src)
    assert_like_twin(dst, twin, "plain")


def test_update_into_a_prioritized_buffer_gives_max_priority() -> None:
    src = make("plain")
    dst = PrioritizedReplayBuffer(10, alpha=0.5, beta=0.4, stack_num=2)
    data, _ = payload("plain", 0)
    dst.add(data)
    dst.update_weight(np.array([0]), np.array([4.0]))
    slots = dst.update(src)
    np.testing.assert_allclose(dst.weight[slots], (4.0 + EPS) ** 0.5)


def test_set_batch_replaces_columns_but_not_lane_state() -> None:
    buf = make("plain")
    state = buf.state_dict()["lanes"]
    new = Batch(
        obs=np.arange(12, dtype=np.float32).reshape(6, 2),
        act=np.arange(6),
        rew=np.ones(6),
        terminated=np.zeros(6, bool),
        truncated=np.zeros(6, bool),
        done=np.zeros(6, bool),
    )
    buf.set_batch(new)
    np.testing.assert_array_equal(buf.obs, new.obs)
    assert buf.act.tolist() == list(range(6))
    after = buf.state_dict()["lanes"]
    # Every stored slot holds new data: its generation moved on; the pointers did not.
    np.testing.assert_array_equal(after.pop("generation"), state.pop("generation") + 1)
    assert after.pop("writes") == state.pop("writes") + 1
    assert_states_equal(after, state)


@pytest.mark.parametrize(
    "bad",
    [
        Batch(obs=np.zeros(5), act=np.zeros(5)),  # wrong number of rows
        Batch(obs=np.zeros(6), custom=np.zeros(6)),  # not a reserved key
        Batch(obs=np.zeros(6), act=np.zeros(4)),  # one column short
    ],
)
def test_bad_set_batch_changes_nothing(bad: Batch) -> None:
    buf, twin = make("plain"), make("plain")
    with pytest.raises((ValueError, TypeError)):
        buf.set_batch(bad)
    assert_like_twin(buf, twin, "plain")


def _offline(n: int, done_at: tuple[int, ...]) -> dict[str, np.ndarray]:
    term = np.zeros(n, dtype=bool)
    term[list(done_at)] = True
    return dict(
        obs=np.arange(2 * n, dtype=np.float32).reshape(n, 2),
        act=np.arange(n) % 2,
        rew=np.arange(n, dtype=np.float64),
        terminated=term,
        truncated=np.zeros(n, dtype=bool),
        obs_next=np.arange(2, 2 * n + 2, dtype=np.float32).reshape(n, 2),
    )


def test_from_data_continues_the_last_unfinished_episode() -> None:
    data = _offline(10, done_at=(5,))
    buf = ReplayBuffer.from_data(**data, done=data["terminated"])
    assert len(buf) == 10 and buf.maxsize == 10
    assert buf.unfinished_index().tolist() == [9]
    assert buf[:].obs.tolist() == data["obs"].tolist()
    assert buf.next(np.array([5, 9])).tolist() == [5, 9]
    assert buf.prev(np.array([6])).tolist() == [6]
    # Steps 6..9 (return 6+7+8+9 = 30) are the running episode: two more steps finish it.
    idx, ep_rew, ep_len, ep_start = buf.add(
        dict(obs=np.zeros(2, np.float32), act=0, rew=1.0, terminated=False, truncated=False)
    )
    assert idx.tolist() == [0] and ep_rew.tolist() == [0.0] and ep_start.tolist() == [6]
    idx, ep_rew, ep_len, ep_start = buf.add(
        dict(obs=np.zeros(2, np.float32), act=0, rew=2.0, terminated=False, truncated=True)
    )
    assert idx.tolist() == [1] and ep_start.tolist() == [6]
    assert ep_rew.tolist() == [33.0] and ep_len.tolist() == [6]
    assert buf.prev(np.array([0])).tolist() == [9]  # the episode continues across the wrap


def test_from_data_ending_on_an_episode_end_starts_a_new_episode() -> None:
    data = _offline(6, done_at=(2, 5))
    buf = ReplayBuffer.from_data(**data)
    assert buf.unfinished_index().tolist() == []
    idx, _, _, ep_start = buf.add(
        dict(obs=np.zeros(2, np.float32), act=0, rew=4.0, terminated=False, truncated=False)
    )
    assert idx.tolist() == [0] and ep_start.tolist() == [0]
    assert buf.prev(np.array([0])).tolist() == [0]
    _, ep_rew, ep_len, _ = buf.add(
        dict(obs=np.zeros(2, np.float32), act=0, rew=1.0, terminated=True, truncated=False)
    )
    assert ep_rew.tolist() == [5.0] and ep_len.tolist() == [2]


def test_from_data_without_any_episode_end() -> None:
    buf = ReplayBuffer.from_data(**_offline(4, done_at=()))
    _, ep_rew, ep_len, ep_start = buf.add(
        dict(obs=np.zeros(2, np.float32), act=0, rew=1.0, terminated=True, truncated=False)
    )
    assert ep_rew.tolist() == [7.0] and ep_len.tolist() == [5] and ep_start.tolist() == [0]


def test_from_data_into_a_prioritized_buffer() -> None:
    buf = PrioritizedReplayBuffer.from_data(**_offline(5, done_at=(1,)), alpha=0.5, beta=0.5)
    assert isinstance(buf, PrioritizedReplayBuffer) and len(buf) == 5
    np.testing.assert_allclose(buf.weight[np.arange(5)], np.ones(5))
    assert set(buf.sample_indices(100).tolist()) <= set(range(5))


@pytest.mark.parametrize(
    "edit",
    [
        lambda d: d.update(rew=np.zeros(3)),  # lengths differ
        lambda d: d.update(terminated=np.full(6, 0.5)),  # not bools
        lambda d: d.update(
            obs=np.zeros((0, 2)),
            act=np.zeros(0),
            rew=np.zeros(0),
            terminated=np.zeros(0, bool),
            truncated=np.zeros(0, bool),
            obs_next=None,
        ),  # empty
        lambda d: d.update(obs=np.float32(1.0)),  # not one row per transition
    ],
)
def test_from_data_refuses_inconsistent_arrays(edit: Callable[[dict[str, Any]], None]) -> None:
    data: dict[str, Any] = _offline(6, done_at=(2,))
    edit(data)
    with pytest.raises((ValueError, TypeError)):
        ReplayBuffer.from_data(**data)
