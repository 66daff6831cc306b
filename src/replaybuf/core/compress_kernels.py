"""Compiled kernels of compressed columns: encode into a lane's arena, decode a batch.

A compressed column (:mod:`replaybuf.core.compressed`) keeps, per slot, one
*index row* of four int64 (``OFF``, ``LEN``, ``KOFF``, ``KINFO``) and, per
lane, an *arena* of bytes. A slot's frame is a *record* of ``LEN`` bytes at
``OFF`` in its lane's arena:

- ``LEN == 0``: the slot holds nothing; it reads as zeros;
- ``LEN == row bytes``: the frame is stored raw (it did not compress);
- ``KOFF == OFF``: a *key frame*, LZ4-compressed on its own;
- otherwise a *delta*: LZ4 of the frame's byte-wise XOR with its key frame
  (the record at ``KOFF``, ``KINFO & 0xFFFFFFFF`` bytes), mostly zeros
  where consecutive frames agree.

``KINFO >> 32`` counts the frames since the key (0 for a key). Every lane
starts a new key frame once ``every`` frames used the last one, so one
lookup decodes at most two records (the key, then the frame); frames of one
stack share their key, which a batch decodes once.

Records are laid in a lane's arena in the order they were written, ring
fashion (the next one follows the last, or starts at 0 when it does not fit
before the end). The *live* bytes of a lane run from the key record of its
oldest stored slot (the *tail*) to the end of its newest record (the
*head*); both are read from the lane table and the index rows, so there is
no other state to keep consistent, and an undo journal that restores index
rows and the lane table restores the arena's bookkeeping too. A write only
ever places records in bytes that are free *before* it (it never reuses the
records of the slots it is about to overwrite): a write that is rolled back
leaves every restored index row pointing at intact bytes. When a lane has
no room, the kernel says so and the caller grows that lane's arena.

The codec's C functions are called by address (:mod:`replaybuf.core.codecs`);
every kernel releases the GIL.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from llvmlite import ir
from numba import carray, cfunc, njit, types
from numba.extending import intrinsic

from replaybuf.core.codecs import F_COMPRESS, F_DECODE
from replaybuf.core.commit_kernels import CD_FN_PLACE, CD_FN_PUT, _i64, _ptr
from replaybuf.core.kernels import CURSOR, LAST, LENGTH, _lane_of

OFF, LEN, KOFF, KINFO = 0, 1, 2, 3
INDEX_WIDTH = 4
_LOW = np.int64(0xFFFFFFFF)
# Statuses of place(): OK, or the id of the lane that needs a larger arena (>= 0).
OK = -1
BAD_ORDER = -2
# The lane's index rows point outside its arena (another process's or a file's damage).
DAMAGED = -3


def _c_call(pattern: str) -> Any:
    """An intrinsic calling the C function ``int f(...)`` at an address; ``pattern`` has a
    ``p`` (pointer) or ``i`` (int) per argument, all passed in as int64."""

    def typing(typingctx, fn, *args):
        sig = types.int64(*([types.int64] * (1 + len(pattern))))

        def codegen(context, builder, signature, values):
            i32 = ir.IntType(32)
            ptr = ir.IntType(8).as_pointer()
            kinds = [ptr if c == "p" else i32 for c in pattern]
            fnty = ir.FunctionType(i32, kinds)
            f = builder.inttoptr(values[0], fnty.as_pointer())
            args_ = [
                builder.inttoptr(v, ptr) if c == "p" else builder.trunc(v, i32)
                for c, v in zip(pattern, values[1:], strict=True)
            ]
            return builder.sext(builder.call(f, args_), ir.IntType(64))

        return sig, codegen

    # numba's intrinsic reads the typing function's argument names: one per C argument.
    names = ", ".join(f"a{k}" for k in range(len(pattern)))
    scope: dict[str, Any] = {"typing": typing}
    exec(f"def call(typingctx, fn, {names}):\n    return typing(typingctx, fn, {names})\n", scope)
    return intrinsic(scope["call"])


# int LZ4_decompress_safe(const char* src, char* dst, int srcSize, int dstCapacity)
_decode: Any = _c_call("ppii")
# int LZ4_compress_fast_extState(void* state, src, dst, srcSize, dstCapacity, acceleration)
_compress: Any = _c_call("pppiii")


@njit(inline="always")
def _arena(addrs: np.ndarray, sizes: np.ndarray, j: int) -> np.ndarray:
    """Lane ``j``'s arena, from the table of arena addresses and sizes."""
    return carray(_ptr(addrs[j]), (sizes[j],), np.uint8)


