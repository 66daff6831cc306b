"""Tests of ``replaybuf.batch.Batch``: the spec's prints, conversion, indexing, stacking."""

from __future__ import annotations

import copy
import pickle
import sys
from typing import Any

import numpy as np
import pytest

from replaybuf.batch import Batch


def _stripped(text: str) -> list[str]:
    return [line.strip() for line in text.strip().splitlines()]


def _rows5() -> Batch:
    """A Batch laid out like the spec's 5-slot demo buffer after 8 adds."""
    obs = np.array([5, 6, 7, 3, 4])
    return Batch(
        obs=obs,
        act=obs.copy(),
        rew=obs.astype(float),
        terminated=np.zeros(5, dtype=bool),
        truncated=np.zeros(5, dtype=bool),
        done=np.zeros(5, dtype=bool),
        obs_next=obs + 1,
        info=Batch(),
        policy=Batch(),
    )


# --------------------------------------------------------------------------- spec prints


GOOD_BATCH_SPEC = """
Batch(
obs: array([1., 2.]),
act: array(0),
rew: array(1.),
terminated: array(False),
truncated: array(False),
obs_next: array([1.5, 2.5]),
info: Batch(
custom_metric: array(0.95),
step_count: array(10),
),
)
"""


def _good_batch() -> Batch:
    return Batch(
        obs=np.array([1.0, 2.0]),
        act=0,
        rew=1.0,
        terminated=False,
        truncated=False,
        obs_next=np.array([1.5, 2.5]),
        info={"custom_metric": 0.95, "step_count": 10},
    )


def test_spec_good_batch_structure_print() -> None:
    assert _stripped(str(_good_batch())) == _stripped(GOOD_BATCH_SPEC)


def test_spec_good_batch_exact_indentation() -> None:
    b = Batch(
        obs=np.array([1.0, 2.0]),
        act=0,
        info={"custom_metric": 0.95, "step_count": 10},
    )
    assert repr(b) == (
        "Batch(\n"
        "    obs: array([1., 2.]),\n"
        "    act: array(0),\n"
        "    info: Batch(\n"
        "        custom_metric: array(0.95),\n"
        "        step_count: array(10),\n"
        "    ),\n"
        ")"
    )


def test_spec_info_row_prints_python_value() -> None:
    # 8.1: "Metadata preserved: info[0] = Batch(\nstep: 0,\n)"
    row = Batch(step=np.array([0, 1]))[0]
    assert str(row) == "Batch(\n    step: 0,\n)"
    assert f"info[0] = {row}".splitlines()[0] == "info[0] = Batch("
    assert _stripped(str(row)) == ["Batch(", "step: 0,", ")"]


def test_spec_slice_print() -> None:
    expected = """
    Batch(
    obs: array([7, 3, 4]),
    act: array([7, 3, 4]),
    rew: array([7., 3., 4.]),
    terminated: array([False, False, False]),
    truncated: array([False, False, False]),
    done: array([False, False, False]),
    obs_next: array([8, 4, 5]),
    info: Batch(),
    policy: Batch(),
    )
    """
    assert _stripped(str(_rows5()[-3:])) == _stripped(expected)


def test_spec_index_array_print() -> None:
    expected = """
    Batch(
    obs: array([5, 7, 4]),
    act: array([5, 7, 4]),
    rew: array([5., 7., 4.]),
    terminated: array([False, False, False]),
    truncated: array([False, False, False]),
    done: array([False, False, False]),
    obs_next: array([6, 8, 5]),
    info: Batch(),
    policy: Batch(),
    )
    """
    assert _stripped(str(_rows5()[np.array([0, 2, 4])])) == _stripped(expected)


def test_spec_object_array_of_empty_dicts_is_empty_batch() -> None:
    # 6.2 passes info=np.array([{}, {}, {}, {}], dtype=object)
    b = Batch(obs=np.zeros((4, 2)), info=np.array([{}, {}, {}, {}], dtype=object))
    assert type(b.info) is Batch
    assert b.info.is_empty()
    assert len(b) == 4
    assert b.obs.shape == (4, 2)


def test_spec_transition_scalars_become_0d_arrays() -> None:
    b = Batch(obs=3, act=3, rew=3.0, terminated=False, truncated=False, obs_next=4, info={})
    for key, dtype_kind in [("obs", "i"), ("rew", "f"), ("terminated", "b")]:
        value = b[key]
        assert type(value) is np.ndarray and value.shape == () and value.dtype.kind == dtype_kind
    assert b.info == Batch()


# --------------------------------------------------------------------------- repr


def test_repr_empty() -> None:
    assert repr(Batch()) == "Batch()"
    assert str(Batch(a=Batch())) == "Batch(\n    a: Batch(),\n)"


def test_repr_multiline_array_stays_inside_block() -> None:
    b = Batch(n=Batch(ab=np.zeros((2, 2), dtype=int)))
    assert repr(b) == (
        "Batch(\n    n: Batch(\n        ab: array([[0, 0],\n                   [0, 0]]),\n    ),\n)"
    )


def test_repr_3d_array_has_no_trailing_spaces() -> None:
    text = repr(Batch(a=np.zeros((2, 1, 1))))
    assert all(line == line.rstrip() for line in text.splitlines())
    assert "" in text.splitlines()  # numpy's blank separator line survives


def test_repr_numpy_scalars_and_none() -> None:
    row = Batch(f=np.array([0.5]), b=np.array([True]), o=np.array(["x"], dtype=object))[0]
    assert _stripped(repr(row)) == ["Batch(", "f: 0.5,", "b: True,", "o: 'x',", ")"]
    assert "a: None," in repr(Batch(a=None))


def test_subclass_name_in_repr() -> None:
    class Sub(Batch):
        pass

    assert repr(Sub(a=1)).startswith("Sub(")


# --------------------------------------------------------------------------- construction


def test_construct_from_dict_batch_and_kwargs() -> None:
    b = Batch({"a": 1, "b": [1, 2]}, c=2.0)
    assert list(b.keys()) == ["a", "b", "c"]
    assert b.b.tolist() == [1, 2]
    b2 = Batch(b, d=0)
    assert list(b2.keys()) == ["a", "b", "c", "d"]
    assert b2.b is b.b
    assert Batch({"a": 1}, a=2).a == 2  # kwargs override batch_dict
    assert Batch(batch_dict={"x": 1}).x == 1


