"""Seeded fuzz of the Tianshou-pickle decoder through ``load_hdf5``: hostile pickles inside
Tianshou-shaped files, each load in a child process with a memory cap and a time limit.

Usage (from the repository root, in a venv with the ``test`` extra)::

    python benchmarks/pickle_fuzz.py                    # 684 cases, seed 0
    python benchmarks/pickle_fuzz.py --cases 2000 --seed 3 --out fuzz.md
    python benchmarks/pickle_fuzz.py --depth-timings    # decode times at 100k and 1M levels

Each case replaces one pickled dataset of a Tianshou 2.0.1 file
(``tests/data/tianshou_2.0.1``: a generator, a priority tree, a vector buffer's
sub-buffers, an object column, an ``np.float32`` maximum priority) by a payload of one
category: deep nesting (lists, dicts, tuples, tuples as dict keys and set items, object
arrays), huge declared sizes, itemsize-0 dtypes, forbidden opcodes, random opcode
streams, truncations and mutations (flips, insertions, deletions, splices) of the real
pickles, memory bombs, parts shared exponentially often, keys that are not flat, calls
of foreign or allow-listed names. The child (``RLIMIT_AS`` 3 GiB) loads the file with
``ComposedReplayBuffer.load_hdf5``; the parent gives each case 20 s. Outcomes:

- *refused*: a ``BufferFileError``;
- *as reference*: the file loaded and holds what Tianshou's own ``load_hdf5`` makes of
  it (its pickles read by ``pickle`` restricted to the same allow-list, run in the
  child): columns, lanes, generators, priorities of stored slots;
- *silently wrong*: it loaded, and holds something else (or the reference cannot read it);
- *MemoryError*, *other exception*: an exception that is not a ``BufferFileError``;
- *crash*: the child died (a signal); *hang*: it ran past the time limit.

The promise: nothing but *refused* and *as reference*. The suite runs a seeded sample
(``tests/test_pickle_fuzz.py``).
"""

from __future__ import annotations

import argparse
import gc
import importlib
import io
import json
import os
import pickle
import selectors
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "data" / "tianshou_2.0.1"
MEMORY_CAP = 3 << 30
CASE_SECONDS = 20.0
# (file, pickled key): what Tianshou pickles in real files
TARGETS = [
    ("plain", "_random_state"),
    ("plain", "_meta/info/tag"),
    ("vector", "buffers"),
    ("prioritized_vector", "weight"),
    ("prioritized_f32", "_max_prio"),
]
# category -> share of the cases (of 684 by default)
CATEGORIES = {
    "deep": 60,
    "huge_sizes": 50,
    "zero_itemsize": 24,
    "bad_opcodes": 40,
    "random_opcodes": 100,
    "truncated": 80,
    "mutated": 200,
    "memory_bombs": 30,
    "shared": 30,
    "keys": 30,
    "calls": 40,
}
OUTCOMES = ("refused", "as reference", "silently wrong", "MemoryError", "other", "crash", "hang")
P4 = b"\x80\x04"


@dataclass
class Case:
    """One probe: ``payload`` replaces the pickle in ``key`` of fixture ``base``."""

    index: int
    category: str
    name: str
    base: str
    key: str
    payload: bytes


# -- payloads -------------------------------------------------------------------------------------


def real_pickle(base: str, key: str) -> bytes:
    import h5py

    with h5py.File(FIXTURES / f"{base}.h5", "r") as f:
        return bytes(np.asarray(f[key][()]).tobytes())


def _u32(n: int) -> bytes:
    return int(n).to_bytes(4, "little")


def _text(s: str) -> bytes:
    raw = s.encode()
    return b"X" + _u32(len(raw)) + raw


def _reconstruct_head() -> bytes:
    return b"cnumpy._core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b\x87R"


