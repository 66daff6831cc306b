"""The heavier ``Batch`` operations: stack, cat, row assignment, copies, nulls, arithmetic.

Kept apart from :mod:`replaybuf.batch` so that module stays about the hot
paths (construction, attribute access, indexing).  Everything here works on
the data dicts (``batch.__dict__``) directly.
"""

from __future__ import annotations

import copy as _copy
import operator
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

import numpy as np

from replaybuf.batch import Batch, _convert, _from_dict, _min_len, _torch_tensor_type

_B = TypeVar("_B", bound=Batch)
_MISSING: Any = object()
_NUMBER_TYPES = (int, float, complex, bool, np.number, np.bool_)


def _is_blank(v: Any) -> bool:
    """None or a Batch without any leaf: a placeholder, not data."""
    return v is None or (isinstance(v, Batch) and v.is_empty(recurse=True))


def _shape(v: Any) -> tuple[int, ...]:
    return tuple(getattr(v, "shape", ()))


def import_torch() -> Any:
    """Import torch, or raise ImportError telling how to install it."""
    try:
        import torch
    except ImportError as exc:
        raise ImportError(
            'this Batch operation needs PyTorch: pip install "replaybuf[torch]"'
        ) from exc
    return torch


# --------------------------------------------------------------------------- stack / cat


def _as_data(items: Any, where: str) -> list[dict[str, Any]]:
    """The data dicts of the non-empty Batches/dicts in ``items``."""
    if isinstance(items, Mapping | Batch):
        raise ValueError(f"Batch.{where} expects a sequence of Batches or dicts")
    out = []
    for i, x in enumerate(items):
        if isinstance(x, Batch):
            d = x.__dict__
        elif isinstance(x, Mapping):
            d = Batch(x).__dict__
        else:
            raise ValueError(
                f"Batch.{where} expects Batches or dicts, got {type(x).__name__} at position {i}"
            )
        if d:
            out.append(d)
    return out


def _alloc(path: str, proto: Any, n: int, stack: bool) -> Any:
    """Zeros (None for object dtype) for ``n`` rows shaped like ``proto``.

    ``stack``: ``proto`` is one row; else ``proto`` has a row axis to drop.
    """
    if isinstance(proto, Batch):
        return Batch._from_dict(
            {
                k: Batch() if _is_blank(v) and v is not None else _alloc(f"{path}.{k}", v, n, stack)
                for k, v in proto.__dict__.items()
            }
        )
    tensor = _torch_tensor_type()
    if tensor is not None and isinstance(proto, tensor):
        torch = import_torch()
        dims = tuple(proto.shape) if stack else tuple(proto.shape[1:])
        return torch.zeros((n, *dims), dtype=proto.dtype, device=proto.device)
    arr = proto if isinstance(proto, np.ndarray | np.generic) else np.asarray(proto)
    if not stack and arr.ndim == 0:
        raise ValueError(f"key {path!r} holds a 0-d value, which cannot be concatenated")
    shape = (n, *arr.shape) if stack else (n, *arr.shape[1:])
    if arr.dtype.kind == "O" or not isinstance(proto, np.ndarray | np.generic):
        return np.full(shape, None, dtype=object)
    return np.zeros(shape, dtype=arr.dtype)


def _fill_partial(
    where: str, path: str, vals: list[Any], rows: list[Any], n: int, stack: bool
) -> Any:
    buf = _alloc(path, vals[0], n, stack)
    for row, v in zip(rows, vals, strict=True):
        try:
            buf[row] = v
        except (ValueError, TypeError, IndexError, RuntimeError) as exc:
            raise ValueError(
                f"Batch.{where}: cannot combine the values of key {path!r}: {exc}"
            ) from exc
    return buf


def _keys_in_order(ds: list[dict[str, Any]]) -> list[str]:
    seen: dict[str, None] = {}
    for d in ds:
        seen.update(dict.fromkeys(d))
    return list(seen)


def stack_dicts(items: Sequence[Any], axis: int) -> dict[str, Any]:
    """Data dict of the Batches/dicts ``items`` stacked along a new ``axis``."""
    return _stack(_as_data(items, "stack"), axis, "")