def test_construct_from_list_of_dicts_stacks() -> None:
    b = Batch([{"x": 1, "n": {"y": 1.0}}, {"x": 2, "n": {"y": 2.0}}])
    assert b.x.tolist() == [1, 2]
    assert b.n.y.tolist() == [1.0, 2.0]
    b2 = Batch((Batch(x=np.zeros(2)), Batch(x=np.ones(2))))
    assert b2.x.shape == (2, 2)
    assert Batch([]).is_empty()


def test_construct_bad_batch_dict() -> None:
    with pytest.raises(TypeError, match="batch_dict"):
        Batch(5)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="only dicts or Batches"):
        Batch([{"a": 1}, 3])  # type: ignore[list-item]
    with pytest.raises(TypeError, match="at most 2 positional"):
        Batch({}, False, 3)  # type: ignore[call-arg]
    with pytest.raises(TypeError, match="multiple values"):
        Batch({}, batch_dict={})  # type: ignore[misc]


def test_copy_flag() -> None:
    arr = np.zeros(3)
    nested = Batch(y=np.ones(2))
    shared = Batch(a=arr, n=nested)
    assert shared.a is arr and shared.n is nested
    copied = Batch(a=arr, n=nested, copy=True)
    assert copied.a is not arr and np.array_equal(copied.a, arr)
    assert copied.n is not nested and copied.n.y is not nested.y
    copied2 = Batch({"a": arr, "d": {"z": arr}}, True)
    assert copied2.a is not arr and copied2.d.z is not arr


@pytest.mark.parametrize(
    ("value", "dtype"),
    [
        (0, np.dtype(int)),
        (1.5, np.dtype(float)),
        (True, np.dtype(bool)),
        (1 + 2j, np.dtype(complex)),
        (np.float32(1.0), np.dtype(np.float32)),
        (np.int8(3), np.dtype(np.int8)),
        (np.uint64(2**63), np.dtype(np.uint64)),
        (np.float16(0.5), np.dtype(np.float16)),
        (np.bool_(True), np.dtype(bool)),
        (np.float64(2.5), np.dtype(np.float64)),
        (np.complex64(1j), np.dtype(np.complex64)),
    ],
)
def test_scalars_become_0d_arrays(value: object, dtype: np.dtype) -> None:
    for b in (Batch(a=value), Batch({"a": value})):
        assert type(b.a) is np.ndarray
        assert b.a.shape == ()
        assert b.a.dtype == dtype
        assert b.a.item() == value


@pytest.mark.parametrize("value", ["ab", b"ab", np.str_("ab"), np.bytes_(b"ab")])
def test_text_scalars_stay_python_strings(value: object) -> None:
    for b in (Batch(a=value), Batch({"a": value}), Batch(n={"a": value}).n):
        assert type(b.a) is (str if isinstance(value, str) else bytes)
        assert b.a == value
    b = Batch(a=1, s=value)
    assert b.to_dict(recursive=True)["s"] == value
    b.s = value
    assert type(b.s) in (str, bytes)


def test_text_arrays_become_object_arrays() -> None:
    for value in (np.array(["a", "bcd"]), ["a", "bcd"], np.array([b"a", b"bcd"])):
        b = Batch(a=value)
        assert b.a.dtype == object and b.a.shape == (2,)
        assert [type(x) for x in b.a] in ([str, str], [bytes, bytes])
    assert Batch(a=np.array("xyz")).a == "xyz"  # 0-d: the string itself
    b = Batch(a=np.array(["a", "b"]))
    b[0] = Batch(a="a longer string")  # a fixed-width array would have cut it to "a"
    assert b.a.tolist() == ["a longer string", "b"]
    b.update(a=np.array(["c", "d"]))
    assert b.a.dtype == object
    assert Batch.stack([Batch(t="x"), Batch(t="yyyy")]).t.tolist() == ["x", "yyyy"]
    assert Batch.stack([Batch(t="x"), Batch(t="yyyy")]).t.dtype == object
    assert Batch.cat([Batch(t=["x"]), Batch(t=np.array(["yyyy"]))]).t.tolist() == ["x", "yyyy"]


def test_value_conversions() -> None:
    arr = np.arange(3)
    b = Batch(a=arr, l=[1, 2], t=(1.0, 2.0), d={"x": 1}, e={}, n=None, s=["a", "b"])
    assert b.a is arr
    assert b.l.dtype.kind == "i" and b.l.tolist() == [1, 2]
    assert b.t.dtype.kind == "f"
    assert type(b.d) is Batch and b.d.x == 1
    assert type(b.e) is Batch and b.e.is_empty()
    assert b.n is None
    assert b.s.tolist() == ["a", "b"]


def test_list_of_dicts_value_is_stacked() -> None:
    b = Batch(info=[{"x": 1}, {"x": 2}])
    assert type(b.info) is Batch
    assert b.info.x.tolist() == [1, 2]
    b2 = Batch(info=np.array([{"x": 1}, {"x": 2}], dtype=object))
    assert b2.info == b.info


def test_object_array_not_of_dicts_is_kept() -> None:
    arr = np.array([1, None], dtype=object)
    assert Batch(a=arr).a is arr
    arr0 = np.array({}, dtype=object)  # 0-d: not a sequence of dicts
    assert Batch(a=arr0).a is arr0


def test_ragged_list_becomes_object_rows_as_in_the_reference() -> None:
    b = Batch(ragged=[np.zeros(2), np.zeros(3)])
    assert b.ragged.dtype == object and b.ragged.shape == (2,)
    assert b.ragged[1].shape == (3,)
    b2 = Batch({"ragged": [[1], [2, 3]]})
    assert b2.ragged.tolist() == [[1], [2, 3]]
    assert b2[1].ragged == [2, 3]


def test_object_list_becomes_object_array() -> None:
    b = Batch(mixed=[1, None])
    assert b.mixed.dtype == object and b.mixed.tolist() == [1, None]
    b2 = Batch(mixed=[{"a": 1}, 2])
    assert b2.mixed.dtype == object and b2.mixed[1] == 2


