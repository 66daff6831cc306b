"""The compiled commit: one call per add checks, journals, claims, books and writes.

Everything a write changes lives in arrays the writer describes once, in a
*descriptor*: one int64 array holding the addresses, sizes and dtypes of
the lane table, edges, returns and generations, the step columns
(``terminated``, ``truncated``, ``done``, ``rew``), the undo journal's
arrays (file backings), the sum tree whose leaves new slots enter
(prioritized samplers) and, per input value, its column. The kernels see
those arrays through the descriptor (:func:`_ptr`), so a commit passes one
array for all of them instead of one argument each; the Python side keeps
every described array alive and rebuilds the descriptor whenever one of
them moves (:mod:`replaybuf.core.commit`).

A commit runs in this order, so that a refused add changes nothing and a
process killed at any instruction leaves what the journal can roll back:

1. every value is checked against its column (shape, range), and the
   values of compressed columns are encoded into free arena bytes (which
   no stored row points at): a status other than 0 returns before anything
   is written;
2. with a journal: the lane table and returns (first in an operation),
   then the old rows of every per-slot array at the slots about to be
   claimed, then the count, then "add in flight" (fenced, so the compiler
   cannot move the flag before the copies);
3. the slots are claimed, the episodes booked, generations stamped, the
   step columns and the values written (a compressed value: its slot's
   index row), new leaves set in the tree.

The per-add entries (:func:`add_one`, :func:`add_rows`) take the input
values as trailing arguments; numba compiles one specialisation per
combination of value types (a *layout signature*) and caches it on disk.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from llvmlite import ir
from numba import carray, cfunc, literal_unroll, njit, types
from numba.core import cgutils
from numba.extending import intrinsic, overload

from replaybuf.core.kernels import CURSOR, EP_LEN, EP_START, LAST, LENGTH
from replaybuf.core.tree_kernels import climb_both, climb_sum

# -- descriptor layout (shared with replaybuf.core.commit) ---------------------------------------
D_TABLE, D_LANES, D_EDGES, D_GEN, D_TOTAL, D_RETURNS, D_K = 0, 1, 2, 3, 4, 5, 6
D_TERM, D_TRUNC, D_DONE, D_REW, D_REW_KIND = 7, 8, 9, 10, 11
D_JHEAD, D_JSLOTS, D_JCAP, D_JTABLE, D_JRETURNS, D_NKEEP, D_KEEP = 12, 13, 14, 15, 16, 17, 18
D_TREE_SUM, D_TREE_MIN, D_TREE_BOUND, D_TREE_SCALARS, D_TREE_ALPHA = 19, 20, 21, 22, 23
D_SNAP, D_DIRTY = 24, 25
D_NVAL, D_VAL = 26, 27
# A test hook (0 in use): the address of [countdown, address of libc's _exit].
D_CRASH = 28
# A commit that takes the buffer's cross-process lock itself (0: the caller holds it):
# the lock file's descriptor + 1 and the address of libc's flock (or, LOCK_MUTEX, a
# robust mutex's address and pthread_mutex_lock's), the address of the
# directory's epoch array and the epoch this descriptor was made at.
D_LOCK, D_FLOCK, D_SYNC, D_SYNC_EPOCH = 29, 30, 31, 32
# The descriptor's length, and the addresses of the compiled parts every layout's
# entries share (called through these, they are not compiled again for each layout).
D_SIZE, D_FN_LOCK, D_FN_UNLOCK, D_FN_PREPARE, D_FN_COMMIT = 33, 34, 35, 36, 37
# How many of the kept arrays (the first ones) are columns, whose rows the journal does not
# copy for a slot that held nothing when the operation began (a fill copies each row once).
D_KEEP_COLUMNS = 38
# A lock that is a robust mutex (LOCK_MUTEX; D_LOCK is then its address and D_FLOCK the
# address of pthread_mutex_lock): the addresses of pthread_mutex_unlock and
# pthread_mutex_consistent, and EOWNERDEAD.
D_LOCK_KIND, D_UNLOCK, D_CONSISTENT, D_OWNERDEAD = 39, 40, 41, 42
LOCK_FLOCK, LOCK_MUTEX = 0, 1
HEADER = 43
_LOCK_EX, _LOCK_UN = 2, 8
# The exit status of a commit the crash countdown stopped (the kill tests' "died").
CRASH_EXIT = 77
# Per kept (journaled) array: address, bytes per slot, address of its journal rows.
KEEP_WIDTH = 3
# Per value: column address, bytes per row, dtype code, row ndim, then up to MAX_DIMS dims.
V_ADDR, V_ROW, V_CODE, V_NDIM, V_DIMS = 0, 1, 2, 3, 4
MAX_DIMS = 6
VALUE_WIDTH = V_DIMS + MAX_DIMS
# Reward column kinds.
REW_F64, REW_F32 = 0, 1
# Column dtype codes (values of V_CODE); -1: not written by the kernels.
DTYPE_CODES = {
    "bool": 0,
    "int8": 1,
    "int16": 2,
    "int32": 3,
    "int64": 4,
    "uint8": 5,
    "uint16": 6,
    "uint32": 7,
    "uint64": 8,
    "float32": 9,
    "float64": 10,
}
C_BOOL, C_I32, C_I64, C_U64, C_F32, C_F64 = 0, 3, 4, 8, 9, 10
# A compressed column (replaybuf.core.compressed): V_ADDR is then the address of its own
# int64 descriptor, which starts with the addresses of its C functions place (encode a
# row per lane into free arena bytes, before anything is written) and put (point the
# claimed slots' index rows at them); see replaybuf.core.compress_kernels.
C_COMPRESSED = 16
CD_FN_PLACE, CD_FN_PUT = 0, 1
# The columns one scalar value (a Python or NumPy number) is written into by the
# commit; scalars for other columns take the planning path.
_SCALAR_COLUMN = np.zeros(C_COMPRESSED + 1, dtype=np.bool_)
_SCALAR_COLUMN[[C_BOOL, C_I32, C_I64, C_F32, C_F64]] = True
# Journal head words and states (replaybuf.core.journal).
J_STATE, J_COUNT, J_ADDED = 0, 1, 2
J_IDLE, J_ADD = 0, 1
# Statuses: 0 done; SLOW: take the planning path (which checks and explains); GROW: the
# journal needs room first; BAD_LEAF: the new-leaf priority is not finite and positive
# (nothing was written in any case).
OK, SLOW, GROW, BAD_LEAF = 0, 1, 2, 3
# A float64 from this magnitude on rounds to inf in float32 (the planning path refuses it).
F32_OVERFLOW = float((2 - 2.0**-24) * 2.0**127)


def _ptr_typing(typingctx, addr):
    """The address ``addr`` as a pointer (what ``carray`` views)."""
    sig = types.voidptr(types.int64)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)

    return sig, codegen


def _fence_typing(typingctx):
    """A compiler and CPU barrier: no store moves across it (journal before flag)."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        builder.fence("seq_cst")
        return context.get_dummy_value()

    return sig, codegen