def _dtype(spec: str) -> bytes:
    """``np.dtype(spec)`` as numpy pickles it: the call, then BUILD with its state."""
    order = _text("|" if spec[0] in "SOb" else "<")
    flags = b"K?" if spec[0] == "O" else b"K\x00"  # an object dtype's flags: 63
    minus_one = b"J\xff\xff\xff\xff"
    return (
        b"cnumpy\ndtype\n"
        + _text(spec)
        + b"\x89\x88\x87R"
        + b"(K\x03"
        + order
        + b"NNN"
        + minus_one
        + minus_one
        + flags
        + b"tb"
    )


def _array(shape: tuple[int, ...], spec: str, raw: bytes) -> bytes:
    dims = b"(" + b"".join(b"\x8a\x08" + int(n).to_bytes(8, "little") for n in shape) + b"t"
    data = b"\x8e" + len(raw).to_bytes(8, "little") + raw  # BINBYTES8
    return _reconstruct_head() + b"(K\x01" + dims + _dtype(spec) + b"\x89" + data + b"tb"


def _deep(kind: str, n: int) -> bytes:
    if kind == "lists":
        return P4 + b"]" * n + b"a" * (n - 1) + b"."
    if kind == "dicts":
        return P4 + b"}" + (_text("k") + b"}") * (n - 1) + b"s" * (n - 1) + b"."
    if kind == "mark_tuples":
        return P4 + b"(" * n + b"t" * n + b"."
    if kind == "tuples":
        return P4 + b")" + b"\x85" * n + b"."
    if kind == "tuple_key":
        return P4 + b"}" + b")" + b"\x85" * n + b"Ns."
    if kind == "tuple_in_set":
        return P4 + b"\x8f(" + b")" + b"\x85" * n + b"\x90."
    if kind == "tuple_in_frozenset":
        return P4 + b"(" + b")" + b"\x85" * n + b"\x91."
    if kind == "object_arrays":
        level = _reconstruct_head() + b"(K\x01K\x01\x85" + _dtype("O8") + b"\x89]"
        return P4 + level * n + b"N" + b"atb" * n + b"."
    if kind == "records":  # Batch records, each the state of the one before
        level = b"ctianshou.data.batch\nBatch\n)\x81" + b"}" + _text("x")
        return P4 + level * n + b"N" + b"sb" * n + b"."
    raise ValueError(kind)


DEEP_KINDS = ["lists", "dicts", "mark_tuples", "tuples", "tuple_key", "tuple_in_set",
              "tuple_in_frozenset", "object_arrays", "records"]  # fmt: skip
DEPTHS = [99, 101, 1_000, 30_000, 200_000]


def _random_stream(rng: np.random.Generator, length: int) -> bytes:
    """Random opcodes of the allowed kinds, with random arguments."""
    parts = [P4]
    names = [b"cnumpy\ndtype\n", b"cnumpy\nndarray\n", b"cbuiltins\nset\n", b"cos\nsystem\n",
             b"cnumpy._core.multiarray\nscalar\n", b"ccollections\nOrderedDict\n",
             b"ctianshou.data.batch\nBatch\n", b"ccopyreg\n_reconstructor\n"]  # fmt: skip
    simple = [b"]", b"}", b"(", b")", b"N", b"\x88", b"\x89", b"a", b"e", b"s", b"u", b"t",
              b"\x85", b"\x86", b"\x87", b"\x94", b"2", b"0", b"1", b"R", b"b", b"\x81",
              b"\x8f", b"\x90", b"\x91", b"l", b"d", b"\x93"]  # fmt: skip
    for _ in range(length):
        r = rng.random()
        if r < 0.55:
            parts.append(simple[rng.integers(len(simple))])
        elif r < 0.65:
            parts.append(b"K" + bytes([int(rng.integers(256))]))
        elif r < 0.72:
            parts.append(b"h" + bytes([int(rng.integers(8))]))
        elif r < 0.8:
            parts.append(_text(["k", "MT19937", "f8", "O8", "S0", ""][int(rng.integers(6))]))
        elif r < 0.88:
            parts.append(names[rng.integers(len(names))])
        elif r < 0.94:
            parts.append(b"C" + bytes([8]) + rng.bytes(8))
        else:
            parts.append(b"G" + rng.bytes(8))  # BINFLOAT
    parts.append(b".")
    return b"".join(parts)


