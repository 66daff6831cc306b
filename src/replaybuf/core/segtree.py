"""Sum tree over non-negative priorities, for proportional prioritized replay.

:class:`SegmentTree` has the public behaviour of the reference library's sum
tree (``tianshou.data.SegmentTree``) and adds a min-tree over the positive
priorities, needed to normalise importance-sampling weights.

The numba kernels live in :mod:`replaybuf.core.tree_kernels` and are imported
on first use, so importing this module does not import numba.
"""

from __future__ import annotations

import math
from typing import overload

import numpy as np

from replaybuf.core.backing import Backing
from replaybuf.core.lazy import tree_kernels as _kernels

__all__ = ["SegmentTree", "rebuild_inner", "tree_problem"]


def _is_int_scalar(x: object) -> bool:
    # bool is rejected: ``tree[True]`` is almost surely a bug, and numpy would
    # read a boolean as a mask, not as index 1.
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _as_int(x: object, what: str) -> int:
    if not _is_int_scalar(x):
        raise TypeError(f"{what} must be an integer, got {type(x).__name__}")
    return int(x)  # type: ignore[call-overload]


def _as_index_array(index: object) -> np.ndarray:
    """``index`` as an integer array; an empty sequence of any dtype is accepted."""
    idx = np.asarray(index)
    if idx.dtype.kind not in "iu":
        if idx.size == 0:  # e.g. ``[]``, which numpy makes float64
            return idx.astype(np.int64)
        raise TypeError(f"indices must be integers, got an array of dtype {idx.dtype}")
    return idx


