"""examples/apex_ray.py: a tiny run on a local Ray cluster trains, evaluates and cleans up."""

from __future__ import annotations

import importlib.util
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("gymnasium")
ray = pytest.importorskip("ray")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "apex_ray.py"


@pytest.fixture
def apex() -> Iterator[ModuleType]:
    """The example as a module (registered, so Ray can pickle its actor class by value)."""
    spec = importlib.util.spec_from_file_location("apex_ray", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["apex_ray"] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        del sys.modules["apex_ray"]


def test_apex_epsilons_follow_the_paper(apex: ModuleType) -> None:
    eps = apex.apex_epsilons(8)
    np.testing.assert_allclose(eps[[0, -1]], [0.4, 0.4**8])
    assert (np.diff(eps) < 0).all()


def test_tiny_run_on_a_local_cluster(apex: ModuleType, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--total-steps", "480", "--learning-starts", "160", "--eval-every", "240"]
    argv += ["--eval-episodes", "1", "--actors", "1", "--envs-per-actor", "2"]
    argv += ["--steps-per-call", "16", "--batch-size", "16", "--hidden", "8", "--target", "1000"]
    assert apex.main(argv) == 0
    assert not ray.is_initialized()  # main started the cluster, so it shut it down
    out = capsys.readouterr().out
    progress = re.findall(r"^step\s+(\d+) .*updates\s+(\d+) .*eval return\s+([\d.]+)", out, re.M)
    assert [int(s) >= 240 for s, _, _ in progress] == [True, True]
    assert int(progress[-1][1]) > 0  # the learner sampled and updated after learning_starts
    final = re.search(r"did not reach the target 1000: .* (\d+) transitions in 2 shards", out)
    assert final is not None and int(final.group(1)) >= 480
