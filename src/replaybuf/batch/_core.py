"""The storage core of ``Batch``: :class:`BatchBase`, row indexing and lengths.

The bottom layer of :mod:`replaybuf.batch`; it imports nothing from replaybuf.

* :class:`BatchBase` is the base class of :class:`replaybuf.batch.Batch`: the
  data dict in the instance ``__dict__``, the mapping methods, row indexing
  (``b[idx]``), ``len``, iteration and splitting.  The helper modules test
  ``isinstance(v, BatchBase)``, so they need no import of the full class.
* The module-level aliases (``_ndarray``, ``_new``, ``_set``, ...) and the
  ``_VALID_KEYS`` cache serve the hot paths (construction and indexing), where
  a global lookup beats an attribute lookup.
* ``_from_dict``, ``_min_len`` and ``_torch_tensor_type`` are shared by every
  module of the package.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator, Sequence
from types import EllipsisType
from typing import TYPE_CHECKING, Any, TypeVar, overload

import numpy as np

IndexType = int | slice | EllipsisType | np.ndarray | Sequence[Any] | tuple[Any, ...]
_B = TypeVar("_B", bound="BatchBase")

_ndarray = np.ndarray
# Arrays whose dtype number is above this one (object, bytes, str, and the rare void,
# datetime and float16 dtypes) take the general conversion path: object arrays of
# mappings become Batches, text arrays object arrays. One int compare on the hot path.
_LAST_NUMBER_DTYPE = np.dtype(np.clongdouble).num
# Numbers that become 0-d arrays as they are: Python's and NumPy's (an environment's reward
# is often a NumPy scalar), checked by exact type in the hot path.
_FAST_SCALARS = frozenset(
    (
        bool,
        int,
        float,
        np.bool_,
        np.float16,
        np.float32,
        np.float64,
        *(np.dtype(c).type for c in "bBhHiIlLqQ"),
    )
)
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
            elif isinstance(v, BatchBase):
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
    """A new ``cls`` instance whose data dict is ``d`` (no conversion, no checks)."""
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
    if isinstance(v, BatchBase):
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


class BatchBase:
    """Storage and read access of :class:`replaybuf.batch.Batch` (see there).

    The data lives in the instance ``__dict__``, so ``b.obs`` is a plain
    attribute lookup.  This class reads the data dict (keys, row indexing,
    ``len``, splitting) and deletes keys; construction, conversion, assignment
    and the whole-tree operations are in ``Batch``.
    """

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

    def __len__(self) -> int:
        """Smallest leading dimension over all leaves (None and empty Batches ignored).

        Raises TypeError naming the key when a leaf is 0-d.
        """
        n = _min_len(self.__dict__)
        return 0 if n is None else n

    def __iter__(self: _B) -> Iterator[_B]:
        for i in range(len(self)):
            yield self[i]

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
        return all(isinstance(v, BatchBase) and v.is_empty(recurse=True) for v in d.values())

    def to_dict(self, recurse: bool = True, *, recursive: bool | None = None) -> dict[str, Any]:
        """A dict of the data; nested Batches become dicts when ``recurse``.

        ``recursive`` is accepted as an alias (Tianshou's spelling).
        """
        if recursive is not None:
            recurse = recursive
        return {
            k: v.to_dict(recurse=True) if recurse and isinstance(v, BatchBase) else v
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
