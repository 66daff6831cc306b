"""Create ``benchmarks/.venv`` and install replaybuf and the anchors into it.

Order matters: ``torch==2.13.0`` is installed first and on its own, then
everything else with ``constraints.txt`` (which pins that torch), so no anchor
can pull a different (multi-GB CUDA) torch. What was installed is stamped in
``.venv/bench-stamp.json`` so later runs skip the installs.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent.parent
REPO = BENCH_DIR.parent
VENV = BENCH_DIR / ".venv"
REQUIREMENTS = BENCH_DIR / "requirements.txt"
CONSTRAINTS = BENCH_DIR / "constraints.txt"
STAMP = VENV / "bench-stamp.json"
TORCH_PIN = "torch==2.13.0"


def venv_python() -> Path:
    """The benchmark venv's interpreter."""
    return VENV / "bin" / "python"


def _requirements() -> list[str]:
    lines = REQUIREMENTS.read_text(encoding="utf-8").splitlines()
    return [ln.split("#", 1)[0].strip() for ln in lines if ln.split("#", 1)[0].strip()]


def _digest() -> str:
    h = hashlib.sha256()
    for p in (REQUIREMENTS, CONSTRAINTS):
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _pip(py: Path, *args: str) -> bool:
    cmd = [str(py), "-m", "pip", "install", "-q", "--progress-bar", "off", *args]
    print("+ " + " ".join(cmd[1:]), flush=True)
    return subprocess.call(cmd) == 0


def ensure(reinstall: bool = False) -> Path:
    """Make sure the venv exists with everything installed; return its python."""
    py = venv_python()
    if not py.exists():
        print(f"creating {VENV} with {sys.executable}", flush=True)
        subprocess.check_call([sys.executable, "-m", "venv", str(VENV)])
    state: dict[str, object] = {}
    if STAMP.exists() and not reinstall:
        try:
            state = json.loads(STAMP.read_text(encoding="utf-8"))
        except ValueError:
            state = {}

    digest = _digest()
    if state.get("anchors") != digest:
        if not _pip(py, TORCH_PIN):
            raise SystemExit(f"could not install {TORCH_PIN} into {VENV}")
        reqs = _requirements()
        failed: list[str] = []
        if not _pip(py, "-c", str(CONSTRAINTS), *reqs):
            # one at a time, so one anchor that cannot be installed does not block the rest
            failed = [r for r in reqs if not _pip(py, "-c", str(CONSTRAINTS), r)]
        if failed:
            print(f"WARNING: could not install {failed}; their cells will read 'error'", flush=True)
        state["anchors"] = digest if not failed else None
        state["failed"] = failed
        state["replaybuf"] = False  # reinstall ours against the fresh environment

    if not state.get("replaybuf"):
        ok = _pip(py, "-c", str(CONSTRAINTS), "-e", str(REPO))
        if not ok:
            print(
                "WARNING: `pip install -e .` failed; replaybuf will be imported from src/ "
                "if its dependencies are present, else its cells read 'error'",
                flush=True,
            )
        state["replaybuf"] = ok

    STAMP.write_text(json.dumps(state, indent=2), encoding="utf-8")
    return py
