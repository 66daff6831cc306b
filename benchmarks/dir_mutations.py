"""The damage mutations of ``benchmarks/dir_fuzz.py``: each makes one seeded change to a
copy of a buffer directory that a check can see (see that script's docstring).

A mutation is ``f(rng, folder, base) -> description``; ``base`` holds the original
buffer's lanes and next counter.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from typing import Any

import numpy as np


def rows(k: int, lanes: int) -> dict[str, Any]:
    return {
        "obs": np.full((lanes, 3), k, dtype=np.float32),
        "obs_next": np.full((lanes, 3), k + 1, dtype=np.float32),
        "act": np.full(lanes, k, dtype=np.int64),
        "rew": np.full(lanes, float(k)),
        "terminated": np.full(lanes, k % 5 == 4),
        "truncated": np.zeros(lanes, dtype=bool),
        "info": {"t": np.full(lanes, k, dtype=np.int64)},
    }


def one_row(k: int) -> dict[str, Any]:
    return {
        key: (v[0] if not isinstance(v, dict) else {"t": v["t"][0]})
        for key, v in rows(k, 1).items()
    }


# -- editing a directory --------------------------------------------------------------------


def manifest(folder: str) -> dict[str, Any]:
    with open(os.path.join(folder, "replaybuf.json"), "rb") as fh:
        return dict(json.loads(fh.read()))


def _write_raw(folder: str, doc: dict[str, Any]) -> None:
    with open(os.path.join(folder, "replaybuf.json"), "w") as fh:
        json.dump(doc, fh)  # allow_nan: NaN is written as a token a parser may take


def reseal(folder: str, doc: dict[str, Any]) -> None:
    """Write ``doc`` with its checksum recomputed, as a forger would."""
    from _reseal import write_manifest

    write_manifest(folder, doc)


def _entries(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {e["name"]: e for e in doc["arrays"]}


def _path(folder: str, name: str) -> str:
    return os.path.join(folder, _entries(manifest(folder))[name]["file"])


def array_of(folder: str, name: str) -> np.memmap:
    e = _entries(manifest(folder))[name]
    return np.memmap(
        os.path.join(folder, e["file"]),
        dtype=np.dtype(e["dtype"]),
        mode="r+",
        shape=tuple(e["shape"]),
    )


def pick(rng: np.random.Generator, items: list[Any]) -> Any:
    return items[int(rng.integers(len(items)))]


_WEIRD: list[Any] = [None, -1, 0, 2**63, "x", "", [], {}, [1, "a"], 1.5, True, float("nan")]


# -- damage: the manifest ---------------------------------------------------------------------


def m_field_edit(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """Any field of the manifest set to a value of another type or out of range (as
    written: the checksum no longer matches)."""
    doc = manifest(folder)
    targets: list[tuple[Any, Any]] = [(doc, k) for k in doc if k != "crc32"]
    for e in doc["arrays"]:
        targets += [(e, k) for k in e]
    targets += [(doc["meta"], k) for k in doc["meta"]]
    holder, key = pick(rng, targets)
    value = pick(rng, [v for v in _WEIRD if v != holder[key]])
    holder[key] = value
    _write_raw(folder, doc)
    return f"{key} = {value!r}"


def m_bytes(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """The manifest's bytes damaged: a byte inverted, cut short, garbage after, emptied."""
    path = os.path.join(folder, "replaybuf.json")
    raw = bytearray(open(path, "rb").read())
    how = pick(rng, ["flip", "cut", "append", "empty", "utf8"])
    if how == "flip":
        raw[int(rng.integers(len(raw)))] ^= 1 << int(rng.integers(8))
    elif how == "cut":
        raw = raw[: int(rng.integers(len(raw)))]
    elif how == "append":
        raw += b' {"x": 1}'
    elif how == "empty":
        raw = bytearray()
    else:
        raw[int(rng.integers(len(raw)))] = 0xFF
    open(path, "wb").write(bytes(raw))
    return how


