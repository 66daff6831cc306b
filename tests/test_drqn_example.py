"""examples/drqn_cartpole.py: a tiny run works, the velocities are hidden, and updates set
R2D2 priorities at the sequence starts."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("gymnasium")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "drqn_cartpole.py"


def load_example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("drqn_cartpole", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_tiny_run_prints_progress(capsys: pytest.CaptureFixture[str]) -> None:
    drqn = load_example()
    argv = ["--total-steps", "320", "--learning-starts", "160", "--eval-every", "160"]
    argv += ["--eval-episodes", "1", "--envs", "4", "--batch-size", "4", "--length", "8"]
    argv += ["--burn-in", "3", "--hidden", "8", "--target", "1000"]
    assert drqn.main(argv) == 0
    out = capsys.readouterr().out
    progress = re.findall(r"^step\s+(\d+)\s+eval return\s+([\d.]+)", out, re.M)
    assert [int(s) for s, _ in progress] == [160, 320]
    assert re.search(r"updates [1-9]\d*", out)  # the learner ran after learning_starts
    assert re.search(r"best eval return [\d.]+ after 320 steps", out)


def test_the_agent_sees_no_velocities() -> None:
    drqn = load_example()
    full = np.array([0.1, 2.0, -0.05, -3.0], dtype=np.float32)
    np.testing.assert_allclose(drqn.hide(full), full[[0, 2]] / drqn.SCALE)


def test_update_sets_sequence_priorities_at_the_starts() -> None:
    import torch

    drqn = load_example()
    args = drqn.parse_args(["--envs", "2", "--batch-size", "8", "--length", "6", "--burn-in", "2"])
    torch.manual_seed(0)
    q = drqn.RecurrentQ(4, 2, 8)
    buffer = drqn.PrioritizedVectorReplayBuffer(200, 2, alpha=1.0, beta=0.4)
    actors = drqn.Actors(2, q, buffer, seed=3)
    for _ in range(60):
        actors.step(eps=1.0)
    learner = drqn.Learner(q, buffer, args)
    before = buffer.weight[np.arange(200)].copy()
    loss = learner.update()
    assert np.isfinite(loss) and learner.updates == 1
    changed = np.flatnonzero(buffer.weight[np.arange(200)] != before)
    # Only sequence starts get new priorities (at most one per sampled sequence).
    assert 0 < changed.size <= args.batch_size
