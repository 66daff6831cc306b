"""MT19937 in numba, bit-exact with NumPy's legacy ``RandomState``.

The reference samples with ``RandomState``: ``choice(n, k)`` (masked
rejection on 32-bit draws) for one lane, and for many lanes a
``choice(lanes, k, p=fill)`` followed by one ``choice`` per lane, each lane
with its own generator. Doing that through ``RandomState`` costs a few
microseconds of Python per call and per lane; these kernels do the same
draws on the generators' plain state arrays (``keys``: ``(G, 624)`` uint32,
``pos``: ``(G,)``), in one call, producing the same numbers.

Imported lazily, through :mod:`replaybuf.core.lazy`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_N = 624
_M = 397
_MATRIX_A = 0x9908B0DF
_UPPER = 0x80000000
_LOWER = 0x7FFFFFFF
_LOW32 = 0xFFFFFFFF

# All arithmetic is on int64 (state words are < 2**32): mixing uint64 with
# int64 would send numba through floating point.


@njit(cache=True, nogil=True, inline="always")
def _twist(key: np.ndarray, i: int, nxt: int, far: int) -> None:
    y = (np.int64(key[i]) & _UPPER) | (np.int64(key[nxt]) & _LOWER)
    value = np.int64(key[far]) ^ (y >> 1)
    if y & 1:
        value ^= _MATRIX_A
    key[i] = value


@njit(cache=True, nogil=True)
def _regenerate(key: np.ndarray) -> None:
    # The three ranges of the classic loop, so no index needs a modulo.
    for i in range(_N - _M):
        _twist(key, i, i + 1, i + _M)
    for i in range(_N - _M, _N - 1):
        _twist(key, i, i + 1, i + _M - _N)
    _twist(key, _N - 1, 0, _M - 1)


@njit(cache=True, nogil=True, inline="always")
def _next32(keys: np.ndarray, pos: np.ndarray, g: int) -> int:
    p = pos[g]
    if p >= _N:
        _regenerate(keys[g])
        p = 0
    y = np.int64(keys[g, p])
    pos[g] = p + 1
    y ^= y >> 11
    y ^= (y << 7) & 0x9D2C5680
    y ^= (y << 15) & 0xEFC60000
    y ^= y >> 18
    return y & _LOW32


@njit(cache=True, nogil=True, inline="always")
def _double(keys: np.ndarray, pos: np.ndarray, g: int) -> float:
    a = _next32(keys, pos, g) >> 5
    b = _next32(keys, pos, g) >> 6
    return (a * 67108864.0 + b) / 9007199254740992.0


@njit(cache=True, nogil=True)
def _mask(rng: int) -> int:
    mask = rng
    mask |= mask >> 1
    mask |= mask >> 2
    mask |= mask >> 4
    mask |= mask >> 8
    mask |= mask >> 16
    mask |= mask >> 32
    return mask


@njit(cache=True, nogil=True, inline="always")
def _bounded(keys: np.ndarray, pos: np.ndarray, g: int, rng: int, mask: int) -> int:
    """A value in ``[0, rng]`` by masked rejection, as NumPy's legacy bounded integers."""
    if rng == 0:
        return 0
    if rng <= _LOW32:
        if rng == _LOW32:
            return _next32(keys, pos, g)
        while True:
            value = _next32(keys, pos, g) & mask
            if value <= rng:
                return value
    while True:
        high = _next32(keys, pos, g)
        # (high << 32 | low) & mask, kept below 2**63 because rng < 2**63
        value = ((high << 32) | _next32(keys, pos, g)) & mask
        if value <= rng:
            return value


@njit(cache=True, nogil=True)
def integers(keys: np.ndarray, pos: np.ndarray, g: int, n: int, out: np.ndarray) -> None:
    """``out[:] = RandomState.randint(0, n, len(out))`` from generator ``g``."""
    rng = n - 1
    mask = _mask(rng)
    for k in range(out.shape[0]):
        out[k] = _bounded(keys, pos, g, rng, mask)


@njit(cache=True, nogil=True)
def uniform(keys: np.ndarray, pos: np.ndarray, g: int, out: np.ndarray) -> None:
    """``out[:] = RandomState.random_sample(len(out))`` from generator ``g``."""
    for k in range(out.shape[0]):
        out[k] = _double(keys, pos, g)


@njit(cache=True, nogil=True)
def lanes_then_slots(
    keys: np.ndarray,
    pos: np.ndarray,
    lengths: np.ndarray,
    offset: np.ndarray,
    out: np.ndarray,
) -> None:
    """The reference's many-lane uniform draw, into ``out`` (lane-grouped, lanes ascending).

    Generator 0 picks a lane per sample with probability proportional to
    ``lengths`` (``choice(lanes, k, p=lengths / lengths.sum())``); then lane
    ``j``'s generator ``j + 1`` draws that lane's count of slots
    (``choice(lengths[j], count)``). ``lengths`` must not be all zero.
    """
    num = lengths.shape[0]
    k = out.shape[0]
    total = 0.0
    for j in range(num):
        total += lengths[j]
    # cdf exactly as NumPy builds it: p = lengths / sum, cumsum, divided by its last
    cdf = np.empty(num, dtype=np.float64)
    acc = 0.0
    for j in range(num):
        acc += lengths[j] / total
        cdf[j] = acc
    last = cdf[num - 1]
    for j in range(num):
        cdf[j] = cdf[j] / last
    counts = np.zeros(num, dtype=np.int64)
    for _ in range(k):
        u = _double(keys, pos, 0)
        # searchsorted(cdf, u, side="right"): entries <= u
        lo, hi = 0, num
        while lo < hi:
            mid = (lo + hi) // 2
            if cdf[mid] <= u:
                lo = mid + 1
            else:
                hi = mid
        counts[lo] += 1
    r = 0
    for j in range(num):
        c = counts[j]
        if c == 0:
            continue
        rng = lengths[j] - 1
        mask = _mask(rng)
        for _ in range(c):
            out[r] = offset[j] + _bounded(keys, pos, j + 1, rng, mask)
            r += 1
