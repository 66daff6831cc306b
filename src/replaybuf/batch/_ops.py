"""Structural ``Batch`` operations: stack, cat and row assignment.

Kept apart from the ``Batch`` class so its module stays about the hot paths
(construction, attribute access, indexing).  Everything here works on the data
dicts (``batch.__dict__``) directly.  The module sits below the one that
defines ``Batch``: the functions that build Batches take the class as their
``batch_cls`` argument (always ``Batch``).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from replaybuf.batch import _convert as _conv
from replaybuf.batch._core import BatchBase, _min_len, _torch_tensor_type

if TYPE_CHECKING:
    from replaybuf.batch._batch import Batch

_MISSING: Any = object()


# --------------------------------------------------------------------------- stack / cat


def _as_data(batch_cls: type[Batch], items: Any, where: str) -> list[dict[str, Any]]:
    """The data dicts of the non-empty Batches/dicts in ``items`` (dicts are converted)."""
    if isinstance(items, Mapping | BatchBase):
        raise ValueError(f"Batch.{where} expects a sequence of Batches or dicts")
    out = []
    for i, x in enumerate(items):
        if isinstance(x, BatchBase):
            d = x.__dict__
        elif isinstance(x, Mapping):
            d = batch_cls(x).__dict__
        else:
            raise ValueError(
                f"Batch.{where} expects Batches or dicts, got {type(x).__name__} at position {i}"
            )
        if d:
            out.append(d)
    return out


def _alloc(batch_cls: type[Batch], path: str, proto: Any, n: int, stack: bool) -> Any:
    """Zeros (None for object dtype) for ``n`` rows shaped like ``proto``.

    ``stack``: ``proto`` is one row; else ``proto`` has a row axis to drop.
    """
    if isinstance(proto, BatchBase):
        return batch_cls._from_dict(
            {
                k: batch_cls()
                if _conv.is_blank(v) and v is not None
                else _alloc(batch_cls, f"{path}.{k}", v, n, stack)
                for k, v in proto.__dict__.items()
            }
        )
    tensor = _torch_tensor_type()
    if tensor is not None and isinstance(proto, tensor):
        torch = _conv.import_torch()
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
    batch_cls: type[Batch],
    where: str,
    path: str,
    vals: list[Any],
    rows: list[Any],
    n: int,
    stack: bool,
) -> Any:
    buf = _alloc(batch_cls, path, vals[0], n, stack)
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


def stack_dicts(batch_cls: type[Batch], items: Sequence[Any], axis: int) -> dict[str, Any]:
    """Data dict of the Batches/dicts ``items`` stacked along a new ``axis``.

    Nested results are ``batch_cls`` Batches.
    """
    return _stack(batch_cls, _as_data(batch_cls, items, "stack"), axis, "")


def _stack(
    batch_cls: type[Batch], ds: list[dict[str, Any]], axis: int, path: str
) -> dict[str, Any]:
    n = len(ds)
    out: dict[str, Any] = {}
    for k in _keys_in_order(ds):
        p = path + k
        vals, rows = [], []
        for i, d in enumerate(ds):
            v = d.get(k, _MISSING)
            if v is _MISSING or (isinstance(v, BatchBase) and not v.__dict__):
                continue
            vals.append(v)
            rows.append(i)
        if not vals:
            out[k] = batch_cls()
        elif len(vals) == n:
            out[k] = _stack_values(batch_cls, p, vals, axis)
        elif axis != 0:
            raise ValueError(
                f"Batch.stack: key {p!r} is missing from some batches; filling it in "
                f"needs axis=0, got axis={axis}"
            )
        else:
            out[k] = _fill_partial(batch_cls, "stack", p, vals, rows, n, stack=True)
    return out


def _stack_values(batch_cls: type[Batch], path: str, vals: list[Any], axis: int) -> Any:
    n_batches = sum(isinstance(v, BatchBase) for v in vals)
    if n_batches:
        if n_batches != len(vals):
            raise ValueError(f"Batch.stack: key {path!r} mixes nested Batches and other values")
        return batch_cls._from_dict(_stack(batch_cls, [v.__dict__ for v in vals], axis, path + "."))
    tensor = _torch_tensor_type()
    if tensor is not None and all(isinstance(v, tensor) for v in vals):
        return _conv.import_torch().stack(vals, axis)
    try:
        stacked = np.stack(vals, axis)
    except ValueError as exc:
        shapes = sorted({_conv.shape_of(v) for v in vals})
        if len(shapes) > 1:
            raise ValueError(
                f"Batch.stack: the values of key {path!r} have different shapes {shapes}"
            ) from exc
        raise ValueError(f"Batch.stack failed for key {path!r}: {exc}") from exc
    # Python strings stack into a fixed-width text array: keep them objects, as on entry.
    return stacked.astype(object) if stacked.dtype.kind in "US" else stacked


def _signature(d: dict[str, Any]) -> dict[str, Any]:
    """Key structure; an empty nested Batch or a leaf both map to None."""
    return {
        k: _signature(v.__dict__) if isinstance(v, BatchBase) and v.__dict__ else None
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


def cat_dicts(batch_cls: type[Batch], items: Sequence[Any]) -> dict[str, Any]:
    """Data dict of the Batches/dicts ``items`` concatenated along the row axis.

    Nested results are ``batch_cls`` Batches.
    """
    ds = _as_data(batch_cls, items, "cat")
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
    return _cat(batch_cls, ds, lens, "")


def _cat(
    batch_cls: type[Batch], ds: list[dict[str, Any]], lens: list[int], path: str
) -> dict[str, Any]:
    bounds = [0]
    for n in lens:
        bounds.append(bounds[-1] + n)
    out: dict[str, Any] = {}
    for k in ds[0]:
        p = path + k
        vals, rows = [], []
        for i, d in enumerate(ds):
            v = d[k]
            if not (isinstance(v, BatchBase) and not v.__dict__):
                vals.append(v)
                rows.append(slice(bounds[i], bounds[i + 1]))
        if not vals:
            out[k] = batch_cls()
        elif len(vals) == len(ds):
            out[k] = _cat_values(batch_cls, p, vals, lens)
        else:
            out[k] = _fill_partial(batch_cls, "cat", p, vals, rows, bounds[-1], stack=False)
    return out


def _cat_values(batch_cls: type[Batch], path: str, vals: list[Any], lens: list[int]) -> Any:
    if isinstance(vals[0], BatchBase):
        return batch_cls._from_dict(_cat(batch_cls, [v.__dict__ for v in vals], lens, path + "."))
    tensor = _torch_tensor_type()
    if tensor is not None and all(isinstance(v, tensor) for v in vals):
        return _conv.import_torch().cat(vals)
    if any(len(_conv.shape_of(v)) == 0 for v in vals):
        raise ValueError(f"Batch.cat: key {path!r} holds a 0-d value, which cannot be concatenated")
    try:
        return np.concatenate(vals)
    except ValueError as exc:
        shapes = sorted({_conv.shape_of(v) for v in vals})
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


def assign_rows(batch_cls: type[Batch], target: BatchBase, index: Any, value: BatchBase) -> None:
    """``target[index] = value``: check every leaf first, then allocate and write.

    Nested Batches it has to create are ``batch_cls`` Batches.
    """
    idx = _RowIndex(index)
    writes: list[tuple[Any, Any]] = []
    sets: list[tuple[dict[str, Any], str, Any]] = []
    _plan(batch_cls, _Level(target.__dict__, None), value.__dict__, idx, "", writes, sets)
    for d, key, v in sets:
        d[key] = v
    for arr, v in writes:
        arr[idx.index] = v


def _plan(
    batch_cls: type[Batch],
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
        tv = td.get(k, _MISSING)
        if v is None:
            _plan_none(tv, idx, p, writes)
            continue
        if isinstance(v, BatchBase):
            if isinstance(tv, BatchBase):
                _plan(batch_cls, _Level(tv.__dict__, level), v.__dict__, idx, p + ".", writes, sets)
            elif tv is _MISSING or tv is None:
                nd: dict[str, Any] = {}
                sets.append((td, k, batch_cls._from_dict(nd)))
                # The new dict has no rows of its own: it borrows this level's.
                _plan(batch_cls, _Level(nd, level), v.__dict__, idx, p + ".", writes, sets)
            else:
                raise ValueError(
                    f"Batch row assignment: key {p!r} holds a {type(tv).__name__} here "
                    "but a Batch in the value"
                )
            continue
        vshape = _conv.shape_of(v)
        if tv is _MISSING or _conv.is_blank(tv):
            n = level.rows()
            if not n:
                raise ValueError(
                    f"Batch row assignment cannot create key {p!r}: the Batch has no rows"
                )
            if not idx.simple:
                raise ValueError(
                    f"Batch row assignment cannot create key {p!r} with index {_index_repr(idx)}"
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
        elif isinstance(tv, BatchBase):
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
                try:
                    v = _conv.import_torch().as_tensor(
                        v if isinstance(v, tensor) else np.asarray(v),
                        dtype=tv.dtype,
                        device=tv.device,
                    )
                except (TypeError, ValueError, RuntimeError) as exc:
                    raise ValueError(
                        f"Batch row assignment: value of key {p!r} cannot be converted to "
                        f"{tv.dtype}: {exc}"
                    ) from exc
            writes.append((tv, v))
        else:
            raise TypeError(
                f"Batch row assignment: key {p!r} holds a {type(tv).__name__}, "
                "whose rows cannot be assigned"
            )


def _plan_none(tv: Any, idx: _RowIndex, path: str, writes: list[tuple[Any, Any]]) -> None:
    """``None`` assigned to the rows of ``tv``: None in an object array, NaN in a float one.

    So ``b[i] = Batch.empty(b[i])`` clears object rows too. A key the target does
    not hold (or holds as a placeholder) is left alone: there is nothing to clear.
    """
    if tv is _MISSING or _conv.is_blank(tv):
        return
    tensor = _torch_tensor_type()
    fill: Any
    if isinstance(tv, np.ndarray) and tv.dtype.kind == "O":
        fill = None
    elif isinstance(tv, np.ndarray) and tv.dtype.kind in "fc":
        fill = np.nan
    elif (
        tensor is not None
        and isinstance(tv, tensor)
        and (tv.is_floating_point() or tv.is_complex())
    ):
        fill = float("nan")
    else:
        kind = getattr(tv, "dtype", type(tv).__name__)
        raise ValueError(
            f"Batch row assignment: the value of key {path!r} is None, which only an object "
            f"or floating-point array can hold; the key holds {kind} here"
        )
    if not tv.shape:
        raise ValueError(f"Batch row assignment: key {path!r} holds a 0-d value here")
    idx.slot(tuple(tv.shape), path)  # the index must fit before anything is written
    writes.append((tv, fill))


def _index_repr(idx: _RowIndex) -> str:
    text = repr(idx.index)
    return text if len(text) <= 60 else text[:57] + "..."


def _alloc_rows(v: Any, shape: tuple[int, ...]) -> Any:
    """A zero-filled (None for objects) column of ``shape`` for values like ``v``."""
    tensor = _torch_tensor_type()
    if tensor is not None and isinstance(v, tensor):
        return _conv.import_torch().zeros(shape, dtype=v.dtype, device=v.device)
    dtype = getattr(v, "dtype", None)
    if dtype is None or dtype.kind == "O":
        return np.full(shape, None, dtype=object)
    return np.zeros(shape, dtype=dtype)


def _cast_for(path: str, v: Any, dtype: np.dtype[Any]) -> Any:
    """Convert ``v`` to ``dtype`` now, so a bad value fails before anything is written."""
    if isinstance(v, np.ndarray | np.generic):
        if v.dtype == dtype:
            return v
    elif dtype.kind == "O":
        return v  # an object slot takes any Python value (a str) as it is
    # (not ``getattr(v, "dtype", None) == dtype``: NumPy finds float64 equal to None)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.asarray(v, dtype=dtype)
    except (ValueError, TypeError) as exc:
        raise ValueError(
            f"Batch row assignment: value of key {path!r} cannot be converted to {dtype}: {exc}"
        ) from exc