def _min_positive(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The min-tree's combination of two children, where 0 stands for "none"."""
    return np.where(a == 0.0, b, np.where(b == 0.0, a, np.minimum(a, b)))


def _levels(nodes: int) -> list[int]:
    """First node of every inner level, from the one above the leaves up to the root."""
    out, lo = [], nodes // 2
    while lo > 1:
        lo //= 2
        out.append(lo)
    return out


def rebuild_inner(sums: np.ndarray, mins: np.ndarray | None) -> None:
    """Recompute every inner node from the leaves, in place (the leaves stay).

    Each node becomes ``left + right`` (and the min-tree's combination), the
    same IEEE operations the kernels' climbs do, so a consistent tree comes out
    bit for bit as it was; a process killed half-way leaves the leaves intact.
    """
    for lo in _levels(sums.shape[0]):
        sums[lo : 2 * lo] = sums[2 * lo : 4 * lo : 2] + sums[2 * lo + 1 : 4 * lo : 2]
        if mins is not None:
            mins[lo : 2 * lo] = _min_positive(
                mins[2 * lo : 4 * lo : 2], mins[2 * lo + 1 : 4 * lo : 2]
            )


def tree_problem(sums: np.ndarray, mins: np.ndarray | None, size: int) -> str | None:
    """What is wrong with the arrays of a tree over ``size`` leaves, or None.

    Leaves must be finite and >= 0, padding leaves 0, every inner node exactly
    what :func:`rebuild_inner` computes from its children, and a min-tree's
    leaves equal to the sum tree's.
    """
    nodes = sums.shape[0]
    bound = nodes // 2
    if sums.ndim != 1 or nodes < 2 or bound & (bound - 1) or not size <= bound < 2 * max(size, 1):
        return f"it has {nodes} nodes, not those of a tree of {size} leaves"
    leaves = sums[bound:]
    if not np.isfinite(leaves).all() or (leaves < 0).any():
        return "a leaf is negative, NaN or infinite"
    if leaves[size:].any():
        return "a padding leaf past the last slot is not 0"
    for lo in _levels(nodes):
        if not np.array_equal(
            sums[lo : 2 * lo], sums[2 * lo : 4 * lo : 2] + sums[2 * lo + 1 : 4 * lo : 2]
        ):
            return "an inner node is not the sum of its children"
    if mins is not None:
        if mins.shape != sums.shape or not np.array_equal(mins[bound:], leaves):
            return "the min-tree's leaves differ from the sum tree's"
        for lo in _levels(nodes):
            want = _min_positive(mins[2 * lo : 4 * lo : 2], mins[2 * lo + 1 : 4 * lo : 2])
            if not np.array_equal(mins[lo : 2 * lo], want):
                return "a min-tree node is not the smaller of its children"
    return None


class SegmentTree:
    """Sum tree (with a parallel min-tree) over ``size`` non-negative priorities.

    Supports, in ``O(log size)`` per element: setting leaves, sums and minima
    over ranges, and the prefix-sum search used for proportional sampling.
    All leaves start at 0.

    Invariants (``bound`` = smallest power of two >= ``size``):

    * ``_sum`` and ``_min`` are plain float64 numpy arrays of length
      ``2 * bound`` (so they could live in shared memory); node ``j`` has
      children ``2j`` and ``2j + 1``, node 1 is the root, slot 0 is unused,
      leaf ``i`` is node ``bound + i``.  Padding leaves ``[bound + size,
      2 * bound)`` stay 0 in both.
    * Every leaf holds a finite value >= 0 (checked on write; -0.0 is stored
      as 0.0).
    * ``_sum[j] == _sum[2j] + _sum[2j+1]`` as one float64 addition, so sums
      are bit-identical to the reference tree's for the same leaves.  As
      sums of non-negative floats never round to 0, ``_sum[j] > 0`` exactly
      when some leaf below ``j`` is > 0; the search relies on this.
    * (When tracked) ``_min[bound + i]`` is leaf ``i``; ``_min[j]`` is the
      smaller *positive* one of ``_min[2j]`` and ``_min[2j+1]``, or 0 when
      both are 0.  So ``_min[1]`` is the smallest positive priority, in O(1),
      and 0 stands for "none" (:meth:`min` reports it as ``inf``).  An empty
      tree is all zeros in both arrays: memory the operating system commits
      only when it is written, so a large tree costs nothing until it is used.

    Parameters
    ----------
    size : int
        Number of leaves, >= 1.
    track_min : bool, default True
        Keep the min-tree. Without it every write touches half the memory
        and :meth:`min` scans the leaves (O(size)); prioritized buffers with
        ``weight_norm=True`` never need the minimum.
    backing : Backing, optional
        Allocate the tree arrays there (as ``name/sum`` and ``name/min``); a
        buffer passes its own, so its priorities live with its other state.
    name : str, default "tree"
        Name prefix of the arrays in ``backing``.

    Raises
    ------
    TypeError
        If ``size`` is not an integer.
    ValueError
        If ``size < 1``.

    Notes
    -----
    Differences from the reference, all on inputs it handles badly:

    * Negative item indices raise :class:`IndexError` (the reference reads
      an internal node for ``tree[-1]``); out-of-range ones too.
    * Priorities must be finite and >= 0 (:class:`ValueError` otherwise);
      negative or NaN priorities would make the search meaningless.
    * Invalid arguments raise ``TypeError``/``ValueError``/``IndexError``
      rather than ``AssertionError``; a failed ``__setitem__`` changes
      nothing.
    * :meth:`get_prefix_sum_idx` never returns a zero-priority or padding
      leaf and never modifies its argument.
    * :meth:`reduce` (and :meth:`min`) reject ranges with ``start > end`` or
      bounds past the tree (the reference returns 0.0 or sums unrelated
      nodes); negative bounds count from the end for both ``start`` and
      ``end`` (the reference does so for ``end`` only).

    The first call that needs a kernel imports numba and compiles the
    kernels (or loads them from numba's on-disk cache).  Each method call
    holds the GIL throughout, so it is atomic with respect to other Python
    threads.

    Examples
    --------
    >>> tree = SegmentTree(4)
    >>> tree[np.array([0, 1, 2, 3])] = np.array([1.0, 0.0, 2.0, 1.0])
    >>> tree.reduce(), tree.reduce(1, 3), tree.min()
    (4.0, 2.0, 1.0)
    >>> tree.get_prefix_sum_idx(np.array([0.0, 1.0, 1.5, 3.9]))
    array([0, 0, 2, 3])
    """

    __slots__ = ("_bound", "_min", "_size", "_sum")

    def __init__(
        self,
        size: int,
        track_min: bool = True,
        *,
        backing: Backing | None = None,
        name: str = "tree",
    ) -> None:
        size = _as_int(size, "size")
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size}")
        self._size = size
        self._bound = 1 << (size - 1).bit_length()
        nodes = 2 * self._bound
        # Zeros on purpose (an empty min-tree is zeros too): np.zeros memory is
        # committed page by page as it is written, not at construction.
        if backing is None:
            self._sum = np.zeros(nodes, dtype=np.float64)
            self._min = np.zeros(nodes, dtype=np.float64) if track_min else None
        else:
            self._sum = backing.allocate(f"{name}/sum", (nodes,), np.float64)
            self._min = backing.allocate(f"{name}/min", (nodes,), np.float64) if track_min else None

    def clear(self) -> None:
        """Set every priority to 0, in place."""
        self._sum[...] = 0.0
        if self._min is not None:
            self._min[...] = 0.0

    def __len__(self) -> int:
        return self._size

    def __repr__(self) -> str:
        return f"{type(self).__name__}(size={self._size}, total={self.reduce()!r})"

    # -- items -------------------------------------------------------------

    @overload
    def __getitem__(self, index: int | np.integer) -> np.float64: ...

    @overload
    def __getitem__(self, index: np.ndarray) -> np.ndarray: ...

    def __getitem__(self, index: int | np.integer | np.ndarray) -> np.float64 | np.ndarray:
        """Return the priority at ``index`` (int) or the priorities at ``index`` (int array).

        An array index gives a float64 array of the same shape.  Indices must
        be in ``[0, size)``: negative indices raise :class:`IndexError`, as
        a negative index into a buffer is much more often a bug than
        "count from the end".

        Examples
        --------
        >>> tree = SegmentTree(3)
        >>> tree[1] = 2.5
        >>> float(tree[1]), tree[np.array([1, 0])]
        (2.5, array([2.5, 0. ]))
        """
        if _is_int_scalar(index):
            i = int(index)
            if not 0 <= i < self._size:
                raise IndexError(f"index {i} is out of range for a tree of size {self._size}")
            return self._sum[self._bound + i]
        idx = _as_index_array(index)
        flat_idx = np.ascontiguousarray(idx, dtype=np.int64).reshape(-1)
        out = np.empty(flat_idx.shape[0], dtype=np.float64)
        bad = _kernels().get_many(self._sum, self._bound, self._size, flat_idx, out)
        if bad >= 0:
            raise IndexError(
                f"index {idx.reshape(-1)[bad]} is out of range for a tree of size {self._size}"
            )
        return out.reshape(idx.shape)

    def __setitem__(self, index: int | np.integer | np.ndarray, value: float | np.ndarray) -> None:
        """Set the priority at ``index`` (int or int array) to ``value``.

        ``value`` is a scalar (broadcast to every index) or an array of the
        index's shape (or broadcastable to it).  With duplicate indices the
        last write wins, as with numpy assignment.  Values must be finite and
        >= 0.  On any error nothing is changed.

        Raises
        ------
        IndexError
            If an index is outside ``[0, size)``.
        TypeError
            If the index is not an integer (array).
        ValueError
            If a value is negative, NaN or infinite, or ``value`` does not
            broadcast to the index's shape.

        Examples
        --------
        >>> tree = SegmentTree(4)
        >>> tree[np.array([0, 1, 0])] = np.array([5.0, 1.0, 3.0])
        >>> tree[np.array([0, 1])]
        array([3., 1.])
        """
        kernels = _kernels()
        if _is_int_scalar(index) and isinstance(value, (int, float, np.integer, np.floating)):
            i = int(index)
            v = float(value)
            if not 0 <= i < self._size:
                raise IndexError(f"index {i} is out of range for a tree of size {self._size}")
            if not (v >= 0.0 and v < math.inf):
                raise ValueError(f"priorities must be finite and >= 0, got {v!r}")
            if self._min is None:
                kernels.set_many_sum(
                    self._sum, self._bound, self._size, np.array([i]), np.array([v])
                )
            else:
                kernels.set_one(self._sum, self._min, self._bound, i, v)
            return
        idx = _as_index_array(index)
        flat_idx = np.ascontiguousarray(idx, dtype=np.int64).reshape(-1)
        vals = np.asarray(value, dtype=np.float64)
        if vals.size == 1:
            flat_vals = vals.reshape(1)  # the kernel broadcasts a single value
        else:
            if vals.shape != idx.shape:
                try:
                    vals = np.broadcast_to(vals, idx.shape)
                except ValueError:
                    raise ValueError(
                        f"cannot set {idx.shape}-shaped indices from {vals.shape}-shaped values"
                    ) from None
            flat_vals = np.ascontiguousarray(vals).reshape(-1)
        if self._min is None:
            bad = kernels.set_many_sum(self._sum, self._bound, self._size, flat_idx, flat_vals)
        else:
            bad = kernels.set_many(
                self._sum, self._min, self._bound, self._size, flat_idx, flat_vals
            )
        if bad >= 0:
            if not 0 <= flat_idx[bad] < self._size:
                i = idx.reshape(-1)[bad]  # not flat_idx: a huge uint64 wraps there
                raise IndexError(f"index {i} is out of range for a tree of size {self._size}")
            v = float(flat_vals[0 if flat_vals.size == 1 else bad])
            raise ValueError(f"priorities must be finite and >= 0, got {v!r}")

    # -- range queries -----------------------------------------------------

    def _range(self, start: int, end: int | None) -> tuple[int, int]:
        n = self._size
        lo = _as_int(start, "start")
        hi = n if end is None else _as_int(end, "end")
        # Negative bounds count from the end, like slices (the reference does
        # this for ``end``); anything still outside [0, size], or start > end,
        # is an error rather than a silently empty or clipped range.
        if lo < 0:
            lo += n
        if hi < 0:
            hi += n
        if not 0 <= lo <= hi <= n:
            raise ValueError(f"invalid range [{start}, {end}) for a tree of size {n}")
        return lo, hi

    def reduce(self, start: int = 0, end: int | None = None) -> float:
        """Return the sum of the priorities in ``[start, end)``.

        Parameters
        ----------
        start : int, default 0
            First leaf; negative counts from the end.
        end : int or None, default None
            One past the last leaf (``None``: ``size``); negative counts from
            the end.

        Returns
        -------
        float
            The sum; 0.0 for an empty range.  The whole range returns the
            root, i.e. exactly the total that the search uses.

        Raises
        ------
        TypeError
            If a bound is not an integer.
        ValueError
            If, after counting negatives from the end, not ``0 <= start <=
            end <= size``.

        Examples
        --------
        >>> tree = SegmentTree(4)
        >>> tree[np.arange(4)] = np.array([1.0, 2.0, 3.0, 4.0])
        >>> tree.reduce(), tree.reduce(1, 3), tree.reduce(0, -1), tree.reduce(2, 2)
        (10.0, 5.0, 6.0, 0.0)
        """
        if end is None and type(start) is int and start == 0:
            return float(self._sum[1])
        lo, hi = self._range(start, end)
        if lo == 0 and hi == self._size:
            return float(self._sum[1])
        return float(_kernels().range_sum(self._sum, self._bound, lo, hi))

    def min(self, start: int = 0, end: int | None = None) -> float:
        """Return the smallest *positive* priority in ``[start, end)``.

        Zero priorities are skipped on purpose: such leaves are never
        sampled, and the prioritized buffer divides by this value to
        normalise importance-sampling weights, ``w_i = (p_i / min)**-beta``.
        The whole tree is O(1), any other range O(log size); without the
        min-tree (``track_min=False``) a scan of the range.

        Parameters
        ----------
        start
            As in :meth:`reduce`.
        end
            As in :meth:`reduce`.

        Returns
        -------
        float
            The minimum, or ``inf`` if the range holds no positive priority
            (in particular if it is empty).

        Examples
        --------
        >>> tree = SegmentTree(4)
        >>> tree[np.arange(4)] = np.array([0.0, 2.0, 0.5, 0.0])
        >>> tree.min(), tree.min(0, 2), tree.min(3)
        (0.5, 2.0, inf)
        """
        if self._min is None:
            lo, hi = self._range(start, end)
            leaves = self._sum[self._bound + lo : self._bound + hi]
            positive = leaves[leaves > 0]
            return float(positive.min()) if positive.size else math.inf
        if end is None and type(start) is int and start == 0:
            return self._root_min()
        lo, hi = self._range(start, end)
        if lo == 0 and hi == self._size:
            return self._root_min()
        return float(_kernels().range_min(self._min, self._bound, lo, hi))

    def _root_min(self) -> float:
        assert self._min is not None
        m = float(self._min[1])
        return m if m > 0.0 else math.inf  # 0: no positive priority

    # -- search ------------------------------------------------------------

    @overload
    def get_prefix_sum_idx(self, value: float) -> int: ...

    @overload
    def get_prefix_sum_idx(self, value: np.ndarray) -> np.ndarray: ...

    def get_prefix_sum_idx(self, value: float | np.ndarray) -> int | np.ndarray:
        r"""Return, for each ``v`` in ``value``, the leaf where the prefix sum reaches ``v``.

        That is the smallest ``i`` with ``v <= sum(tree[0..i])`` (both ends
        included) and ``tree[i] > 0``, i.e. proportional sampling when ``v``
        is uniform in ``[0, total)``.  On the edges this matches the
        reference:

        * a ``v`` exactly equal to a prefix sum goes to the lower index
          (with priorities ``[1, 1]``, ``v = 1.0`` gives 0);
        * ``v == 0`` gives the first positive leaf (the reference gives 0
          even when ``tree[0] == 0``);
        * ``v == total`` gives the last positive leaf, the smallest ``i`` the
          definition above names (the reference fails an assertion there);
        * ``v`` must satisfy ``0 <= v <= total`` (``ValueError`` otherwise,
          NaN included; the reference fails an assertion), so a tree whose
          priorities are all 0 cannot be searched.

        The result is never a zero-priority leaf or a padding leaf: where
        float rounding in the descent carries ``v`` past the end of a
        subtree, the last positive leaf of that subtree is returned (the
        reference can return an index >= size there).

        Parameters
        ----------
        value : float or numpy.ndarray
            One value, or an array of any shape (not modified).

        Returns
        -------
        int or numpy.ndarray
            An int for a scalar, else an int64 array of ``value``'s shape.

        Examples
        --------
        >>> tree = SegmentTree(4)
        >>> tree[np.arange(4)] = np.array([0.0, 1.0, 1.0, 0.0])
        >>> tree.get_prefix_sum_idx(0.0), tree.get_prefix_sum_idx(1.0)
        (1, 1)
        >>> tree.get_prefix_sum_idx(np.array([0.5, 1.5, 1.999]))
        array([1, 2, 2])
        """
        total = float(self._sum[1])
        if isinstance(value, (int, float, np.integer, np.floating)):
            v = float(value)
            self._check_total(total)
            if not (v >= 0.0 and v <= total):
                raise ValueError(f"value {v!r} is outside [0, total={total!r}]")
            return int(_kernels().search_one(self._sum, self._bound, v))
        # The kernel takes values below its limit: the float just above the total
        # lets the total itself through.
        above = float(np.nextafter(total, math.inf))
        x = np.asarray(value, dtype=np.float64)
        flat = np.ascontiguousarray(x).reshape(-1)
        out = np.empty(flat.shape[0], dtype=np.int64)
        status = _kernels().search(self._sum, self._bound, flat, above, 1.0, out)
        if status != -1:
            self._check_total(total)
            raise ValueError(f"value {float(flat[status])!r} is outside [0, total={total!r}]")
        return out.reshape(x.shape)

    def sample_proportional(self, uniform_u: np.ndarray) -> np.ndarray:
        """Map uniforms in ``[0, 1)`` to leaves, with probability proportional to priority.

        For the prioritized buffer (private API).  Same as
        ``get_prefix_sum_idx(uniform_u * reduce())`` but with the scaling
        done inside the kernel (no temporary array), and robust to rounding at
        the top end: every result is in ``[0, size)`` and has a positive
        priority.

        Parameters
        ----------
        uniform_u : numpy.ndarray
            Floats in ``[0, 1)``, any shape; float64 C-contiguous avoids a copy.

        Returns
        -------
        numpy.ndarray
            int64 leaf indices of ``uniform_u``'s shape.

        Raises
        ------
        ValueError
            If some ``u`` is outside ``[0, 1)`` (or NaN), or the total priority
            is 0 (nothing to sample) or infinite (priorities overflowed).

        Examples
        --------
        >>> tree = SegmentTree(3)
        >>> tree[np.arange(3)] = np.array([1.0, 0.0, 3.0])
        >>> tree.sample_proportional(np.array([0.0, 0.2, 0.25, 0.9]))
        array([0, 0, 0, 2])
        """
        return self._search(np.asarray(uniform_u), 1.0, float(self._sum[1]), "uniform_u")

    def _sample_weighted(
        self, uniform_u: np.ndarray, beta: float, p_min: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`sample_proportional` plus importance weights ``(p / m) ** -beta``.

        ``m`` is ``p_min`` when positive, else the batch's smallest priority.
        For the prioritized buffer (private API): ``uniform_u`` is a 1-d float64
        array of values in ``[0, 1)``.
        """
        n = uniform_u.shape[0]
        out = np.empty(n, dtype=np.int64)
        weights = np.empty(n, dtype=np.float64)
        status = _kernels().sample_weighted(
            self._sum, self._bound, uniform_u, beta, p_min, out, weights
        )
        if status != -1:
            # The plain search raises the precise error.
            self._search(uniform_u, 1.0, float(self._sum[1]), "uniform_u")
        return out, weights

    def _search(self, x: np.ndarray, limit: float, scale: float, what: str) -> np.ndarray:
        """Run the batch search kernel on ``x * scale``, requiring ``0 <= x < limit``."""
        flat = np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
        out = np.empty(flat.shape[0], dtype=np.int64)
        status = _kernels().search(self._sum, self._bound, flat, limit, scale, out)
        if status != -1:
            self._check_total(float(self._sum[1]))
            raise ValueError(f"{what} {float(flat[status])!r} is outside [0, {limit!r})")
        return out.reshape(x.shape)

    @staticmethod
    def _check_total(total: float) -> None:
        if total == 0.0:
            raise ValueError("cannot search a tree whose priorities are all 0")
        if not total < math.inf:
            raise ValueError(f"cannot search a tree whose total priority is {total!r}")