def _stack(ds: list[dict[str, Any]], axis: int, path: str) -> dict[str, Any]:
    n = len(ds)
    out: dict[str, Any] = {}
    for k in _keys_in_order(ds):
        p = path + k
        vals, rows = [], []
        for i, d in enumerate(ds):
            v = d.get(k, _MISSING)
            if v is _MISSING or (isinstance(v, Batch) and not v.__dict__):
                continue
            vals.append(v)
            rows.append(i)
        if not vals:
            out[k] = Batch()
        elif len(vals) == n:
            out[k] = _stack_values(p, vals, axis)
        elif axis != 0:
            raise ValueError(
                f"Batch.stack: key {p!r} is missing from some batches; filling it in "
                f"needs axis=0, got axis={axis}"
            )
        else:
            out[k] = _fill_partial("stack", p, vals, rows, n, stack=True)
    return out


def _stack_values(path: str, vals: list[Any], axis: int) -> Any:
    n_batches = sum(isinstance(v, Batch) for v in vals)
    if n_batches:
        if n_batches != len(vals):
            raise ValueError(f"Batch.stack: key {path!r} mixes nested Batches and other values")
        return Batch._from_dict(_stack([v.__dict__ for v in vals], axis, path + "."))
    tensor = _torch_tensor_type()
    if tensor is not None and all(isinstance(v, tensor) for v in vals):
        return import_torch().stack(vals, axis)
    try:
        return np.stack(vals, axis)
    except ValueError as exc:
        shapes = sorted({_shape(v) for v in vals})
        if len(shapes) > 1:
            raise ValueError(
                f"Batch.stack: the values of key {path!r} have different shapes {shapes}"
            ) from exc
        raise ValueError(f"Batch.stack failed for key {path!r}: {exc}") from exc


def _signature(d: dict[str, Any]) -> dict[str, Any]:
    """Key structure; an empty nested Batch or a leaf both map to None."""
    return {
        k: _signature(v.__dict__) if isinstance(v, Batch) and v.__dict__ else None
        for k, v in d.items()
    }


def _signature_diff(a: dict[str, Any], b: dict[str, Any], path: str = "") -> list[str]:
    diffs = []
    for k in a.keys() - b.keys():
        diffs.append(f"missing {path + k!r}")
    for k in b.keys() - a.keys():
        diffs.append(f"extra {path + k!r}")
    for k in a.keys() & b.keys():
        x, y = a[k], b[k]
        if isinstance(x, dict) and isinstance(y, dict):
            diffs.extend(_signature_diff(x, y, f"{path}{k}."))
        elif isinstance(x, dict) or isinstance(y, dict):
            diffs.append(f"{path + k!r} is a nested Batch in only one of them")
    return sorted(diffs)


def cat_dicts(items: Sequence[Any]) -> dict[str, Any]:
    """Data dict of the Batches/dicts ``items`` concatenated along the row axis."""
    ds = _as_data(items, "cat")
    if not ds:
        return {}
    first = _signature(ds[0])
    for i, d in enumerate(ds[1:], 1):
        sig = _signature(d)
        if sig != first:
            raise ValueError(
                "Batch.cat needs batches with the same keys; batch "
                f"{i} differs from batch 0: {', '.join(_signature_diff(first, sig))}"
            )
    lens = []
    for d in ds:
        try:
            n = _min_len(d)
        except TypeError as exc:
            raise ValueError(f"Batch.cat cannot concatenate 0-d values: {exc}") from exc
        lens.append(n or 0)
    return _cat(ds, lens, "")


def _cat(ds: list[dict[str, Any]], lens: list[int], path: str) -> dict[str, Any]:
    bounds = [0]
    for n in lens:
        bounds.append(bounds[-1] + n)
    out: dict[str, Any] = {}
    for k in ds[0]:
        p = path + k
        vals, rows = [], []
        for i, d in enumerate(ds):
            v = d[k]
            if not (isinstance(v, Batch) and not v.__dict__):
                vals.append(v)
                rows.append(slice(bounds[i], bounds[i + 1]))
        if not vals:
            out[k] = Batch()
        elif len(vals) == len(ds):
            out[k] = _cat_values(p, vals, lens)
        else:
            out[k] = _fill_partial("cat", p, vals, rows, bounds[-1], stack=False)
    return out