def _mutated(rng: np.random.Generator, raw: bytes) -> tuple[str, bytes]:
    data = bytearray(raw)
    how = ["flip", "flips", "insert", "delete", "splice", "duplicate", "byte"][int(rng.integers(7))]
    if how == "flip":
        data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
    elif how == "flips":
        for pos in rng.integers(len(data), size=int(rng.integers(2, 12))):
            data[int(pos)] ^= int(rng.integers(1, 256))
    elif how == "insert":
        pos = int(rng.integers(len(data)))
        data[pos:pos] = rng.bytes(int(rng.integers(1, 9)))
    elif how == "delete":
        pos = int(rng.integers(len(data)))
        del data[pos : pos + int(rng.integers(1, 9))]
    elif how == "splice":
        a, b = sorted(int(x) for x in rng.integers(len(data), size=2))
        data = data[:a] + data[b:]
    elif how == "duplicate":
        a, b = sorted(int(x) for x in rng.integers(len(data), size=2))
        data = data[:b] + data[a:b] + data[b:]
    else:  # one byte set to an opcode
        data[int(rng.integers(len(data)))] = int(rng.choice(list(b"]}()tRbsae.\x94h0")))
    return how, bytes(data)


class _Reduce:
    def __init__(self, func: Any, *args: Any) -> None:
        self.func, self.args = func, args

    def __reduce__(self) -> Any:
        return (self.func, self.args)


