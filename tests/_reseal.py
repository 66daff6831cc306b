"""Re-seal an edited buffer file: recompute its checksums as a forger would.

Tests that edit a file to probe one check use this, so that the check under
test (not the checksums, which catch every unsealed edit) is what refuses it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np

from replaybuf.io import hdf5
from replaybuf.io.safety import DIGEST_ATTR, crc32_of, digest, inventory


def _ranges(f: h5py.File) -> list[tuple[int, int]]:
    try:
        lanes = {k: f["lanes"][k][()] for k in ("capacity", "lengths")}
        return [(lo, hi) for lo, hi in hdf5._stored_ranges(lanes) if hi > lo]
    except Exception:  # a damaged lane state: seal the whole columns
        rows = next((ds.shape[0] for ds in _datasets(f, "data") if ds.shape), 0)
        return [(0, rows)]


def _datasets(f: h5py.File, top: str) -> list[Any]:
    out: list[Any] = []
    if top not in f or not isinstance(f[top], h5py.Group):
        return out
    f[top].visititems(lambda _, obj: out.append(obj) if isinstance(obj, h5py.Dataset) else None)
    return out


def reseal(path: Path) -> Path:
    """Recompute every ``crc32`` and the metadata digest of the file at ``path``."""
    with h5py.File(path, "a") as f:
        ranges = _ranges(f)
        for ds in _datasets(f, "data") + _datasets(f, "nones"):
            if ds.shape == () or any(hi > ds.shape[0] for _, hi in ranges):
                continue
            if ds.size > 10**8:
                continue  # declared far too big: the loader refuses it before any checksum
            kind = ds.attrs.get("kind", "")
            kind = kind.decode() if isinstance(kind, bytes) else kind
            try:
                if kind == "str" and h5py.check_string_dtype(ds.dtype):
                    full = np.empty(ds.shape, dtype=object)
                    full[...] = ds.asstr()[()]
                    crc = hdf5._text_crc(full, ranges)
                else:
                    crc = crc32_of([ds[lo:hi] for lo, hi in ranges])
            except (TypeError, ValueError, OSError):
                continue  # contents no checksum covers (objects): refused on their own
            ds.attrs["crc32"] = crc
        for top in ("config", "lanes", "rng", "sampler", "extra"):
            for ds in _datasets(f, top):
                if ds.size <= 10**8:
                    ds.attrs["crc32"] = crc32_of([np.asarray(ds[()])])
        f.attrs[DIGEST_ATTR] = digest(inventory(f))
    return path