class _Env:
    """Stands for an environment object users put in ``info``."""


@pytest.mark.parametrize("value", [{1, 2}, len, object(), _Env()])
def test_arbitrary_objects_are_kept_as_they_are(value: object) -> None:
    b = Batch(weird=value)
    assert b.weird is value
    b2 = Batch()
    b2.weird = value
    assert b2.weird is value
    rows = Batch.stack([Batch(x=0, weird=value), Batch(x=1, weird=value)])
    assert rows.weird.dtype == object and rows.weird[1] is value and rows[0].weird is value


@pytest.mark.parametrize(
    "key", ["keys", "items", "values", "shape", "copy", "split", "get", "cat_"]
)
def test_reserved_keys_rejected(key: str) -> None:
    if key != "copy":  # Batch(copy=...) is the constructor's parameter
        with pytest.raises(ValueError, match=f"'{key}'"):
            Batch(**{key: 1})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=f"'{key}'"):
        Batch({key: 1})
    with pytest.raises(ValueError, match=f"'{key}'"):
        Batch(info={key: 1})
    b = Batch()
    with pytest.raises(ValueError, match=f"'{key}'"):
        setattr(b, key, 1)
    with pytest.raises(ValueError, match=f"'{key}'"):
        b[key] = 1
    with pytest.raises(ValueError, match=f"'{key}'"):
        b.update({key: 1})
    assert b.is_empty()


def test_underscore_and_non_str_keys_rejected() -> None:
    with pytest.raises(ValueError, match="'_private'"):
        Batch(_private=1)
    with pytest.raises(ValueError, match="'_x'"):
        Batch({"_x": 1})
    with pytest.raises(ValueError, match="must be str"):
        Batch({1: 2})  # type: ignore[dict-item]
    b = Batch()
    with pytest.raises(ValueError, match="'_y'"):
        b._y = 1
    assert b.is_empty()


def test_batch_dict_as_data_key_via_dict() -> None:
    # "batch_dict" is a normal key when it does not bind the parameter
    b = Batch({"batch_dict": 1})
    assert b.batch_dict == 1
    b.batch_dict = 2
    assert Batch(batch_dict={"k": 1}).k == 1  # still binds the parameter afterwards


def test_torch_tensor_kept_without_conversion() -> None:
    torch = pytest.importorskip("torch")
    t = torch.arange(3)
    b = Batch(t=t, info={"u": torch.ones(2)})
    assert b.t is t
    assert isinstance(b.info.u, torch.Tensor)
    assert Batch(t=t, copy=True).t is not t


# --------------------------------------------------------------------------- storage


def test_data_lives_in_instance_dict() -> None:
    b = Batch(a=np.zeros(2), n={"c": 1})
    assert set(vars(b)) == {"a", "n"}
    assert b.__dict__["a"] is b.a
    assert "__getattr__" not in Batch.__dict__
    with pytest.raises(AttributeError):
        _ = b.missing


def test_setattr_converts() -> None:
    b = Batch()
    b.x = 1
    b.y = [1.0, 2.0]
    b.z = {"w": True}
    b.e = {}
    assert type(b.x) is np.ndarray and b.x.shape == ()
    assert b.y.dtype.kind == "f"
    assert type(b.z) is Batch and b.z.w.dtype == bool
    assert b.e == Batch()
    b["s"] = 2
    assert type(b.s) is np.ndarray


def test_from_dict_trusts_its_input() -> None:
    d = {"a": 1, "_weird": [1, 2]}
    b = Batch._from_dict(d)
    assert b.__dict__ is d
    assert b.a == 1 and type(b.a) is int  # no conversion
    assert type(b) is Batch


# --------------------------------------------------------------------------- access


def test_len() -> None:
    assert len(Batch()) == 0
    assert len(Batch(a=np.zeros(3), b=np.zeros((5, 2)))) == 3
    assert len(Batch(a=np.zeros(3), info=Batch())) == 3
    assert len(Batch(a=np.zeros(4), n=Batch(c=np.zeros(2)))) == 2
    assert len(Batch(a=np.zeros(4), n=None)) == 4
    assert len(Batch(info=Batch(x=Batch()))) == 0
    assert len(Batch(a=np.zeros(0))) == 0


def test_len_of_0d_value_names_the_key() -> None:
    with pytest.raises(TypeError, match=r"'act'.*no length"):
        len(Batch(obs=np.zeros(2), act=0))
    with pytest.raises(TypeError, match=r"'info\.step'"):
        len(Batch(obs=np.zeros(2), info={"step": 1}))
    with pytest.raises(TypeError, match="'step'"):
        len(Batch(step=np.array([0, 1]))[0])


def test_shape() -> None:
    assert Batch().shape == []
    assert Batch(a=np.zeros((3, 4)), b=np.zeros((3, 4, 5))).shape == [3, 4]
    # the smallest size of every dimension all leaves have: shape[0] == len(batch)
    assert Batch(a=np.zeros((3, 4)), b=np.zeros((3, 5))).shape == [3, 4]
    assert Batch(a=np.zeros((3, 4)), info=Batch()).shape == [3, 4]
    assert Batch(a=np.zeros((3, 4)), n=Batch(c=np.zeros((3, 2)))).shape == [3, 2]
    assert Batch(a=np.zeros(3), b=np.zeros(4)).shape == [3]
    assert Batch(a=np.zeros((5, 1)), b=np.zeros((2, 7, 3))).shape == [2, 1]
    b = Batch(a=[[1, 2]], n={"c": np.zeros([3, 2, 1])})
    assert b.shape == [1, 2] and b.shape[0] == len(b)
    assert Batch(a=np.zeros((3, 4)), s=np.zeros(())).shape == []
    assert Batch(a=1).shape == []
    assert Batch(a=None).shape == []
    assert isinstance(Batch(a=np.zeros((2, 2))).shape[0], int)


def test_keys_values_items_get_keys() -> None:
    b = Batch(a=1, n={"c": 2})
    assert list(b.keys()) == ["a", "n"]
    assert list(b.get_keys()) == ["a", "n"]
    assert b.get_keys() == {"a", "n"}
    assert [type(v) for v in b.values()] == [np.ndarray, Batch]
    assert [k for k, _ in b.items()] == ["a", "n"]
    assert "a" in b and "c" not in b and "c" in b.n