@njit(cache=True, nogil=True, inline="always")
def _copy(dst: np.ndarray, src: np.ndarray, n: int) -> None:
    for b in range(n):
        dst[b] = src[b]


@njit(cache=True, nogil=True, inline="always")
def _xor(dst: np.ndarray, a: np.ndarray, b: np.ndarray, n: int) -> None:
    """``dst[:n] = a[:n] ^ b[:n]`` (the delta filter, and its inverse)."""
    for i in range(n):
        dst[i] = a[i] ^ b[i]


@njit(cache=True, nogil=True)
def place(
    fns: np.ndarray,
    state: np.ndarray,
    index: np.ndarray,
    addrs: np.ndarray,
    sizes: np.ndarray,
    edges: np.ndarray,
    table: np.ndarray,
    frames: np.ndarray,
    lanes: np.ndarray,
    slots: np.ndarray,
    predict: bool,
    newest_given: int,
    oldest_given: int,
    first: int,
    every: int,
    accel: int,
    pending: np.ndarray,
    scratch: np.ndarray,
    lane_keys: np.ndarray,
    lane_tags: np.ndarray,
) -> int:
    """Encode ``frames[first:]`` (rows of bytes) for lanes ``lanes`` into free arena bytes.

    With ``predict`` the slots are those the next claims of ``lanes`` take
    (written to ``slots``); otherwise ``slots`` are given. The lanes' state
    before the write is read from ``table`` and ``index``, unless
    ``newest_given`` is -1 (every lane taken as empty: a column filled anew)
    or a slot (the newest record so far, ``oldest_given`` the oldest: a column
    filled anew a chunk at a time, one lane per call). Rows of one lane
    must be consecutive. ``pending[r]`` receives row ``r``'s index row, which
    the caller writes at ``slots[r]`` once the slots are claimed. Returns OK,
    or the lane whose arena has no room (nothing that was stored changed).

    ``lane_keys[j]`` holds lane ``j``'s last key frame decoded, that of the
    record at ``lane_tags[j]`` (-1: none), so an add does not decode it again;
    the caller empties ``lane_tags`` when records move. ``scratch`` is two rows
    of bytes: the compressed record, and the delta.
    """
    rows = frames.shape[0]
    width = frames.shape[1]
    lane = -1
    count = 0
    head = 0
    tail = -1
    wrapped = False
    kdist = 0
    koff = 0
    klen = 0
    have_key = False
    keyraw = lane_keys[0]
    out = scratch[0]
    delta = scratch[1]
    for r in range(rows):
        j = lanes[r]
        if j != lane:
            for q in range(r):  # a lane met before, then left: its rows are not consecutive
                if lanes[q] == j:
                    return BAD_ORDER
            lane = j
            count = 0
            cap = edges[j + 1] - edges[j]
            length = table[j, LENGTH] if newest_given == -2 else (newest_given >= 0) * 1
            have_key = False
            keyraw = lane_keys[j]
            kdist = every
            if length == 0:
                head, tail, wrapped = 0, -1, False
            else:
                if newest_given >= 0:
                    newest, oldest = newest_given, oldest_given
                else:
                    newest = edges[j] + table[j, LAST]
                    oldest = edges[j] + (0 if length < cap else table[j, CURSOR])
                head = index[newest, OFF] + index[newest, LEN]
                tail = index[oldest, KOFF]
                wrapped = index[newest, OFF] < tail
                if index[newest, OFF] < 0 or head > sizes[j] or tail < 0 or tail > sizes[j]:
                    return DAMAGED
                if index[newest, LEN] > 0:
                    koff = index[newest, KOFF]
                    klen = index[newest, KINFO] & _LOW
                    kdist = index[newest, KINFO] >> 32
                    have_key = lane_tags[j] == koff
        cap = edges[j + 1] - edges[j]
        if predict:
            slots[r] = edges[j] + (table[j, CURSOR] + count) % cap
        count += 1
        if r < first:
            continue
        arena = _arena(addrs, sizes, j)
        size = arena.shape[0]
        src = frames[r]
        key = kdist + 1 >= every
        if not key and not have_key:
            # The key frame the delta is taken to, decoded (a raw key is its own frame).
            if klen == width:
                _copy(keyraw, arena[koff:], width)
                have_key = True
            elif 0 < klen < width and koff + klen <= size:
                got = _decode(
                    fns[F_DECODE], arena[koff:].ctypes.data, keyraw.ctypes.data, klen, width
                )
                have_key = got == width
            lane_tags[j] = koff if have_key else -1
            key = not have_key
        body = src
        if not key:
            _xor(delta, src, keyraw, width)
            body = delta
        n = _compress(
            fns[F_COMPRESS],
            state.ctypes.data,
            body.ctypes.data,
            out.ctypes.data,
            width,
            width - 1,
            accel,
        )
        stored_raw = n <= 0
        if stored_raw:
            n = width
        # Where the record goes: after the head, in bytes free before this write.
        if tail < 0:
            if head + n > size:
                return j
            p = head
            tail = p
        elif not wrapped:
            if head + n <= size:
                p = head
            elif n <= tail:
                p = 0
                wrapped = True
            else:
                return j
        elif head + n <= tail:
            p = head
        else:
            return j
        if stored_raw:
            _copy(arena[p:], src, n)
        else:
            _copy(arena[p:], out, n)
        if key:
            koff, klen, kdist = p, n, 0
            _copy(keyraw, src, width)
            lane_tags[j] = p
            have_key = True
        else:
            kdist += 1
        pending[r, OFF] = p
        pending[r, LEN] = n
        pending[r, KOFF] = koff
        pending[r, KINFO] = klen | (kdist << 32)
        head = p + n
    return OK


