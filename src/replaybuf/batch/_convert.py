"""Key checks, value conversion and text output for :class:`replaybuf.batch.Batch`.

The general (slower) paths behind the constructor, ``__setattr__`` and
``update``; the constructor's own loop handles the common value types itself.
Also the small leaf helpers (blank values, shapes, torch) the other modules share.

This module sits below the one that defines ``Batch``: the functions that build
nested Batches take the class as their ``batch_cls`` argument (always ``Batch``).
"""

from __future__ import annotations

import copy as _copy
import sys
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from replaybuf.batch import _core
from replaybuf.batch._core import (
    _FAST_SCALARS,
    _LAST_NUMBER_DTYPE,
    _VALID_KEYS_MAX,
    BatchBase,
    _ndarray,
    _new,
    _torch_tensor_type,
)

if TYPE_CHECKING:
    from replaybuf.batch._batch import Batch

# Assigned, not imported by name, for the faster method calls on it (see ._batch).
_VALID_KEYS = _core._VALID_KEYS
# Numbers become 0-d arrays; text (str, bytes) stays a Python object, as the reference keeps it.
_SCALARS = (bool, int, float, complex, np.generic)


def is_blank(v: Any) -> bool:
    """None or a Batch without any leaf: a placeholder, not data."""
    return v is None or (isinstance(v, BatchBase) and v.is_empty(recurse=True))


def shape_of(v: Any) -> tuple[int, ...]:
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


def is_tensor(value: Any) -> bool:
    tensor = _torch_tensor_type()
    return tensor is not None and isinstance(value, tensor)


def tensor_to_numpy(value: Any, key: str) -> np.ndarray:
    """A torch tensor as a NumPy array (detached, on the CPU), or a TypeError naming ``key``.

    NumPy has no bfloat16, no float8 and no complex32: such tensors are widened
    to float32 (complex64), which holds every one of their values exactly, so
    nothing is lost. A tensor of any other dtype NumPy lacks is refused.
    """
    t = value.detach().cpu().resolve_conj().resolve_neg()
    try:
        return t.numpy()
    except TypeError:
        pass  # a dtype NumPy lacks
    torch = sys.modules["torch"]
    if t.is_complex() and t.element_size() <= 4:
        return t.to(torch.complex64).numpy()
    if t.is_floating_point() and t.element_size() <= 2:
        return t.to(torch.float32).numpy()
    raise TypeError(
        f"key '{key}': torch dtype {t.dtype} has no NumPy equivalent; convert the tensor first"
    )


def check_keys(cls: type, keys: Any, cache: bool) -> None:
    """Raise ValueError for the first key that is not a valid key of ``cls`` Batches.

    With ``cache`` (only for ``Batch`` itself: a subclass may reserve more
    names), the keys that pass are remembered in ``_VALID_KEYS``.
    """
    reserved = reserved_names(cls)
    for key in keys:
        if not isinstance(key, str):
            raise ValueError(f"Batch keys must be str, got {key!r} of type {type(key).__name__}")
        if key.startswith("_"):
            raise ValueError(f"Batch key {key!r} must not start with '_'")
        if key in reserved:
            raise ValueError(
                f"Batch key {key!r} would shadow the Batch attribute {cls.__name__}.{key}; "
                "use another name"
            )
        # "batch_dict" must keep taking the general path of __init__
        if cache and key != "batch_dict" and len(_VALID_KEYS) < _VALID_KEYS_MAX:
            _VALID_KEYS.add(key)


def reserved_names(cls: type) -> frozenset[str]:
    names: frozenset[str] | None = cls.__dict__.get("_reserved_names_")
    if names is None:
        names = frozenset(n for n in dir(cls) if not n.startswith("_"))
        type.__setattr__(cls, "_reserved_names_", names)
    return names


def convert(batch_cls: type[Batch], key: str, value: Any, copy: bool) -> Any:
    """Turn one user value into a Batch leaf or nested ``batch_cls`` (the general path)."""
    if isinstance(value, _ndarray):
        if value.dtype.kind == "O":
            if value.ndim == 1 and value.size and _all_empty_dicts(value.tolist()):
                # Per-row empty dicts (np.array([{}] * n, dtype=object), as the
                # reference's examples write info): stacking them gives nothing.
                return _new(batch_cls)
            if value.ndim >= 1 and len(value) > 0 and all_mappings(value):
                return batch_cls.stack(list(value))
            return _copy.deepcopy(value) if copy else value
        if value.dtype.kind in "US":
            return text_objects(value)
        return value.copy() if copy else value
    if isinstance(value, BatchBase):
        return value.copy(deep=True) if copy else value
    if isinstance(value, Mapping):
        if not value:
            return _new(batch_cls)
        return batch_cls._from_dict(convert_mapping(batch_cls, batch_cls, value, copy))
    if value is None:
        return None
    if isinstance(value, str | bytes):
        # Immutable: nothing to copy. A NumPy str_/bytes_ becomes the Python value.
        if isinstance(value, np.generic):
            return value.item()
        return value
    if isinstance(value, _SCALARS):
        return np.array(value)
    if isinstance(value, list | tuple):
        if value and all_mappings(value):
            return batch_cls.stack(value)
        stacked = stacked_tensors(value, key)
        if stacked is not None:
            return stacked
        arr = object_rows(value, key)
        if arr.dtype.kind in "US":
            return text_objects(arr)
        return _copy.deepcopy(arr) if copy and arr.dtype.kind == "O" else arr
    if is_tensor(value):
        return value.clone() if copy else value
    # Any other Python object (an environment, a custom class in ``info``) is kept
    # as it is, as the reference keeps it; saving refuses it, naming the key.
    return _copy.deepcopy(value) if copy else value