def test_get_pop_update() -> None:
    b = Batch(a=1)
    assert b.get("a") == 1
    assert b.get("zz") is None
    assert b.get("zz", 5) == 5
    assert b.pop("zz", 7) == 7
    assert b.pop("a") == 1 and "a" not in b
    b.update({"x": 1}, y=[1, 2])
    b.update(Batch(z=3.0))
    b.update(x=[5])
    b.update()
    assert list(b.keys()) == ["x", "y", "z"]
    assert b.x.tolist() == [5]
    assert type(b.z) is np.ndarray


def test_delete() -> None:
    b = Batch(a=1, b=2)
    del b.a
    del b["b"]
    assert b.is_empty()
    with pytest.raises(AttributeError, match="'a'"):
        del b.a
    with pytest.raises(KeyError):
        del b["b"]


def test_is_empty() -> None:
    assert Batch().is_empty() and Batch().is_empty(recurse=True)
    nested_empty = Batch(a=Batch(), b=Batch(c=Batch()))
    assert not nested_empty.is_empty()
    assert nested_empty.is_empty(recurse=True)
    assert not Batch(a=Batch(), b=1).is_empty(recurse=True)
    assert not Batch(a=None).is_empty(recurse=True)


def test_iteration_yields_rows() -> None:
    b = Batch(a=np.arange(3), n={"c": np.arange(3) * 2})
    rows = list(b)
    assert len(rows) == 3
    assert [r.a for r in rows] == [0, 1, 2]
    assert [r.n.c for r in rows] == [0, 2, 4]
    assert list(Batch()) == []
    assert list(Batch(info=Batch())) == []


def test_hash_is_none() -> None:
    assert Batch.__hash__ is None
    with pytest.raises(TypeError):
        hash(Batch())


# --------------------------------------------------------------------------- indexing


def _sample() -> Batch:
    return Batch(
        a=np.arange(5),
        f=np.arange(10.0).reshape(5, 2),
        n=Batch(c=np.arange(15).reshape(5, 3), e=Batch()),
        e=Batch(),
        z=None,
    )


@pytest.mark.parametrize(
    "index",
    [
        0,
        -1,
        np.int64(2),
        slice(1, 4),
        slice(None, None, -2),
        [0, 2, 4],
        [-1, 0],
        np.array([4, 0, 0]),
        np.array([[0, 1], [2, 3]]),
        np.array([1, 3], dtype=np.uint8),
        np.array([True, False, True, False, True]),
        [True, False, False, False, True],
        Ellipsis,
        [],
    ],
    ids=repr,
)
def test_index_matches_leaf_indexing(index: object) -> None:
    b = _sample()
    got = b[index]  # type: ignore[call-overload]
    assert type(got) is Batch
    for key in ("a", "f"):
        expected = b[key][np.asarray(index) if isinstance(index, list) and index else index]
        if isinstance(index, list) and not index:
            expected = b[key][np.array([], dtype=int)]
        assert np.array_equal(got[key], expected)
        assert np.shape(got[key]) == np.shape(expected)
    assert np.shape(got.n.c)[: np.ndim(got.a)] == np.shape(got.a)
    assert got.e == Batch() and got.e is not b.e
    assert got.n.e == Batch()
    assert got.z is None


def test_int_index_gives_numpy_scalars() -> None:
    row = _sample()[1]
    assert type(row.a) is np.int64 and row.a == 1
    assert type(row.f) is np.ndarray and row.f.tolist() == [2.0, 3.0]


def test_tuple_index() -> None:
    b = Batch(a=np.arange(6).reshape(3, 2), n={"c": np.arange(6).reshape(3, 2) * 10})
    got = b[:, 1]
    assert got.a.tolist() == [1, 3, 5]
    assert got.n.c.tolist() == [10, 30, 50]


def test_index_results_are_independent_for_fancy_and_views_for_slices() -> None:
    b = Batch(a=np.arange(4), f=np.zeros((4, 2)))
    fancy = b[np.array([0, 1])]
    fancy.f[0, 0] = 9
    assert b.f[0, 0] == 0
    view = b[0:2]
    view.f[0, 0] = 7
    assert b.f[0, 0] == 7


def test_index_errors_name_the_key() -> None:
    b = Batch(a=np.arange(5), n=Batch(c=np.arange(3)))
    with pytest.raises(IndexError, match="'a'"):
        b[7]
    with pytest.raises(IndexError, match=r"'n\.c'"):
        b[np.array([4])]
    with pytest.raises(IndexError, match=r"'n\.c'"):
        b[[0, 4]]
    with pytest.raises(IndexError, match="'s'"):
        Batch(s=np.array(1))[0]
    with pytest.raises(IndexError, match="empty Batch"):
        Batch()[0]
    with pytest.raises(KeyError):
        b["missing"]


def test_index_with_torch_leaves() -> None:
    torch = pytest.importorskip("torch")
    b = Batch(t=torch.arange(4), a=np.arange(4))
    got = b[np.array([3, 1])]
    assert got.t.tolist() == [3, 1] and got.a.tolist() == [3, 1]
    assert b[1:3].t.tolist() == [1, 2]


# --------------------------------------------------------------------------- index assignment


def test_setitem_rows() -> None:
    b = Batch(a=np.zeros(4, dtype=int), n=Batch(c=np.zeros((4, 2))))
    b[1] = Batch(a=5, n={"c": np.array([1.0, 2.0])})
    b[np.array([2, 3])] = {"a": np.array([7, 8])}
    b[0:1] = Batch(n=Batch(c=np.ones((1, 2))))
    assert b.a.tolist() == [0, 5, 7, 8]
    assert b.n.c.tolist() == [[1, 1], [1, 2], [0, 0], [0, 0]]
    b[[True, False, False, True]] = Batch(a=np.array([-1, -2]))
    assert b.a.tolist() == [-1, 5, 7, -2]
    b[:] = Batch(a=3)  # broadcast
    assert b.a.tolist() == [3, 3, 3, 3]


