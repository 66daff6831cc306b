"""The codecs a compressed column may use, found in the libraries that implement them.

A compressed column never runs a codec written here. ``"lz4"`` is LZ4's
block format, as the ``lz4`` package (python-lz4, the ``compress`` extra)
builds it: the compiled kernels of :mod:`replaybuf.core.compress_kernels`
call LZ4's own C functions, which python-lz4's extension module exports
(``LZ4_decompress_safe``, ``LZ4_compress_fast_extState``), by address. So a
batch is decoded in one compiled call, with the GIL released, straight into
the batch's memory: python-lz4's Python API (``lz4.block.decompress``)
returns a new ``bytes`` per frame and cannot write into a caller's buffer
(nor can python-zstandard's ``ZstdDecompressor.decompress``; Blosc2's
``decompress2`` can, but its 32-byte chunk header alone is a tenth of a
compressed Pong frame).

Why LZ4: measured on 84×84 Atari frames (``benchmarks/atari_compression.py``),
LZ4 decodes a frame several times faster than Zstandard. Frames between key
frames are stored as LZ4 of their XOR difference to the key frame (mostly
zeros, which LZ4 encodes and decodes at memory speed): the delta filter is
a byte-wise XOR in the kernels, the compression is LZ4's.

Nothing here is imported by ``import replaybuf``; ``lz4`` is imported the
first time a compressed column is made.
"""

from __future__ import annotations

import ctypes

import numpy as np

__all__ = ["CODECS", "F_COMPRESS", "F_DECODE", "F_STATE", "check_codec", "functions"]

CODECS = ("lz4",)
# Positions in the function table handed to the kernels.
F_DECODE, F_COMPRESS, F_STATE = range(3)
_SYMBOLS = ("LZ4_decompress_safe", "LZ4_compress_fast_extState", "LZ4_sizeofState")
# Compresses as LZ4_compress_fast_extState does without clearing its 16 KiB state first
# (a third of the time of a mostly-zero delta frame); the state starts zeroed, which LZ4
# counts as initialised. Taken when the library exports it.
_FAST_RESET = "LZ4_compress_fast_extState_fastReset"
_table: list[np.ndarray] = []


def check_codec(name: str, what: str) -> None:
    """ValueError naming ``what`` unless ``name`` is a known codec."""
    if name not in CODECS:
        raise ValueError(f"{what}: unknown codec {name!r}; the codecs are {list(CODECS)}")


def functions(codec: str = "lz4") -> np.ndarray:
    """The codec's C functions as an int64 table of addresses (see ``F_*``); the last
    entry is the size of LZ4's compression state. ImportError if the library is missing."""
    check_codec(codec, "compress")
    if _table:
        return _table[0]
    try:
        from lz4.block import _block  # type: ignore[import-not-found,unused-ignore]
    except ImportError:
        raise ImportError(
            "compressed columns (compress='lz4') need the lz4 package: "
            "pip install 'replaybuf[compress]'"
        ) from None
    lib = ctypes.CDLL(_block.__file__)
    table = np.zeros(len(_SYMBOLS), dtype=np.int64)
    for i, name in enumerate(_SYMBOLS):
        try:
            fn = getattr(lib, name)
        except AttributeError:
            raise ImportError(
                f"the installed lz4 package does not export LZ4's C function {name}, which "
                "compressed columns call: install python-lz4's wheel from PyPI (lz4>=4)"
            ) from None
        table[i] = int(ctypes.cast(fn, ctypes.c_void_p).value or 0)
    fast = getattr(lib, _FAST_RESET, None)
    if fast is not None:
        table[F_COMPRESS] = int(ctypes.cast(fast, ctypes.c_void_p).value or 0)
    sizeof = ctypes.CFUNCTYPE(ctypes.c_int)(int(table[F_STATE]))
    table[F_STATE] = int(sizeof())
    table.flags.writeable = False
    _table.append(table)
    return table