@njit(cache=True, nogil=True)
def decode(
    fns: np.ndarray,
    index: np.ndarray,
    addrs: np.ndarray,
    sizes: np.ndarray,
    edges: np.ndarray,
    slots: np.ndarray,
    out: np.ndarray,
    keys: np.ndarray,
    tags: np.ndarray,
) -> int:
    """Decode the frames of ``slots`` into the rows of ``out`` (``(len(slots), bytes)``
    uint8, each row contiguous). Returns -1, or the first position whose record is damaged
    (out of its arena, or not decoding to exactly one row).

    ``keys`` (``(C, bytes)``) caches decoded key frames, ``tags`` (``(C, 2)``) says
    whose (lane, key offset; lane -1: none): the frames of a stack, and a next
    observation, share their key (a key frame read for itself is kept too: the frames
    after it are its deltas). The caller empties ``tags`` whenever arena bytes may
    have changed."""
    width = out.shape[1]
    slots_c = keys.shape[0]
    for r in range(slots.shape[0]):
        s = slots[r]
        dst = out[r]
        n = index[s, LEN]
        if n == 0:
            dst[:] = 0
            continue
        j = _lane_of(s, edges)
        arena = _arena(addrs, sizes, j)
        size = arena.shape[0]
        off = index[s, OFF]
        if off < 0 or n < 0 or n > width or off + n > size:
            return r
        if n == width:
            _copy(dst, arena[off:], width)
            continue
        koff = index[s, KOFF]
        h = ((koff >> 3) ^ (koff >> 13) ^ (j * 7919)) % slots_c
        if koff == off:
            got = _decode(fns[F_DECODE], arena[off:].ctypes.data, dst.ctypes.data, n, width)
            if got == width:  # the frames after it in a stack are its deltas: keep it
                _copy(keys[h], dst, width)
                tags[h, 0] = j
                tags[h, 1] = koff
        else:
            key = keys[h]
            if tags[h, 0] != j or tags[h, 1] != koff:
                tags[h, 0] = -1
                klen = index[s, KINFO] & _LOW
                if koff < 0 or klen <= 0 or klen > width or koff + klen > size:
                    return r
                if klen == width:
                    _copy(key, arena[koff:], width)
                else:
                    got = _decode(
                        fns[F_DECODE], arena[koff:].ctypes.data, key.ctypes.data, klen, width
                    )
                    if got != width:
                        return r
                tags[h, 0] = j
                tags[h, 1] = koff
            got = _decode(fns[F_DECODE], arena[off:].ctypes.data, dst.ctypes.data, n, width)
            if got == width:
                _xor(dst, dst, key, width)
        if got != width:
            return r
    return -1


