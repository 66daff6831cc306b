"""``Batch``: a tree of arrays with attribute access, row indexing and stacking.

A :class:`Batch` maps string keys to leaves (NumPy arrays, torch tensors or
``None``) or to nested Batches.  Every leaf shares a leading "row" axis, so
``b[idx]`` selects rows of all leaves at once.  The API mirrors Tianshou 2.x.

The data lives in the instance ``__dict__``: ``b.obs`` is a plain attribute
lookup, which matters because a Batch is built and read on every env step.

This module holds the class itself: the constructor's hot path, attribute and
row assignment, and the public methods, which hand the work to the helper
modules below it (:mod:`._convert`, :mod:`._ops`, :mod:`._tree`).  Storage,
row indexing and the mapping methods come from :class:`._core.BatchBase`.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import numpy as np

from replaybuf.batch import _convert as _conv
from replaybuf.batch import _core, _ops, _tree
from replaybuf.batch._core import (
    _FAST_SCALARS,
    _LAST_NUMBER_DTYPE,
    BatchBase,
    IndexType,
    _array,
    _from_dict,
    _ndarray,
    _new,
    _set,
)

# Bound by assignment, not by ``from ... import``: CPython 3.11 compiles
# ``name.method(...)`` on an imported name as an attribute load plus a call (it
# expects a module there), which builds a bound method on every call of the
# constructor's ``_VALID_KEYS.issuperset(kwargs)``.
_VALID_KEYS = _core._VALID_KEYS

_B = TypeVar("_B", bound="Batch")


class Batch(BatchBase):
    """A tree of arrays sharing a leading row axis, with attribute access.

    Parameters
    ----------
    batch_dict
        A dict or Batch of values, or a non-empty list/tuple of dicts/Batches
        (these are stacked into one Batch along a new first axis).
    copy
        Copy arrays (and deep-copy nested Batches) instead of keeping references.
    **kwargs
        More ``key=value`` pairs; they override keys of ``batch_dict``.

    Notes
    -----
    Values are converted: scalars become 0-d arrays, lists become arrays,
    dicts become nested Batches; arrays, tensors and Batches are kept.

    Examples
    --------
    >>> b = Batch(obs=np.array([1.0, 2.0]), act=0, info={"step": 10})
    >>> b.act
    array(0)
    >>> b.info.step
    array(10)
    """

    __hash__: ClassVar[None] = None  # type: ignore[assignment]

    if TYPE_CHECKING:

        def __init__(
            self,
            batch_dict: Mapping[str, Any]
            | Batch
            | Sequence[Mapping[str, Any] | Batch]
            | None = None,
            copy: bool = False,
            **kwargs: Any,
        ) -> None: ...

    else:

        def __init__(self, *args, **kwargs):
            # Hot path (one env step): only keyword data with known-good keys.
            # ``*args`` avoids CPython binding named parameters, which costs
            # more than the rest of this loop; "copy" and "batch_dict" are
            # never in _VALID_KEYS, so they always take the general path.
            if args or type(self) is not Batch or not _VALID_KEYS.issuperset(kwargs):
                self._init_general(args, kwargs)
                return
            # ``kwargs`` is a fresh dict we own: convert in place and adopt it.
            for k, v in kwargs.items():
                t = type(v)
                if t is _ndarray:
                    if v.dtype.num > _LAST_NUMBER_DTYPE:
                        kwargs[k] = _conv.convert(Batch, k, v, False)
                elif t in _FAST_SCALARS:
                    kwargs[k] = _array(v)
                elif t is dict:
                    kwargs[k] = (
                        _from_dict(Batch, _conv.convert_mapping(Batch, Batch, v, False))
                        if v
                        else _new(Batch)
                    )
                elif t is not Batch:
                    kwargs[k] = _conv.convert(Batch, k, v, False)
            _set(self, "__dict__", kwargs)

    def _init_general(self, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
        """``__init__`` with positional arguments, ``copy`` or an unchecked key."""
        if len(args) > 2:
            raise TypeError(f"Batch() takes at most 2 positional arguments ({len(args)} given)")
        batch_dict = args[0] if args else None
        copy = args[1] if len(args) > 1 else False
        if "batch_dict" in kwargs:
            if args:
                raise TypeError("Batch() got multiple values for argument 'batch_dict'")
            batch_dict = kwargs.pop("batch_dict")
        if "copy" in kwargs:
            if len(args) > 1:
                raise TypeError("Batch() got multiple values for argument 'copy'")
            copy = kwargs.pop("copy")
        data: dict[str, Any] = {}
        if batch_dict is not None:
            data.update(self._data_from(batch_dict, bool(copy)))
        if kwargs:
            data.update(_conv.convert_mapping(Batch, type(self), kwargs, bool(copy)))
        _set(self, "__dict__", data)

    def _data_from(self, batch_dict: Any, copy: bool) -> dict[str, Any]:
        if isinstance(batch_dict, Batch):
            return _conv.convert_mapping(Batch, type(self), batch_dict.__dict__, copy)
        if isinstance(batch_dict, Mapping):
            return _conv.convert_mapping(Batch, type(self), batch_dict, copy)
        if isinstance(batch_dict, list | tuple | _ndarray):
            items = list(batch_dict)
            if not _conv.all_mappings(items):
                raise TypeError("a list/tuple batch_dict must hold only dicts or Batches")
            # ``stack`` always builds new arrays, so ``copy`` needs no extra work.
            return _ops.stack_dicts(Batch, items, 0) if items else {}
        raise TypeError(
            f"batch_dict must be a dict, a Batch or a list of them, got {type(batch_dict).__name__}"
        )

    def __setattr__(self, key: str, value: Any) -> None:
        """Set ``self.key = value``, converting ``value`` like the constructor."""
        if type(self) is not Batch or key not in _VALID_KEYS:
            _conv.check_keys(type(self), (key,), type(self) is Batch)
        t = type(value)
        if (t is _ndarray and value.dtype.num <= _LAST_NUMBER_DTYPE) or t is Batch:
            self.__dict__[key] = value
        else:
            self.__dict__[key] = _conv.convert(Batch, key, value, False)

    def __setitem__(self, index: str | IndexType, value: Any) -> None:
        """Set key ``index`` (a str) or assign the rows ``index`` from a Batch or dict.

        Row assignment writes leaf by leaf; keys of ``value`` missing here are
        allocated (zeros, or None for object dtype).  Everything is checked
        before anything is written, so a failing assignment changes nothing.
        """
        if type(index) is str:
            setattr(self, index, value)
            return
        if isinstance(value, Mapping):
            value = Batch(value)
        elif not isinstance(value, Batch):
            raise ValueError(
                "row assignment needs a Batch or dict value, got "
                f"{type(value).__name__}; assign arrays per key instead"
            )
        _ops.assign_rows(Batch, self, index, value)

    @property
    def shape(self) -> list[int]:
        """The smallest size of each dimension over all leaves, for the dimensions every
        leaf has (``[]`` for an empty Batch); None and empty Batches are ignored.

        So ``shape[0] == len(self)`` and an index within ``shape`` is valid for every
        leaf, as in the reference.

        Examples
        --------
        >>> Batch(a=np.zeros((3, 4)), b=np.zeros((3, 4, 5))).shape
        [3, 4]
        >>> Batch(a=np.zeros((3, 4)), b=np.zeros((5, 2))).shape
        [3, 2]
        """
        shapes: list[tuple[int, ...]] = []
        _conv.leaf_shapes(self.__dict__, shapes)
        if not shapes:
            return []
        # zip stops at the leaf with the fewest dimensions
        return [int(min(dims)) for dims in zip(*shapes, strict=False)]

    def update(self, other: Mapping[str, Any] | Batch | None = None, **kwargs: Any) -> None:
        """Set the keys of ``other`` and ``kwargs`` (values converted, whole keys replaced).

        Examples
        --------
        >>> b = Batch(a=1)
        >>> b.update({"b": 2}, c=[3])
        >>> list(b.keys())
        ['a', 'b', 'c']
        """
        cls = type(self)
        if other is not None:
            src = other.__dict__ if isinstance(other, Batch) else other
            self.__dict__.update(_conv.convert_mapping(Batch, cls, src, False))
        if kwargs:
            self.__dict__.update(_conv.convert_mapping(Batch, cls, kwargs, False))

    def __repr__(self) -> str:
        return _conv.format_batch(self, 0)

    __str__ = __repr__

    def __eq__(self, other: object) -> bool:
        """Exact structural equality: same keys everywhere and equal leaves.

        Leaves are equal when they have the same shape, the same dtype and equal
        values, NaN equal to NaN; a tensor compares as the NumPy array it converts
        to, so it equals an array of the same dtype and values.

        Examples
        --------
        >>> Batch(a=[1, 2]) == Batch(a=(1, 2)), Batch(a=1) == Batch(a=1.0)
        (True, False)
        """
        if not isinstance(other, Batch):
            return NotImplemented
        return _tree.tree_equal(self.__dict__, other.__dict__)

    def copy(self: _B, deep: bool = True) -> _B:
        """A new Batch tree; ``deep`` also copies the arrays, else they are shared.

        Examples
        --------
        >>> a = Batch(x=np.zeros(2))
        >>> a.copy().x is a.x, a.copy(deep=False).x is a.x
        (False, True)
        """
        return _tree.copy_tree(self, deep, None)

    def __copy__(self: _B) -> _B:
        return _tree.copy_tree(self, False, None)

    def __deepcopy__(self: _B, memo: dict[int, Any]) -> _B:
        return _tree.copy_tree(self, True, memo)

    @staticmethod
    def stack(batches: Sequence[Mapping[str, Any] | Batch], axis: int = 0) -> Batch:
        """Stack Batches/dicts along a new ``axis``; see :meth:`stack_`.

        Examples
        --------
        >>> Batch.stack([Batch(a=1), Batch(a=2, b=3.0)])
        Batch(
            a: array([1, 2]),
            b: array([0., 3.]),
        )
        """
        return Batch._from_dict(_ops.stack_dicts(Batch, batches, axis))

    def stack_(self, batches: Sequence[Mapping[str, Any] | Batch], axis: int = 0) -> None:
        """Replace the data of ``self`` by ``stack([self, *batches], axis)``.

        Empty Batches are skipped.  A key missing from some Batches (or holding
        an empty Batch there) is filled with zeros (None for object dtype) in
        their rows; this needs ``axis=0``.
        """
        if not _conv.has_data(batches):
            return
        data = _ops.stack_dicts(Batch, [self, *batches] if self.__dict__ else batches, axis)
        self.__dict__.clear()
        self.__dict__.update(data)

    @staticmethod
    def cat(batches: Sequence[Mapping[str, Any] | Batch]) -> Batch:
        """Concatenate Batches/dicts along the row axis; see :meth:`cat_`.

        Examples
        --------
        >>> Batch.cat([Batch(a=np.zeros(2)), Batch(a=np.ones(1))]).a
        array([0., 0., 1.])
        """
        return Batch._from_dict(_ops.cat_dicts(Batch, batches))

    def cat_(
        self, batches: Mapping[str, Any] | Batch | Sequence[Mapping[str, Any] | Batch]
    ) -> None:
        """Replace the data of ``self`` by ``cat([self, *batches])``.

        Empty Batches are skipped; the others must have the same key
        structure, where a key holding an empty Batch in some of them is
        filled with zeros there.
        """
        if isinstance(batches, Mapping | Batch):
            batches = [batches]
        if not _conv.has_data(batches):
            return
        data = _ops.cat_dicts(Batch, [self, *batches] if self.__dict__ else batches)
        self.__dict__.clear()
        self.__dict__.update(data)

    def to_numpy(self: _B) -> _B:
        """A deep copy with every torch tensor turned into a NumPy array."""
        result = self.copy(deep=True)
        result.to_numpy_()
        return result

    def to_numpy_(self) -> None:
        """Turn every torch tensor into a NumPy array, in place."""
        _tree.to_numpy_inplace(self)

    def to_torch(self: _B, dtype: Any = None, device: Any = "cpu") -> _B:
        """A deep copy with every array turned into a torch tensor; see :meth:`to_torch_`."""
        result = self.copy(deep=True)
        result.to_torch_(dtype=dtype, device=device)
        return result

    def to_torch_(self, dtype: Any = None, device: Any = "cpu") -> None:
        """Turn every array into a torch tensor on ``device`` (cast to ``dtype`` if given).

        Raises ImportError if torch is not installed.
        """
        _tree.to_torch_inplace(self, dtype, device)

    def isnull(self: _B) -> _B:
        """Same tree with bool arrays: NaN (floats) or None/NaN (objects) is True.

        Examples
        --------
        >>> Batch(a=np.array([1.0, np.nan])).isnull().a
        array([False,  True])
        """
        return _tree.isnull(self)

    def hasnull(self) -> bool:
        """True if any leaf holds a null (see :meth:`isnull`)."""
        return _tree.hasnull(self.__dict__)

    def dropnull(self: _B) -> _B:
        """The rows where no leaf holds a null (leaves that are None are ignored)."""
        return _tree.dropnull(self)

    def apply_values_transform(self: _B, values_transform: Any, inplace: bool = False) -> _B | None:
        """Apply ``values_transform`` to every leaf; a new tree unless ``inplace``."""
        return _tree.apply_values(Batch, self, values_transform, inplace)

    def set_array_at_key(
        self,
        arr: Any,
        key: str,
        index: IndexType | None = None,
        default_value: float | None = None,
    ) -> None:
        """Set ``arr`` as the values of ``key``, at the rows ``index`` if given.

        Without ``index``, ``arr`` must have one row per row of the batch. With
        ``index`` and a new ``key``, the other rows get ``default_value`` cast to
        ``arr``'s dtype (``None`` gives NaN in a float array).

        Examples
        --------
        >>> b = Batch(a=np.arange(3))
        >>> b.set_array_at_key(np.array([1.5, 2.5]), "c", index=[0, 2])
        >>> b.c.tolist()
        [1.5, nan, 2.5]
        """
        arr = np.asarray(arr)
        if index is None:
            if arr.ndim == 0 or len(arr) != len(self):
                raise ValueError(
                    f"set_array_at_key: {key!r} needs {len(self)} rows, got shape {arr.shape}; "
                    "pass index= to set some rows and fill the rest"
                )
            self[key] = arr
            return
        if key in self.__dict__:
            existing = self.__dict__[key]
            if isinstance(existing, Batch):
                raise ValueError(f"set_array_at_key: {key!r} holds a nested Batch, not an array")
            existing[index] = arr
            return
        try:
            column = np.array([default_value] * len(self), dtype=arr.dtype)
        except (TypeError, ValueError) as exc:
            raise TypeError(
                f"set_array_at_key: cannot fill an array of dtype {arr.dtype} with "
                f"default_value={default_value!r}; pass another default or dtype"
            ) from exc
        if arr.ndim > 1:
            column = np.broadcast_to(
                column.reshape(-1, *(1,) * (arr.ndim - 1)), (len(self), *arr.shape[1:])
            ).copy()
        column[index] = arr
        self[key] = column

    def to_at_least_2d(self: _B) -> _B:
        """A new Batch whose arrays have at least 2 dimensions (``np.atleast_2d`` on each leaf).

        Examples
        --------
        >>> Batch(a=np.arange(3)).to_at_least_2d().a.shape
        (1, 3)
        """
        out = self.apply_values_transform(np.atleast_2d)
        assert out is not None
        return out

    def replace_empty_batches_by_none(self) -> None:
        """Replace every empty nested Batch by None, in place (recursively).

        Examples
        --------
        >>> b = Batch(a=1, info=Batch(), n={"x": Batch()})
        >>> b.replace_empty_batches_by_none()
        >>> b.info is None, b.n.x is None
        (True, True)
        """
        for key, value in list(self.__dict__.items()):
            if isinstance(value, Batch):
                if not value.__dict__:
                    self.__dict__[key] = None
                else:
                    value.replace_empty_batches_by_none()

    def empty_(self: _B, index: IndexType | None = None) -> _B:
        """Zero the rows ``index`` (all rows if None) of every leaf in place; returns self."""
        _tree.empty_inplace(self, index)
        return self

    @staticmethod
    def empty(batch: _B, index: IndexType | None = None) -> _B:
        """A deep copy of ``batch`` with the rows ``index`` zeroed."""
        return batch.copy(deep=True).empty_(index)

    def __add__(self: _B, other: Any) -> _B:
        return _tree.binary(self, other, "add", False)

    def __sub__(self: _B, other: Any) -> _B:
        return _tree.binary(self, other, "sub", False)

    def __mul__(self: _B, other: Any) -> _B:
        return _tree.binary(self, other, "mul", False)

    def __truediv__(self: _B, other: Any) -> _B:
        return _tree.binary(self, other, "truediv", False)

    def __radd__(self: _B, other: Any) -> _B:
        return _tree.binary(self, other, "radd", False)

    def __rsub__(self: _B, other: Any) -> _B:
        return _tree.binary(self, other, "rsub", False)

    def __rmul__(self: _B, other: Any) -> _B:
        return _tree.binary(self, other, "rmul", False)

    def __rtruediv__(self: _B, other: Any) -> _B:
        return _tree.binary(self, other, "rtruediv", False)

    def __iadd__(self: _B, other: Any) -> _B:
        return _tree.binary(self, other, "add", True)

    def __isub__(self: _B, other: Any) -> _B:
        return _tree.binary(self, other, "sub", True)

    def __imul__(self: _B, other: Any) -> _B:
        return _tree.binary(self, other, "mul", True)

    def __itruediv__(self: _B, other: Any) -> _B:
        return _tree.binary(self, other, "truediv", True)


_conv.reserved_names(Batch)
# Pickles and reprs name the public module, not this private one, so pickled
# Batches keep loading whatever this package's layout becomes.
Batch.__module__ = "replaybuf.batch"


def _documented_init(
    self: Batch,
    batch_dict: Mapping[str, Any] | Batch | Sequence[Mapping[str, Any] | Batch] | None = None,
    copy: bool = False,
    **kwargs: Any,
) -> None: ...


# help() and IDEs show the real parameters, not the hot path's (*args, **kwargs).
Batch.__init__.__signature__ = inspect.signature(_documented_init)  # type: ignore[attr-defined]