def _column_names(doc: dict[str, Any]) -> list[str]:
    return [e["name"] for e in doc["arrays"] if e["name"].startswith("columns/")]


def _internal_names(doc: dict[str, Any]) -> list[str]:
    return [
        e["name"]
        for e in doc["arrays"]
        if not e["name"].startswith(("columns/", "journal/columns/"))
    ]


def r_shape(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """Resealed: an array's shape changed (a column's first dimension, or any internal
    array's shape: its size or its layout)."""
    doc = manifest(folder)
    e = _entries(doc)[pick(rng, _column_names(doc) + _internal_names(doc))]
    shape = list(e["shape"])
    how = pick(rng, ["grow", "shrink", "reshape", "drop-dim", "add-dim"])
    if e["name"].startswith("columns/") and how in ("reshape", "drop-dim", "add-dim"):
        how = "grow"  # a column reshaped behind its first dimension is another valid buffer
    if how == "grow":
        shape[0] = shape[0] + int(rng.integers(1, 5))
    elif how == "shrink":
        shape[0] = max(0, shape[0] - int(rng.integers(1, shape[0] + 1)))
    elif how == "reshape" and len(shape) >= 1 and shape[0] % 2 == 0:
        shape = [shape[0] // 2, 2, *shape[1:]]
    elif how == "drop-dim" and len(shape) >= 2:
        shape = [shape[0] * shape[1], *shape[2:]]
    else:
        shape = [*shape, 1]
    e["shape"] = shape
    reseal(folder, doc)
    return f"{e['name']} shape {shape} ({how})"


def r_dtype(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """Resealed: an array's dtype changed: byte-swapped, another size, not a number; any
    other dtype for an internal array."""
    doc = manifest(folder)
    e = _entries(doc)[pick(rng, _column_names(doc) + _internal_names(doc))]
    dt = np.dtype(e["dtype"])
    options = ["|O", "<U4", "|V8", "|S4", "<M8[s]"]
    if dt.itemsize > 1:
        options.append(dt.newbyteorder(">").str)
    options += [d for d in ("<f8", "<i4", "|u1", "<c16") if np.dtype(d).itemsize != dt.itemsize]
    if not e["name"].startswith("columns/"):
        options += [d for d in ("<f8", "<i8", "<u8", "<f4", "<i4") if d != dt.str]
    e["dtype"] = pick(rng, options)
    reseal(folder, doc)
    return f"{e['name']} dtype {e['dtype']}"


def r_file(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """Resealed: an array names a missing file, another array's file, a path, a lock file."""
    doc = manifest(folder)
    names = [e["name"] for e in doc["arrays"]]
    e = _entries(doc)[pick(rng, names)]
    other = _entries(doc)[pick(rng, [n for n in names if n != e["name"]])]
    e["file"] = pick(
        rng,
        [other["file"], "../outside.bin", "/etc/passwd", "lock", "handles", "a99999.bin",
         "a1.bin.tmp", "replaybuf.json", ""],
    )  # fmt: skip
    reseal(folder, doc)
    return f"{e['name']} file {e['file']!r}"


def r_header(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """Resealed: format, version, kind or next_file changed."""
    doc = manifest(folder)
    key = pick(rng, ["format", "version", "kind", "next_file"])
    largest = max(int(e["file"][1:-4]) for e in doc["arrays"])
    choices = {
        "format": ["replaybuf", "replaybuf-directory-2", "", None],
        "version": [0, -1, 2, 99, "1", 1.0, None, True],
        "kind": ["ram", "tmpfs", "", None, 1],
        "next_file": [0, largest, -1, "7", None, 1.5],
    }[key]
    doc[key] = pick(rng, choices)
    reseal(folder, doc)
    return f"{key} = {doc[key]!r}"


def r_entries(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """Resealed: an array entry removed, repeated, or given fields of the wrong type."""
    doc = manifest(folder)
    names = [e["name"] for e in doc["arrays"] if not e["name"].startswith("journal/columns/")]
    name = pick(rng, names)
    how = pick(rng, ["remove", "repeat", "bad-field", "extra-field", "not-a-dict"])
    e = _entries(doc)[name]
    if how == "remove":
        doc["arrays"].remove(e)
    elif how == "repeat":
        doc["arrays"].append(dict(e))
    elif how == "bad-field":
        e[pick(rng, ["name", "shape"])] = pick(rng, [None, 3, "x", [None], [-1]])
    elif how == "extra-field":
        e["offset"] = 0
    else:
        doc["arrays"][doc["arrays"].index(e)] = [name, e["file"]]
    reseal(folder, doc)
    return f"{name}: {how}"


def r_meta(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """Resealed: the configuration, class, capacities, column tree or reward shape wrong."""
    doc = manifest(folder)
    meta = doc["meta"]
    key = pick(rng, ["class", "capacities", "config", "columns", "rew_shape"])
    if key == "class":
        meta["class"] = pick(rng, ["Unknown", "", 3, None, "ComposedReplayBuffer.__init__"])
    elif key == "capacities":
        caps = list(meta["capacities"])
        meta["capacities"] = pick(rng, [[c + 1 for c in caps], caps[:-1] or [0], [-1], "24", None])
    elif key == "config":
        cfg = dict(meta["config"])
        sub = pick(rng, sorted(cfg))
        cfg[sub] = pick(rng, [v for v in _WEIRD if not isinstance(v, float)])
        meta["config"] = cfg
    elif key == "columns":
        cols = dict(meta["columns"])
        how = pick(rng, ["missing-array", "not-a-tree", "leaf-as-tree", "bad-key", "gone"])
        if how == "gone":  # the column tree lost: every column's data is still there
            del meta["columns"]
            reseal(folder, doc)
            return "meta columns removed"
        if how == "missing-array":
            cols["never_made"] = None
        elif how == "not-a-tree":
            cols = pick(rng, [[], "obs", 3])  # type: ignore[assignment]
        elif how == "leaf-as-tree":
            cols["obs"] = {"x": None}
        else:
            cols["a/b"] = None
        meta["columns"] = cols
    else:
        meta["rew_shape"] = pick(rng, [[3], [0], "ab", [-1], [1, 2], 5])
    reseal(folder, doc)
    return f"meta {key} = {meta.get(key)!r}"


# -- damage: files ----------------------------------------------------------------------------


def _replace(rng: np.random.Generator, path: str, outside: str) -> str:
    how = pick(rng, ["dir", "dangling-link", "link-outside", "hardlink-outside", "fifo"])
    if os.path.lexists(path):
        if os.path.exists(path):
            shutil.copy(path, outside)
        os.unlink(path)
    if not os.path.exists(outside):
        open(outside, "wb").close()
    if how == "dir":
        os.mkdir(path)
    elif how == "dangling-link":
        os.symlink(outside + ".missing", path)
    elif how == "link-outside":
        os.symlink(outside, path)
    elif how == "hardlink-outside":
        os.link(outside, path)
    else:
        os.mkfifo(path)
    return how


def f_array_file(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """An array's file cut short, made longer, emptied, deleted, or replaced by a folder,
    a link, a hard link or a FIFO."""
    doc = manifest(folder)
    name = pick(
        rng,
        [
            e["name"]
            for e in doc["arrays"]
            if _entries(doc)[e["name"]]["shape"] and np.prod(e["shape"])
        ],
    )
    path = _path(folder, name)
    how = pick(rng, ["truncate", "extend", "empty", "delete", "replace"])
    if how == "truncate":
        size = os.path.getsize(path)
        os.truncate(path, int(rng.integers(0, size)))
    elif how == "extend":
        with open(path, "ab") as fh:
            fh.write(b"\0" * int(rng.integers(1, 64)))
    elif how == "empty":
        os.truncate(path, 0)
    elif how == "delete":
        os.unlink(path)
    else:
        how = _replace(rng, path, os.path.join(os.path.dirname(folder), "outside.bin"))
    return f"{name}: {how}"


def f_lock_file(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """The lock or handle file, or the manifest, replaced by a folder, a link or a FIFO."""
    name = pick(rng, ["lock", "handles", "replaybuf.json"])
    how = _replace(rng, os.path.join(folder, name), os.path.join(os.path.dirname(folder), name))
    return f"{name}: {how}"


# -- damage: small state ----------------------------------------------------------------------


def s_lanes(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """The lane table, capacities, edges or generations outside their invariants."""
    what = pick(rng, ["cursor", "lengths", "last", "ep_start", "ep_len", "capacity", "edges",
                       "generation", "clock"])  # fmt: skip
    cap = 24 // base["lanes"]
    lane = int(rng.integers(base["lanes"]))
    col = {"cursor": 0, "lengths": 1, "last": 2, "ep_len": 3, "ep_start": 4}
    if what in col:
        arr = array_of(folder, "lanes/table")
        bad = {
            "cursor": [cap, -1, cap + 7],
            "lengths": [cap + 1, -1],
            "last": [cap, -2],
            "ep_start": [cap + 3, -1],
            "ep_len": [-1, -100],
        }[what]
        value = pick(rng, bad)
        arr[lane, col[what]] = value
    elif what == "capacity":
        arr = array_of(folder, "lanes/capacity")
        value = pick(rng, [cap + 1, cap - 1, 0, -cap])
        arr[lane] = value
    elif what == "edges":
        arr = array_of(folder, "lanes/edges")
        i = int(rng.integers(arr.shape[0]))
        value = int(arr[i]) + pick(rng, [1, -1, 1000])
        arr[i] = value
    else:
        arr = array_of(folder, "lanes/generation")
        i = arr.shape[0] - 1 if what == "clock" else int(rng.integers(arr.shape[0] - 1))
        value = pick(rng, [-1, -(2**62)])
        arr[i] = value
    arr.flush()
    return f"{what}[{lane}] = {value}"


def s_generators(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """A generator's MT19937 state all zero, its position outside [0, 624], its cached
    normal NaN or infinite, or its cache flag not 0 or 1."""
    what = pick(rng, ["keys", "pos", "gauss", "flag"])
    g = int(rng.integers(array_of(folder, "rng/pos").shape[0]))
    if what == "keys":
        arr = array_of(folder, "rng/keys")
        arr[g] = 0
        if rng.random() < 0.5:
            arr[g, 0] = 0x7FFFFFFF  # word 0's low bits are not part of the state
        value: Any = "zero state"
    elif what == "pos":
        arr = array_of(folder, "rng/pos")
        value = pick(rng, [625, -1, 10**6])
        arr[g] = value
    elif what == "gauss":
        arr = array_of(folder, "rng/gauss")
        value = pick(rng, [np.nan, np.inf, -np.inf])
        arr[g, 1] = value
    else:
        arr = array_of(folder, "rng/gauss")
        value = pick(rng, [2.0, -1.0, 0.5, np.nan])
        arr[g, 0] = value
    arr.flush()
    return f"{what}[{g}] = {value}"


def trees(folder: str) -> list[str]:
    return [
        n
        for n in _entries(manifest(folder))
        if n.startswith("sampler/") and n.endswith(("/sum", "/min"))
    ]


def s_trees(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """A sum or min tree's node changed, a leaf NaN, infinite or negative, a priority on
    an empty slot or none on a stored one, a padding leaf set."""
    found = trees(folder)
    if not found:
        return s_lanes(rng, folder, base)
    name = pick(rng, found)
    arr = array_of(folder, name)
    bound = arr.shape[0] // 2
    how = pick(rng, ["inner", "inner-zero", "leaf-nan", "leaf-inf", "leaf-negative",
                      "padding", "all-inner-zero"])  # fmt: skip
    if how == "inner":
        i = int(rng.integers(1, bound))
        arr[i] = arr[i] + pick(rng, [1.0, 0.5, 1e-9 * max(1.0, abs(float(arr[i])))])
        if arr[i] == arr[i] - 0:  # an addition lost in rounding is no change: make one
            arr[i] = -1.0
    elif how == "inner-zero":
        arr[1] = 0.0
    elif how == "all-inner-zero":
        arr[1:bound] = 0.0
    elif how in ("leaf-nan", "leaf-inf", "leaf-negative"):
        arr[bound + int(rng.integers(24))] = {"leaf-nan": np.nan, "leaf-inf": np.inf,
                                              "leaf-negative": -1.0}[how]  # fmt: skip
    else:
        if bound == 24:
            arr[1:bound] = 0.0
            how = "all-inner-zero"
        else:
            arr[bound + 24 + int(rng.integers(bound - 24))] = 1.0
    arr.flush()
    return f"{name}: {how}"


def s_scalars(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """Priority scalars (beta, max_prio, min_prio, stale_updates) or the limiter's state
    NaN, infinite, negative, zero or fractional."""
    names = _entries(manifest(folder))
    options = [n for n in ("sampler/priority/scalars", "limiter/state") if n in names]
    if not options:
        return s_generators(rng, folder, base)
    name = pick(rng, options)
    arr = array_of(folder, name)
    i = int(rng.integers(arr.shape[0]))
    if name == "sampler/priority/scalars":
        bad = {0: [np.nan, -0.5, np.inf], 1: [np.nan, 0.0, -1.0, np.inf],
               2: [np.nan, 0.0, -1.0, np.inf], 3: [0.5, -1.0, np.nan, np.inf]}[i]  # fmt: skip
    else:
        bad = [np.nan, np.inf, -np.inf, -1.0, 1e300]
    value = pick(rng, bad)
    before = float(arr[i])
    arr[i] = value
    arr.flush()
    return f"{name}[{i}] = {value} (was {before})"


def s_journal(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """The journal head or the snapshot state holds what no process writes."""
    what = pick(rng, ["state", "count", "slots", "snapshot-pid", "snapshot-flag", "live-snapshot"])
    if what.startswith("snapshot") or what == "live-snapshot":
        arr = array_of(folder, "snapshot/state")
        if what == "snapshot-pid":
            arr[0] = -int(rng.integers(1, 1000))
        elif what == "snapshot-flag":
            arr[1] = pick(rng, [2, -1, 7])
        else:
            arr[0] = 1  # init is alive; no flags array was ever made
        arr.flush()
        return what
    head = array_of(folder, "journal/head")
    slots = array_of(folder, "journal/slots")
    if what == "state":
        head[0] = pick(rng, [5, 9, -1, 2**40])
    elif what == "count":
        head[0] = 1  # an add in flight ...
        head[1] = pick(rng, [-1, slots.shape[0] + 1, 2**40])  # ... keeping impossible rows
    else:
        head[0] = 1
        head[1] = 2
        slots[:2] = pick(rng, [[-1, 0], [0, 10**6]])
        slots.flush()
    head.flush()
    return f"journal {what}: head {head.tolist()}"


DAMAGE: dict[str, Callable[[np.random.Generator, str, dict[str, Any]], str]] = {
    "manifest field (edited)": m_field_edit,
    "manifest bytes": m_bytes,
    "shape (resealed)": r_shape,
    "dtype (resealed)": r_dtype,
    "file name (resealed)": r_file,
    "format/version/kind/next_file (resealed)": r_header,
    "array entries (resealed)": r_entries,
    "meta (resealed)": r_meta,
    "array file": f_array_file,
    "lock files and manifest": f_lock_file,
    "lane state": s_lanes,
    "generator state": s_generators,
    "sum/min trees": s_trees,
    "priority and limiter scalars": s_scalars,
    "journal and snapshot": s_journal,
}