@njit(cache=True, nogil=True)
def relay(
    index: np.ndarray, order: np.ndarray, src: np.ndarray, dst: np.ndarray, width: int
) -> int:
    """Copy the records of ``order`` (one lane's stored slots, oldest first) and their key
    records from arena ``src`` into ``dst``, packed from 0, and point their index rows at
    the copies: no record is decoded or encoded again. Returns the bytes used, or -1 if a
    record lies outside ``src`` or the copies do not fit ``dst``."""
    size = src.shape[0]
    room = dst.shape[0]
    pos = 0
    old_key = -1
    new_key = -1
    for q in range(order.shape[0]):
        s = order[q]
        off = index[s, OFF]
        n = index[s, LEN]
        if n == 0:
            continue
        if off < 0 or n < 0 or n > width or off + n > size:
            return -1
        koff = index[s, KOFF]
        if koff != off and n < width:
            klen = index[s, KINFO] & _LOW
            if koff < 0 or klen <= 0 or klen > width or koff + klen > size:
                return -1
            if koff != old_key:
                if pos + klen > room:
                    return -1
                _copy(dst[pos:], src[koff:], klen)
                old_key, new_key = koff, pos
                pos += klen
            if pos + n > room:
                return -1
            _copy(dst[pos:], src[off:], n)
            index[s, OFF] = pos
            index[s, KOFF] = new_key
            pos += n
        else:
            if pos + n > room:
                return -1
            _copy(dst[pos:], src[off:], n)
            if koff == off:
                old_key, new_key = off, pos
                index[s, KOFF] = pos
            elif koff == old_key:  # a raw frame among its key's deltas keeps the key
                index[s, KOFF] = new_key
            else:  # its key is not kept: the raw frame is its own (raw) key
                index[s, KOFF] = pos
                index[s, KINFO] = ((index[s, KINFO] >> 32) << 32) | width
            index[s, OFF] = pos
            pos += n
    return pos


