"""Directory fuzz: tamper with memory-mapped buffer directories, then open them.

Usage (from the repository root)::

    python benchmarks/dir_fuzz.py                    # 30 cases per mutation, seed 0
    python benchmarks/dir_fuzz.py --per 5 --seed 3 --out dir_fuzz.md

Four buffers are written to directories (plain, prioritized vector, frame stacks with
``sample_avail``, one with a rate limiter). Each case copies one of them and applies
one seeded mutation, then, in a child process (``fork``; 3 GiB address space, 20 s),
opens the copy, compares its whole state with the original's, samples, adds, closes,
and checks that a file of the user's in the directory survived. Mutations come in
two groups:

- *damage*: the directory is made wrong in a way a check can see. Manifest edits as
  written (refused by its CRC-32), manifest edits resealed as a forger would (the
  checksum recomputed, so the check of the field is what must refuse it: shapes,
  dtypes, file names, versions, kinds, next_file, the configuration, the column
  tree), array and lock files truncated, extended, deleted or replaced by folders,
  links, hard links and FIFOs, and small-state arrays given values outside their
  invariants (lane table, capacities, edges, generations, generator states, sum
  and min trees, priority scalars, journal head, snapshot state, limiter state).
  The promise: every one is a ``BufferFileError``.
- *leftovers*: what dead or interrupted writers leave (array files no manifest
  names, manifest temporaries, a missing lock file, a dead process's snapshot
  mark, an add or priority update in flight, a column allocated but never added,
  the user's own files). The promise: each opens into exactly the buffer that was
  there, which then samples and adds.

A change of one valid state into another valid one (a lane's running episode one
step longer, a column's float32 data read as int32 by a resealed manifest) is a
different buffer, which no check can tell from a real one; no mutation makes those.

Outcomes: ``BufferFileError``; another exception; a crash (the child died); a hang
(> 20 s); a ``MemoryError`` that escaped; *silently wrong* (opened, but the state
differs from the original's, or a later sample, add or close failed, or the user's
file is gone); *opened unchanged*. The suite runs a small seeded sample
(``tests/test_dir_hostile.py``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import select
import shutil
import signal
import stat
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for _p in (REPO / "src", REPO / "tests", REPO / "benchmarks"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from dir_mutations import (  # noqa: E402
    DAMAGE,
    array_of,
    manifest,
    one_row,
    pick,
    reseal,
    rows,
    trees,
)

LIMIT_AS = 3 << 30
TIMEOUT = 20.0
OUTCOMES = (
    "BufferFileError",
    "other exception",
    "crash",
    "hang",
    "MemoryError",
    "silently wrong",
    "opened unchanged",
)
CANARY = "user-notes.txt"
_LANES = 4


def make_bases(root: str) -> dict[str, dict[str, Any]]:
    """The buffers every case starts from: their folder, state and next counter."""
    from replaybuf import PrioritizedVectorReplayBuffer, ReplayBuffer, SampleToInsertRatio

    bases: dict[str, dict[str, Any]] = {}
    makers: dict[str, Callable[[str], Any]] = {
        "plain": lambda p: ReplayBuffer(24, storage="memmap", path=p),
        "prio-vector": lambda p: PrioritizedVectorReplayBuffer(
            2 * 12, 2, alpha=0.6, beta=0.4, storage="memmap", path=p
        ),
        "stack": lambda p: ReplayBuffer(
            24, stack_num=3, sample_avail=True, storage="memmap", path=p
        ),
        "limited": lambda p: ReplayBuffer(
            24,
            storage="memmap",
            path=p,
            rate_limiter=SampleToInsertRatio(4.0, 2, 1e6),
        ),
    }
    for name, make in makers.items():
        folder = os.path.join(root, name)
        buf = make(folder)
        lanes = buf.buffer_num
        for k in range(30):
            if lanes == 1:
                buf.add(one_row(k))
            else:
                buf.add(rows(k, lanes), buffer_ids=list(range(lanes)))
        if name == "prio-vector":
            _, idx = buf.sample(10)
            buf.update_weight(idx, np.linspace(0.5, 3.0, 10))
        if name == "limited":
            buf.sample(4)
        state = buf.state_dict()
        buf.close()
        bases[name] = {"folder": folder, "state": state, "lanes": lanes, "next": 30}
    return bases


# -- leftovers ----------------------------------------------------------------------------------


def _dead_pid() -> int:
    pid = os.fork()
    if pid == 0:
        os._exit(0)
    os.waitpid(pid, 0)
    return pid


def l_stray_files(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """Array files no manifest names (a dead allocation's, a replaced array's), manifest
    temporaries of dead and live processes."""
    doc = manifest(folder)
    n = int(rng.integers(1, 4))
    made = []
    for _ in range(n):
        kind = pick(rng, ["next", "later", "dead-tmp", "live-tmp"])
        if kind == "next":
            name = f"a{doc['next_file']}.bin"
        elif kind == "later":
            name = f"a{doc['next_file'] + int(rng.integers(1, 50))}.bin"
        elif kind == "dead-tmp":
            name = f".replaybuf.json.{_dead_pid()}.{int(rng.integers(2**63)):016x}.tmp"
        else:
            name = f".replaybuf.json.{os.getpid()}.{int(rng.integers(2**63)):016x}.tmp"
        with open(os.path.join(folder, name), "wb") as fh:
            fh.write(bytes(int(rng.integers(0, 256))))
        made.append(kind)
    return ", ".join(made)


def l_lock_missing(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """The lock or handle file is gone (it is made again)."""
    name = pick(rng, ["lock", "handles"])
    os.unlink(os.path.join(folder, name))
    return name


def l_dead_snapshot(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """A snapshot mark of a process that died taking it."""
    arr = array_of(folder, "snapshot/state")
    arr[0] = _dead_pid()
    arr[1] = int(rng.integers(2))
    arr.flush()
    return f"snapshot by dead process {int(arr[0])}"


def l_in_flight(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """An add killed after writing some of its columns (it is rolled back), or a
    priority update killed anywhere (the tree is rebuilt from its leaves)."""
    if trees(folder) and rng.random() < 0.5:
        head = array_of(folder, "journal/head")
        head[0] = 2
        head.flush()
        name = pick(rng, trees(folder))
        if name.endswith("/sum"):
            arr = array_of(folder, name)
            arr[1 : arr.shape[0] // 2] = 0.0  # torn inner nodes: rebuilt from the leaves
            arr.flush()
        return "update_weight in flight"
    keep = float(rng.random())
    pid = os.fork()
    if pid == 0:  # a writer that dies after ``keep`` of the add's column writes
        try:
            from replaybuf import ComposedReplayBuffer
            from replaybuf.core.storage import ColumnStorage

            def part(self: Any, plan: Any, slots: Any) -> None:
                for target, value in plan.assign[: int(len(plan.assign) * keep)]:
                    getattr(target, "array", target)[slots] = value
                os._exit(0)

            buf = ComposedReplayBuffer.open(folder)
            ColumnStorage.write = part  # type: ignore[method-assign]
            buf._writer.inner.fast = False
            k = base["next"]
            if base["lanes"] == 1:
                buf.add(one_row(k))
            else:
                buf.add(rows(k, base["lanes"]), buffer_ids=list(range(base["lanes"])))
        finally:
            os._exit(1)
    _, status = os.waitpid(pid, 0)
    return f"add killed after {keep:.0%} of its column writes (exit {os.WEXITSTATUS(status)})"


# What a rollback changes on purpose: the rolled-back slots' generations move on.
VOLATILE = {"operation in flight": ("generation", "writes")}


def l_unadded_column(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """A column an add allocated before it was refused or killed (named by the manifest,
    not in the column tree; it never held a row)."""
    doc = manifest(folder)
    rows = 24
    name = pick(rng, ["columns/extra", "columns/info/late", "columns/obs2"])
    file = f"a{doc['next_file']}.bin"
    with open(os.path.join(folder, file), "wb") as fh:
        fh.write(bytes(rows * 8))
    doc["arrays"].append({"name": name, "file": file, "dtype": "<f8", "shape": [rows]})
    doc["next_file"] += 1
    reseal(folder, doc)
    return name


def l_user_files(rng: np.random.Generator, folder: str, base: dict[str, Any]) -> str:
    """The user's own files and folders beside the buffer's."""
    os.mkdir(os.path.join(folder, "runs"))
    for name in ("README", "a.bin", "lock.old", "replaybuf.json.bak"):
        with open(os.path.join(folder, name), "w") as fh:
            fh.write("the user's")
    return "files and a folder of the user's"


MUTATIONS: dict[str, tuple[str, Callable[[np.random.Generator, str, dict[str, Any]], str]]] = {
    **{name: ("damage", fn) for name, fn in DAMAGE.items()},
    "stray files": ("leftovers", l_stray_files),
    "lock file missing": ("leftovers", l_lock_missing),
    "dead snapshot": ("leftovers", l_dead_snapshot),
    "operation in flight": ("leftovers", l_in_flight),
    "column never added": ("leftovers", l_unadded_column),
    "user files": ("leftovers", l_user_files),
}


# -- one case ------------------------------------------------------------------------------------


def _without(state: dict[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    return {**state, "lanes": {k: v for k, v in state["lanes"].items() if k not in keys}}


def _evaluate(folder: str, base: dict[str, Any], volatile: tuple[str, ...] = ()) -> tuple[str, str]:
    from _state import assert_states_equal
    from replaybuf import BufferFileError, ComposedReplayBuffer

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            buf = ComposedReplayBuffer.open(folder)
    except BufferFileError as exc:
        return "BufferFileError", str(exc).replace(folder, "DIR")
    except MemoryError as exc:
        return "MemoryError", str(exc)
    except Exception as exc:
        return "other exception", f"{type(exc).__name__}: {exc}"
    try:
        assert_states_equal(_without(buf.state_dict(), volatile), _without(base["state"], volatile))
    except AssertionError as exc:
        return "silently wrong", f"state differs: {str(exc).splitlines()[0]}"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _, idx = buf.sample(8, timeout=1.0) if buf._limiter else buf.sample(8)
            if len(idx) != 8:
                return "silently wrong", f"sample(8) gave {len(idx)} rows"
            k = base["next"]
            if base["lanes"] == 1:
                buf.add(one_row(k))
            else:
                buf.add(rows(k, base["lanes"]), buffer_ids=list(range(base["lanes"])))
            buf.close()
    except Exception as exc:
        return "silently wrong", f"opened, then {type(exc).__name__}: {exc}"
    if not os.path.exists(os.path.join(folder, CANARY)):
        return "silently wrong", "the user's file was deleted"
    return "opened unchanged", ""


def _child(name: str, base: dict[str, Any], seed: int, folder: str) -> dict[str, Any]:
    shutil.copytree(base["folder"], folder)
    with open(os.path.join(folder, CANARY), "w") as fh:
        fh.write("the user's notes")
    rng = np.random.default_rng(seed)
    what = MUTATIONS[name][1](rng, folder, base)
    outcome, detail = _evaluate(folder, base, VOLATILE.get(name, ()))
    return {"outcome": outcome, "detail": detail, "what": what}


def run_forked(job: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """``job()`` in a forked child (3 GiB address space, 20 s): its result, or the
    outcome ``crash``, ``hang`` or ``MemoryError`` (a JSON-able dict with ``outcome``)."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child
        os.close(r)
        code = 0
        try:
            resource.setrlimit(resource.RLIMIT_AS, (LIMIT_AS, LIMIT_AS))
            try:
                result = job()
            except MemoryError as exc:
                result = {"outcome": "MemoryError", "detail": str(exc), "what": "?"}
            os.write(w, json.dumps(result).encode())
        except BaseException:
            code = 1
        finally:
            os._exit(code)
    os.close(w)
    chunks, deadline, hung = [], time.monotonic() + TIMEOUT, False
    with os.fdopen(r, "rb") as fh:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                hung = True
                break
            ready, _, _ = select.select([fh], [], [], left)
            if not ready:
                continue
            chunk = os.read(fh.fileno(), 1 << 16)
            if not chunk:
                break
            chunks.append(chunk)
    if hung:
        os.kill(pid, signal.SIGKILL)
    _, status = os.waitpid(pid, 0)
    if hung:
        return {"outcome": "hang", "detail": f"no answer in {TIMEOUT:g} s", "what": "?"}
    if os.WIFSIGNALED(status):
        sig = signal.Signals(os.WTERMSIG(status)).name
        return {"outcome": "crash", "detail": sig, "what": "?"}
    if not chunks:
        return {"outcome": "crash", "detail": f"exit {os.WEXITSTATUS(status)}", "what": "?"}
    return dict(json.loads(b"".join(chunks)))