def _payload(rng: np.random.Generator, category: str, base: str, key: str) -> tuple[str, bytes]:
    """``(name, pickle)`` of one case of ``category``."""
    if category == "deep":
        kind = DEEP_KINDS[int(rng.integers(len(DEEP_KINDS)))]
        n = DEPTHS[int(rng.integers(len(DEPTHS)))]
        return f"{kind} x{n}", _deep(kind, n)
    if category == "huge_sizes":
        which = int(rng.integers(6))
        big = int(rng.choice([1 << 31, 1 << 40, (1 << 62) - 1, 1 << 62, 1 << 63]))
        if which == 0:  # a shape far larger than its data
            return f"shape {big} f8", P4 + _array((big,), "f8", b"\0" * 8) + b"."
        if which == 1:  # declared byte strings longer than the pickle
            return f"BINBYTES8 {big}", P4 + b"\x8e" + big.to_bytes(8, "little") + b"xx."
        if which == 2:
            return f"BINUNICODE8 {big}", P4 + b"\x8d" + big.to_bytes(8, "little") + b"xx."
        if which == 3:
            return f"LONG4 {big}", P4 + b"\x8b" + _u32(min(big, (1 << 32) - 1)) + b"\x01."
        if which == 4:  # an object array claiming many items, listing few
            body = _reconstruct_head() + b"(K\x01(\x8a\x08" + big.to_bytes(8, "little") + b"t"
            return f"object shape {big}", P4 + body + _dtype("O8") + b"\x89]Natb."
        return f"FRAME {big}", P4 + b"\x95" + big.to_bytes(8, "little") + b"N."
    if category == "zero_itemsize":
        spec = ["S0", "U0", "S", "U"][int(rng.integers(4))]
        shape = tuple(int(x) for x in rng.choice([1 << 20, 1 << 30, 1 << 40, 3], size=2))
        return f"{spec} {shape}", P4 + _array(shape, spec, b"") + b"."
    if category == "bad_opcodes":
        op = [b"i", b"o", b"P", b"Q", b"\x82", b"\x83", b"\x84", b"\x97", b"\x98"][
            int(rng.integers(9))
        ]
        tail = [b"(S'x'\nios\nsystem\n.", b"K\x01" + op + b".", op + b"\x01\x00\x00\x00."]
        return f"opcode {op!r}", P4 + op + tail[int(rng.integers(3))]
    if category == "random_opcodes":
        length = int(rng.integers(2, 400))
        return f"stream of {length}", _random_stream(rng, length)
    if category == "truncated":
        raw = real_pickle(base, key)
        cut = int(rng.integers(len(raw)))
        return f"cut at {cut}/{len(raw)}", raw[:cut]
    if category == "mutated":
        how, data = _mutated(rng, real_pickle(base, key))
        return how, data
    if category == "memory_bombs":
        which = int(rng.integers(5))
        n = int(rng.choice([1 << 19, 1 << 20]))
        if which == 0:  # many empty lists in one list
            return f"{n} lists", P4 + b"](" + b"]" * n + b"e."
        if which == 1:  # many empty sets (216 bytes each from one byte)
            return f"{n} sets", P4 + b"](" + b"\x8f" * n + b"e."
        if which == 2:  # one list referenced many times
            return f"{n} refs", P4 + b"]]\x94(" + b"h\x00" * n + b"e."
        if which == 3:  # a huge memo
            return f"{n} memo", P4 + b"N" + b"\x94" * n + b"."
        return f"{n} marks", P4 + b"(" * n + b"N."
    if category == "shared":
        levels = int(rng.integers(30, 95))
        t: Any = ()
        for _ in range(levels):
            t = (t, t, t, t)
        if rng.random() < 0.5:
            return f"call of 4**{levels}", pickle.dumps(_Reduce(os.system, t))
        row: Any = [1]
        for _ in range(levels):
            row = [row, row]
        column = np.empty(10, dtype=object)
        column[:] = [row] * 10
        return f"column of 2**{levels}", pickle.dumps(column)
    if category == "keys":
        which = int(rng.integers(6))
        if which == 0:  # ints of one hash (mod 2**61 - 1): collisions
            m = (1 << 61) - 1
            body = b"}(" + b"".join(b"\x8a\x09" + (7 + i * m).to_bytes(9, "little") + b"N"
                                    for i in range(2000)) + b"u"  # fmt: skip
            return "colliding int keys", P4 + body + b"."
        value: Any = [{(1, 2): 1}, {frozenset([1]): 2}, {(1,)}, {2**70: 1}, {1j: 0}][which - 1]
        return f"key {type(next(iter(value))).__name__}", pickle.dumps(value)
    if category == "calls":
        which = int(rng.integers(6))
        if which == 0:
            return "os.system", pickle.dumps(_Reduce(os.system, "true"))
        if which == 1:
            return "eval", pickle.dumps(_Reduce(eval, "1+1"), protocol=0)
        if which == 2:  # an allowed name with arguments it does not take
            return "dtype M8", pickle.dumps(_Reduce(np.dtype, "M8[ns]"))
        if which == 3:
            return "getattr chain", pickle.dumps(
                _Reduce(getattr, _Reduce(__import__, "os"), "system")
            )
        if which == 4:  # a generator state smuggling a call
            state = np.random.RandomState(1).get_state(legacy=False)
            return "smuggled", pickle.dumps({**state, "gauss": _Reduce(os.getcwd)})
        return "bytes subclass", pickle.dumps(_Reduce(bytearray, b"x" * 16))
    raise ValueError(category)


def make_case(seed: int, index: int, category: str) -> Case:
    rng = np.random.default_rng([seed, index])
    base, key = TARGETS[int(rng.integers(len(TARGETS)))]
    name, payload = _payload(rng, category, base, key)
    return Case(index, category, name, base, key, payload)


def plan(seed: int, cases: int) -> list[str]:
    """The category of every case: shares as in CATEGORIES, in a seeded order."""
    total = sum(CATEGORIES.values())
    cats = [c for c, share in CATEGORIES.items() for _ in range(round(share * cases / total))]
    while len(cats) < cases:
        cats.append("random_opcodes")
    cats = cats[:cases]
    np.random.default_rng(seed).shuffle(cats)
    return cats


# -- the child: one case at a time ----------------------------------------------------------------

