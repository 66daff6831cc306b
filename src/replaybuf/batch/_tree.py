"""Whole-tree ``Batch`` operations: equality, copies, leaf maps, nulls, NumPy/torch, arithmetic.

Everything here walks the data dicts (``batch.__dict__``) directly.  New trees
take the class of the tree they come from (``type(b)``); only
:func:`apply_values`, which converts values like the constructor, takes the
``Batch`` class as its ``batch_cls`` argument.
"""

from __future__ import annotations

import copy as _copy
import operator
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from replaybuf.batch import _convert as _conv
from replaybuf.batch._core import BatchBase, _from_dict, _torch_tensor_type

if TYPE_CHECKING:
    from replaybuf.batch._batch import Batch

_B = TypeVar("_B", bound=BatchBase)
_NUMBER_TYPES = (int, float, complex, bool, np.number, np.bool_)


# --------------------------------------------------------------------------- equality, copies


def tree_equal(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Same keys at every level and equal leaves (see :func:`leaf_equal`)."""
    if a.keys() != b.keys():
        return False
    for k, x in a.items():
        y = b[k]
        if isinstance(x, BatchBase) or isinstance(y, BatchBase):
            if not (isinstance(x, BatchBase) and isinstance(y, BatchBase)):
                return False
            if not tree_equal(x.__dict__, y.__dict__):
                return False
        elif not leaf_equal(x, y):
            return False
    return True


def _to_numpy_leaf(v: Any, path: str = "?") -> Any:
    tensor = _torch_tensor_type()
    if tensor is not None and isinstance(v, tensor):
        return _conv.tensor_to_numpy(v, path)
    return v


def leaf_equal(x: Any, y: Any) -> bool:
    """Equal shapes, dtypes and values; NaN equals NaN; tensors compare through NumPy."""
    if x is None or y is None:
        return x is None and y is None
    a = np.asarray(_to_numpy_leaf(x))
    b = np.asarray(_to_numpy_leaf(y))
    # A different dtype is a different leaf (1 != 1.0), as in the reference.
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype.kind == "O" or b.dtype.kind == "O":
        return all(_object_equal(p, q) for p, q in zip(a.flat, b.flat, strict=True))
    nan = a.dtype.kind in "fc" and b.dtype.kind in "fc"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return bool(np.array_equal(a, b, equal_nan=nan))
    except (TypeError, ValueError):
        return False


def _object_equal(p: Any, q: Any) -> bool:
    if p is q:
        return True
    if isinstance(p, BatchBase) or isinstance(q, BatchBase):
        return (
            isinstance(p, BatchBase)
            and isinstance(q, BatchBase)
            and tree_equal(p.__dict__, q.__dict__)
        )
    if isinstance(p, np.ndarray) or isinstance(q, np.ndarray):
        return leaf_equal(p, q)
    if _is_nan(p) and _is_nan(q):
        return True
    try:
        return bool(p == q)
    except (TypeError, ValueError):
        return False


def _is_nan(v: Any) -> bool:
    return isinstance(v, float | complex | np.floating | np.complexfloating) and v != v


def copy_tree(b: _B, deep: bool, memo: dict[int, Any] | None) -> _B:
    """A new tree of Batches; leaves copied when ``deep``, else shared."""
    if memo is not None and id(b) in memo:
        found: _B = memo[id(b)]
        return found
    out: dict[str, Any] = {}
    result = _from_dict(type(b), out)
    if memo is not None:
        memo[id(b)] = result
    for k, v in b.__dict__.items():
        if isinstance(v, BatchBase):
            out[k] = copy_tree(v, deep, memo)
        elif not deep or v is None:
            out[k] = v
        elif memo is None and type(v) is np.ndarray and v.dtype.kind != "O":
            out[k] = v.copy()
        else:
            out[k] = _copy.deepcopy(v, memo)
    return result


def _map_leaves(b: _B, fn: Callable[[str, Any], Any], path: str = "") -> _B:
    """A new tree with ``fn(path, leaf)`` for every leaf."""
    out = {
        k: _map_leaves(v, fn, f"{path}{k}.") if isinstance(v, BatchBase) else fn(path + k, v)
        for k, v in b.__dict__.items()
    }
    return _from_dict(type(b), out)


def _update_leaves(b: BatchBase, fn: Callable[[str, Any], Any], path: str = "") -> None:
    """Replace every leaf by ``fn(path, leaf)``, in place."""
    d = b.__dict__
    for k, v in d.items():
        if isinstance(v, BatchBase):
            _update_leaves(v, fn, f"{path}{k}.")
        else:
            d[k] = fn(path + k, v)


def apply_values(
    batch_cls: type[Batch], b: _B, fn: Callable[[Any], Any], inplace: bool
) -> _B | None:
    """Apply ``fn`` to every leaf, converting its results like the constructor.

    Results that need a nested Batch (dicts, lists of dicts) get ``batch_cls`` ones.
    """

    def leaf(path: str, v: Any) -> Any:
        return _conv.convert(batch_cls, path, fn(v), False)

    if inplace:
        _update_leaves(b, leaf)
        return None
    return _map_leaves(b, leaf)


def empty_inplace(b: BatchBase, index: Any) -> None:
    """Zero (None for object dtype) the rows ``index`` of every leaf."""
    tensor = _torch_tensor_type()
    d = b.__dict__
    for k, v in d.items():
        if isinstance(v, BatchBase):
            empty_inplace(v, index)
        elif v is None:
            continue
        elif isinstance(v, np.ndarray) or (tensor is not None and isinstance(v, tensor)):
            fill = None if isinstance(v, np.ndarray) and v.dtype.kind == "O" else 0
            v[... if index is None else index] = fill
        elif isinstance(v, np.generic):
            d[k] = np.zeros((), dtype=v.dtype)[()]
        else:
            d[k] = None


# --------------------------------------------------------------------------- numpy / torch


def to_numpy_inplace(b: BatchBase) -> None:
    """Turn every torch tensor leaf into a NumPy array."""
    _update_leaves(b, lambda path, v: _to_numpy_leaf(v, path))


def to_torch_inplace(b: BatchBase, dtype: Any, device: Any) -> None:
    """Turn every leaf (arrays, NumPy scalars, tensors) into a tensor on ``device``."""
    torch = _conv.import_torch()
    dev = device if isinstance(device, torch.device) else torch.device(device)

    def leaf(path: str, v: Any) -> Any:
        if v is None:
            return None
        if isinstance(v, torch.Tensor):
            t = v
        else:
            arr = np.asarray(v)
            if arr.dtype.kind not in "biufc":
                raise TypeError(
                    f"Batch.to_torch: key {path!r} has dtype {arr.dtype}, which torch cannot hold"
                )
            try:
                t = torch.as_tensor(arr)
            except (ValueError, RuntimeError, TypeError):
                # e.g. negative strides, which torch refuses to share
                t = torch.as_tensor(np.ascontiguousarray(arr))
        return t.to(device=dev, dtype=dtype) if dtype is not None else t.to(device=dev)

    _update_leaves(b, leaf)


# --------------------------------------------------------------------------- nulls


def _object_null(v: Any) -> bool:
    return v is None or _is_nan(v)


def _null_mask(v: Any) -> Any:
    """Bool mask of the nulls of one leaf (an array, NumPy scalar or tensor)."""
    tensor = _torch_tensor_type()
    if tensor is not None and isinstance(v, tensor):
        torch = _conv.import_torch()
        if v.is_floating_point() or v.is_complex():
            return torch.isnan(v)
        return torch.zeros_like(v, dtype=torch.bool)
    if v is None:
        return np.array(True)
    arr = np.asarray(v)
    kind = arr.dtype.kind
    if kind in "fc":
        mask = np.isnan(arr)
    elif kind in "mM":
        mask = np.isnat(arr)
    elif kind == "O":
        mask = np.fromiter(map(_object_null, arr.flat), dtype=bool, count=arr.size)
        mask = mask.reshape(arr.shape)
    else:
        mask = np.zeros(arr.shape, dtype=bool)
    result: Any = mask
    return result if isinstance(v, np.ndarray) else result[()]


def isnull(b: _B) -> _B:
    """Same tree with a bool mask per leaf (True: NaN, None or NaT)."""
    return _map_leaves(b, lambda _path, v: _null_mask(v))


def hasnull(d: dict[str, Any]) -> bool:
    """Whether any leaf under ``d`` holds a null."""
    for v in d.values():
        if isinstance(v, BatchBase):
            if hasnull(v.__dict__):
                return True
        elif bool(_null_mask(v).any()):
            return True
    return False


def _null_rows(d: dict[str, Any], n: int, mask: np.ndarray) -> None:
    for v in d.values():
        if isinstance(v, BatchBase):
            _null_rows(v.__dict__, n, mask)
        elif v is not None:
            nulls = np.asarray(_to_numpy_leaf(_null_mask(v)))
            rows: Any = nulls.reshape(nulls.shape[0], -1).any(axis=1)
            mask |= rows[:n]


def dropnull(b: _B) -> _B:
    """The rows of ``b`` without nulls in any leaf (None leaves are ignored)."""
    if not b.__dict__:
        return copy_tree(b, True, None)
    n = len(b)
    mask = np.zeros(n, dtype=bool)
    _null_rows(b.__dict__, n, mask)
    return b[np.flatnonzero(~mask)]


# --------------------------------------------------------------------------- arithmetic

_BINARY: dict[str, Callable[[Any, Any], Any]] = {
    "add": operator.add,
    "sub": operator.sub,
    "mul": operator.mul,
    "truediv": operator.truediv,
    "radd": lambda a, b: b + a,
    "rsub": lambda a, b: b - a,
    "rmul": lambda a, b: b * a,
    "rtruediv": lambda a, b: b / a,
}
_INPLACE: dict[str, Callable[[Any, Any], Any]] = {
    "add": operator.iadd,
    "sub": operator.isub,
    "mul": operator.imul,
    "truediv": operator.itruediv,
}


def binary(b: _B, other: Any, op: str, inplace: bool) -> Any:
    """``b <op> other`` leaf by leaf, for a number or a Batch of the same keys.

    None leaves and empty nested Batches are left as they are.
    """
    fn = _INPLACE[op] if inplace else _BINARY[op]
    if isinstance(other, BatchBase):
        if op.startswith("r"):
            return NotImplemented
        out = _zip_leaves(b.__dict__, other.__dict__, fn, "", inplace)
    elif isinstance(other, _NUMBER_TYPES):
        out = _scalar_leaves(b.__dict__, other, fn, inplace)
    else:
        return NotImplemented
    return b if inplace else _from_dict(type(b), out)


def _scalar_leaves(d: dict[str, Any], x: Any, fn: Callable[[Any, Any], Any], inplace: bool) -> Any:
    out = d if inplace else {}
    for k, v in d.items():
        if _conv.is_blank(v):
            out[k] = v if inplace or v is None else copy_tree(v, False, None)
        elif isinstance(v, BatchBase):
            res = _scalar_leaves(v.__dict__, x, fn, inplace)
            out[k] = v if inplace else _from_dict(type(v), res)
        else:
            out[k] = fn(v, x)
    return out


def _zip_leaves(
    a: dict[str, Any], b: dict[str, Any], fn: Callable[[Any, Any], Any], path: str, inplace: bool
) -> Any:
    extra = [k for k, v in b.items() if k not in a and not _conv.is_blank(v)]
    if extra:
        raise ValueError(
            f"Batch arithmetic: keys {[path + k for k in extra]} are only in the right operand"
        )
    out = a if inplace else {}
    for k, x in a.items():
        if _conv.is_blank(x):
            out[k] = x if inplace or x is None else copy_tree(x, False, None)
            continue
        y = b.get(k)
        if _conv.is_blank(y):
            raise ValueError(
                f"Batch arithmetic: key {path + k!r} is missing from the right operand"
            )
        if isinstance(x, BatchBase) and isinstance(y, BatchBase):
            res = _zip_leaves(x.__dict__, y.__dict__, fn, f"{path}{k}.", inplace)
            out[k] = x if inplace else _from_dict(type(x), res)
        elif isinstance(x, BatchBase) or isinstance(y, BatchBase):
            raise ValueError(
                f"Batch arithmetic: key {path + k!r} is a nested Batch on one side only"
            )
        else:
            out[k] = fn(x, y)
    return out