def _exit_typing(typingctx, fn, code):
    """Call the C function ``void f(int)`` at address ``fn`` (libc's ``_exit``)."""
    sig = types.void(types.int64, types.int64)

    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.VoidType(), [ir.IntType(32)])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        builder.call(f, [builder.trunc(args[1], ir.IntType(32))])
        return context.get_dummy_value()

    return sig, codegen


def _call2_typing(typingctx, fn, a, b):
    """Call the C function ``int f(int, int)`` at address ``fn`` (libc's ``flock``)."""
    sig = types.int64(types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(i32, [i32, i32])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        r = builder.call(f, [builder.trunc(args[1], i32), builder.trunc(args[2], i32)])
        return builder.sext(r, ir.IntType(64))

    return sig, codegen


def _callp_typing(typingctx, fn, p):
    """Call the C function ``int f(void *)`` at address ``fn`` (the pthread mutex calls)."""
    sig = types.int64(types.int64, types.int64)

    def codegen(context, builder, signature, args):
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.IntType(32), [i8p])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        r = builder.call(f, [builder.inttoptr(args[1], i8p)])
        return builder.sext(r, ir.IntType(64))

    return sig, codegen


def _call_typing(typingctx, fn, args):
    """Call ``int64 f(int64, ...)`` at address ``fn`` with the int64s of tuple ``args``
    (the shared parts, as C functions: their code is not compiled into the caller)."""
    n = len(args)
    sig = types.int64(types.int64, types.UniTuple(types.int64, n))

    def codegen(context, builder, signature, cargs):
        i64 = ir.IntType(64)
        fnty = ir.FunctionType(i64, [i64] * n)
        f = builder.inttoptr(cargs[0], fnty.as_pointer())
        values = [builder.extract_value(cargs[1], i) for i in range(n)]
        return builder.call(f, values)

    return sig, codegen


