"""Minari fuzz: damage Minari datasets, then load them with ``replaybuf.from_minari``.

Usage (from the repository root, with the ``minari`` extra)::

    python benchmarks/minari_fuzz.py                 # 10 cases per mutation, seed 0
    python benchmarks/minari_fuzz.py --per 3 --seed 5 --out minari_fuzz.md

Three datasets are written with ``to_minari`` (Box observations and Discrete
actions; Dict observations and MultiDiscrete actions; Box actions with infos).
Each case copies one, applies one seeded mutation to its HDF5 file or metadata,
and loads it in a forked child (3 GiB address space, 20 s; the harness of
``dir_fuzz.py``). Mutations come in three groups:

- *layout*: what an episode's group must be (a key removed, an episode missing,
  stored as a dataset, an external, soft or hard link in its place or in a
  member's, a member's data in external files, row counts and ``total_steps``
  that disagree), a damaged ``metadata.json`` or data file. The promise: a
  ``BufferFileError``.
- *values*: data outside the dataset's spaces (actions out of bounds, fractional
  or NaN discrete actions, NaN or infinite rewards, flags not 0 or 1,
  observations of another shape or a dtype the Box cannot hold, a Dict key
  missing). The promise: a ``ValueError`` raised by replaybuf, naming the episode.
- *valid*: changes that keep the dataset valid (whole-number float actions, an
  unrelated group or attribute in the file). The promise: the same transitions
  as the original.

Outcomes: replaybuf's own error (a ``BufferFileError``, or a ``ValueError`` raised
in replaybuf's code); another exception; a crash; a hang; a ``MemoryError``;
*silently wrong* (loaded a damaged dataset, or a valid one into other
transitions); *loaded the same*. The suite runs a small seeded sample
(``tests/test_minari.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for _p in (REPO / "src", REPO / "tests", REPO / "benchmarks"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from dir_fuzz import run_forked  # noqa: E402

OUTCOMES = (
    "replaybuf's own error",
    "other exception",
    "crash",
    "hang",
    "MemoryError",
    "silently wrong",
    "loaded the same",
)


def make_datasets(home: str) -> dict[str, dict[str, Any]]:
    """The datasets every case starts from (written with ``to_minari``)."""
    from replaybuf import Batch, ReplayBuffer, to_minari

    rng = np.random.default_rng(0)
    out: dict[str, dict[str, Any]] = {}
    for name in ("discrete", "dict-multi", "box-infos"):
        buf = ReplayBuffer(200)
        t = 0
        for ep in range(5):
            for step in range(4 + ep):
                end = step == 3 + ep
                if name == "discrete":
                    obs: Any = rng.normal(size=4).astype(np.float32)
                    act: Any = int(rng.integers(3))
                elif name == "dict-multi":
                    obs = {"pos": rng.normal(size=2).astype(np.float32), "goal": rng.normal(size=1)}
                    act = np.array([rng.integers(3), rng.integers(2)])
                else:
                    obs = rng.normal(size=3)
                    act = rng.uniform(-1, 1, size=2).astype(np.float32)
                row = {"obs": obs, "act": act, "rew": float(rng.normal()), "terminated": end,
                       "truncated": False, "obs_next": obs}  # fmt: skip
                if name == "box-infos":
                    row["info"] = {"t": np.int64(t), "d": rng.normal()}
                buf.add(Batch(**row))
                t += 1
        dataset_id = f"fuzz/{name}-v0"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            to_minari(buf, dataset_id)
        out[name] = {"id": dataset_id, "path": os.path.join(home, "fuzz", f"{name}-v0")}
    return out


# -- mutations: f(rng, h5 file, dataset folder) -> description ---------------------------------


def _pick(rng: np.random.Generator, items: list[Any]) -> Any:
    return items[int(rng.integers(len(items)))]


def _episode(rng: np.random.Generator, f: Any) -> str:
    return _pick(rng, sorted(k for k in f if k.startswith("episode_")))


def _replace(f: Any, path: str, value: Any) -> None:
    del f[path]
    f[path] = value


def _leaf(rng: np.random.Generator, f: Any, ep: str, key: str) -> str:
    """A dataset under ``ep/key`` (a Dict space's key is a group of them)."""
    import h5py

    path = f"{ep}/{key}"
    while isinstance(f[path], h5py.Group):
        path = f"{path}/{_pick(rng, sorted(f[path]))}"
    return path


def l_key_removed(rng: np.random.Generator, f: Any, folder: str) -> str:
    ep = _episode(rng, f)
    key = _pick(rng, ["observations", "actions", "rewards", "terminations", "truncations"])
    del f[f"{ep}/{key}"]
    return f"{ep}/{key} removed"


def l_episode(rng: np.random.Generator, f: Any, folder: str) -> str:
    import h5py

    ep = _episode(rng, f)
    other = _pick(rng, [k for k in f if k.startswith("episode_") and k != ep])
    how = _pick(rng, ["missing", "dataset", "external", "soft", "hard", "soft-dangling"])
    if how == "missing":
        del f[ep]
    elif how == "dataset":
        _replace(f, ep, np.arange(4))
    elif how == "external":
        _replace(f, ep, h5py.ExternalLink(os.path.join(folder, "other.hdf5"), f"/{other}"))
    elif how == "soft":
        _replace(f, ep, h5py.SoftLink(f"/{other}"))
    elif how == "hard":
        _replace(f, ep, f[other])
    else:
        _replace(f, ep, h5py.SoftLink("/nowhere"))
    return f"{ep}: {how}"


def l_member(rng: np.random.Generator, f: Any, folder: str) -> str:
    import h5py

    ep = _episode(rng, f)
    key = _pick(rng, ["observations", "actions", "rewards", "terminations", "truncations"])
    path = _leaf(rng, f, ep, key)
    how = _pick(rng, ["soft", "external", "external-storage", "group"])
    if how == "soft":
        other = _pick(rng, [k for k in f if k.startswith("episode_") and k != ep])
        _replace(f, path, h5py.SoftLink(f"/{other}/{path.split('/', 1)[1]}"))
    elif how == "external":
        _replace(f, path, h5py.ExternalLink("elsewhere.hdf5", "/data"))
    elif how == "external-storage":
        data = f[path][()]
        raw = os.path.join(folder, "raw.bin")
        data.tofile(raw)
        del f[path]
        f.create_dataset(path, shape=data.shape, dtype=data.dtype, external=[(raw, 0, data.nbytes)])
    else:
        del f[path]
        f.create_group(path)
    return f"{path}: {how}"


def l_rows(rng: np.random.Generator, f: Any, folder: str) -> str:
    ep = _episode(rng, f)
    key = _pick(rng, ["observations", "actions", "rewards", "terminations", "truncations", "attr"])
    if key == "attr":
        f[ep].attrs["total_steps"] = _pick(rng, [0, 999, -1, "4", 2.5])
        return f"{ep}@total_steps = {f[ep].attrs['total_steps']!r}"
    path = _leaf(rng, f, ep, key)
    data = f[path][()]
    data = data[:-1] if rng.random() < 0.5 or len(data) < 2 else np.concatenate([data, data[:1]])
    _replace(f, path, data)
    return f"{path}: {len(data)} rows"


def l_files(rng: np.random.Generator, f: Any, folder: str) -> str:
    """Damage to ``metadata.json`` or to the data file (done after the file is closed)."""
    return "files"  # the work is in _damage_files (the HDF5 file must be closed)


def _damage_files(rng: np.random.Generator, folder: str) -> str:
    meta = os.path.join(folder, "data", "metadata.json")
    data = os.path.join(folder, "data", "main_data.hdf5")
    how = _pick(rng, ["json", "field", "no-metadata", "truncate", "zero-superblock", "not-hdf5"])
    if how == "json":
        with open(meta, "a") as fh:
            fh.write("{")
    elif how == "field":
        doc = json.load(open(meta))
        key = _pick(rng, ["observation_space", "action_space", "total_steps", "data_format",
                          "total_episodes", "dataset_id"])  # fmt: skip
        # (total_steps None is no damage: Minari then counts the episodes' steps)
        doc[key] = _pick(rng, [3, "x", [1], -5] if key == "total_steps" else [3, None, "x", [1]])
        json.dump(doc, open(meta, "w"))
        how = f"field {key} = {doc[key]!r}"
    elif how == "no-metadata":
        os.unlink(meta)
    elif how == "truncate":
        os.truncate(data, int(os.path.getsize(data) * rng.uniform(0.1, 0.9)))
    elif how == "zero-superblock":
        with open(data, "r+b") as fh:
            fh.write(b"\0" * 64)
    else:
        with open(data, "wb") as fh:
            fh.write(b"not an hdf5 file")
    return how


def v_actions(rng: np.random.Generator, f: Any, folder: str) -> str:
    ep = _episode(rng, f)
    path = _leaf(rng, f, ep, "actions")
    data = f[path][()]
    if data.dtype.kind == "f":  # a Box: values outside its dtype's kind or shape
        how = _pick(rng, ["shape", "dtype"])
        data = data[..., :1] if how == "shape" and data.ndim > 1 else data.astype(np.complex64)
    else:
        how = _pick(rng, ["above", "negative", "fractional", "nan", "huge"])
        data = data.astype(np.float64) if how in ("fractional", "nan") else data.copy()
        i = int(rng.integers(len(data)))
        data[i] = {"above": data.max() + 7, "negative": -1, "fractional": 0.5, "nan": np.nan,
                   "huge": 2**40}[how]  # fmt: skip
    _replace(f, path, data)
    return f"{path}: {how}"


def v_rewards(rng: np.random.Generator, f: Any, folder: str) -> str:
    ep = _episode(rng, f)
    path = f"{ep}/rewards"
    data = f[path][()].astype(np.float64)
    how = _pick(rng, ["nan", "inf", "-inf", "text"])
    if how == "text":
        _replace(f, path, np.array([b"r"] * len(data)))
        return f"{path}: text"
    data[int(rng.integers(len(data)))] = float(how)
    _replace(f, path, data)
    return f"{path}: {how}"


def v_flags(rng: np.random.Generator, f: Any, folder: str) -> str:
    ep = _episode(rng, f)
    path = f"{ep}/{_pick(rng, ['terminations', 'truncations'])}"
    data = f[path][()].astype(np.int64)
    how = _pick(rng, ["two", "negative", "float"])
    if how == "float":
        _replace(f, path, data.astype(np.float32) + 0.5)
    else:
        data[-1] = 2 if how == "two" else -1
        _replace(f, path, data)
    return f"{path}: {how}"


def v_observations(rng: np.random.Generator, f: Any, folder: str) -> str:
    import h5py

    ep = _episode(rng, f)
    if isinstance(f[f"{ep}/observations"], h5py.Group) and rng.random() < 0.5:
        key = _pick(rng, sorted(f[f"{ep}/observations"]))
        del f[f"{ep}/observations/{key}"]
        return f"{ep}/observations/{key} removed"
    path = _leaf(rng, f, ep, "observations")
    data = f[path][()]
    how = _pick(rng, ["narrower", "wider", "dtype"])
    if how == "narrower" and data.ndim > 1 and data.shape[1] > 1:
        data = data[:, :-1]
    elif how in ("narrower", "wider"):
        data = np.concatenate([data.reshape(len(data), -1)] * 2, axis=1)
        how = "wider"
    else:
        data = data.astype(np.complex128 if data.dtype == np.float64 else np.float64)
    _replace(f, path, data)
    return f"{path}: {how}"


def ok_float_actions(rng: np.random.Generator, f: Any, folder: str) -> str:
    n = 0
    for ep in [k for k in f if k.startswith("episode_")]:
        path = _leaf(rng, f, ep, "actions")
        if f[path].dtype.kind in "iu":
            _replace(f, path, f[path][()].astype(np.float64))
            n += 1
    return f"{n} episodes' discrete actions as whole-number floats"


def ok_extras(rng: np.random.Generator, f: Any, folder: str) -> str:
    f.create_group("notes").attrs["by"] = "someone"
    f[_episode(rng, f)].attrs["comment"] = "kept"
    return "an extra group and attribute"


MUTATIONS: dict[str, tuple[str, Callable[..., str]]] = {
    "episode key removed": ("layout", l_key_removed),
    "episode missing or linked": ("layout", l_episode),
    "member linked or external": ("layout", l_member),
    "row counts": ("layout", l_rows),
    "metadata and data file": ("layout", l_files),
    "actions": ("values", v_actions),
    "rewards": ("values", v_rewards),
    "terminations and truncations": ("values", v_flags),
    "observations": ("values", v_observations),
    "whole-number float actions": ("valid", ok_float_actions),
    "extra group and attribute": ("valid", ok_extras),
}


# -- one case ------------------------------------------------------------------------------------


def _ours(exc: BaseException) -> bool:
    """Whether ``exc`` is replaybuf's: a BufferFileError, or a ValueError it raised."""
    from replaybuf import BufferFileError

    if isinstance(exc, BufferFileError):
        return True
    frames = traceback.extract_tb(exc.__traceback__)
    return isinstance(exc, ValueError) and bool(frames) and "replaybuf" in frames[-1].filename


def _child(name: str, base: dict[str, Any], seed: int, home: str, want: Any) -> dict[str, Any]:
    import h5py

    import replaybuf
    from _state import assert_states_equal

    group, mutate = MUTATIONS[name]
    target = os.path.join(home, "fuzz", f"case{seed}-v0")
    shutil.copytree(base["path"], target)
    rng = np.random.default_rng(seed)
    with h5py.File(os.path.join(target, "data", "main_data.hdf5"), "r+") as f:
        what = mutate(rng, f, target)
    if mutate is l_files:
        what = _damage_files(rng, target)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            got = replaybuf.from_minari(f"fuzz/case{seed}-v0")
    except MemoryError as exc:
        return {"outcome": "MemoryError", "detail": str(exc), "what": what}
    except Exception as exc:
        outcome = "replaybuf's own error" if _ours(exc) else "other exception"
        if group == "valid":
            outcome = "silently wrong"  # a valid dataset refused
        return {"outcome": outcome, "detail": f"{type(exc).__name__}: {exc}", "what": what}
    if group != "valid":
        return {"outcome": "silently wrong", "detail": "loaded", "what": what}
    try:
        assert_states_equal(got.state_dict(), want)
    except AssertionError as exc:
        return {"outcome": "silently wrong", "detail": str(exc).splitlines()[0], "what": what}
    return {"outcome": "loaded the same", "detail": "", "what": what}


def fuzz(per: int, seed: int, verbose: bool = True) -> list[dict[str, Any]]:
    import replaybuf

    home = tempfile.mkdtemp(prefix="replaybuf-minari-fuzz-")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = home
    results = []
    try:
        bases = make_datasets(home)
        wants = {k: replaybuf.from_minari(b["id"]).state_dict() for k, b in bases.items()}
        rng = np.random.default_rng(seed)
        names = list(bases)
        for name, (group, _) in MUTATIONS.items():
            for i in range(per):
                base = names[(i + len(results)) % len(names)]
                case_seed = int(rng.integers(2**31))
                got = run_forked(
                    lambda: _child(name, bases[base], case_seed, home, wants[base])  # noqa: B023
                )
                shutil.rmtree(os.path.join(home, "fuzz", f"case{case_seed}-v0"), ignore_errors=True)
                results.append({"mutation": name, "group": group, "base": base, **got})
                expected = "loaded the same" if group == "valid" else "replaybuf's own error"
                if verbose and got["outcome"] != expected:
                    print(f"  {got['outcome'].upper()}: {name} [{base}, seed {case_seed}] "
                          f"{got.get('what')}: {got['detail']}", flush=True)  # fmt: skip
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
        shutil.rmtree(home, ignore_errors=True)
    return results


def table(results: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| group | mutation | cases | " + " | ".join(OUTCOMES) + " |",
        "|---|---|---|" + "---|" * len(OUTCOMES),
    ]
    for group in ("layout", "values", "valid"):
        rows = [r for r in results if r["group"] == group]
        for name in dict.fromkeys(r["mutation"] for r in rows):
            mine = [r for r in rows if r["mutation"] == name]
            counts = " | ".join(str(sum(r["outcome"] == o for r in mine)) for o in OUTCOMES)
            lines.append(f"| {group} | {name} | {len(mine)} | {counts} |")
        counts = " | ".join(f"**{sum(r['outcome'] == o for r in rows)}**" for o in OUTCOMES)
        lines.append(f"| **{group}** | **all** | **{len(rows)}** | {counts} |")
    return lines


def failures(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [
        r
        for r in results
        if r["outcome"] != ("loaded the same" if r["group"] == "valid" else "replaybuf's own error")
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--per", type=int, default=10, help="cases per mutation")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="also write a markdown table here")
    args = ap.parse_args(argv)
    started = time.time()
    results = fuzz(args.per, args.seed)
    lines = [
        f"Minari fuzz: {len(results)} cases ({args.per} per mutation), seed {args.seed} "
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
