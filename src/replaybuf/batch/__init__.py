"""``Batch``: a tree of arrays with attribute access, row indexing and stacking.

The public face of the package; the modules behind it, each importing only
the ones below it:

* :mod:`._core`: :class:`BatchBase` (storage, row indexing, the mapping
  methods) and the hot-path aliases, the key cache and ``_from_dict``;
* :mod:`._convert`: key checks, value conversion, repr;
* :mod:`._ops`: stack, cat and row assignment;
* :mod:`._tree`: equality, copies, nulls, NumPy/torch, arithmetic;
* :mod:`._batch`: the :class:`Batch` class, on top of all of them.
"""

from replaybuf.batch._batch import Batch
from replaybuf.batch._core import IndexType

__all__ = ["Batch", "IndexType"]