def _cat_values(path: str, vals: list[Any], lens: list[int]) -> Any:
    if isinstance(vals[0], Batch):
        return Batch._from_dict(_cat([v.__dict__ for v in vals], lens, path + "."))
    tensor = _torch_tensor_type()
    if tensor is not None and all(isinstance(v, tensor) for v in vals):
        return import_torch().cat(vals)
    if any(len(_shape(v)) == 0 for v in vals):
        raise ValueError(f"Batch.cat: key {path!r} holds a 0-d value, which cannot be concatenated")
    try:
        return np.concatenate(vals)
    except ValueError as exc:
        shapes = sorted({_shape(v) for v in vals})
        raise ValueError(
            f"Batch.cat: the values of key {path!r} have incompatible shapes {shapes}"
        ) from exc


# --------------------------------------------------------------------------- row assignment


def _fits(vshape: tuple[int, ...], tshape: tuple[int, ...]) -> bool:
    """Whether a value of ``vshape`` can be assigned into a slot of ``tshape``."""
    vs = list(vshape)
    while len(vs) > len(tshape) and vs[0] == 1:
        vs.pop(0)
    if len(vs) > len(tshape):
        return False
    return all(a in (1, b) for a, b in zip(reversed(vs), reversed(tshape), strict=False))


class _RowIndex:
    """The index of one row assignment, with the slot shapes it selects."""

    def __init__(self, index: Any) -> None:
        if type(index) is list:
            arr = np.asarray(index)
            index = arr.astype(np.intp) if arr.size == 0 else arr
        self.index = index
        # One leading axis consumed: lead shapes per row count can be cached.
        self.simple = not (
            isinstance(index, tuple)
            or index is Ellipsis
            or index is None
            or (isinstance(index, np.ndarray) and index.dtype.kind == "b" and index.ndim > 1)
        )
        self._lead: dict[int, tuple[int, ...]] = {}

    def lead(self, n: int, path: str) -> tuple[int, ...]:
        shape = self._lead.get(n)
        if shape is None:
            try:
                shape = np.empty(n, dtype=np.uint8)[self.index].shape
            except (IndexError, TypeError, ValueError) as exc:
                raise IndexError(
                    f"row index {self.index!r} does not fit key {path!r} with {n} rows: {exc}"
                ) from exc
            self._lead[n] = shape
        return shape

    def slot(self, shape: tuple[int, ...], path: str) -> tuple[int, ...]:
        if self.simple:
            return self.lead(shape[0], path) + shape[1:]
        try:
            return np.broadcast_to(np.empty((), dtype=np.uint8), shape)[self.index].shape
        except (IndexError, TypeError, ValueError) as exc:
            raise IndexError(
                f"row index {self.index!r} does not fit key {path!r} of shape {shape}: {exc}"
            ) from exc


class _Level:
    """One data dict of the target tree, with its row count found lazily."""

    def __init__(self, d: dict[str, Any], parent: _Level | None) -> None:
        self.d = d
        self.parent = parent
        self._n: Any = _MISSING

    def rows(self) -> int | None:
        if self._n is _MISSING:
            n = _min_len(self.d)
            self._n = n if n is not None else (self.parent.rows() if self.parent else None)
        result: int | None = self._n
        return result


def assign_rows(target: Batch, index: Any, value: Batch) -> None:
    """``target[index] = value``: check every leaf first, then allocate and write."""
    idx = _RowIndex(index)
    writes: list[tuple[Any, Any]] = []
    sets: list[tuple[dict[str, Any], str, Any]] = []
    _plan(_Level(target.__dict__, None), value.__dict__, idx, "", writes, sets)
    for d, key, v in sets:
        d[key] = v
    for arr, v in writes:
        arr[idx.index] = v


