"""Run the replaybuf benchmark suite against the anchors, in one process, and write the tables.

Usage (from the repository root)::

    python benchmarks/run.py            # full run: builds benchmarks/.venv on first use
    python benchmarks/run.py --quick    # smoke run: small buffers, fewer rounds
    python benchmarks/run.py --only sample,prio
    python benchmarks/run.py --scaling  # also the 1e7 size in the scaling table
    python benchmarks/run.py --python /path/to/venv/bin/python   # use an existing environment
    python benchmarks/run.py shared [ARGS]   # a suite of its own: shared, memmap or ray
                                             # (benchmarks/<suite>_bench.py, in the same venv)

Without ``--python``/``--no-venv`` the script creates ``benchmarks/.venv`` if missing,
installs ``torch==2.13.0`` first, then the anchors and replaybuf (``pip install -e .``)
with ``constraints.txt``, and re-executes itself inside that venv.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

BENCH_DIR = Path(__file__).resolve().parent
REPO = BENCH_DIR.parent
INNER_ENV = "REPLAYBUF_BENCH_INNER"
PYTHON_ENV = "REPLAYBUF_BENCH_PYTHON"
README_START = "<!-- benchmark-results:start -->"
README_END = "<!-- benchmark-results:end -->"

if str(BENCH_DIR) not in sys.path:
    sys.path.insert(0, str(BENCH_DIR))

WORKLOAD_NAMES = (
    "batch",
    "add",
    "add_call",
    "vec_add",
    "vec_add_spec",
    "vec_add_call",
    "sb3_add",
    "sample",
    "vec_sample",
    "prio",
    "framestack",
    "framestack_small",
    "hdf5",
    "memory",
    "scaling",
    "nstep",
    "sequences",
    "epoch",
)
LIBRARY_NAMES = ("replaybuf", "tianshou", "cpprb", "sb3", "torchrl")


def parse_args(argv: list[str]) -> argparse.Namespace:
    """The command line."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--quick", action="store_true", help="small buffers, 3 short rounds (smoke run)"
    )
    ap.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="NAME[,NAME]",
        help="run only these workloads: " + ", ".join(WORKLOAD_NAMES),
    )
    ap.add_argument(
        "--libs",
        default=",".join(LIBRARY_NAMES),
        help="comma-separated libraries (default: all): " + ", ".join(LIBRARY_NAMES),
    )
    ap.add_argument(
        "--scaling", action="store_true", help="add the 1e7 size to the scaling workload"
    )
    ap.add_argument("--rounds", type=int, default=None, help="timed rounds (default 7; quick 3)")
    ap.add_argument(
        "--target", type=float, default=None, help="seconds per library per round (default 0.2)"
    )
    ap.add_argument(
        "--python",
        default=os.environ.get(PYTHON_ENV),
        help=f"run in this interpreter, installing nothing (or set {PYTHON_ENV})",
    )
    ap.add_argument("--no-venv", action="store_true", help="run in the current interpreter")
    ap.add_argument("--reinstall", action="store_true", help="redo the installs into .venv")
    ap.add_argument(
        "--out",
        default=None,
        help="output path prefix (default benchmarks/results; "
        "benchmarks/results-partial with --quick or --only)",
    )
    ap.add_argument(
        "--update-readme",
        action="append",
        default=[],
        metavar="PATH",
        help=f"also put the summary between {README_START} / {README_END} in PATH",
    )
    args = ap.parse_args(argv)
    only: list[str] = []
    for item in args.only:
        only += [x.strip() for x in item.split(",") if x.strip()]
    bad = sorted(set(only) - set(WORKLOAD_NAMES))
    if bad:
        ap.error(f"unknown workload(s) {bad}; choose from {', '.join(WORKLOAD_NAMES)}")
    args.only = only
    args.libs = [x.strip() for x in args.libs.split(",") if x.strip()]
    bad = sorted(set(args.libs) - set(LIBRARY_NAMES))
    if bad:
        ap.error(f"unknown libraries {bad}; choose from {', '.join(LIBRARY_NAMES)}")
    return args


def reexec(python: str, argv: list[str]) -> None:
    """Replace this process with ``python run.py argv`` marked as the measuring process."""
    env = dict(os.environ)
    env[INNER_ENV] = "1"
    env.pop(PYTHON_ENV, None)
    print(f"running in {python}", flush=True)
    os.execve(python, [python, str(Path(__file__).resolve()), *argv], env)


def bootstrap(args: argparse.Namespace, argv: list[str]) -> None:
    """Pick (and if needed build) the interpreter, then re-execute in it."""
    if os.environ.get(INNER_ENV) == "1" or args.no_venv:
        return
    passthrough = [a for a in argv if a != "--reinstall"]
    if args.python:
        # drop --python and its value so the inner process does not loop
        cleaned: list[str] = []
        skip = False
        for a in passthrough:
            if skip:
                skip = False
                continue
            if a == "--python":
                skip = True
                continue
            if a.startswith("--python="):
                continue
            cleaned.append(a)
        reexec(args.python, cleaned)
    from rbbench import venv

    py = venv.ensure(reinstall=args.reinstall)
    reexec(str(py), passthrough)


def ensure_replaybuf_importable() -> str:
    """Where replaybuf comes from: installed, or the repo's src/ put on sys.path."""
    import importlib.util

    if importlib.util.find_spec("replaybuf") is not None:
        return "installed"
    sys.path.insert(0, str(REPO / "src"))
    return "src/ (not installed)"


def single_threaded_torch() -> str:
    """Run torch single-threaded like the NumPy libraries.

    With its default intra-op pool on a small (shared) machine, one 900 kB
    tensor copy swings between 0.04 and 9 ms whenever the other core is busy,
    which would make the torch-based anchors' figures noise.
    """
    try:
        import torch
    except ImportError:
        return "torch not installed"
    torch.set_num_threads(1)
    return str(torch.get_num_threads())