_TS_CLASSES = {
    "plain": "ReplayBuffer",
    "vector": "VectorReplayBuffer",
    "prioritized_vector": "PrioritizedVectorReplayBuffer",
    "prioritized_f32": "PrioritizedReplayBuffer",
}


# The globals the reference's reader may import: what Tianshou's files name (written out
# here, not taken from the replaybuf under test).
_REFERENCE_GLOBALS = {
    *((m, n) for m in ("numpy.core.multiarray", "numpy._core.multiarray")
      for n in ("_reconstruct", "scalar")),
    *((m, "_frombuffer") for m in ("numpy.core.numeric", "numpy._core.numeric")),
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.random._pickle", "__randomstate_ctor"),
    ("numpy.random._pickle", "__bit_generator_ctor"), ("numpy.random._mt19937", "MT19937"),
    *(("builtins", n) for n in ("set", "frozenset", "bytearray", "bytes", "complex", "object")),
    ("_codecs", "encode"), ("copyreg", "_reconstructor"), ("collections", "OrderedDict"),
    ("tianshou.data.buffer.buffer_base", "ReplayBuffer"),
    ("tianshou.data.buffer.prio", "PrioritizedReplayBuffer"),
    ("tianshou.data.buffer.manager", "ReplayBufferManager"),
    ("tianshou.data.buffer.vecbuf", "VectorReplayBuffer"),
    ("tianshou.data.batch", "Batch"), ("tianshou.data.utils.segtree", "SegmentTree"),
}  # fmt: skip


class _Restricted(pickle.Unpickler):
    """``pickle`` limited to the globals Tianshou's files name (the reference's reader)."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _REFERENCE_GLOBALS:
            return getattr(importlib.import_module(module), name)
        raise pickle.UnpicklingError(f"{module}.{name} is not allowed")


class _RestrictedPickle:
    """Stands in for the ``pickle`` module inside Tianshou's converter."""

    @staticmethod
    def loads(data: bytes) -> Any:
        return _Restricted(io.BytesIO(bytes(data))).load()

    def __getattr__(self, name: str) -> Any:
        return getattr(pickle, name)


def _reference_view(path: str, base: str) -> Any:
    """What Tianshou's own load_hdf5 reads from ``path``, described (stored priorities only)."""
    sys.path.insert(0, str(REPO / "tests"))
    import tianshou.data as ts
    import tianshou.data.utils.converter as converter

    from _tianshou_files import maker

    converter.pickle = _RestrictedPickle()  # type: ignore[attr-defined]
    ref = getattr(ts, _TS_CLASSES[base]).load_hdf5(path)
    return _stored_only(maker.describe(ref))


def _stored_only(view: dict[str, Any]) -> dict[str, Any]:
    if "sampler" in view:
        stored = np.zeros(len(view["sampler"]["priorities"]), dtype=bool)
        start = 0
        for lane in view["lanes"]:
            stored[start : start + min(lane["lengths"], lane["capacity"])] = True
            start += lane["capacity"]
        prio = np.asarray(view["sampler"]["priorities"])
        view["sampler"]["priorities"] = np.where(stored, prio, 0.0).tolist()
    return view


def _write(case: Case, folder: str) -> str:
    import h5py

    path = os.path.join(folder, "case.h5")
    shutil.copyfile(FIXTURES / f"{case.base}.h5", path)
    with h5py.File(path, "r+") as f:
        attrs = dict(f[case.key].attrs)
        del f[case.key]
        ds = f.create_dataset(case.key, data=np.frombuffer(case.payload, dtype=np.int8))
        for k, v in attrs.items():
            ds.attrs[k] = v
    return path