def run_case(name: str, base: dict[str, Any], seed: int, work: str) -> dict[str, Any]:
    """One case in a forked child (3 GiB address space, 20 s); its outcome."""
    folder = os.path.join(work, f"case-{seed}")
    try:
        return run_forked(lambda: _child(name, base, seed, folder))
    finally:
        with contextlib.suppress(OSError):
            _chmod_tree(folder)
        shutil.rmtree(folder, ignore_errors=True)


def _chmod_tree(folder: str) -> None:
    for root, dirs, _ in os.walk(folder):
        for d in dirs:
            p = os.path.join(root, d)
            if not os.path.islink(p):
                os.chmod(p, stat.S_IRWXU)


def cases(per: int, seed: int) -> list[tuple[str, str, int]]:
    """``per`` cases of every mutation, spread over the bases: (mutation, base, seed)."""
    rng = np.random.default_rng(seed)
    bases = ["plain", "prio-vector", "stack", "limited"]
    out = []
    for name in MUTATIONS:
        for i in range(per):
            out.append((name, bases[(i + len(out)) % len(bases)], int(rng.integers(2**31))))
    return out


def fuzz(per: int, seed: int, verbose: bool = True) -> list[dict[str, Any]]:
    """Run every case; one record per case (mutation, group, base, outcome, detail)."""
    results = []
    work = tempfile.mkdtemp(prefix="replaybuf-dir-fuzz-")
    try:
        bases = make_bases(os.path.join(work, "bases"))
        for name, base, case_seed in cases(per, seed):
            group = MUTATIONS[name][0]
            got = run_case(name, bases[base], case_seed, work)
            record = {"mutation": name, "group": group, "base": base, "seed": case_seed, **got}
            results.append(record)
            expected = "BufferFileError" if group == "damage" else "opened unchanged"
            if verbose and got["outcome"] != expected:
                print(f"  {got['outcome'].upper()}: {name} [{base}, seed {case_seed}] "
                      f"{got.get('what')}: {got['detail']}", flush=True)  # fmt: skip
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return results


