"""A seeded sample of ``benchmarks/pickle_fuzz.py``: hostile pickles inside Tianshou's files.

Two cases of each category (deep nesting, huge declared sizes, itemsize-0 dtypes,
forbidden opcodes, random opcode streams, truncations and mutations of real pickles,
memory bombs, exponentially shared parts, keys that are not flat, foreign calls) and more
mutations, each loaded in a child process with a 3 GiB address-space limit: every case is
refused with a ``BufferFileError`` or loads exactly what Tianshou's own loader reads from
the same file. No crash, hang, ``MemoryError`` or other exception.
"""

from __future__ import annotations

import importlib.util
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "pickle_fuzz.py"


def _fuzz() -> Any:
    name = "pickle_fuzz"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, BENCHMARK)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def test_a_sample_of_hostile_pickles_is_refused_or_read_as_the_reference() -> None:
    pytest.importorskip("tianshou", reason="the reference reads what loads")
    fuzz = _fuzz()
    categories = fuzz.plan(0, 684)
    picked: list[int] = []
    for cat in fuzz.CATEGORIES:
        picked += [i for i, c in enumerate(categories) if c == cat][: 10 if cat == "mutated" else 2]
    # a generous limit a case: this checks that nothing hangs, not how fast it is refused
    records = fuzz.run(0, 684, picked, case_seconds=120)
    assert [r["index"] for r in records] == sorted(picked)
    outcomes = Counter(r["outcome"] for r in records)
    bad = [r for r in records if r["outcome"] not in ("refused", "as reference")]
    assert not bad, bad
    assert outcomes["refused"] >= len(picked) - 10  # only mutations may load