def _memcpy_typing(typingctx, dst, src, n):
    """``memcpy(dst, src, n)`` on addresses (an LLVM memcpy: little code to compile)."""
    sig = types.void(types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        u8p = ir.IntType(8).as_pointer()
        d = builder.inttoptr(args[0], u8p)
        s_ = builder.inttoptr(args[1], u8p)
        cgutils.raw_memcpy(builder, d, s_, args[2], 1)
        return context.get_dummy_value()

    return sig, codegen


def _store_typing(typingctx, addr, value):
    """Store ``value`` (an int or float of the column's width) at address ``addr``."""
    sig = types.void(types.int64, value)

    def codegen(context, builder, signature, args):
        ty = context.get_data_type(signature.args[1])
        builder.store(args[1], builder.inttoptr(args[0], ty.as_pointer()))
        return context.get_dummy_value()

    return sig, codegen


_ptr: Any = intrinsic(_ptr_typing)
_memcpy: Any = intrinsic(_memcpy_typing)
_store: Any = intrinsic(_store_typing)
_exit: Any = intrinsic(_exit_typing)
_call: Any = intrinsic(_call_typing)
_call2: Any = intrinsic(_call2_typing)
_callp: Any = intrinsic(_callp_typing)
_fence: Any = intrinsic(_fence_typing)
# Options of the overloads' compiled implementations (a plain dict: numba's stubs type
# jit_options without "cache").
_JIT: Any = {"cache": True, "nogil": True}


@njit(inline="always")
def _i64(addr, n):
    return carray(_ptr(addr), (n,), np.int64)


@njit(inline="always")
def _f64(addr, n):
    return carray(_ptr(addr), (n,), np.float64)


@njit(inline="always")
def _u8(addr, n):
    return carray(_ptr(addr), (n,), np.uint8)


@njit(inline="always")
def step(desc):
    """A point where a process may die (kill tests): with the crash countdown set, count
    down, and exit as ``kill -9`` would (no clean-up) when it reaches 0."""
    if desc[D_CRASH] != 0:
        cell = _i64(desc[D_CRASH], 2)
        cell[0] -= 1
        if cell[0] == 0:
            _exit(cell[1], CRASH_EXIT)


@njit(inline="always")
def _bytes_copy(dst, src, n):
    """Copy ``n`` bytes from address ``src`` to address ``dst``."""
    if n > 0:
        _memcpy(dst, src, n)


# -- values ----------------------------------------------------------------------------------


def item(x):
    """The element of a 0-d array (a Batch's scalar), or ``x`` itself."""


@overload(item, jit_options=_JIT)
def _item(x):
    if isinstance(x, types.Array):
        return lambda x: x[()]
    return lambda x: x


def check_value(desc, base, v, rows):
    """0 if value ``v`` fits its column (descriptor at ``desc[base:]``) as it is, else SLOW.

    ``rows`` is -1 for one unstacked transition, else the leading dimension.
    """


def put_value(desc, base, v, slots, rows):
    """Write ``v`` (checked) at ``slots`` (``rows`` of them; one for ``rows == -1``)."""


def place_value(desc, base, v, lanes_at, rows):
    """Encode ``v`` (checked) for the next claims of the lanes at ``lanes_at`` if its
    column is compressed (into free arena bytes only); OK, or SLOW with nothing stored
    (no room in an arena, or a value the encoder cannot read as it is)."""


@overload(place_value, jit_options=_JIT)
def _place_value(desc, base, v, lanes_at, rows):
    if isinstance(v, types.Array) and v.layout == "C":

        def place_array(desc, base, v, lanes_at, rows):
            if desc[base + V_CODE] != C_COMPRESSED:
                return OK
            cd = desc[base + V_ADDR]
            n = 1 if rows < 0 else rows
            return _call(_i64(cd, 2)[CD_FN_PLACE], (cd, desc[D_TABLE], lanes_at, n, v.ctypes.data))

        return place_array

    def place_other(desc, base, v, lanes_at, rows):
        # A strided array (or a scalar, which checks refuse for a compressed column).
        return SLOW if desc[base + V_CODE] == C_COMPRESSED else OK

    return place_other


@overload(check_value, jit_options=_JIT)
def _check_value(desc, base, v, rows):
    if isinstance(v, types.Array) and v.ndim == 0:

        def check_0d(desc, base, v, rows):
            return OK if rows < 0 and desc[base + V_NDIM] == 0 else SLOW

        return check_0d
    if isinstance(v, types.Array):
        nd = v.ndim

        def check_array(desc, base, v, rows):
            lead = 0 if rows < 0 else 1
            if nd != desc[base + V_NDIM] + lead:
                return SLOW
            if lead and v.shape[0] != rows:
                return SLOW
            for d in range(lead, nd):
                if v.shape[d] != desc[base + V_DIMS + d - lead]:
                    return SLOW
            return OK

        return check_array
    if isinstance(v, types.Boolean):

        def check_bool(desc, base, v, rows):
            if rows >= 0 or desc[base + V_NDIM] != 0:
                return SLOW
            return OK if _SCALAR_COLUMN[desc[base + V_CODE]] else SLOW

        return check_bool
    if isinstance(v, types.Integer):
        signed = bool(getattr(v, "signed", True))
        wide_unsigned = not signed and getattr(v, "bitwidth", 64) == 64

        def check_int(desc, base, v, rows):
            # NumPy's same-kind casts: integers into int32, int64 and float columns,
            # fitting the int32 ones (a bool column takes no integer).
            code = desc[base + V_CODE]
            if rows >= 0 or desc[base + V_NDIM] != 0 or code == C_BOOL:
                return SLOW
            if not _SCALAR_COLUMN[code] or wide_unsigned:
                return SLOW
            if code == C_I32:
                x = np.int64(v)
                return OK if -(2**31) <= x <= 2**31 - 1 else SLOW
            return OK

        return check_int
    if isinstance(v, types.Float):

        def check_float(desc, base, v, rows):
            code = desc[base + V_CODE]
            if rows >= 0 or desc[base + V_NDIM] != 0:
                return SLOW
            if code == C_F64:
                return OK
            if code == C_F32:
                x = np.float64(v)
                if abs(x) >= F32_OVERFLOW and abs(x) < np.inf:
                    return SLOW  # a finite value that overflows: refused there
                return OK
            return SLOW

        return check_float
    return None


@overload(put_value, jit_options=_JIT)
def _put_value(desc, base, v, slots, rows):
    if isinstance(v, types.Array) and v.layout == "C":

        def put_array(desc, base, v, slots, rows):
            if desc[base + V_CODE] == C_COMPRESSED:  # placed already: its index rows
                cd = desc[base + V_ADDR]
                _call(_i64(cd, 2)[CD_FN_PUT], (cd, slots.ctypes.data, 1 if rows < 0 else rows))
                return
            # Bytes from the array's own memory: no NumPy routine is compiled per dtype.
            width = desc[base + V_ROW]
            addr = desc[base + V_ADDR]
            src = v.ctypes.data
            count = 1 if rows < 0 else rows
            for r in range(count):
                _bytes_copy(addr + slots[r] * width, src + r * width, width)

        return put_array
    if isinstance(v, types.Array):

        def put_strided(desc, base, v, slots, rows):
            width = desc[base + V_ROW]
            addr = desc[base + V_ADDR]
            src = np.ascontiguousarray(v)  # a copy of a strided input, then its bytes
            at = src.ctypes.data
            count = 1 if rows < 0 else rows
            for r in range(count):
                _bytes_copy(addr + slots[r] * width, at + r * width, width)

        return put_strided

    def put_scalar(desc, base, v, slots, rows):
        # Checked: the column is one of _SCALAR_COLUMN's, and the value fits it.
        code = desc[base + V_CODE]
        at = desc[base + V_ADDR]
        slot = slots[0]
        if code == C_F64:
            _store(at + slot * 8, np.float64(v))
        elif code == C_F32:
            _store(at + slot * 4, np.float32(v))
        elif code == C_I64:
            _store(at + slot * 8, np.int64(v))
        elif code == C_I32:
            _store(at + slot * 4, np.int32(v))
        else:  # C_BOOL
            _store(at + slot, np.uint8(1 if v else 0))

    return put_scalar


# -- the generic parts --------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def next_slots(desc: np.ndarray, lanes: np.ndarray, out: np.ndarray) -> None:
    """The slots the claims for rows going to ``lanes`` (in order) will take."""
    nlanes = desc[D_LANES]
    table = _i64(desc[D_TABLE], nlanes * 5)
    edges = _i64(desc[D_EDGES], nlanes + 1)
    counts = np.zeros(nlanes, dtype=np.int64)
    for r in range(lanes.shape[0]):
        j = lanes[r]
        cap = edges[j + 1] - edges[j]
        out[r] = edges[j] + (table[j * 5 + CURSOR] + counts[j]) % max(cap, 1)
        counts[j] += 1


@njit(cache=True, nogil=True)
def journal_keep(desc: np.ndarray, lanes: np.ndarray, slots: np.ndarray, added: int) -> int:
    """Step 2 of a commit (file backings): keep what the write of ``slots`` overwrites.

    A slot that held nothing when the operation began (past its lane's
    length then) is kept as ``-1 - slot`` without its column rows: rolling
    back clears it. Returns GROW, having changed nothing, when the journal
    has no room for them.
    """
    head = _i64(desc[D_JHEAD], 4)
    k = slots.shape[0]
    if head[J_STATE] == J_IDLE:
        n = 0
    else:
        n = head[J_COUNT]
    if n + k > desc[D_JCAP]:
        return GROW
    nlanes = desc[D_LANES]
    if head[J_STATE] == J_IDLE:
        step(desc)
        _bytes_copy(desc[D_JTABLE], desc[D_TABLE], nlanes * 5 * 8)
        step(desc)
        _bytes_copy(desc[D_JRETURNS], desc[D_RETURNS], nlanes * desc[D_K] * 8)
        step(desc)
        head[J_ADDED] = 0
    began = _i64(desc[D_JTABLE], nlanes * 5)  # the lane table when the operation began
    edges = _i64(desc[D_EDGES], nlanes + 1)
    held = np.empty(k, dtype=np.bool_)
    for r in range(k):
        j = lanes[r]
        held[r] = slots[r] - edges[j] < began[j * 5 + LENGTH]
    kept = _i64(desc[D_JSLOTS], desc[D_JCAP])
    base = desc[D_KEEP]
    columns = desc[D_KEEP_COLUMNS]
    for a in range(desc[D_NKEEP]):
        src = desc[base + a * KEEP_WIDTH]
        width = desc[base + a * KEEP_WIDTH + 1]
        dst = desc[base + a * KEEP_WIDTH + 2]
        for r in range(k):
            if held[r] or a >= columns:
                step(desc)
                _bytes_copy(dst + (n + r) * width, src + slots[r] * width, width)
    for r in range(k):
        step(desc)
        kept[n + r] = slots[r] if held[r] else -1 - slots[r]
    snap = _i64(desc[D_SNAP], 2)
    if snap[0] != 0:
        dirty = _u8(desc[D_DIRTY], desc[D_TOTAL])
        for r in range(k):
            step(desc)
            dirty[slots[r]] = 1
    step(desc)
    head[J_ADDED] += added
    _fence()
    step(desc)
    head[J_COUNT] = n + k  # the kept rows are complete before they count
    _fence()
    step(desc)
    head[J_STATE] = J_ADD
    _fence()
    return OK


@njit(cache=True, nogil=True)
def commit_steps(
    desc: np.ndarray,
    lanes: np.ndarray,
    term: np.ndarray,
    trunc: np.ndarray,
    rew: np.ndarray,
    book: bool,
    write_steps: bool,
    out: np.ndarray,
    out_ret: np.ndarray,
) -> None:
    """Step 3 of a commit, but for the values: claim a slot per row, book, stamp, write steps.

    Row ``r`` goes to lane ``lanes[r]`` (checked by the caller). With ``book``
    each row is a step of its lane's running episode (``rew`` holds ``k``
    components a row); without, the slots are only claimed (copies between
    lanes). ``write_steps`` (scalar rewards) writes the step columns too. ``out[0]``
    receives the slots, ``out[1:3]`` and ``out_ret`` the episode lengths,
    starts and returns as ``add`` reports them. New slots enter the tree.
    """
    nlanes = desc[D_LANES]
    total = desc[D_TOTAL]
    table = _i64(desc[D_TABLE], nlanes * 5)
    edges = _i64(desc[D_EDGES], nlanes + 1)
    gen = _i64(desc[D_GEN], total + 1)
    k = desc[D_K]
    returns = _f64(desc[D_RETURNS], nlanes * k)
    steps = book and write_steps
    rew_f32 = desc[D_REW_KIND] == REW_F32
    for r in range(lanes.shape[0]):
        step(desc)
        j = lanes[r]
        t = j * 5
        offset = edges[j]
        cap = edges[j + 1] - offset
        cur = table[t + CURSOR]
        slot = offset + cur
        table[t + LAST] = cur
        cur += 1
        if cur == cap:
            cur = 0
        table[t + CURSOR] = cur
        if table[t + LENGTH] < cap:
            table[t + LENGTH] += 1
        gen[slot] += 1
        gen[total] += 1
        out[0, r] = slot
        if not book:
            continue
        done = term[r] or trunc[r]
        out[2, r] = offset + table[t + EP_START]
        if done:
            for c in range(k):
                out_ret[r * k + c] = returns[j * k + c] + rew[r * k + c]
                returns[j * k + c] = 0.0
            out[1, r] = table[t + EP_LEN] + 1
            table[t + EP_LEN] = 0
            table[t + EP_START] = table[t + CURSOR]
        else:
            for c in range(k):
                returns[j * k + c] += rew[r * k + c]
                out_ret[r * k + c] = 0.0
            out[1, r] = 0
            table[t + EP_LEN] += 1
        if steps:
            step(desc)
            carray(_ptr(desc[D_TERM] + slot), (1,), np.bool_)[0] = term[r]
            carray(_ptr(desc[D_TRUNC] + slot), (1,), np.bool_)[0] = trunc[r]
            carray(_ptr(desc[D_DONE] + slot), (1,), np.bool_)[0] = done
            if rew_f32:
                carray(_ptr(desc[D_REW] + slot * 4), (1,), np.float32)[0] = rew[r]
            else:
                carray(_ptr(desc[D_REW] + slot * 8), (1,), np.float64)[0] = rew[r]
    enter_tree(desc, out[0])


@njit(cache=True, nogil=True)
def new_leaf(max_prio: float, alpha: float) -> float:
    """The priority a new transition enters the tree with: ``max_prio ** alpha``."""
    return max_prio**alpha


@njit(cache=True, nogil=True)
def leaf_ok(desc: np.ndarray) -> bool:
    """Whether new slots may enter the tree (its new-leaf priority finite and positive)."""
    if desc[D_TREE_SUM] == 0:
        return True
    value = new_leaf(_f64(desc[D_TREE_SCALARS], 4)[1], _f64(desc[D_TREE_ALPHA], 1)[0])
    return value > 0.0 and value < np.inf


@njit(cache=True, nogil=True)
def enter_tree(desc: np.ndarray, slots: np.ndarray) -> None:
    """New transitions at ``slots`` get the tree's new-leaf priority (prioritized samplers)."""
    if desc[D_TREE_SUM] == 0:
        return
    bound = desc[D_TREE_BOUND]
    value = new_leaf(_f64(desc[D_TREE_SCALARS], 4)[1], _f64(desc[D_TREE_ALPHA], 1)[0])
    sums = _f64(desc[D_TREE_SUM], 2 * bound)
    if desc[D_TREE_MIN] != 0:
        mins = _f64(desc[D_TREE_MIN], 2 * bound)
        for r in range(slots.shape[0]):
            step(desc)
            climb_both(sums, mins, bound, slots[r], value)
    else:
        for r in range(slots.shape[0]):
            step(desc)
            climb_sum(sums, bound, slots[r], value)


@njit(cache=True, nogil=True)
def check_lanes(desc: np.ndarray, lanes: np.ndarray) -> int:
    """0 if ``lanes`` are distinct lane ids in range, else SLOW."""
    nlanes = desc[D_LANES]
    seen = np.zeros(nlanes, dtype=np.bool_)
    for r in range(lanes.shape[0]):
        j = lanes[r]
        if j < 0 or j >= nlanes or seen[j]:
            return SLOW
        seen[j] = True
    return OK


@njit(cache=True, nogil=True)
def check_values(desc, rows, *values):
    """OK if every value fits its column as it is (``rows`` -1: one transition)."""
    base = desc[D_VAL]
    status = OK
    for v in literal_unroll(values):
        if status == OK:
            status = check_value(desc, base, v, rows)
        base += VALUE_WIDTH
    return status


@njit(cache=True, nogil=True)
def place_values(desc, lanes_at, rows, *values):
    """Encode every compressed value (checked) for the lanes' next claims: OK or SLOW."""
    base = desc[D_VAL]
    status = OK
    for v in literal_unroll(values):
        if status == OK:
            status = place_value(desc, base, v, lanes_at, rows)
        base += VALUE_WIDTH
    return status


@njit(cache=True, nogil=True)
def put_values(desc, slots, rows, *values):
    """Write every value (checked) at ``slots``."""
    base = desc[D_VAL]
    for v in literal_unroll(values):
        step(desc)
        put_value(desc, base, v, slots, rows)
        base += VALUE_WIDTH


# -- the per-add entries ---------------------------------------------------------------------


@njit(cache=True, nogil=True)
def lock(desc: np.ndarray) -> int:
    """Take the cross-process lock when the descriptor says so; OK when the commit may go on.

    SLOW (the lock not held) if taking it fails, or if, once held, the
    directory moved on since the descriptor was made (another process made
    arrays) or a dead process left an operation half-way (a robust mutex
    whose holder died, or a journal not idle): the caller's planning path
    syncs and rolls back under its own lock.
    """
    if desc[D_LOCK] == 0:
        return OK
    if desc[D_LOCK_KIND] == LOCK_MUTEX:
        status = _callp(desc[D_FLOCK], desc[D_LOCK])
        if status == desc[D_OWNERDEAD]:
            _callp(desc[D_CONSISTENT], desc[D_LOCK])
            _callp(desc[D_UNLOCK], desc[D_LOCK])
            return SLOW
        if status != 0:
            return SLOW
    elif _call2(desc[D_FLOCK], desc[D_LOCK] - 1, _LOCK_EX) != 0:
        return SLOW
    current = _i64(desc[D_SYNC], 4)[0] == desc[D_SYNC_EPOCH]
    if not current or (desc[D_JHEAD] != 0 and _i64(desc[D_JHEAD], 4)[J_STATE] != J_IDLE):
        _let_go(desc)
        return SLOW
    return OK


@njit(cache=True, nogil=True)
def _let_go(desc: np.ndarray) -> None:
    if desc[D_LOCK_KIND] == LOCK_MUTEX:
        _callp(desc[D_UNLOCK], desc[D_LOCK])
    else:
        _call2(desc[D_FLOCK], desc[D_LOCK] - 1, _LOCK_UN)


@njit(cache=True, nogil=True)
def unlock(desc: np.ndarray, done: bool) -> None:
    """Let go of a lock :func:`lock` took; a commit that was ``done`` is whole first
    (its journal idle: nothing to roll back)."""
    if desc[D_LOCK] == 0:
        return
    if done and desc[D_JHEAD] != 0:
        _fence()
        step(desc)
        _i64(desc[D_JHEAD], 4)[J_STATE] = J_IDLE
        _fence()
    _let_go(desc)


# -- the shared parts, as C functions ---------------------------------------------------------

_I64 = types.int64


@njit(inline="always")
def _desc(addr):
    """The descriptor at ``addr`` (its length is in it)."""
    return _i64(addr, _i64(addr, HEADER)[D_SIZE])


@cfunc(_I64(_I64), cache=True)
def c_lock(d):
    return lock(_desc(d))


@cfunc(_I64(_I64, _I64), cache=True)
def c_unlock(d, done):
    unlock(_desc(d), done != 0)
    return 0


@cfunc(_I64(_I64, _I64, _I64, _I64), cache=True)
def c_prepare(d, lanes_at, rows, added):
    """Before any write: the lanes, the tree's new-leaf priority, the journal's copies."""
    desc = _desc(d)
    lanes = _i64(lanes_at, rows)
    if check_lanes(desc, lanes) != OK or not leaf_ok(desc):
        return SLOW
    if desc[D_JHEAD] == 0:
        return OK
    slots = np.empty(rows, dtype=np.int64)
    next_slots(desc, lanes, slots)
    return journal_keep(desc, lanes, slots, added)


@cfunc(_I64(_I64, _I64, _I64, _I64, _I64, _I64, _I64, _I64), cache=True)
def c_commit(d, lanes_at, rows, term_at, trunc_at, steps_at, out_at, ret_at):
    """Claim, book, stamp, write the step columns, enter the tree (rows checked)."""
    desc = _desc(d)
    lanes = _i64(lanes_at, rows)
    term = carray(_ptr(term_at), (rows,), np.bool_)
    trunc = carray(_ptr(trunc_at), (rows,), np.bool_)
    steps = _f64(steps_at, rows)
    out = carray(_ptr(out_at), (3, rows), np.int64)
    ret = _f64(ret_at, rows)
    commit_steps(desc, lanes, term, trunc, steps, True, True, out, ret)
    return 0


def shared_parts() -> dict[int, int]:
    """The descriptor fields of the shared parts: their addresses."""
    parts: dict[int, Any] = {
        D_FN_LOCK: c_lock,
        D_FN_UNLOCK: c_unlock,
        D_FN_PREPARE: c_prepare,
        D_FN_COMMIT: c_commit,
    }
    return {field: int(fn.address) for field, fn in parts.items()}


# -- the per-add entries (compiled per layout: only the values' checks and writes) ------------


@njit(cache=True, nogil=True)
def add_one(desc, out, term, trunc, rew, *values):
    """One transition into lane 0: ``term``/``trunc`` bools, ``rew`` a float (scalar reward).

    ``out`` (int64, ``(3, 1)``) receives the slot, episode length and start;
    the return is the episode return (0 while it goes on). A status other
    than OK is returned as ``out[0, 0] = -status`` with nothing changed.
    """
    if desc[D_VAL] == 0:  # the dry run that compiles this specialisation
        return 0.0
    d = desc.ctypes.data
    if _call(desc[D_FN_LOCK], (d,)) != OK:
        out[0, 0] = -SLOW
        return 0.0
    r = np.float64(item(rew))
    status = check_values(desc, -1, *values)
    if desc[D_REW_KIND] == REW_F32 and abs(r) >= F32_OVERFLOW and abs(r) < np.inf:
        status = SLOW
    lanes = np.zeros(1, dtype=np.int64)
    if status == OK:
        status = place_values(desc, lanes.ctypes.data, -1, *values)
    if status == OK:
        status = _call(desc[D_FN_PREPARE], (d, lanes.ctypes.data, 1, 1))
    if status != OK:
        out[0, 0] = -status
        _call(desc[D_FN_UNLOCK], (d, 0))
        return 0.0
    flags = np.empty(2, dtype=np.bool_)
    flags[0] = item(term)
    flags[1] = item(trunc)
    steps = np.empty(2, dtype=np.float64)  # [reward, return]
    steps[0] = r
    f, at = flags.ctypes.data, steps.ctypes.data
    _call(desc[D_FN_COMMIT], (d, lanes.ctypes.data, 1, f, f + 1, at, out.ctypes.data, at + 8))
    put_values(desc, out[0], -1, *values)
    _call(desc[D_FN_UNLOCK], (d, 1))
    return steps[1]


@njit(cache=True, nogil=True)
def add_rows(desc, out, ret, lanes, term, trunc, rew, *values):
    """One row per lane ``lanes[r]``: flag arrays, a flat reward array, stacked values.

    ``out`` (int64, ``(3, rows)``) and ``ret`` (float64, ``rows``) receive what
    ``add`` returns. Returns a status; nothing changes unless it is OK.
    """
    if desc[D_VAL] == 0:  # the dry run that compiles this specialisation
        return OK
    d = desc.ctypes.data
    rows = lanes.shape[0]
    if rows == 0 or term.shape[0] != rows or trunc.shape[0] != rows or rew.shape[0] != rows:
        return SLOW
    if _call(desc[D_FN_LOCK], (d,)) != OK:
        return SLOW
    status = check_values(desc, rows, *values)
    steps = np.empty(rows, dtype=np.float64)
    for r in range(rows):
        x = np.float64(rew[r])
        steps[r] = x
        if desc[D_REW_KIND] == REW_F32 and abs(x) >= F32_OVERFLOW and abs(x) < np.inf:
            status = SLOW
    lanes_c = np.ascontiguousarray(lanes)
    if status == OK:
        status = place_values(desc, lanes_c.ctypes.data, rows, *values)
    if status == OK:
        status = _call(desc[D_FN_PREPARE], (d, lanes_c.ctypes.data, rows, rows))
    if status != OK:
        _call(desc[D_FN_UNLOCK], (d, 0))
        return status
    term_c = np.ascontiguousarray(term)
    trunc_c = np.ascontiguousarray(trunc)
    _call(
        desc[D_FN_COMMIT],
        (
            d,
            lanes_c.ctypes.data,
            rows,
            term_c.ctypes.data,
            trunc_c.ctypes.data,
            steps.ctypes.data,
            out.ctypes.data,
            ret.ctypes.data,
        ),
    )
    put_values(desc, out[0], rows, *values)
    _call(desc[D_FN_UNLOCK], (d, 1))
    return OK


@njit(cache=True, nogil=True)
def claim_rows(
    desc: np.ndarray,
    lanes: np.ndarray,
    term: np.ndarray,
    trunc: np.ndarray,
    rew: np.ndarray,
    book: bool,
    added: int,
    out: np.ndarray,
    out_ret: np.ndarray,
) -> int:
    """The commit of the planning path and of bulk writes: journal, claim, book (no values).

    The caller has checked everything and writes the columns itself after.
    ``rew`` holds ``k`` components a row when ``book``. Returns OK, or GROW /
    BAD_LEAF with nothing changed.
    """
    if not leaf_ok(desc):
        return BAD_LEAF
    if desc[D_JHEAD] != 0:
        slots = np.empty(lanes.shape[0], dtype=np.int64)
        next_slots(desc, lanes, slots)
        if journal_keep(desc, lanes, slots, added) != OK:
            return GROW
    commit_steps(desc, lanes, term, trunc, rew, book, False, out, out_ret)
    return OK