def _probe(case: Case, folder: str) -> tuple[str, str]:
    sys.path.insert(0, str(REPO / "tests"))
    from _tianshou_files import describe
    from replaybuf import BufferFileError, ComposedReplayBuffer

    path = _write(case, folder)
    try:
        buf = ComposedReplayBuffer.load_hdf5(path)
    except BufferFileError as exc:
        return "refused", str(exc)[-300:]
    except MemoryError as exc:
        return "MemoryError", str(exc)[-300:]
    except Exception as exc:
        return "other", "".join(traceback.format_exception_only(exc))[-300:]
    try:
        got = _stored_only(describe(buf))
        want = _reference_view(path, case.base)
    except Exception as exc:  # the reference cannot read what replaybuf loaded
        return "silently wrong", f"reference: {type(exc).__name__}: {exc}"[-300:]
    if json.dumps(got, sort_keys=True) != json.dumps(want, sort_keys=True):
        return "silently wrong", "loaded state differs from the reference's"
    return "as reference", ""


def _child(seed: int, cases: int, todo: list[int], folder: str) -> None:
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, resource.getrlimit(resource.RLIMIT_AS)[1]))
    sys.path.insert(0, os.environ.get("PYTHONPATH", str(REPO / "src")))
    sys.path.insert(0, str(REPO / "tests"))
    import tianshou.data  # noqa: F401  (imported now: it takes seconds, not a case's time)

    import _tianshou_files  # noqa: F401  (the fixtures' module, for the reference's pickles)
    import replaybuf.io.hdf5  # noqa: F401

    categories = plan(seed, cases)
    for index in todo:
        print(f"START {index}", flush=True)
        start, cpu = time.perf_counter(), time.process_time()
        outcome, detail = _probe(make_case(seed, index, categories[index]), folder)
        gc.collect()  # freeing what the case built is part of it
        line = [index, outcome, detail, time.perf_counter() - start, time.process_time() - cpu]
        print("RESULT " + json.dumps(line), flush=True)


# -- the parent -----------------------------------------------------------------------------------


def run(
    seed: int,
    cases: int,
    indices: list[int] | None = None,
    case_seconds: float = CASE_SECONDS,
    src: Path = REPO / "src",
) -> list[dict[str, Any]]:
    """Probe the cases (all of ``cases``, or ``indices`` of them) with the replaybuf in
    ``src``; one record per case."""
    categories = plan(seed, cases)
    todo = list(range(cases)) if indices is None else list(indices)
    records: dict[int, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as folder:
        while todo:
            _run_child(seed, cases, todo, folder, categories, records, case_seconds, src)
            todo = [i for i in todo if i not in records]
    return [records[i] for i in sorted(records)]


def _run_child(
    seed: int,
    cases: int,
    todo: list[int],
    folder: str,
    categories: list[str],
    records: dict[int, dict[str, Any]],
    case_seconds: float,
    src: Path,
) -> None:
    """One child over ``todo``, until it is done, dies (a crash) or overruns (a hang)."""
    env = {**os.environ, "PYTHONPATH": str(src)}
    with open(os.path.join(folder, "child.err"), "w+b") as errors:
        proc = subprocess.Popen(
            [sys.executable, __file__, "--child", str(seed), str(cases), json.dumps(todo), folder],
            stdout=subprocess.PIPE,
            stderr=errors,
            env=env,
            start_new_session=True,
        )
        assert proc.stdout is not None
        fd = proc.stdout.fileno()
        current, started, pending = None, False, b""
        deadline = time.monotonic() + 300  # imports, at first
        try:
            with selectors.DefaultSelector() as sel:
                sel.register(fd, selectors.EVENT_READ)
                while True:
                    if not sel.select(max(0.0, deadline - time.monotonic())):
                        if current is None:
                            raise RuntimeError("the fuzz child stalled between cases")
                        records[current] = _record(
                            current, categories, "hang", "", case_seconds, case_seconds
                        )
                        return
                    chunk = os.read(fd, 1 << 16)  # unbuffered: select sees all that is left
                    if not chunk:  # the child died, in `current`
                        proc.wait()
                        errors.seek(0)
                        tail = errors.read()[-300:].decode(errors="replace")
                        if not started:
                            raise RuntimeError(f"the fuzz child failed to start: {tail}")
                        if current is not None:
                            records[current] = _record(
                                current, categories, "crash",
                                f"status {proc.returncode}: {tail}", 0.0, 0.0,
                            )  # fmt: skip
                        return
                    *lines, pending = (pending + chunk).split(b"\n")
                    for raw in lines:
                        line = raw.decode()
                        if line.startswith("START "):
                            current, started = int(line.split()[1]), True
                        elif line.startswith("RESULT "):
                            index, outcome, detail, secs, cpu = json.loads(line[len("RESULT ") :])
                            records[index] = _record(index, categories, outcome, detail, secs, cpu)
                            current = None
                        deadline = time.monotonic() + case_seconds
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, 9)
                proc.wait()
            proc.stdout.close()