def table(results: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| group | mutation | cases | " + " | ".join(OUTCOMES) + " |",
        "|---|---|---|" + "---|" * len(OUTCOMES),
    ]
    for group in ("damage", "leftovers"):
        rows = [r for r in results if r["group"] == group]
        for name in dict.fromkeys(r["mutation"] for r in rows):
            mine = [r for r in rows if r["mutation"] == name]
            counts = [sum(r["outcome"] == o for r in mine) for o in OUTCOMES]
            lines.append(
                f"| {group} | {name} | {len(mine)} | " + " | ".join(map(str, counts)) + " |"
            )
        counts = [sum(r["outcome"] == o for r in rows) for o in OUTCOMES]
        lines.append(
            f"| **{group}** | **all** | **{len(rows)}** | "
            + " | ".join(f"**{c}**" for c in counts)
            + " |"
        )
    return lines


def failures(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The cases whose outcome is not the promised one."""
    return [
        r
        for r in results
        if r["outcome"] != ("BufferFileError" if r["group"] == "damage" else "opened unchanged")
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--per", type=int, default=30, help="cases per mutation")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="also write a markdown table here")
    args = ap.parse_args(argv)
    started = time.time()
    results = fuzz(args.per, args.seed)
    lines = [
        f"Directory fuzz: {len(results)} cases ({args.per} per mutation), seed {args.seed} "
        f"({time.time() - started:.0f} s).",
        "",
        *table(results),
    ]
    print("\n".join(lines))
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n", encoding="utf-8")
    return 1 if failures(results) else 0


if __name__ == "__main__":
    raise SystemExit(main())
