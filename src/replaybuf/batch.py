"""``Batch``: a tree of arrays with attribute access, row indexing and stacking.

A :class:`Batch` maps string keys to leaves (NumPy arrays, torch tensors or
``None``) or to nested Batches.  Every leaf shares a leading "row" axis, so
``b[idx]`` selects rows of all leaves at once.  The API mirrors Tianshou 2.x.

The data lives in the instance ``__dict__``: ``b.obs`` is a plain attribute
lookup, which matters because a Batch is built and read on every env step.
"""

from __future__ import annotations

import inspect
import sys
from collections.abc import Iterator, Mapping, Sequence
from types import EllipsisType
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar, overload

import numpy as np

__all__ = ["Batch", "IndexType"]

IndexType = int | slice | EllipsisType | np.ndarray | Sequence[Any] | tuple[Any, ...]
_B = TypeVar("_B", bound="Batch")

_ndarray = np.ndarray
_OBJ = np.dtype(object)
_FAST_SCALARS = frozenset((bool, int, float))
_array = np.array
_new = object.__new__
_set = object.__setattr__
# Keys that already passed validation for plain ``Batch``; a set lookup per
# key is much cheaper than re-checking prefix and reserved names each time.
_VALID_KEYS: set[str] = set()
_VALID_KEYS_MAX = 4096


def _torch_tensor_type() -> Any:
    """``torch.Tensor`` if torch was already imported by someone, else None.

    Never imports torch itself: importing it costs seconds.
    """
    torch = sys.modules.get("torch")
    return None if torch is None else torch.Tensor


class _KeyPathError(Exception):
    """Carries the key path of a failing leaf up through nested Batches."""

    def __init__(self, path: list[str], error: Exception) -> None:
        super().__init__(str(error))
        self.path = path
        self.error = error


def _index_dict(d: dict[str, Any], index: Any, take: bool) -> dict[str, Any]:
    out: dict[str, Any] = {}
    k = ""
    try:
        for k, v in d.items():
            if type(v) is _ndarray:
                # take() beats fancy indexing on 2-D+ arrays, not on 1-D ones
                out[k] = v.take(index, 0) if take and v.ndim > 1 else v[index]
            elif isinstance(v, Batch):
                vd = v.__dict__
                out[k] = _from_dict(type(v), _index_dict(vd, index, take) if vd else {})
            elif v is None:
                out[k] = None
            else:
                out[k] = v[index]
    except _KeyPathError as exc:
        exc.path.insert(0, k)
        raise
    except (IndexError, TypeError, ValueError) as exc:
        raise _KeyPathError([k], exc) from exc
    return out


def _from_dict(cls: type[_B], d: dict[str, Any]) -> _B:
    b = _new(cls)
    _set(b, "__dict__", d)
    return b


def _normalize_index(index: Any) -> tuple[Any, bool]:
    """Return ``(index, take)``; ``take`` says ``ndarray.take(index, 0)`` is equivalent.

    ``take`` is several times faster than fancy indexing for a 1-D signed int
    index, the common case when sampling from a buffer.
    """
    t = type(index)
    if t is list:
        arr = np.asarray(index)
        if arr.size == 0:
            arr = arr.astype(np.intp)
        if arr.dtype.kind in "iub":
            index = arr
            t = _ndarray
    if t is _ndarray:
        return index, index.dtype.kind == "i"
    return index, False


def _leaf_len(path: str, v: Any) -> int | None:
    if v is None:
        return None
    if isinstance(v, Batch):
        return _min_len(v.__dict__, path + ".")
    shape: tuple[int, ...] = tuple(getattr(v, "shape", ()))
    if not shape:
        raise TypeError(f"Batch key {path!r} holds a 0-d value {v!r}, which has no length")
    return int(shape[0])


def _min_len(d: dict[str, Any], prefix: str = "") -> int | None:
    """Smallest leading dimension over the leaves; None if there are no sized leaves."""
    best: int | None = None
    for k, v in d.items():
        n: int | None
        if type(v) is _ndarray and v.ndim:
            n = v.shape[0]
        else:
            n = _leaf_len(prefix + k, v)
            if n is None:
                continue
        if best is None or n < best:
            best = n
    return best


