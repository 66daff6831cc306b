"""Compressed columns: a column kind of the storage whose rows live compressed.

A :class:`CompressedColumn` stands in the column tree where an array would
(``storage.tree["obs"]``) and reads like one: ``shape``, ``dtype``,
``take``, indexing and ``np.asarray`` give the decoded rows. Underneath it
is an index array of ``(capacity, 4)`` int64 (``columns/<path>@index``) and
one arena of bytes per lane (``columns/<path>@arena<j>``), all allocated
through the backing, so ``nbytes`` and the process's memory show what the
frames really take. The layout, and why writes never touch bytes that a
rolled-back write could need, is in :mod:`replaybuf.core.compress_kernels`.

Writing is two steps, around the commit that claims the slots:

1. :meth:`CompressedColumn.place` encodes the rows into free arena bytes,
   for the slots the claims are about to take (a lane without room has its
   arena grown first: its records are copied packed into a larger one, as
   they are, never encoded again) and returns a :class:`Pending`;
2. ``column[slots] = pending`` writes the index rows, after the commit
   (which journals their old values on file backings).

So the storage's plan/write split holds: everything that may fail (encode,
allocate) happens before the commit, and what follows it cannot fail.

Which columns are compressed is the buffer's ``compress`` setting
(:func:`parse_compress`): key paths and their codec, or every image-like
column (uint8, at least two dimensions per row).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from typing import Any

import numpy as np

from replaybuf.core import outpool as _outpool
from replaybuf.core.backing import Backing
from replaybuf.core.codecs import CODECS, F_STATE, check_codec, functions
from replaybuf.core.lazy import imported

__all__ = [
    "KEY_EVERY",
    "CompressedColumn",
    "CompressedRows",
    "CompressedSlice",
    "Pending",
    "compressed_path",
    "first_damaged",
    "parse_compress",
]

# A key frame every KEY_EVERY frames of a lane: one lookup decodes at most two records.
KEY_EVERY = 8
# LZ4's acceleration (1: its default, the best ratio of its fast mode).
ACCELERATION = 1
# The largest row a compressed column holds (LZ4 blocks address up to 2 GB; the index
# keeps a key's length in 32 bits).
MAX_ROW_BYTES = 2**31 - 1
# First arena of a lane: room for its capacity at this ratio (it grows when needed).
FIRST_RATIO = 64
MIN_ARENA = 4096


def kernels() -> Any:
    """:mod:`replaybuf.core.compress_kernels` (numba; imported on first use)."""
    return imported("replaybuf.core.compress_kernels")


def parse_compress(value: Any) -> str:
    """The ``compress`` setting as its canonical text (what configurations and files keep).

    ``None``/``""``: nothing compressed. A codec name (``"lz4"``): every
    image-like column (uint8 with at least two dimensions per row). A mapping
    of key paths (``"obs"``, ``"obs/image"`` or ``"obs.image"``) to codec
    names: those columns. Canonical text: ``""``, ``"lz4"``, or
    ``"obs=lz4,obs/image=lz4"`` (paths sorted).
    """
    if value is None or value == "":
        return ""
    if isinstance(value, str):
        if "=" not in value:
            check_codec(value, "compress")
            return value
        pairs: dict[str, Any] = {}
        for part in value.split(","):
            path, sep, codec = part.partition("=")
            if not sep or not path:
                raise ValueError(f"compress: {part!r} is not 'key=codec'")
            pairs[path] = codec
        value = pairs
    if not isinstance(value, Mapping):
        raise TypeError(
            f"compress must be a codec name (e.g. 'lz4') or a mapping of keys to codecs, "
            f"got {type(value).__name__}"
        )
    if not value:
        return ""
    items = []
    for key, codec in value.items():
        if not isinstance(key, str) or not key.strip("./"):
            raise TypeError(f"compress: keys must be key paths (text), got {key!r}")
        path = key.replace(".", "/").strip("/")
        if any(not part for part in path.split("/")) or any(c in path for c in "=,"):
            raise ValueError(f"compress: {key!r} is not a key path")
        if not isinstance(codec, str):
            raise TypeError(f"compress: the codec of '{key}' must be text, got {codec!r}")
        check_codec(codec, f"compress['{key}']")
        items.append((path, codec))
    return ",".join(f"{path}={codec}" for path, codec in sorted(items))


def compressed_path(setting: str, path: str, row_shape: tuple[int, ...], dtype: np.dtype) -> str:
    """The codec that column ``path`` (rows of ``row_shape`` and ``dtype``) is compressed
    with under the canonical ``setting``, or ``""``. A named path that cannot be
    compressed (objects, empty rows) is a TypeError naming it."""
    if not setting:
        return ""
    if setting in CODECS:
        image = dtype == np.uint8 and len(row_shape) >= 2 and math.prod(row_shape) > 1
        return setting if image else ""
    for part in setting.split(","):
        key, _, codec = part.partition("=")
        if key == path:
            if dtype.hasobject or dtype.kind in "USV":
                raise TypeError(
                    f"key '{path}': compress names it, but its values ({dtype}) are not "
                    "numbers: only fixed-size numeric rows can be compressed"
                )
            if math.prod(row_shape) * dtype.itemsize < 2:
                raise ValueError(
                    f"key '{path}': compress names it, but its rows of shape {row_shape} "
                    f"({dtype}) hold under 2 bytes: nothing to compress"
                )
            return codec
    return ""


class Pending:
    """Index rows that :meth:`CompressedColumn.place` prepared, written by assigning them."""

    __slots__ = ("rows",)

    def __init__(self, rows: np.ndarray) -> None:
        self.rows = rows

    def __getitem__(self, key: Any) -> Pending:
        return Pending(self.rows[key])


class CompressedRows:
    """A compressed column's content as plain arrays (a state's value, a file's column).

    ``index`` is ``(capacity, 4)`` int64 and ``arenas`` one uint8 array per
    lane, as in :mod:`replaybuf.core.compress_kernels`. It reads like a column
    source: ``shape``/``dtype`` of the decoded column, and ``read_into(out,
    ranges)`` decodes rows (a buffer that does not compress the key).
    """

    def __init__(
        self,
        codec: str,
        row_shape: tuple[int, ...],
        dtype: Any,
        index: np.ndarray,
        arenas: list[np.ndarray],
        edges: np.ndarray,
        path: str = "",
    ) -> None:
        self.path = path
        self.codec = codec
        self.row_shape = tuple(int(n) for n in row_shape)
        self.dtype = np.dtype(dtype)
        self.index = np.ascontiguousarray(index, dtype=np.int64)
        self.arenas = [np.ascontiguousarray(a, dtype=np.uint8) for a in arenas]
        self.edges = edges
        self.shape = (index.shape[0], *self.row_shape)
        self.addrs, self.sizes = _arena_table(self.arenas)

    def __getstate__(self) -> dict[str, Any]:
        # The arenas' addresses are this process's: a copy finds its own.
        return {k: v for k, v in self.__dict__.items() if k not in ("addrs", "sizes")}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.arenas = [np.ascontiguousarray(a, dtype=np.uint8) for a in self.arenas]
        self.addrs, self.sizes = _arena_table(self.arenas)

    @property
    def row_bytes(self) -> int:
        return math.prod(self.row_shape) * self.dtype.itemsize

    @property
    def nbytes(self) -> int:
        return int(self.index.nbytes + sum(a.nbytes for a in self.arenas))

    def read_into(self, out: np.ndarray, ranges: list[tuple[int, int]]) -> None:
        for lo, hi in ranges:
            slots = np.arange(lo, hi, dtype=np.int64)
            out[lo:hi] = _decode_rows(self, slots)

    def damaged(self, slots: np.ndarray) -> int | None:
        """The first of ``slots`` whose frame does not decode to exactly one row, or None."""
        return first_damaged(self, slots)

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        out = _decode_rows(self, np.arange(self.shape[0], dtype=np.int64))
        return out if dtype is None else out.astype(dtype)


def _attached(
    backing: Backing, name: str, shape: tuple[int, ...] | None, dtype: Any, path: str
) -> np.ndarray:
    """Array ``name`` of a compressed column the backing holds, as it should be (``shape``
    None: any one-dimensional length); ValueError naming the column otherwise."""
    try:
        arr = backing[name]
    except KeyError:
        raise ValueError(f"compressed column '{path}' lacks its array '{name}'") from None
    ok = arr.dtype == np.dtype(dtype) and arr.flags.c_contiguous
    ok = ok and (arr.ndim == 1 if shape is None else arr.shape == shape)
    if not ok:
        want = "one dimension" if shape is None else f"shape {shape}"
        raise ValueError(
            f"compressed column '{path}': '{name}' is {arr.dtype} of shape {arr.shape}, it "
            f"should be {np.dtype(dtype)} of {want}"
        )
    return arr


def _arena_table(arenas: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The addresses and sizes of ``arenas`` (what the kernels read them through)."""
    addrs = np.array([a.ctypes.data for a in arenas], dtype=np.int64)
    sizes = np.array([a.shape[0] for a in arenas], dtype=np.int64)
    return addrs, sizes