def test_setitem_missing_keys_left_alone() -> None:
    b = Batch(a=np.arange(3), b=np.arange(3) * 10)
    b[0] = Batch(a=9)
    assert b.a.tolist() == [9, 1, 2]
    assert b.b.tolist() == [0, 10, 20]


def test_setitem_allocates_new_keys() -> None:
    b = Batch(a=np.arange(4))
    b[np.array([1, 3])] = Batch(
        x=np.array([1.5, 2.5]),
        m=np.ones((2, 3), dtype=np.float32),
        o=np.array(["s", None], dtype=object),
        n={"k": np.array([True, True])},
    )
    assert b.x.tolist() == [0.0, 1.5, 0.0, 2.5] and b.x.dtype == float
    assert b.m.shape == (4, 3) and b.m.dtype == np.float32
    assert b.m[[0, 2]].sum() == 0 and b.m[[1, 3]].sum() == 6
    assert b.o.tolist() == [None, "s", None, None]
    assert b.n.k.tolist() == [False, True, False, True]
    b[2] = Batch(row=np.array([1, 2, 3]))  # an int index gives one row
    assert b.row.shape == (4, 3) and b.row[2].tolist() == [1, 2, 3]


def test_setitem_fills_empty_placeholder() -> None:
    b = Batch(a=np.arange(3), info=Batch())
    b[1] = Batch(info={"x": 2.0})
    assert b.info.x.tolist() == [0.0, 2.0, 0.0]


def test_setitem_validates_before_writing() -> None:
    b = Batch(a=np.zeros(3), b=np.zeros(3), c=np.zeros((3, 2)))
    before = b.copy()
    bad = Batch(a=np.ones(2), b=np.ones(2), c=np.ones((2, 5)), new=np.ones(2))
    with pytest.raises(ValueError, match="'c'"):
        b[np.array([0, 1])] = bad
    assert b == before
    assert "new" not in b


def test_setitem_nested_failure_changes_nothing() -> None:
    b = Batch(a=np.zeros(3), n=Batch(c=np.zeros(3)))
    before = b.copy()
    with pytest.raises(ValueError, match=r"'n\.c'"):
        b[0:2] = Batch(a=np.ones(2), n=Batch(c=np.ones(3)), m={"q": np.ones(2)})
    assert b == before
    assert "m" not in b


def test_setitem_bad_dtype_changes_nothing() -> None:
    b = Batch(a=np.zeros(2), f=np.zeros(2))
    with pytest.raises(ValueError, match="'f'"):
        b[0] = Batch(a=1.0, f="not a number")
    assert b.a.tolist() == [0.0, 0.0]


def test_setitem_bad_index_changes_nothing() -> None:
    b = Batch(a=np.zeros(2))
    with pytest.raises(IndexError, match="'a'"):
        b[5] = Batch(a=1.0)
    with pytest.raises(IndexError, match="'x'"):
        b[5] = Batch(x=1.0)
    assert "x" not in b and b.a.tolist() == [0.0, 0.0]


def test_setitem_structure_mismatch_errors() -> None:
    b = Batch(a=np.zeros(2), n=Batch(c=np.zeros(2)))
    with pytest.raises(ValueError, match="'n'"):
        b[0] = Batch(n=1)
    with pytest.raises(ValueError, match="'a'"):
        b[0] = Batch(a={"x": 1})
    with pytest.raises(ValueError, match="Batch or dict"):
        b[0] = np.zeros(2)
    with pytest.raises(ValueError, match="no rows"):
        Batch()[0] = Batch(a=1)
    with pytest.raises(ValueError, match="'s'"):
        Batch(s=np.array(1.0))[0] = Batch(s=2.0)


def test_setitem_tuple_index() -> None:
    b = Batch(a=np.zeros((3, 2)))
    b[1, 1] = Batch(a=5.0)
    assert b.a[1].tolist() == [0.0, 5.0]
    with pytest.raises(ValueError, match="'x'"):
        b[1, 1] = Batch(x=5.0)


def test_setitem_torch_leaves() -> None:
    torch = pytest.importorskip("torch")
    b = Batch(t=torch.zeros(3), a=np.zeros(3))
    b[np.array([0, 2])] = Batch(t=np.array([1.0, 2.0]), a=torch.tensor([3.0, 4.0]))
    assert b.t.tolist() == [1.0, 0.0, 2.0]
    assert b.a.tolist() == [3.0, 0.0, 4.0]
    b[1] = Batch(new=torch.ones(2))
    assert isinstance(b.new, torch.Tensor) and b.new.shape == (3, 2)


# --------------------------------------------------------------------------- stack / cat


def test_stack_basic_and_axis() -> None:
    b1 = Batch(a=np.zeros((2, 3)), n={"c": 1})
    b2 = Batch(a=np.ones((2, 3)), n={"c": 2})
    s = Batch.stack([b1, b2])
    assert s.a.shape == (2, 2, 3) and s.n.c.tolist() == [1, 2]
    s1 = Batch.stack([Batch(a=np.zeros((2, 3))), Batch(a=np.ones((2, 3)))], axis=1)
    assert s1.a.shape == (2, 2, 3) and s1.a[:, 1].sum() == 6
    assert Batch.stack([{"a": 1}, {"a": 2}]).a.tolist() == [1, 2]


def test_stack_fills_missing_keys() -> None:
    s = Batch.stack(
        [
            Batch(a=1, f=np.array([1.0, 2.0]), o=np.array(["x"], dtype=object), info={"x": 1}),
            Batch(a=2, info={}),
            Batch(a=3, f=np.array([3.0, 4.0]), info={"x": 3, "y": True}),
        ]
    )
    assert s.a.tolist() == [1, 2, 3]
    assert s.f.tolist() == [[1.0, 2.0], [0.0, 0.0], [3.0, 4.0]]
    assert s.o.tolist() == [["x"], [None], [None]]
    assert s.info.x.tolist() == [1, 0, 3]
    assert s.info.y.tolist() == [False, False, True]


def test_stack_skips_empty_and_keeps_all_empty_keys() -> None:
    s = Batch.stack([Batch(), Batch(a=1, e=Batch()), {}, Batch(a=2, e=Batch())])
    assert s.a.tolist() == [1, 2]
    assert s.e == Batch()
    assert Batch.stack([Batch(), {}]).is_empty()