def _record(index: int, categories: list[str], outcome: str, detail: str,
            seconds: float, cpu: float) -> dict[str, Any]:  # fmt: skip
    return {"index": index, "category": categories[index], "outcome": outcome,
            "detail": detail, "seconds": seconds, "cpu": cpu}  # fmt: skip


def table(records: list[dict[str, Any]]) -> list[str]:
    lines = ["| category | cases | " + " | ".join(OUTCOMES) + " | slowest (CPU) |",
             "|---" * (len(OUTCOMES) + 3) + "|"]  # fmt: skip
    for cat in [*CATEGORIES, "all"]:
        mine = [r for r in records if cat in ("all", r["category"])]
        if not mine:
            continue
        counts = [sum(r["outcome"] == o for r in mine) for o in OUTCOMES]
        slowest = max(mine, key=lambda r: r["seconds"])
        name = f"**{cat}**" if cat == "all" else cat
        lines.append(f"| {name} | {len(mine)} | " + " | ".join(map(str, counts))
                     + f" | {slowest['seconds']:.2f} s ({slowest['cpu']:.2f} s) |")  # fmt: skip
    return lines


def depth_timings() -> list[str]:
    """Decode times (CPU seconds, in this process) to reach the depth limits."""
    sys.path.insert(0, str(REPO / "src"))
    from replaybuf.io.safe_pickle import PickleDataError, decode

    lines = ["| nesting | levels | pickle bytes | CPU s | outcome |", "|---|---|---|---|---|"]
    for kind in DEEP_KINDS:
        for n in (100_000, 1_000_000):
            data = _deep(kind, n)
            start = time.process_time()
            try:
                decode(data)
                out = "decoded"
            except PickleDataError as exc:
                out = str(exc)
            lines.append(f"| {kind} | {n:,} | {len(data):,} | "
                         f"{time.process_time() - start:.2f} | {out} |")  # fmt: skip
    return lines


def _shown(path: Path) -> str:
    """``path`` relative to the repository where it is inside it."""
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--child":
        _child(int(argv[1]), int(argv[2]), json.loads(argv[3]), argv[4])
        return 0
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--cases", type=int, default=sum(CATEGORIES.values()))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="also write the markdown tables here")
    ap.add_argument("--depth-timings", action="store_true", help="time the depth limits only")
    ap.add_argument("--src", default=str(REPO / "src"), help="the replaybuf to probe (a src/)")
    args = ap.parse_args(argv)
    if args.depth_timings:
        lines = depth_timings()
    else:
        started = time.time()
        records = run(args.seed, args.cases, src=Path(args.src))
        bad = [r for r in records if r["outcome"] not in ("refused", "as reference")]
        for r in bad:
            print(f"  {r['outcome'].upper()}: case {r['index']} ({r['category']}): {r['detail']}")
        lines = [
            f"Pickle fuzz of {_shown(Path(args.src))}: {args.cases} cases, seed {args.seed}, "
            f"{MEMORY_CAP >> 30} GiB cap, "
            f"{CASE_SECONDS:.0f} s a case ({time.time() - started:.0f} s in all).",
            "",
            *table(records),
        ]
    print("\n".join(lines))
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n", encoding="utf-8")
    if args.depth_timings:
        return 0
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