def _decode_rows(col: Any, slots: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Rows ``slots`` (int64, any shape) of a compressed column or its rows, decoded.

    A column of a buffer other processes write (memory-mapped, shared) is read
    holding the buffer's lock, which first brings the column up to date: another
    process may have grown an arena (a new file) or reused the bytes of records
    it dropped."""
    lock = getattr(col.backing, "read_lock", None) if type(col) is CompressedColumn else None
    if lock is None:
        return _decode_now(col, slots, out)
    with lock:
        return _decode_now(col, slots, out)


def _decode_now(col: Any, slots: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    if type(col) is CompressedColumn and col._moving[0]:
        col.finish_move()  # a move left half-way (an interrupted write): rows agree again
    flat = np.ascontiguousarray(slots, dtype=np.int64).reshape(-1)
    shape = (*slots.shape, *col.row_shape)
    if out is None:
        nbytes = flat.shape[0] * col.row_bytes
        make = _outpool.empty if nbytes >= _outpool.MIN_BYTES else np.empty
        out = make(shape, col.dtype)
    rows = _byte_rows(out, flat.shape[0], col.row_bytes)
    target = rows if rows is not None else np.empty((flat.shape[0], col.row_bytes), np.uint8)
    if flat.shape[0]:
        if flat.min() < 0 or flat.max() >= col.index.shape[0]:
            raise IndexError(f"slots out of range [0, {col.index.shape[0]})")
        keys, tags = _key_cache(col)
        bad = kernels().decode(
            functions(col.codec), col.index, col.addrs, col.sizes, col.edges, flat, target,
            keys, tags,
        )  # fmt: skip
        if bad >= 0:
            name = f"key '{col.path}': " if col.path else ""
            raise ValueError(
                f"{name}a compressed frame is damaged (slot {int(flat[bad])}): it does not "
                "decode to one row"
            )
    if rows is None:
        out[...] = target.view(col.dtype).reshape(shape)
    return out


# Decoded key frames a thread keeps per compressed column (direct-mapped by offset): up
# to KEY_CACHE of them, in at most KEY_CACHE_BYTES (at least 16 frames). A sample of 32
# 4-frame stacks and their next frames needs ~45: room for them all keeps the next
# frames' keys from being evicted by the stacks'.
KEY_CACHE = 256
KEY_CACHE_BYTES = 4 << 20


def _key_cache(col: Any) -> tuple[np.ndarray, np.ndarray]:
    """The key-frame cache of ``col`` for this thread: a live column's persists between
    reads and is emptied when its arenas changed (``col.gen``); rows get a fresh one."""
    if type(col) is not CompressedColumn:
        return np.empty((4, col.row_bytes), np.uint8), np.full((4, 2), -1, np.int64)
    local = col._local
    cache = getattr(local, "keys", None)
    if cache is None:
        entries = max(16, min(KEY_CACHE, KEY_CACHE_BYTES // max(col.row_bytes, 1)))
        cache = local.keys = (
            np.empty((entries, col.row_bytes), np.uint8),
            np.full((entries, 2), -1, np.int64),
        )
        local.gen = col.gen
    elif local.gen != col.gen:
        cache[1][:, 0] = -1
        local.gen = col.gen
    return cache


def _byte_rows(out: np.ndarray, n: int, width: int) -> np.ndarray | None:
    """``out`` as ``(n, width)`` uint8 rows sharing its memory, or None if it cannot be."""
    try:
        rows = out.reshape(n, -1)
        if not np.shares_memory(rows, out) and out.size:
            return None
        if rows.strides[1] != rows.itemsize:
            return None
        rows = rows.view(np.uint8)
    except (ValueError, AttributeError):
        return None
    if rows.shape != (n, width):
        return None
    return rows


class CompressedColumn:
    """A column of ``capacity`` rows kept compressed (see the module docstring).

    Parameters
    ----------
    backing:
        Where its index and arenas are allocated.
    path:
        The column's key path (``obs``, ``obs/image``).
    capacity, row_shape, dtype:
        Rows, the shape and dtype of one row.
    codec:
        The codec's name (``"lz4"``).
    lanes:
        The buffer's :class:`~replaybuf.core.lanes.LaneState` (the ring of
        each lane's arena follows the lane).
    """

    def __init__(
        self,
        backing: Backing,
        path: str,
        capacity: int,
        row_shape: tuple[int, ...],
        dtype: Any,
        codec: str,
        lanes: Any,
        attach: bool = False,
    ) -> None:
        self.fns = functions(codec)  # ImportError before anything is allocated
        self.backing = backing
        self.path = path
        self.codec = codec
        self.row_shape = tuple(int(n) for n in row_shape)
        self.dtype = np.dtype(dtype)
        self.shape = (int(capacity), *self.row_shape)
        self.ndim = len(self.shape)
        self.row_bytes = math.prod(self.row_shape) * self.dtype.itemsize
        if self.row_bytes > MAX_ROW_BYTES:
            raise ValueError(
                f"key '{path}': rows of {self.row_bytes} bytes are too large to compress "
                f"(at most {MAX_ROW_BYTES})"
            )
        self.lanes = lanes
        self.edges = lanes.edges
        cap = self.shape[0]
        if attach:
            self.index = _attached(backing, self._name("index"), (cap, 4), np.int64, path)
            self.arenas = [
                _attached(backing, self._arena_name(j), None, np.uint8, path)
                for j in range(lanes.num)
            ]
            self._gen = _attached(backing, self._name("gen"), (1,), np.int64, path)
            self._moving = _attached(backing, self._name("moving"), (4,), np.int64, path)
        else:
            with backing.changes():  # a file-backed column is named whole or not at all
                self.index = backing.allocate(self._name("index"), (cap, 4), np.int64)
                self.arenas = []
                for j in range(lanes.num):
                    lane_cap = int(lanes.edges[j + 1] - lanes.edges[j])
                    size = max(MIN_ARENA, lane_cap * self.row_bytes // FIRST_RATIO)
                    self.arenas.append(backing.allocate(self._arena_name(j), (size,), np.uint8))
                # Bumped whenever arena bytes may change (any process's write, a grown
                # arena, a fill): readers' caches of decoded key frames are then emptied.
                self._gen = backing.allocate(self._name("gen"), (1,), np.int64)
                # A lane's records being moved (see _grow): [lane + 1, by, tail, head].
                self._moving = backing.allocate(self._name("moving"), (4,), np.int64)
        self.addrs, self.sizes = _arena_table(self.arenas)
        # LZ4's compression state (8-byte aligned) and row scratch, reused by every write.
        words = -(-int(self.fns[F_STATE]) // 8)
        self._state = np.zeros(words, dtype=np.int64).view(np.uint8)
        self._scratch = np.empty((2, self.row_bytes), dtype=np.uint8)
        # Each lane's last key frame, decoded, and whose record it is (-1: none); trusted
        # while the generation is the one this process's last write left (_mine).
        self._lane_keys = np.empty((lanes.num, self.row_bytes), dtype=np.uint8)
        self._lane_tags = np.full(lanes.num, -1, dtype=np.int64)
        self._mine = np.full(1, -1, dtype=np.int64)
        # One write's index rows and slots, placed inside the compiled commit (a row a lane).
        self._pending = np.zeros((lanes.num, 4), dtype=np.int64)
        self._commit_slots = np.zeros(lanes.num, dtype=np.int64)
        self._local = threading.local()
        if attach:
            self._check_attached()

    def _name(self, part: str) -> str:
        return f"columns/{self.path}@{part}"

    def reattach(self) -> None:
        """Take the arrays from the backing again (another process grew an arena): this
        object stays the column that the buffer's views and layouts hold."""
        fresh = CompressedColumn(
            self.backing, self.path, self.shape[0], self.row_shape, self.dtype, self.codec,
            self.lanes, attach=True,
        )  # fmt: skip
        self.index, self.arenas = fresh.index, fresh.arenas
        self._gen, self._moving = fresh._gen, fresh._moving
        self.addrs, self.sizes = fresh.addrs, fresh.sizes
        self._lane_tags[:] = -1

    @property
    def gen(self) -> int:
        """How many times arena bytes may have changed (see ``_key_cache``)."""
        return int(self._gen[0])

    def _bump(self) -> None:
        """Arena bytes are about to change: readers' key caches go; this process's own
        cache of lanes' key frames goes too if another process wrote since its last write."""
        gen = self._gen
        if gen[0] != self._mine[0]:
            self._lane_tags[:] = -1
        gen[0] += 1
        self._mine[0] = gen[0]

    def commit_fields(self) -> tuple[np.ndarray, list[np.ndarray]]:
        """This column's descriptor for the compiled commit (see
        :mod:`replaybuf.core.compress_kernels`), and the arrays it points into."""
        k = kernels()
        arrays = [
            self.fns, self._state, self.index, self.addrs, self.sizes, self.edges,
            self._pending, self._commit_slots, self._scratch, self._lane_keys, self._lane_tags,
            self._gen, self._mine, self._moving,
        ]  # fmt: skip
        cd = np.zeros(k.CD_LEN, dtype=np.int64)
        cd[k.CD_FN_PLACE] = k.c_place.address
        cd[k.CD_FN_PUT] = k.c_put.address
        cd[k.CD_SIZE] = k.CD_LEN
        cd[k.CD_FNS] = self.fns.ctypes.data
        cd[k.CD_STATE] = self._state.ctypes.data
        cd[k.CD_STATE_LEN] = self._state.shape[0]
        cd[k.CD_INDEX] = self.index.ctypes.data
        cd[k.CD_CAP] = self.index.shape[0]
        cd[k.CD_ADDRS] = self.addrs.ctypes.data
        cd[k.CD_SIZES] = self.sizes.ctypes.data
        cd[k.CD_NLANES] = self.lanes.num
        cd[k.CD_EDGES] = self.edges.ctypes.data
        cd[k.CD_WIDTH] = self.row_bytes
        cd[k.CD_EVERY] = KEY_EVERY
        cd[k.CD_ACCEL] = ACCELERATION
        cd[k.CD_PENDING] = self._pending.ctypes.data
        cd[k.CD_SLOTS] = self._commit_slots.ctypes.data
        cd[k.CD_SCRATCH] = self._scratch.ctypes.data
        cd[k.CD_KEYS] = self._lane_keys.ctypes.data
        cd[k.CD_TAGS] = self._lane_tags.ctypes.data
        cd[k.CD_GEN] = self._gen.ctypes.data
        cd[k.CD_MINE] = self._mine.ctypes.data
        cd[k.CD_MOVING] = self._moving.ctypes.data
        return cd, arrays

    def _arena_name(self, lane: int) -> str:
        return f"columns/{self.path}@arena{lane}"

    def names(self) -> list[str]:
        """The backing names of its arrays."""
        return [
            self._name("index"),
            *(self._arena_name(j) for j in range(len(self.arenas))),
            self._name("gen"),
            self._name("moving"),
        ]

    def _check_attached(self) -> None:
        """ValueError naming the column unless every stored slot's records lie in its lane's
        arena (what another process or a file left is read, never trusted, before a write
        places records from it)."""
        index, width = self.index, self.row_bytes
        for j in range(self.lanes.num):
            lo, hi = int(self.edges[j]), int(self.edges[j + 1])
            rows = index[lo:hi]
            used = rows[:, 1] != 0
            off, n, koff = rows[used, 0], rows[used, 1], rows[used, 2]
            klen = rows[used, 3] & 0xFFFFFFFF
            size = self.arenas[j].shape[0]
            bad = (off < 0) | (n < 0) | (n > width) | (off + n > size)
            keyed = (koff != off) & (n < width)
            bad |= keyed & ((koff < 0) | (klen <= 0) | (klen > width) | (koff + klen > size))
            if bad.any() or (rows[~used] != 0).any():
                slot = lo + int(np.flatnonzero(used)[np.flatnonzero(bad)[0]]) if bad.any() else lo
                raise ValueError(
                    f"key '{self.path}': the compressed record of slot {slot} lies outside "
                    f"lane {j}'s arena of {size} bytes (or its index row is malformed)"
                )
        moving = self._moving
        if moving[0] and not (
            1 <= moving[0] <= self.lanes.num and 0 <= moving[2] <= moving[1] and moving[3] >= 0
        ):
            raise ValueError(f"key '{self.path}': its record of a move is malformed")

    # -- reading like an array ------------------------------------------------------------------

    @property
    def nbytes(self) -> int:
        """Bytes it holds: the index and every arena (what the frames really take)."""
        return int(self.index.nbytes + sum(a.nbytes for a in self.arenas))

    @property
    def raw_nbytes(self) -> int:
        """Bytes the same column would take uncompressed."""
        return self.shape[0] * self.row_bytes

    def __len__(self) -> int:
        return self.shape[0]

    def take(
        self, indices: Any, axis: int = 0, out: np.ndarray | None = None, mode: str = "raise"
    ) -> np.ndarray:
        """Rows ``indices`` decoded (into ``out`` when given), as ``ndarray.take`` along 0."""
        if axis != 0:
            raise ValueError("a compressed column is taken along axis 0 only")
        slots = np.asarray(indices, dtype=np.int64)
        if out is not None and out.shape != (*slots.shape, *self.row_shape):
            raise ValueError(f"out has shape {out.shape}, not {(*slots.shape, *self.row_shape)}")
        return _decode_rows(self, slots, out)

    def __getitem__(self, key: Any) -> Any:
        if isinstance(key, tuple):
            head, rest = key[0], key[1:]
            return self[head][(slice(None), *rest) if np.ndim(self._slots(head)) else rest]
        slots = self._slots(key)
        rows = _decode_rows(self, np.asarray(slots, dtype=np.int64))
        return rows

    def _slots(self, key: Any) -> Any:
        if isinstance(key, slice):
            return np.arange(*key.indices(self.shape[0]), dtype=np.int64)
        if isinstance(key, int | np.integer):
            k = int(key)
            if not -self.shape[0] <= k < self.shape[0]:
                raise IndexError(f"index {k} out of range for a column of {self.shape[0]} rows")
            return np.int64(k % self.shape[0])
        arr = np.asarray(key)
        if arr.dtype == bool:
            return np.flatnonzero(arr)
        arr = arr.astype(np.int64)
        return np.where(arr < 0, arr + self.shape[0], arr)

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        out = self[:]
        return out if dtype is None else out.astype(dtype)

    def __repr__(self) -> str:
        return (
            f"CompressedColumn({self.path!r}, shape={self.shape}, dtype={self.dtype}, "
            f"codec={self.codec!r}, nbytes={self.nbytes})"
        )

    # -- writing --------------------------------------------------------------------------------

    def place(
        self,
        values: np.ndarray,
        lanes: np.ndarray,
        slots: np.ndarray | None = None,
        first: int = 0,
        after: tuple[int, int] | None = None,
    ) -> tuple[Pending, np.ndarray]:
        """Encode ``values`` (rows of this column's row shape) for the next claims of
        ``lanes`` (or at ``slots``) into free arena bytes; the index rows to write after
        the claims, and the slots. Rows before ``first`` are not written (only counted).
        ``after``: the column is being filled anew, one lane per call; ``(-1, -1)`` for
        its first rows, else the (newest, oldest) slots filled so far."""
        rows = lanes.shape[0]
        frames = np.ascontiguousarray(values).reshape(rows, -1).view(np.uint8)
        if frames.shape[1] != self.row_bytes:
            raise ValueError(
                f"key '{self.path}': rows of {frames.shape[1]} bytes, not {self.row_bytes}"
            )
        predict = slots is None
        out = np.empty(rows, dtype=np.int64) if slots is None else slots
        if self._moving[0]:
            self.finish_move()
        self._bump()
        pending = np.zeros((rows, 4), dtype=np.int64)
        k = kernels()
        while True:
            status = k.place(
                self.fns,
                self._state,
                self.index,
                self.addrs,
                self.sizes,
                self.edges,
                self.lanes.table,
                frames,
                lanes,
                out,
                predict,
                -2 if after is None else after[0],
                -1 if after is None else after[1],
                first,
                KEY_EVERY,
                ACCELERATION,
                pending,
                self._scratch,
                self._lane_keys,
                self._lane_tags,
            )
            if status == k.OK:
                return Pending(pending), out
            if status == k.BAD_ORDER:
                raise ValueError("rows of one lane must be consecutive in a compressed write")
            if status == k.DAMAGED:
                raise ValueError(
                    f"key '{self.path}': its index rows point outside their arena (damaged)"
                )
            self._grow(int(status), rows - first, after)

    def _grow(self, lane: int, rows: int, after: tuple[int, int] | None) -> None:
        """Give lane ``lane`` a larger arena: its bytes copied as they are (every index row
        stays right), named in one manifest change on file backings, then room for
        ``rows`` more records after the newest one.

        A lane whose records wrapped round (the newest before the oldest) has its
        room after the newest one bounded by the oldest; its newer run (from 0 to
        the newest) is then copied past the older run's end and its index rows are
        pointed at the copies (:meth:`finish_move`), so the records lie in one run
        again, followed by the new room. The copies are made before the index is
        touched, under a record of the move (``@moving``): a process killed
        half-way leaves index rows that point at intact bytes either way, and the
        next writer (any process) finishes the move first."""
        old = self.arenas[lane]
        index = self.index
        order = self.lanes.lane_order(lane).astype(np.int64)
        if after is not None:  # filling anew: the records so far are those up to `newest`
            order = (
                order[: int(np.flatnonzero(order == after[0])[0]) + 1]
                if after[0] >= 0
                else order[:0]
            )
        order = order[index[order, 1] > 0]
        head = tail = end = 0
        wrapped = False
        if order.size:
            newest, oldest = order[-1], order[0]
            head = int(index[newest, 0] + index[newest, 1])
            tail = int(index[oldest, 2])
            wrapped = int(index[newest, 0]) < tail
            if wrapped:  # the older run [tail, end): records and keys at or after the tail
                kept = index[order]
                ends = np.concatenate(
                    [
                        (kept[:, 0] + kept[:, 1])[kept[:, 0] >= tail],
                        (kept[:, 2] + (kept[:, 3] & 0xFFFFFFFF))[kept[:, 2] >= tail],
                    ]
                )
                end = int(ends.max())
        need = (end + head if wrapped else head) + rows * self.row_bytes
        size = max(old.shape[0] + old.shape[0] // 4, need, MIN_ARENA)
        try:
            with self.backing.changes():
                new = self.backing.allocate(self._arena_name(lane), (size,), np.uint8)
                new[: old.shape[0]] = old
        except MemoryError:
            raise MemoryError(
                f"key '{self.path}': cannot grow lane {lane}'s arena to {size} bytes"
            ) from None
        self.arenas[lane] = new
        self.addrs, self.sizes = _arena_table(self.arenas)
        self._moved()
        self.backing.array_epoch += 1
        if wrapped:
            new[end : end + head] = new[:head]
            self._moving[1:] = (end, tail, head)
            self._moving[0] = lane + 1
            self.finish_move()

    def finish_move(self) -> None:
        """Finish the move :meth:`_grow` recorded (idempotent: a process may have died in it).

        The newer run's records were copied ``by`` bytes on; every index row of the
        lane that still points before the older run's start (``tail``) is moved on
        by as much, record and key alike. Until it has finished, a key frame's row
        may have one of the two moved (it would read as a delta): every read and
        write of the column, in any process, finishes a recorded move first."""
        lane = int(self._moving[0]) - 1
        if lane < 0:
            return
        by, tail = int(self._moving[1]), int(self._moving[2])
        lo, hi = int(self.edges[lane]), int(self.edges[lane + 1])
        rows = self.index[lo:hi]
        used = rows[:, 1] > 0
        keys = used & (rows[:, 2] < tail)
        rows[keys, 2] += by
        offs = used & (rows[:, 0] < tail)
        rows[offs, 0] += by
        self._moving[0] = 0
        self._moved()

    def __setitem__(self, key: Any, value: Any) -> None:
        if type(value) is Pending:
            self.index[key] = value.rows[0] if isinstance(key, int | np.integer) else value.rows
            return
        if isinstance(key, slice) and (value is None or (np.isscalar(value) and value == 0)):
            self.index[key] = 0  # those slots hold nothing (a reset)
            return
        raise TypeError(
            f"key '{self.path}' is compressed: its rows are written by adds, not assigned"
        )

    @property
    def journaled(self) -> np.ndarray:
        """The per-slot array an undo journal keeps for this column: its index rows (the
        arenas are only ever written where no stored row points)."""
        return self.index

    def restored(self) -> None:
        """A journal wrote index rows back: decoded key frames are not trusted any more."""
        self._moved()

    def _moved(self) -> None:
        """Records moved or were dropped: no decoded key frame is trusted any more."""
        self._bump()
        self._lane_tags[:] = -1

    def clear(self) -> None:
        """Every slot holds nothing (the arenas' bytes are free)."""
        self.index[...] = 0
        self._moved()

    # -- whole columns ----------------------------------------------------------------------------

    def copy(self) -> CompressedRows:
        """The content as :class:`CompressedRows`: its stored records, packed (not re-encoded)."""
        index = self.index.copy()
        arenas = []
        for j, old in enumerate(self.arenas):
            order = self.lanes.lane_order(j).astype(np.int64)
            arena = np.zeros(old.shape[0], dtype=np.uint8)
            used = kernels().relay(index, order, old, arena, self.row_bytes)
            if used < 0:
                raise ValueError(
                    f"key '{self.path}': the compressed records of lane {j} are damaged"
                )
            arenas.append(arena[:used].copy())
        return CompressedRows(
            self.codec, self.row_shape, self.dtype, index, arenas, self.edges.copy(), self.path
        )

    def rows_view(self) -> CompressedRows:
        """The live content as :class:`CompressedRows` (not copied, not packed)."""
        return CompressedRows(
            self.codec, self.row_shape, self.dtype, self.index, self.arenas, self.edges, self.path
        )

    def fill(self, source: Any, ranges: list[tuple[int, int]]) -> None:
        """Make the rows of the stored slots (``ranges``) those of ``source``: a
        :class:`CompressedRows` (its records copied, checked), an array or a column source
        (encoded, lane by lane, oldest first). The other slots hold nothing."""
        self.index[...] = 0
        self._moved()
        stored = np.zeros(self.shape[0], dtype=bool)
        for lo, hi in ranges:
            stored[lo:hi] = True
        if type(source) is CompressedColumn:
            source = source.rows_view()
        if isinstance(source, CompressedRows):
            self._adopt(source, stored)
            return
        for j in range(self.lanes.num):
            order = self.lanes.lane_order(j).astype(np.int64)
            # Oldest first, in chunks (a file's column is read a chunk at a time).
            for lo in range(0, order.size, _CHUNK):
                part = order[lo : lo + _CHUNK]
                values = _rows_of(source, part, self.shape, self.dtype)
                lanes = np.full(part.size, j, dtype=np.int64)
                after = (-1, -1) if lo == 0 else (int(order[lo - 1]), int(order[0]))
                pending, _ = self.place(values, lanes, slots=part, after=after)
                self.index[part] = pending.rows

    def _adopt(self, source: CompressedRows, stored: np.ndarray) -> None:
        if source.codec != self.codec or source.row_shape != self.row_shape:
            raise ValueError(
                f"key '{self.path}': compressed rows of {source.codec} {source.row_shape} do not "
                f"fit a column of {self.codec} {self.row_shape}"
            )
        if source.dtype != self.dtype:
            raise TypeError(
                f"key '{self.path}': compressed rows of dtype {source.dtype}, not {self.dtype}"
            )
        if len(source.arenas) != self.lanes.num or source.index.shape != self.index.shape:
            raise ValueError(f"key '{self.path}': compressed rows of another lane layout")
        index = np.ascontiguousarray(source.index, dtype=np.int64).copy()
        index[~stored] = 0
        k = kernels()
        for j in range(self.lanes.num):
            order = self.lanes.lane_order(j).astype(np.int64)
            src = np.ascontiguousarray(source.arenas[j], dtype=np.uint8)
            size = max(self.arenas[j].shape[0], src.shape[0], MIN_ARENA)
            arena = self.backing.allocate(self._arena_name(j), (size,), np.uint8)
            if k.relay(index, order, src, arena, self.row_bytes) < 0:
                raise ValueError(
                    f"key '{self.path}': a compressed frame of lane {j} lies outside its arena"
                )
            self.arenas[j] = arena
        self.addrs, self.sizes = _arena_table(self.arenas)
        self._moved()
        self.index[...] = index
        check = self.damaged(np.flatnonzero(stored).astype(np.int64))
        if check is not None:
            self.index[...] = 0
            raise ValueError(
                f"key '{self.path}': the compressed frame of slot {check} does not decode to "
                f"one row of {self.row_bytes} bytes"
            )
        self.backing.array_epoch += 1

    def damaged(self, slots: np.ndarray) -> int | None:
        """The first of ``slots`` whose frame does not decode to exactly one row, or None."""
        return first_damaged(self, slots)


def first_damaged(col: Any, slots: np.ndarray) -> int | None:
    """The first of ``slots`` whose frame in ``col`` (a compressed column or its rows) does
    not decode to exactly one row, or None; decoded a few MiB at a time."""
    width = col.row_bytes
    step = max(1, (1 << 22) // max(width, 1))
    out = np.empty((min(step, max(slots.size, 1)), width), dtype=np.uint8)
    keys = np.empty((4, width), dtype=np.uint8)
    tags = np.full((4, 2), -1, dtype=np.int64)  # a fresh cache: nothing decoded is trusted
    fns = functions(col.codec)
    for lo in range(0, slots.size, step):
        part = np.ascontiguousarray(slots[lo : lo + step], dtype=np.int64)
        bad = kernels().decode(
            fns, col.index, col.addrs, col.sizes, col.edges, part, out[: part.size], keys, tags
        )
        if bad >= 0:
            return int(part[bad])
    return None


class CompressedSlice:
    """Rows ``[start, stop)`` of a compressed column (a lane view's), read-only and live."""

    def __init__(self, column: CompressedColumn, rows: slice) -> None:
        start, stop, _ = rows.indices(column.shape[0])
        self.column = column
        self.start = start
        self.shape = (stop - start, *column.row_shape)
        self.ndim = len(self.shape)
        self.dtype = column.dtype
        self.row_shape = column.row_shape
        self.codec = column.codec

    @property
    def nbytes(self) -> int:
        return self.column.nbytes

    def __len__(self) -> int:
        return self.shape[0]

    def _slots(self, key: Any) -> Any:
        if isinstance(key, slice):
            return np.arange(*key.indices(self.shape[0]), dtype=np.int64) + self.start
        arr = np.asarray(key)
        if arr.dtype == bool:
            return np.flatnonzero(arr) + self.start
        arr = arr.astype(np.int64)
        if arr.size and (arr.min() < -self.shape[0] or arr.max() >= self.shape[0]):
            raise IndexError(f"index out of range for {self.shape[0]} rows")
        return np.where(arr < 0, arr + self.shape[0], arr) + self.start

    def take(
        self, indices: Any, axis: int = 0, out: np.ndarray | None = None, mode: str = "raise"
    ) -> np.ndarray:
        return self.column.take(self._slots(np.asarray(indices)), axis, out, mode)

    def __getitem__(self, key: Any) -> Any:
        if isinstance(key, tuple):
            rest = key[1:]
            return self[key[0]][(slice(None), *rest) if np.ndim(self._slots(key[0])) else rest]
        return self.column[self._slots(key)]

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        out = self[:]
        return out if dtype is None else out.astype(dtype)


# Rows encoded per call when a column is filled from an array or a file.
_CHUNK = 4096


def _rows_of(source: Any, slots: np.ndarray, shape: tuple[int, ...], dtype: np.dtype) -> Any:
    """Rows ``slots`` (consecutive runs) of an array or a column source (``read_into``)."""
    if isinstance(source, np.ndarray):
        return source[slots]
    # np.empty of the whole column reserves address space only: the pages read are the
    # chunk's.
    whole = np.empty(shape, dtype=dtype)
    breaks = np.flatnonzero(np.diff(slots) != 1) + 1
    runs = [(int(r[0]), int(r[-1]) + 1) for r in np.split(slots, breaks) if r.size]
    source.read_into(whole, runs)
    return whole[slots]
