"""``to_numpy``, ``to_torch`` and ``to_torch_as``: the reference's value converters.

They take what Tianshou's take — arrays, tensors, numbers, ``None``, lists,
dicts and Batches (converted leaf by leaf, into a new Batch) — and import
torch only when a tensor has to be made: ``import replaybuf`` stays light.
"""

from __future__ import annotations

import copy
import sys
from numbers import Number
from typing import Any

import numpy as np

from replaybuf.batch import Batch
from replaybuf.batch._convert import import_torch, object_rows

__all__ = ["to_numpy", "to_torch", "to_torch_as"]


def _is_tensor(x: Any) -> bool:
    torch = sys.modules.get("torch")  # a tensor exists only if torch was imported
    return torch is not None and isinstance(x, torch.Tensor)


def to_numpy(x: Any) -> Any:
    """``x`` without torch tensors: tensors become arrays (detached, on the CPU).

    Numbers become 0-d arrays, ``None`` a 0-d object array, lists arrays (an
    object array if NumPy cannot make a numeric one), dicts and Batches a new
    Batch of arrays; arrays are returned as they are.

    Examples
    --------
    >>> to_numpy([1, 2])
    array([1, 2])
    >>> to_numpy({"a": 1.0}).a
    array(1.)
    """
    if isinstance(x, np.ndarray):
        return x
    if _is_tensor(x):
        return x.detach().cpu().numpy()
    if isinstance(x, np.number | np.bool_ | Number):
        return np.asanyarray(x)
    if x is None:
        return np.array(None, dtype=object)
    if isinstance(x, dict | Batch):
        out = Batch(x) if isinstance(x, dict) else copy.deepcopy(x)
        out.to_numpy_()
        return out
    if isinstance(x, list | tuple):
        if x and all(isinstance(v, dict | Batch) for v in x):
            return to_numpy(Batch.stack(list(x)))
        return object_rows(x)
    return np.asanyarray(x)


def to_torch(x: Any, dtype: Any = None, device: Any = "cpu") -> Any:
    """``x`` without NumPy arrays: numeric arrays and numbers become tensors on ``device``.

    ``dtype`` casts them when given; dicts and Batches give a new Batch of
    tensors. Object arrays and other objects raise TypeError. Needs torch
    (``pip install "replaybuf[torch]"``).

    Examples
    --------
    >>> to_torch(np.array([1.0, 2.0])).dtype
    torch.float64
    """
    torch = import_torch()
    if isinstance(x, dict | Batch):
        # A new Batch, so the caller's dict or Batch keeps its arrays.
        tree = Batch(x, copy=True) if isinstance(x, dict) else copy.deepcopy(x)
        tree.to_torch_(dtype, device)
        return tree
    if isinstance(x, list | tuple):
        # What NumPy makes of it (a Batch for a list of dicts), then converted as that.
        return to_torch(to_numpy(x), dtype, device)
    tensor = _leaf_tensor(torch, x)
    if dtype is not None:
        tensor = tensor.type(dtype)
    return tensor.to(device)


def _leaf_tensor(torch: Any, x: Any) -> Any:
    """One value as a tensor, before any cast: tensors as they are, numeric arrays and
    scalars through ``torch.from_numpy`` (sharing an array's memory)."""
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, np.number | np.bool_ | Number):
        x = np.asanyarray(x)  # a 0-d array of NumPy's dtype for it (float64 for a float)
    if isinstance(x, np.ndarray) and issubclass(x.dtype.type, np.bool_ | np.number):
        return torch.from_numpy(x)
    raise TypeError(f"object {x!r} of type {type(x).__name__} cannot be converted to torch")


def to_torch_as(x: Any, y: Any) -> Any:
    """:func:`to_torch` with the dtype and device of the tensor ``y``.

    Examples
    --------
    >>> import torch
    >>> to_torch_as(np.zeros(2), torch.zeros(1, dtype=torch.float16)).dtype
    torch.float16
    """
    torch = import_torch()
    if not isinstance(y, torch.Tensor):
        raise TypeError(f"to_torch_as: y must be a torch.Tensor, got {type(y).__name__}")
    return to_torch(x, dtype=y.dtype, device=y.device)