def _loadavg() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def git_describe() -> str:
    """The repository's commit (and whether the tree has changes), for the report."""
    import subprocess

    try:
        head = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "no commit yet"
    return head + (" (with uncommitted changes)" if dirty else "")


def _write_path_text(
    sections: dict[str, Any],
    targets: Any,
    table: Any,
) -> str:
    """The add path's two tables (the issue's targets, the call against end to end), if run."""
    parts = []
    got = targets(sections)
    if got:
        parts.append(
            "Add-path targets (issue 21), ratios of this run (speed: above 1× replaybuf is "
            "faster; the SB3 adapter rows are time ratios):\n\n" + got
        )
    if any(k in sections for k in ("add_call", "vec_add_call")):
        parts.append(
            "The add call alone (input built beforehand) beside the end-to-end add (input "
            "built in the loop), µs per call; building the input is their difference (sb3's and "
            "cpprb's inputs need nothing built, so theirs shows the noise):\n\n" + table(sections)
        )
    return "\n".join(parts).rstrip()


# Suites that start processes, Ray clusters or files larger than RAM: one script each.
SUITES = {"memmap": "memmap_bench.py", "shared": "shared_bench.py", "ray": "ray_bench.py"}


def run_suite(argv: list[str]) -> None:
    """``run.py SUITE ARGS``: that suite's script, in the benchmark venv (built if needed)."""
    if os.environ.get(INNER_ENV) != "1":
        from rbbench import venv

        reexec(str(venv.ensure(reinstall=False)), argv)
    script = BENCH_DIR / SUITES[argv[0]]
    os.execv(sys.executable, [sys.executable, str(script), *argv[1:]])


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] and argv[0] in SUITES:
        run_suite(argv)
    args = parse_args(argv)
    bootstrap(args, argv)

    origin = ensure_replaybuf_importable()
    from rbbench import report
    from rbbench.harness import TimingConfig
    from rbbench.libs import all_libraries
    from rbbench.suite import PRESENTATION, WORKLOADS
    from rbbench.workloads import QUICK, Context, Params
    from rbbench.write_path import targets_markdown, write_path_markdown

    threads = single_threaded_torch()
    params = QUICK if args.quick else Params()
    if args.scaling:
        params = Params(**{**params.__dict__, "scaling_sizes": (*params.scaling_sizes, 10_000_000)})
    timing = TimingConfig(
        rounds=args.rounds or (3 if args.quick else 7),
        target_s=args.target or (0.03 if args.quick else 0.2),
        warmup_s=0.03 if args.quick else 0.1,
    )
    libs = {k: v for k, v in all_libraries().items() if k in args.libs}

    def log(msg: str) -> None:
        print(msg, flush=True)

    ctx = Context(libs=libs, params=params, timing=timing, log=log)
    selected = [w for w in WORKLOADS if not args.only or w.name in args.only]
    log(f"python {sys.executable}; replaybuf from {origin}")
    log(f"workloads: {', '.join(w.name for w in selected)}; libraries: {', '.join(libs)}")
    load_start = _loadavg()
    started = time.perf_counter()
    sections: dict[str, Any] = {}
    for i, wl in enumerate(selected):
        keep: set[str] = set()
        for later in selected[i:]:
            keep |= later.families
        ctx.drop(keep)
        log(f"== {wl.name}")
        t0 = time.perf_counter()
        for sec in wl.fn(ctx):
            sections[sec.key] = sec
        log(f"   ({time.perf_counter() - t0:.1f} s)")
    ctx.drop(set())
    elapsed = time.perf_counter() - started

    ordered_secs = [sections[k] for k in PRESENTATION if k in sections]
    info = report.machine_info(libs.values())
    info["replaybuf_from"] = origin
    info["torch_threads"] = threads
    info["load"] = f"{load_start} at start, {_loadavg()} at end (1/5/15-min load average)"
    info["repo"] = git_describe()
    settings = {
        "argv": argv,
        "quick": args.quick,
        "rounds": timing.rounds,
        "target_s": timing.target_s,
        "params": {k: v for k, v in params.__dict__.items()},
        "elapsed_s": round(elapsed, 1),
    }
    write_path = _write_path_text(sections, targets_markdown, write_path_markdown)
    md = report.results_markdown(info, ordered_secs, list(libs), settings, write_path)
    partial = args.quick or bool(args.only)
    prefix = (
        Path(args.out) if args.out else BENCH_DIR / ("results-partial" if partial else "results")
    )
    prefix.parent.mkdir(parents=True, exist_ok=True)
    md_path, json_path = prefix.with_suffix(".md"), prefix.with_suffix(".json")
    md_path.write_text(md, encoding="utf-8")
    json_path.write_text(
        json.dumps(report.results_json(info, ordered_secs, settings), indent=2, default=str),
        encoding="utf-8",
    )
    print("\n" + md)
    log(f"wrote {md_path} and {json_path} ({elapsed:.0f} s of measuring)")

    targets = list(args.update_readme)
    if not partial:
        targets.append(str(BENCH_DIR / "README.md"))
    summary = (
        f"Measured {info['date']} on {info['cpu']} ({info['cores']} cores, {info['ram']}), "
        f"{info['python']}, load average {info['load']}; full tables in "
        "`benchmarks/results.md`.\n\n" + report.summary_markdown(ordered_secs, list(libs))
    )
    if write_path:
        summary += "\n\n" + write_path
    for target in targets:
        if os.path.exists(target) and report.inject(target, summary, README_START, README_END):
            log(f"updated the results table in {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