def test_stack_errors() -> None:
    with pytest.raises(ValueError, match=r"'a'.*\(2,\).*\(3,\)"):
        Batch.stack([Batch(a=np.zeros(2)), Batch(a=np.zeros(3))])
    with pytest.raises(ValueError, match=r"'n\.c'"):
        Batch.stack([Batch(n={"c": np.zeros(2)}), Batch(n={"c": np.zeros(3)})])
    with pytest.raises(ValueError, match=r"'b'.*axis=0"):
        Batch.stack([Batch(a=np.zeros(2), b=1), Batch(a=np.zeros(2))], axis=1)
    with pytest.raises(ValueError, match=r"'a'.*mixes"):
        Batch.stack([Batch(a={"x": 1}), Batch(a=1)])
    with pytest.raises(ValueError, match="position 1"):
        Batch.stack([Batch(a=1), 5])  # type: ignore[list-item]


def test_stack_in_place() -> None:
    b = Batch(a=np.zeros(2))
    b.stack_([Batch(a=np.ones(2)), Batch(a=np.full(2, 2.0))])
    assert b.a.tolist() == [[0, 0], [1, 1], [2, 2]]
    b.stack_([Batch()])  # nothing to add: unchanged
    assert b.a.shape == (3, 2)
    e = Batch()
    e.stack_([Batch(a=1), Batch(a=2)])
    assert e.a.tolist() == [1, 2]


def test_cat_basic_and_nested() -> None:
    c = Batch.cat(
        [
            Batch(a=np.zeros(2), n={"c": np.zeros((2, 3))}),
            Batch(),
            {"a": np.ones(1), "n": {"c": np.ones((1, 3))}},
        ]
    )
    assert c.a.tolist() == [0.0, 0.0, 1.0]
    assert c.n.c.shape == (3, 3) and c.n.c[2].tolist() == [1.0, 1.0, 1.0]
    assert Batch.cat([]).is_empty()


def test_cat_fills_empty_placeholders() -> None:
    c = Batch.cat([Batch(a=np.zeros(2), c=Batch()), Batch(a=np.ones(3), c=np.arange(3))])
    assert c.c.tolist() == [0, 0, 0, 1, 2]
    c2 = Batch.cat([Batch(a=np.zeros(2), e=Batch()), Batch(a=np.ones(1), e=Batch())])
    assert c2.e == Batch() and c2.a.shape == (3,)


def test_cat_different_keys_error_names_them() -> None:
    # Like the reference: cat needs the same key structure (stack fills instead).
    with pytest.raises(ValueError, match=r"missing 'b'"):
        Batch.cat([Batch(a=np.zeros(2), b=np.zeros(2)), Batch(a=np.ones(3))])
    with pytest.raises(ValueError, match=r"'n\.y'"):
        Batch.cat([Batch(n={"x": np.zeros(1)}), Batch(n={"x": np.zeros(1), "y": np.zeros(1)})])


def test_cat_errors() -> None:
    with pytest.raises(ValueError, match=r"'a'.*\(2, 2\).*\(3, 3\)"):
        Batch.cat([Batch(a=np.zeros((2, 2))), Batch(a=np.ones((3, 3)))])
    with pytest.raises(ValueError, match=r"'a'.*0-d"):
        Batch.cat([Batch(a=1), Batch(a=2)])
    with pytest.raises(ValueError, match="Batches or dicts"):
        Batch.cat([Batch(a=np.zeros(1)), [1]])  # type: ignore[list-item]


def test_cat_in_place() -> None:
    b = Batch(a=np.zeros(2))
    b.cat_(Batch(a=np.ones(1)))
    b.cat_([{"a": np.full(2, 2.0)}])
    assert b.a.tolist() == [0, 0, 1, 2, 2]
    with pytest.raises(ValueError, match="'z'"):
        b.cat_([Batch(z=np.zeros(1))])
    assert b.a.tolist() == [0, 0, 1, 2, 2]


def test_stack_and_cat_torch() -> None:
    torch = pytest.importorskip("torch")
    rows = [Batch(t=torch.tensor([1.0, 2.0])), Batch(t=torch.tensor([3.0, 4.0]))]
    s = Batch.stack(rows)
    assert isinstance(s.t, torch.Tensor) and s.t.shape == (2, 2)
    c = Batch.cat(rows)
    assert isinstance(c.t, torch.Tensor) and c.t.tolist() == [1.0, 2.0, 3.0, 4.0]


# --------------------------------------------------------------------------- split


def test_split() -> None:
    b = Batch(a=np.arange(10))
    parts = list(b.split(3, shuffle=False))
    assert [p.a.tolist() for p in parts] == [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9]]
    merged = list(b.split(3, shuffle=False, merge_last=True))
    assert [len(p) for p in merged] == [3, 3, 4]
    assert [len(p) for p in b.split(5, shuffle=False, merge_last=True)] == [5, 5]
    assert [len(p) for p in b.split(-1)] == [10]
    assert [len(p) for p in b.split(100)] == [10]
    shuffled = np.concatenate([p.a for p in b.split(4)])
    assert sorted(shuffled.tolist()) == list(range(10))
    with pytest.raises(ValueError, match="positive"):
        list(b.split(0))
    assert list(Batch(a=np.zeros(0)).split(2)) == []


# --------------------------------------------------------------------------- conversions


def test_to_dict_and_list_of_dicts() -> None:
    b = Batch(a=np.arange(2), n={"c": np.arange(2) * 2})
    d = b.to_dict()
    assert set(d) == {"a", "n"} and isinstance(d["n"], dict) and d["a"] is b.a
    flat = b.to_dict(recurse=False)
    assert flat["n"] is b.n
    assert b.to_dict(recursive=False)["n"] is b.n
    rows = b.to_list_of_dicts()
    assert rows == [{"a": 0, "n": {"c": 0}}, {"a": 1, "n": {"c": 2}}]