def text_objects(arr: np.ndarray) -> Any:
    """A str/bytes array as an object array of Python strings (a 0-d one as the string).

    Fixed-width text arrays cut longer strings written into them later (row
    assignment, ``stack``/``cat`` with them): object arrays never do.
    """
    out = arr.astype(object)
    return out.item() if out.ndim == 0 else out


def stacked_tensors(value: list[Any] | tuple[Any, ...], key: str) -> Any:
    """A list of torch tensors as one tensor stacked along a new first axis, as the
    reference stores it (None when ``value`` is not a non-empty list of tensors only).

    Raises TypeError naming ``key`` when the tensors' shapes differ.
    """
    tensor = _torch_tensor_type()
    if tensor is None or not value or not all(isinstance(v, tensor) for v in value):
        return None
    shapes = {tuple(v.shape) for v in value}
    if len(shapes) > 1:
        raise TypeError(
            f"key '{key}': a list of tensors of different shapes {sorted(shapes)} cannot be "
            "stacked into one tensor; pad them to one shape or store them as separate keys"
        )
    return sys.modules["torch"].stack(list(value))


def object_rows(value: list[Any] | tuple[Any, ...], key: str | None = None) -> np.ndarray:
    """A list as an array: numeric when NumPy can, else a 1-d object array of its items.

    Ragged nested lists and lists of mixed objects become one object entry per
    item, as the reference stores them. Torch tensors are never kept inside an
    object array (nothing could convert or save it): such a list is a TypeError
    (naming ``key`` when given).
    """
    try:
        arr = np.array(value)
    except ValueError:  # ragged: NumPy refuses to guess
        arr = None
    if arr is not None and arr.dtype.kind != "O":
        return arr
    tensor = _torch_tensor_type()
    if tensor is not None and any(isinstance(v, tensor) for v in value):
        where = "" if key is None else f"key '{key}': "
        raise TypeError(
            f"{where}a list that holds torch tensors must become one array or tensor: "
            "its items have different shapes or mix tensors with other values"
        )
    rows = np.empty(len(value), dtype=object)
    for i, item in enumerate(value):
        rows[i] = item
    return rows


def has_data(batches: Any) -> bool:
    """Whether any of ``batches`` has a key (non-Batch items count: they error later)."""
    return any(not isinstance(b, Mapping | BatchBase) or len(b.keys()) > 0 for b in batches)


def _all_empty_dicts(values: list[Any]) -> bool:
    for v in values:
        if type(v) is not dict or v:
            return False
    return True


def all_mappings(values: Any) -> bool:
    return all(isinstance(v, Mapping | BatchBase) for v in values)


def convert_mapping(
    batch_cls: type[Batch], cls: type, src: Mapping[Any, Any], copy: bool
) -> dict[str, Any]:
    """Validate the keys of ``src`` for ``cls`` and convert its values into a fresh data dict.

    ``cls`` is ``batch_cls`` or a subclass of it; nested values become
    ``batch_cls`` Batches either way.
    """
    if cls is not batch_cls or not _VALID_KEYS.issuperset(src):
        check_keys(cls, src, cls is batch_cls)
    if copy:
        return {k: convert(batch_cls, k, v, True) for k, v in src.items()}
    out: dict[str, Any] = {}
    for k, v in src.items():
        t = type(v)
        if t is _ndarray:
            out[k] = v if v.dtype.num <= _LAST_NUMBER_DTYPE else convert(batch_cls, k, v, False)
        elif t in _FAST_SCALARS:
            out[k] = np.array(v)
        elif t is batch_cls:
            out[k] = v
        elif t is dict and not v:
            out[k] = _new(batch_cls)
        else:
            out[k] = convert(batch_cls, k, v, False)
    return out


def leaf_shapes(d: dict[str, Any], out: list[tuple[int, ...]]) -> None:
    for v in d.values():
        if isinstance(v, BatchBase):
            leaf_shapes(v.__dict__, out)
        elif v is not None:
            out.append(tuple(getattr(v, "shape", ())))


def _leaf_repr(v: Any) -> str:
    if isinstance(v, np.number | np.bool_):
        return str(v)  # the spec prints ``step: 0``, not ``np.int64(0)``
    if isinstance(v, np.generic):
        return repr(v.item())
    return repr(v)


def format_batch(b: BatchBase, level: int) -> str:
    d = b.__dict__
    name = type(b).__name__
    if not d:
        return f"{name}()"
    pad = "    " * (level + 1)
    parts = [f"{name}(\n"]
    for k, v in d.items():
        if isinstance(v, BatchBase):
            text = format_batch(v, level + 1)
        else:
            text = _leaf_repr(v)
            if "\n" in text:
                # keep continuation lines inside this block, aligned after "key: "
                first, *rest = text.split("\n")
                cont = pad + " " * (len(k) + 2)
                text = "\n".join([first, *(cont + line if line else "" for line in rest)])
        parts.append(f"{pad}{k}: {text},\n")
    parts.append("    " * level + ")")
    return "".join(parts)