# -- inside the compiled commit ------------------------------------------------------------------
# A compressed column's descriptor (int64; replaybuf.core.commit_kernels reads its first two
# fields, the addresses of c_place and c_put): where its arrays live, and the scratch of
# one write (pending index rows and slots, one per lane).
CD_SIZE, CD_FNS, CD_STATE, CD_STATE_LEN = 2, 3, 4, 5
CD_INDEX, CD_CAP, CD_ADDRS, CD_SIZES, CD_NLANES, CD_EDGES = 6, 7, 8, 9, 10, 11
CD_WIDTH, CD_EVERY, CD_ACCEL = 12, 13, 14
CD_PENDING, CD_SLOTS, CD_SCRATCH, CD_KEYS, CD_TAGS, CD_GEN = 15, 16, 17, 18, 19, 20
# The generation this process's last write left (its lanes' key frames are trusted while
# the shared one is still that), and the column's record of a move (see CompressedColumn).
CD_MINE, CD_MOVING = 21, 22
CD_LEN = 23
__all__ = ["CD_FN_PLACE", "CD_FN_PUT", "decode", "place", "relay"]
# Statuses of c_place, as the commit's (replaybuf.core.commit_kernels OK and SLOW).
_C_OK, _C_SLOW = 0, 1


@cfunc(types.int64(types.int64, types.int64, types.int64, types.int64, types.int64), cache=True)
def c_place(cd_at, table_at, lanes_at, rows, src_at):
    """Encode ``rows`` rows at ``src_at`` (one per lane, distinct lanes) for the lanes' next
    claims, into free arena bytes; their index rows wait in the descriptor's pending rows.
    SLOW (nothing stored) when the lanes are not distinct, or an arena has no room (the
    caller's planning path grows it)."""
    cd = _i64(cd_at, CD_LEN)
    nl = cd[CD_NLANES]
    width = cd[CD_WIDTH]
    lanes = _i64(lanes_at, rows)
    if rows > nl:
        return _C_SLOW
    seen = _i64(cd[CD_SLOTS], nl)
    seen[:] = 0
    for r in range(rows):
        j = lanes[r]
        if j < 0 or j >= nl or seen[j] != 0:
            return _C_SLOW
        seen[j] = 1
    if _i64(cd[CD_MOVING], 4)[0] != 0:
        return _C_SLOW  # a move to finish first (the planning path does)
    gen = _i64(cd[CD_GEN], 1)
    mine = _i64(cd[CD_MINE], 1)
    tags = _i64(cd[CD_TAGS], nl)
    if gen[0] != mine[0]:  # another process wrote since: its lanes' key frames may differ
        tags[:] = -1
    gen[0] += 1
    mine[0] = gen[0]
    status = place(
        _i64(cd[CD_FNS], 3),
        carray(_ptr(cd[CD_STATE]), (cd[CD_STATE_LEN],), np.uint8),
        carray(_ptr(cd[CD_INDEX]), (cd[CD_CAP], INDEX_WIDTH), np.int64),
        _i64(cd[CD_ADDRS], nl),
        _i64(cd[CD_SIZES], nl),
        _i64(cd[CD_EDGES], nl + 1),
        carray(_ptr(table_at), (nl, 5), np.int64),
        carray(_ptr(src_at), (rows, width), np.uint8),
        lanes,
        _i64(cd[CD_SLOTS], rows),
        True,
        -2,
        -1,
        0,
        cd[CD_EVERY],
        cd[CD_ACCEL],
        carray(_ptr(cd[CD_PENDING]), (rows, INDEX_WIDTH), np.int64),
        carray(_ptr(cd[CD_SCRATCH]), (2, width), np.uint8),
        carray(_ptr(cd[CD_KEYS]), (nl, width), np.uint8),
        tags,
    )
    return _C_OK if status == OK else _C_SLOW


@cfunc(types.int64(types.int64, types.int64, types.int64), cache=True)
def c_put(cd_at, slots_at, rows):
    """Point the index rows of the claimed ``slots`` at the records :func:`c_place` placed."""
    cd = _i64(cd_at, CD_LEN)
    index = carray(_ptr(cd[CD_INDEX]), (cd[CD_CAP], INDEX_WIDTH), np.int64)
    pending = carray(_ptr(cd[CD_PENDING]), (rows, INDEX_WIDTH), np.int64)
    slots = _i64(slots_at, rows)
    for r in range(rows):
        for c in range(INDEX_WIDTH):
            index[slots[r], c] = pending[r, c]
    return 0