def test_to_torch_and_back() -> None:
    torch = pytest.importorskip("torch")
    b = Batch(f=np.arange(3.0), i=np.arange(3), n={"c": np.ones((3, 2), dtype=np.float32)}, z=None)
    t = b.to_torch()
    assert isinstance(t.f, torch.Tensor) and t.f.dtype == torch.float64
    assert isinstance(t.n.c, torch.Tensor) and t.z is None
    t.f[0] = 100.0
    assert b.f[0] == 0.0  # to_torch copies
    t32 = b.to_torch(dtype=torch.float32, device="cpu")
    assert t32.i.dtype == torch.float32
    back = t.to_numpy()
    assert type(back.f) is np.ndarray and back.f.tolist() == [100.0, 1.0, 2.0]
    assert type(back.n.c) is np.ndarray
    t.to_numpy_()
    assert type(t.i) is np.ndarray
    row = b[0].to_torch()
    assert isinstance(row.f, torch.Tensor) and row.f.shape == ()
    in_place = Batch(a=np.arange(2.0))
    in_place.to_torch_(dtype=torch.float16)
    assert in_place.a.dtype == torch.float16
    with pytest.raises(TypeError, match="'o'"):
        Batch(o=np.array(["x"], dtype=object)).to_torch()


def test_to_torch_without_torch_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "torch", None)
    with pytest.raises(ImportError, match=r'pip install "replaybuf\[torch\]"'):
        Batch(a=np.zeros(2)).to_torch()
    with pytest.raises(ImportError, match="replaybuf"):
        Batch(a=np.zeros(2)).to_torch_()


def test_to_numpy_without_torch_is_a_copy() -> None:
    b = Batch(a=np.zeros(2), n={"c": np.zeros(1)})
    c = b.to_numpy()
    assert c == b and c.a is not b.a and c.n.c is not b.n.c
    b.to_numpy_()
    assert type(b.a) is np.ndarray


# --------------------------------------------------------------------------- copies, pickle


def test_copy_deep_and_shallow() -> None:
    objects = np.empty(1, dtype=object)
    objects[0] = [1]
    b = Batch(a=np.zeros(2), n=Batch(c=np.zeros(2)), o=objects)
    deep = b.copy()
    assert deep == b and deep.a is not b.a and deep.n is not b.n and deep.n.c is not b.n.c
    assert deep.o is not b.o and deep.o[0] is not b.o[0] and deep.o[0] == [1]
    shallow = b.copy(deep=False)
    assert shallow.n is not b.n and shallow.a is b.a and shallow.n.c is b.n.c
    std_shallow = copy.copy(b)
    assert std_shallow.n is not b.n and std_shallow.a is b.a
    std_deep = copy.deepcopy(b)
    assert std_deep == b and std_deep.a is not b.a
    shallow.extra = 1
    assert "extra" not in b


def test_deepcopy_keeps_aliasing_and_subclass() -> None:
    class Sub(Batch):
        pass

    arr = np.zeros(2)
    b = Sub(a=arr, b=arr)
    d = copy.deepcopy(b)
    assert type(d) is Sub and d.a is d.b and d.a is not arr
    assert type(b.copy()) is Sub


def test_pickle_round_trip() -> None:
    b = Batch(
        a=np.arange(3),
        f=np.array([1.0, np.nan, 2.0]),
        n={"c": np.ones((3, 2)), "e": {}},
        o=np.array(["x", None, 1], dtype=object),
        z=None,
    )
    back = pickle.loads(pickle.dumps(b))
    assert back == b
    assert back.a.dtype == b.a.dtype and back.n.c.shape == (3, 2)
    assert list(back.keys()) == list(b.keys())
    assert type(back.n.e) is Batch and back.n.e.is_empty()


# --------------------------------------------------------------------------- equality


def test_equality() -> None:
    assert Batch() == Batch()
    assert Batch(a=np.array([1.0, np.nan])) == Batch(a=np.array([1.0, np.nan]))
    assert Batch(a=1, b=2) == Batch(b=2, a=1)  # key order does not matter
    assert Batch(a=1) != Batch(a=2)
    assert Batch(a=1) != Batch(a=1, b=1)
    assert Batch(a=np.zeros(2)) != Batch(a=np.zeros(3))
    assert Batch(a=Batch(x=1)) != Batch(a=1)
    assert Batch(a=Batch()) != Batch()
    assert Batch(a=None) == Batch(a=None)
    assert Batch(a=None) != Batch(a=np.zeros(1))
    assert Batch(o=np.array([None, np.nan], dtype=object)) == Batch(
        o=np.array([None, np.nan], dtype=object)
    )
    assert Batch(o=np.array(["a", 1], dtype=object)) != Batch(o=np.array(["a", 2], dtype=object))
    assert Batch(s=np.array(["a"])) != Batch(s=np.array([1]))
    assert (Batch(a=1) == {"a": 1}) is False
    assert Batch(a=1) != 1


def test_equality_with_torch() -> None:
    torch = pytest.importorskip("torch")
    nan = float("nan")
    assert Batch(a=torch.tensor([1.0, nan], dtype=torch.float64)) == Batch(a=np.array([1.0, nan]))
    assert Batch(a=torch.tensor([1, 2])) != Batch(a=torch.tensor([1, 3]))
    # a different dtype is a different leaf, tensor or not
    assert Batch(b=np.array([4, 5])) != Batch(b=torch.tensor([4.0, 5.0]))
    assert Batch(b=torch.tensor([4.0, 5.0])) == Batch(b=np.array([4.0, 5.0], dtype=np.float32))


def test_equality_needs_equal_dtypes() -> None:
    assert Batch(a=1) != Batch(a=1.0)
    assert Batch(a=np.array([1, 2], dtype=np.int32)) != Batch(a=np.array([1, 2]))
    assert Batch(a=np.zeros(2, dtype=np.float32)) != Batch(a=np.zeros(2))
    assert Batch(n={"x": [1, 2]}) == Batch(n=Batch(x=np.array([1, 2])))
    assert Batch(s="ab") == Batch(s="ab") and Batch(s="ab") != Batch(s="abc")


# --------------------------------------------------------------------------- nulls