def _plan(
    level: _Level,
    vd: dict[str, Any],
    idx: _RowIndex,
    path: str,
    writes: list[tuple[Any, Any]],
    sets: list[tuple[dict[str, Any], str, Any]],
) -> None:
    td = level.d
    tensor = _torch_tensor_type()
    for k, v in vd.items():
        p = path + k
        if v is None:
            continue
        tv = td.get(k, _MISSING)
        if isinstance(v, Batch):
            if isinstance(tv, Batch):
                _plan(_Level(tv.__dict__, level), v.__dict__, idx, p + ".", writes, sets)
            elif tv is _MISSING or tv is None:
                nd: dict[str, Any] = {}
                sets.append((td, k, Batch._from_dict(nd)))
                # The new dict has no rows of its own: it borrows this level's.
                _plan(_Level(nd, level), v.__dict__, idx, p + ".", writes, sets)
            else:
                raise ValueError(
                    f"Batch row assignment: key {p!r} holds a {type(tv).__name__} here "
                    "but a Batch in the value"
                )
            continue
        vshape = _shape(v)
        if tv is _MISSING or _is_blank(tv):
            n = level.rows()
            if not n:
                raise ValueError(
                    f"Batch row assignment cannot create key {p!r}: the Batch has no rows"
                )
            if not idx.simple:
                raise ValueError(
                    f"Batch row assignment cannot create key {p!r} with index {index_repr(idx)}"
                )
            lead = idx.lead(n, p)
            row = vshape[len(lead) :]
            if not _fits(vshape, lead + row):
                raise ValueError(
                    f"Batch row assignment: value of key {p!r} has shape {vshape}, "
                    f"which does not fit the selected rows {lead}"
                )
            arr = _alloc_rows(v, (n, *row))
            sets.append((td, k, arr))
            writes.append((arr, v))
        elif isinstance(tv, Batch):
            raise ValueError(
                f"Batch row assignment: key {p!r} is a nested Batch here but a "
                f"{type(v).__name__} in the value"
            )
        elif isinstance(tv, np.ndarray) or (tensor is not None and isinstance(tv, tensor)):
            tshape = tuple(tv.shape)
            if not tshape:
                raise ValueError(f"Batch row assignment: key {p!r} holds a 0-d value here")
            slot = idx.slot(tshape, p)
            if not _fits(vshape, slot):
                raise ValueError(
                    f"Batch row assignment: value of key {p!r} has shape {vshape}, "
                    f"which does not fit the selected slot of shape {slot}"
                )
            if isinstance(tv, np.ndarray):
                v = _cast_for(p, v, tv.dtype)
            else:
                v = import_torch().as_tensor(np.asarray(v) if not isinstance(v, tensor) else v)
            writes.append((tv, v))
        else:
            raise TypeError(
                f"Batch row assignment: key {p!r} holds a {type(tv).__name__}, "
                "whose rows cannot be assigned"
            )


def index_repr(idx: _RowIndex) -> str:
    text = repr(idx.index)
    return text if len(text) <= 60 else text[:57] + "..."


def _alloc_rows(v: Any, shape: tuple[int, ...]) -> Any:
    """A zero-filled (None for objects) column of ``shape`` for values like ``v``."""
    tensor = _torch_tensor_type()
    if tensor is not None and isinstance(v, tensor):
        return import_torch().zeros(shape, dtype=v.dtype, device=v.device)
    dtype = getattr(v, "dtype", None)
    if dtype is None or dtype.kind == "O":
        return np.full(shape, None, dtype=object)
    return np.zeros(shape, dtype=dtype)


def _cast_for(path: str, v: Any, dtype: np.dtype[Any]) -> Any:
    """Convert ``v`` to ``dtype`` now, so a bad value fails before anything is written."""
    if getattr(v, "dtype", dtype) == dtype:
        return v
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.asarray(v, dtype=dtype)
    except (ValueError, TypeError) as exc:
        raise ValueError(
            f"Batch row assignment: value of key {path!r} cannot be converted to {dtype}: {exc}"
        ) from exc


# --------------------------------------------------------------------------- equality, copies


