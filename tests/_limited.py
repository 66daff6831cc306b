"""Run Python code in a child process with an address-space limit and a time limit.

For the tests whose failure could crash the interpreter, hang it or take more
memory than a test may: the child dies, the test does not. ``RESULT`` lines
the child prints (``print("RESULT", json.dumps(...))``) come back parsed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SRC = Path(__file__).resolve().parents[1] / "src"
_PRELUDE = """\
import resource, sys
resource.setrlimit(resource.RLIMIT_AS, ({mem}, resource.getrlimit(resource.RLIMIT_AS)[1]))
sys.path.insert(0, {src!r})
"""


@dataclass
class Child:
    """How a child run ended: its exit status (negative: the signal), output and results."""

    returncode: int
    stdout: str
    stderr: str
    results: list[Any]


def run_limited(code: str, *args: str, mem: int = 3 << 30, timeout: float = 120) -> Child:
    """Run ``code`` (dedented) with ``sys.argv[1:] == args`` under ``mem`` bytes of
    address space; ``subprocess.TimeoutExpired`` if it runs past ``timeout`` seconds."""
    script = _PRELUDE.format(mem=int(mem), src=str(SRC)) + textwrap.dedent(code)
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    env.pop("PYTHONSTARTUP", None)
    done = subprocess.run(
        [sys.executable, "-c", script, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        check=False,
    )
    results = [
        json.loads(line[len("RESULT ") :])
        for line in done.stdout.splitlines()
        if line.startswith("RESULT ")
    ]
    return Child(done.returncode, done.stdout, done.stderr, results)