def test_isnull_hasnull() -> None:
    b = Batch(
        f=np.array([1.0, np.nan]),
        i=np.array([1, 2]),
        o=np.array([None, "x"], dtype=object),
        n={"c": np.array([np.nan, 1.0])},
        t=np.array(["2020-01-01", "NaT"], dtype="datetime64[D]"),
    )
    nulls = b.isnull()
    assert nulls.f.tolist() == [False, True]
    assert nulls.i.tolist() == [False, False] and nulls.i.dtype == bool
    assert nulls.o.tolist() == [True, False]
    assert nulls.n.c.tolist() == [True, False]
    assert nulls.t.tolist() == [False, True]
    assert b.hasnull()
    assert not Batch(a=np.arange(3), n={"c": np.ones(2)}).hasnull()
    assert Batch(a=np.arange(2), z=None).hasnull()
    assert Batch(o=np.array([1, float("nan")], dtype=object)).hasnull()
    row = Batch(f=np.array([np.nan]))[0].isnull()
    assert row.f is np.True_ or row.f == np.True_


def test_dropnull() -> None:
    b = Batch(
        f=np.array([1.0, np.nan, 3.0, 4.0]),
        m=np.array([[1.0, 1.0], [1.0, 1.0], [np.nan, 1.0], [1.0, 1.0]]),
        n={"o": np.array([None, 1, 2, 3], dtype=object)},
        i=np.arange(4),
        e=Batch(),
    )
    kept = b.dropnull()
    assert kept.i.tolist() == [3]
    assert kept.n.o.tolist() == [3]
    assert kept.e == Batch()
    assert Batch(a=np.arange(3)).dropnull() == Batch(a=np.arange(3))
    assert Batch().dropnull() == Batch()


def test_isnull_torch() -> None:
    torch = pytest.importorskip("torch")
    b = Batch(t=torch.tensor([1.0, float("nan")]), i=torch.tensor([1, 2]))
    assert b.isnull().t.tolist() == [False, True]
    assert b.isnull().i.tolist() == [False, False]
    assert b.dropnull().i.tolist() == [1]


# --------------------------------------------------------------------------- arithmetic


def test_arithmetic_with_scalars() -> None:
    b = Batch(a=np.array([1.0, 2.0]), n={"c": np.array([2, 4])}, e=Batch(), z=None)
    assert (b + 1).a.tolist() == [2.0, 3.0]
    assert (b - 1).n.c.tolist() == [1, 3]
    assert (b * 2).n.c.tolist() == [4, 8]
    assert (b / 2).n.c.tolist() == [1.0, 2.0]
    assert (1 + b).a.tolist() == [2.0, 3.0]
    assert (10 - b).a.tolist() == [9.0, 8.0]
    assert (2 * b).a.tolist() == [2.0, 4.0]
    assert (4 / b).a.tolist() == [4.0, 2.0]
    assert (b + np.float32(1)).e == Batch() and (b + 1).z is None
    assert b.a.tolist() == [1.0, 2.0]  # out-of-place ops leave b alone


def test_arithmetic_with_batches_and_in_place() -> None:
    a = Batch(x=np.array([1.0, 2.0]), n={"y": np.array([3.0])})
    b = Batch(n={"y": np.array([1.0])}, x=np.array([10.0, 20.0]))
    s = a + b
    assert s.x.tolist() == [11.0, 22.0] and s.n.y.tolist() == [4.0]
    assert (b - a).x.tolist() == [9.0, 18.0]
    assert (a * b).n.y.tolist() == [3.0]
    assert (b / a).x.tolist() == [10.0, 10.0]
    x_arr = a.x
    a += b
    a *= 2
    a -= 1
    a /= 3
    assert a.x is x_arr
    assert a.x.tolist() == [7.0, 43.0 / 3]
    with pytest.raises(ValueError, match="'z'"):
        _ = a + Batch(x=np.zeros(2), n={"y": np.zeros(1)}, z=np.zeros(1))
    with pytest.raises(ValueError, match="'n'"):
        _ = a + Batch(x=np.zeros(2))
    with pytest.raises(TypeError):
        _ = a + "s"


# --------------------------------------------------------------------------- misc API


def test_constructor_signature_is_documented() -> None:
    import inspect

    params = inspect.signature(Batch).parameters
    assert list(params)[:2] == ["batch_dict", "copy"]
    assert params["copy"].default is False


def test_constructor_does_not_adopt_callers_dict() -> None:
    d = {"a": np.zeros(2)}
    b = Batch(d)
    b.x = 1
    assert b.__dict__ is not d and "x" not in d
    kw: dict[str, Any] = {"a": 1}
    b2 = Batch(**kw)
    b2.y = 2
    assert kw == {"a": 1}


def test_subclass_reserved_names_are_checked() -> None:
    class Sub(Batch):
        def extra_method(self) -> int:
            return 1

    assert Batch(extra_method=1).extra_method == 1  # a plain key for Batch
    with pytest.raises(ValueError, match="'extra_method'"):
        Sub(extra_method=1)
    s = Sub(a=1)
    with pytest.raises(ValueError, match="'extra_method'"):
        s.extra_method = 2  # type: ignore[method-assign, assignment]
    assert s.extra_method() == 1


def test_apply_values_transform() -> None:
    b = Batch(a=np.arange(3), n={"c": np.ones(2)}, e=Batch())
    doubled = b.apply_values_transform(lambda v: v * 2)
    assert doubled is not None
    assert doubled.a.tolist() == [0, 2, 4] and doubled.n.c.tolist() == [2.0, 2.0]
    assert doubled.e == Batch() and b.a.tolist() == [0, 1, 2]
    assert b.apply_values_transform(np.sum, inplace=True) is None
    assert type(b.a) is np.ndarray and b.a.shape == () and b.a == 3


def test_empty_and_empty_() -> None:
    b = Batch(a=np.arange(1, 4), o=np.array(["x", "y", "z"], dtype=object), n={"c": np.ones(3)})
    e = Batch.empty(b, 1)
    assert e.a.tolist() == [1, 0, 3] and e.o.tolist() == ["x", None, "z"]
    assert e.n.c.tolist() == [1.0, 0.0, 1.0]
    assert b.a.tolist() == [1, 2, 3]  # empty() copies
    assert b.empty_() is b
    assert b.a.tolist() == [0, 0, 0] and b.o.tolist() == [None, None, None]
    row = Batch(a=np.arange(1, 3))[1]
    row.empty_()
    assert row.a == 0 and type(row.a) is np.int64