class Batch:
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
                    if v.dtype is _OBJ:
                        kwargs[k] = _conv.convert(k, v, False)
                elif t in _FAST_SCALARS:
                    kwargs[k] = _array(v)
                elif t is dict:
                    kwargs[k] = (
                        _from_dict(Batch, _conv.convert_mapping(Batch, v, False))
                        if v
                        else _new(Batch)
                    )
                elif t is not Batch:
                    kwargs[k] = _conv.convert(k, v, False)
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
            data.update(_conv.convert_mapping(type(self), kwargs, bool(copy)))
        _set(self, "__dict__", data)

    def _data_from(self, batch_dict: Any, copy: bool) -> dict[str, Any]:
        if isinstance(batch_dict, Batch):
            return _conv.convert_mapping(type(self), batch_dict.__dict__, copy)
        if isinstance(batch_dict, Mapping):
            return _conv.convert_mapping(type(self), batch_dict, copy)
        if isinstance(batch_dict, list | tuple | _ndarray):
            items = list(batch_dict)
            if not _conv.all_mappings(items):
                raise TypeError("a list/tuple batch_dict must hold only dicts or Batches")
            # ``stack`` always builds new arrays, so ``copy`` needs no extra work.
            return _ops.stack_dicts(items, 0) if items else {}
        raise TypeError(
            f"batch_dict must be a dict, a Batch or a list of them, got {type(batch_dict).__name__}"
        )

    @classmethod
    def _from_dict(cls: type[_B], d: dict[str, Any]) -> _B:
        """Wrap a ready data dict without conversion or validation (internal fast path).

        The dict becomes the new Batch's storage; its values must already be
        arrays, tensors, None or Batches and its keys valid.
        """
        b = _new(cls)
        _set(b, "__dict__", d)
        return b

    if TYPE_CHECKING:
        # Only for type checkers: data keys are dynamic attributes.  At run time
        # there is no __getattr__, so attribute reads stay plain dict lookups.
        def __getattr__(self, key: str) -> Any: ...

    def __setattr__(self, key: str, value: Any) -> None:
        """Set ``self.key = value``, converting ``value`` like the constructor."""
        if type(self) is not Batch or key not in _VALID_KEYS:
            _conv.check_keys(type(self), (key,))
        t = type(value)
        if (t is _ndarray and value.dtype is not _OBJ) or t is Batch:
            self.__dict__[key] = value
        else:
            self.__dict__[key] = _conv.convert(key, value, False)

    def __delattr__(self, key: str) -> None:
        try:
            del self.__dict__[key]
        except KeyError:
            raise AttributeError(f"Batch has no key {key!r}") from None

    def __delitem__(self, key: str) -> None:
        del self.__dict__[key]

    def __contains__(self, key: object) -> bool:
        return key in self.__dict__

    @overload
    def __getitem__(self, index: str) -> Any: ...

    @overload
    def __getitem__(self: _B, index: IndexType) -> _B: ...

    def __getitem__(self, index: Any) -> Any:
        """Return the value of key ``index`` (a str), or a new Batch of the selected rows.

        Examples
        --------
        >>> b = Batch(a=np.arange(4), n=Batch(c=np.arange(8).reshape(4, 2)))
        >>> b[[0, 2]].n.c
        array([[0, 1],
               [4, 5]])
        """
        if type(index) is str:
            return self.__dict__[index]
        d = self.__dict__
        if not d:
            raise IndexError("cannot index an empty Batch")
        idx, take = _normalize_index(index)
        try:
            return _from_dict(type(self), _index_dict(d, idx, take))
        except _KeyPathError as exc:
            err = exc.error
            cls = IndexError if isinstance(err, IndexError) else type(err)
            if cls not in (IndexError, TypeError, ValueError):
                cls = ValueError
            raise cls(f"Batch index {index!r} failed at key {'.'.join(exc.path)!r}: {err}") from err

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
        _ops.assign_rows(self, index, value)

    def __len__(self) -> int:
        """Smallest leading dimension over all leaves (None and empty Batches ignored).

        Raises TypeError naming the key when a leaf is 0-d.
        """
        n = _min_len(self.__dict__)
        return 0 if n is None else n

    def __iter__(self: _B) -> Iterator[_B]:
        for i in range(len(self)):
            yield self[i]

    @property
    def shape(self) -> list[int]:
        """Leading dimensions common to every leaf (``[]`` for an empty Batch).

        Examples
        --------
        >>> Batch(a=np.zeros((3, 4)), b=np.zeros((3, 4, 5))).shape
        [3, 4]
        """
        shapes: list[tuple[int, ...]] = []
        _conv.leaf_shapes(self.__dict__, shapes)
        if not shapes:
            return []
        common: list[int] = []
        for dims in zip(*shapes, strict=False):
            if any(x != dims[0] for x in dims):
                break
            common.append(int(dims[0]))
        return common

    def keys(self) -> Any:
        """Top-level keys (a dict keys view)."""
        return self.__dict__.keys()

    def values(self) -> Any:
        """Top-level values (a dict values view)."""
        return self.__dict__.values()

    def items(self) -> Any:
        """Top-level ``(key, value)`` pairs (a dict items view)."""
        return self.__dict__.items()

    def get_keys(self) -> Any:
        """Top-level keys, like :meth:`keys` (Tianshou's name)."""
        return self.__dict__.keys()

    def get(self, key: str, default: Any = None) -> Any:
        """Value of ``key``, or ``default`` if missing."""
        return self.__dict__.get(key, default)

    def pop(self, key: str, default: Any = None) -> Any:
        """Remove ``key`` and return its value, or ``default`` if missing."""
        return self.__dict__.pop(key, default)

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
            self.__dict__.update(_conv.convert_mapping(cls, src, False))
        if kwargs:
            self.__dict__.update(_conv.convert_mapping(cls, kwargs, False))

    def is_empty(self, recurse: bool = False) -> bool:
        """True if there are no keys; with ``recurse``, also if every value is an empty Batch.

        Examples
        --------
        >>> Batch(info=Batch()).is_empty(), Batch(info=Batch()).is_empty(recurse=True)
        (False, True)
        """
        d = self.__dict__
        if not d:
            return True
        if not recurse:
            return False
        return all(isinstance(v, Batch) and v.is_empty(recurse=True) for v in d.values())

    def __repr__(self) -> str:
        return _conv.format_batch(self, 0)

    __str__ = __repr__

    def __eq__(self, other: object) -> bool:
        """Exact structural equality: same keys everywhere and equal leaves (NaN == NaN)."""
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

    def to_dict(self, recurse: bool = True, *, recursive: bool | None = None) -> dict[str, Any]:
        """A dict of the data; nested Batches become dicts when ``recurse``.

        ``recursive`` is accepted as an alias (Tianshou's spelling).
        """
        if recursive is not None:
            recurse = recursive
        return {
            k: v.to_dict(recurse=True) if recurse and isinstance(v, Batch) else v
            for k, v in self.__dict__.items()
        }

    def to_list_of_dicts(self) -> list[dict[str, Any]]:
        """One dict per row: ``[self[i].to_dict() for i in range(len(self))]``."""
        return [row.to_dict() for row in self]

    def split(self: _B, size: int, shuffle: bool = True, merge_last: bool = False) -> Iterator[_B]:
        """Yield consecutive Batches of ``size`` rows (``-1``: one Batch of all rows).

        Parameters
        ----------
        size
            Rows per piece; larger than ``len(self)`` gives the whole Batch.
        shuffle
            Visit the rows in a random order (``np.random.permutation``).
        merge_last
            Merge a short last piece into the one before it.

        Examples
        --------
        >>> [len(p) for p in Batch(a=np.arange(10)).split(4, shuffle=False)]
        [4, 4, 2]
        """
        length = len(self)
        if size == -1:
            size = length
        if not isinstance(size, int | np.integer) or size < 1:
            if length == 0 and size == 0:
                return
            raise ValueError(f"split size must be a positive int or -1, got {size!r}")
        # The legacy global RNG on purpose: ``np.random.seed`` seeds it, as in Tianshou.
        order = np.random.permutation(length) if shuffle else np.arange(length)
        merge_last = merge_last and length % size > 0
        for start in range(0, length, size):
            if merge_last and start + 2 * size >= length:
                yield self[order[start:]]
                return
            yield self[order[start : start + size]]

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
        return Batch._from_dict(_ops.stack_dicts(batches, axis))

    def stack_(self, batches: Sequence[Mapping[str, Any] | Batch], axis: int = 0) -> None:
        """Replace the data of ``self`` by ``stack([self, *batches], axis)``.

        Empty Batches are skipped.  A key missing from some Batches (or holding
        an empty Batch there) is filled with zeros (None for object dtype) in
        their rows; this needs ``axis=0``.
        """
        if not _conv.has_data(batches):
            return
        data = _ops.stack_dicts([self, *batches] if self.__dict__ else batches, axis)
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
        return Batch._from_dict(_ops.cat_dicts(batches))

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
        data = _ops.cat_dicts([self, *batches] if self.__dict__ else batches)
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
        return _tree.apply_values(self, values_transform, inplace)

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


# At the end on purpose: the helper modules import Batch from this one.
from replaybuf import _batch_convert as _conv  # noqa: E402
from replaybuf import _batch_ops as _ops  # noqa: E402
from replaybuf import _batch_tree as _tree  # noqa: E402

_conv.reserved_names(Batch)


def _documented_init(
    self: Batch,
    batch_dict: Mapping[str, Any] | Batch | Sequence[Mapping[str, Any] | Batch] | None = None,
    copy: bool = False,
    **kwargs: Any,
) -> None: ...


# help() and IDEs show the real parameters, not the hot path's (*args, **kwargs).
Batch.__init__.__signature__ = inspect.signature(_documented_init)  # type: ignore[attr-defined]