def tree_equal(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Same keys at every level and equal leaves (see :func:`leaf_equal`)."""
    if a.keys() != b.keys():
        return False
    for k, x in a.items():
        y = b[k]
        if isinstance(x, Batch) or isinstance(y, Batch):
            if not (isinstance(x, Batch) and isinstance(y, Batch)):
                return False
            if not tree_equal(x.__dict__, y.__dict__):
                return False
        elif not leaf_equal(x, y):
            return False
    return True


def _to_numpy_leaf(v: Any) -> Any:
    tensor = _torch_tensor_type()
    if tensor is not None and isinstance(v, tensor):
        return v.detach().cpu().numpy()
    return v


def leaf_equal(x: Any, y: Any) -> bool:
    """Equal shapes and values; NaN equals NaN; tensors compare through NumPy."""
    if x is None or y is None:
        return x is None and y is None
    a = np.asarray(_to_numpy_leaf(x))
    b = np.asarray(_to_numpy_leaf(y))
    if a.shape != b.shape:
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
    if isinstance(p, Batch) or isinstance(q, Batch):
        return isinstance(p, Batch) and isinstance(q, Batch) and tree_equal(p.__dict__, q.__dict__)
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
        if isinstance(v, Batch):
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
        k: _map_leaves(v, fn, f"{path}{k}.") if isinstance(v, Batch) else fn(path + k, v)
        for k, v in b.__dict__.items()
    }
    return _from_dict(type(b), out)


def _update_leaves(b: Batch, fn: Callable[[str, Any], Any], path: str = "") -> None:
    """Replace every leaf by ``fn(path, leaf)``, in place."""
    d = b.__dict__
    for k, v in d.items():
        if isinstance(v, Batch):
            _update_leaves(v, fn, f"{path}{k}.")
        else:
            d[k] = fn(path + k, v)


def apply_values(b: _B, fn: Callable[[Any], Any], inplace: bool) -> _B | None:
    """Apply ``fn`` to every leaf, converting its results like the constructor."""

    def leaf(path: str, v: Any) -> Any:
        return _convert(path, fn(v), False)

    if inplace:
        _update_leaves(b, leaf)
        return None
    return _map_leaves(b, leaf)


def empty_inplace(b: Batch, index: Any) -> None:
    """Zero (None for object dtype) the rows ``index`` of every leaf."""
    tensor = _torch_tensor_type()
    d = b.__dict__
    for k, v in d.items():
        if isinstance(v, Batch):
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


def to_numpy_inplace(b: Batch) -> None:
    """Turn every torch tensor leaf into a NumPy array."""
    _update_leaves(b, lambda _path, v: _to_numpy_leaf(v))


def to_torch_inplace(b: Batch, dtype: Any, device: Any) -> None:
    """Turn every leaf (arrays, NumPy scalars, tensors) into a tensor on ``device``."""
    torch = import_torch()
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
        torch = import_torch()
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
        if isinstance(v, Batch):
            if hasnull(v.__dict__):
                return True
        elif bool(_null_mask(v).any()):
            return True
    return False


def _null_rows(d: dict[str, Any], n: int, mask: np.ndarray) -> None:
    for v in d.values():
        if isinstance(v, Batch):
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
    if isinstance(other, Batch):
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
        if _is_blank(v):
            out[k] = v if inplace or v is None else copy_tree(v, False, None)
        elif isinstance(v, Batch):
            res = _scalar_leaves(v.__dict__, x, fn, inplace)
            out[k] = v if inplace else _from_dict(type(v), res)
        else:
            out[k] = fn(v, x)
    return out


def _zip_leaves(
    a: dict[str, Any], b: dict[str, Any], fn: Callable[[Any, Any], Any], path: str, inplace: bool
) -> Any:
    extra = [k for k, v in b.items() if k not in a and not _is_blank(v)]
    if extra:
        raise ValueError(
            f"Batch arithmetic: keys {[path + k for k in extra]} are only in the right operand"
        )
    out = a if inplace else {}
    for k, x in a.items():
        if _is_blank(x):
            out[k] = x if inplace or x is None else copy_tree(x, False, None)
            continue
        y = b.get(k)
        if _is_blank(y):
            raise ValueError(
                f"Batch arithmetic: key {path + k!r} is missing from the right operand"
            )
        if isinstance(x, Batch) and isinstance(y, Batch):
            res = _zip_leaves(x.__dict__, y.__dict__, fn, f"{path}{k}.", inplace)
            out[k] = x if inplace else _from_dict(type(x), res)
        elif isinstance(x, Batch) or isinstance(y, Batch):
            raise ValueError(
                f"Batch arithmetic: key {path + k!r} is a nested Batch on one side only"
            )
        else:
            out[k] = fn(x, y)
    return out
