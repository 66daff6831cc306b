"""examples/dqn_cartpole.py: a tiny run works, and its n-step targets are right."""

from __future__ import annotations

import argparse
import importlib.util
import re
import subprocess
import sys
import threading
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("gymnasium")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "dqn_cartpole.py"


def load_example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("dqn_cartpole", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_tiny_run_prints_progress() -> None:
    proc = subprocess.run(
        [
            sys.executable,
            str(EXAMPLE),
            "--total-steps",
            "400",
            "--learning-starts",
            "100",
            "--eval-every",
            "200",
            "--eval-episodes",
            "2",
            "--eval-envs",
            "2",
            "--envs",
            "2",
            "--batch-size",
            "32",
            "--updates",
            "2",
            "--collect-steps",
            "8",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    progress = re.findall(r"^step\s+(\d+) .*eval return\s+([\d.]+)", proc.stdout, re.M)
    assert len(progress) == 2, proc.stdout
    assert [int(s) for s, _ in progress] == sorted(int(s) for s, _ in progress)
    assert re.search(r"target 475: eval return [\d.]+ after \d+ steps", proc.stdout)
    assert "Traceback" not in proc.stderr


def test_learner_update_uses_the_buffers_n_step_targets() -> None:
    dqn = load_example()
    from replaybuf import PrioritizedVectorReplayBuffer

    args = dqn.parse_args(["--n-step", "3", "--gamma", "0.5", "--envs", "2", "--batch-size", "6"])
    buf = PrioritizedVectorReplayBuffer(20, 2, alpha=0.6, beta=0.4)
    # Lane 0: rewards 1, 2, 4 (terminated), 8, 16 (under way); lane 1: 1, 1 (truncated).
    for t, (lane, rew, term, trunc) in enumerate(
        [
            (0, 1.0, False, False),
            (0, 2.0, False, False),
            (0, 4.0, True, False),
            (0, 8.0, False, False),
            (0, 16.0, False, False),
            (1, 1.0, False, False),
            (1, 1.0, False, True),
        ]
    ):
        buf.add(
            {
                "obs": np.full((1, 4), t, np.float32),
                "act": np.array([0]),
                "rew": np.array([rew]),
                "terminated": np.array([term]),
                "truncated": np.array([trunc]),
                "obs_next": np.full((1, 4), t + 0.5, np.float32),
            },
            buffer_ids=[lane],
        )
    batch, idx = buf.sample_nstep(0, args.n_step, args.gamma)
    assert idx.tolist() == [0, 1, 2, 3, 4, 10, 11]
    np.testing.assert_allclose(batch.returns, [1 + 1 + 1, 2 + 2, 4, 8 + 8, 16, 1 + 0.5, 1])
    # Bootstrap discounts: none after a termination, gamma**k otherwise (truncation included).
    np.testing.assert_allclose(batch.bootstrap_discount, [0, 0, 0, 0.25, 0.5, 0.25, 0.5])
    np.testing.assert_array_equal(batch.obs_next[:, 0], [2.5, 2.5, 2.5, 4.5, 4.5, 6.5, 6.5])
    learner = dqn.Learner(dqn.QNet(4, 2, 8), buf, args)
    try:
        loss = learner.update()
    finally:
        learner.close()
    assert np.isfinite(loss) and learner.updates == 1


def test_the_learner_trains_from_prefetch_on_the_plain_calls_batches() -> None:
    import torch

    from replaybuf import PrioritizedVectorReplayBuffer

    dqn = load_example()

    def run(depth: int) -> tuple[list[list[int]], int]:
        args = dqn.parse_args(["--envs", "2", "--batch-size", "8", "--prefetch", str(depth)])
        buf = PrioritizedVectorReplayBuffer(40, 2, alpha=0.6, beta=0.4, random_seed=5)
        rng = np.random.default_rng(0)
        for _ in range(30):
            buf.add(
                {
                    "obs": rng.random((2, 4), dtype=np.float32),
                    "act": rng.integers(0, 2, 2),
                    "rew": np.ones(2),
                    "terminated": rng.random(2) < 0.1,
                    "truncated": np.zeros(2, dtype=bool),
                    "obs_next": rng.random((2, 4), dtype=np.float32),
                },
                buffer_ids=[0, 1],
            )
        torch.manual_seed(0)
        learner = dqn.Learner(dqn.QNet(4, 2, 8), buf, args)
        drawn = []
        try:
            for _ in range(depth + 1):
                _, idx = learner.sample()
                drawn.append(idx.tolist())
                buf.update_weight(idx, np.full(8, 2.0))
            threads = [t for t in threading.enumerate() if t.name.startswith("replaybuf-")]
        finally:
            learner.close()
        for thread in threads:
            thread.join(60.0)
            assert not thread.is_alive()
        return drawn, len(threads)

    plain, none = run(0)
    prefetched, one = run(2)
    # Updates reach a prefetcher's draws depth + 1 batches on: its first depth + 1
    # batches are drawn before any update, as a plain loop's first batch is.
    assert prefetched[0] == plain[0] and (none, one) == (0, 1)
    with pytest.raises(SystemExit):
        dqn.parse_args(["--prefetch", "-1"])


def test_policy_explores_only_through_exploration_noise() -> None:
    dqn = load_example()
    policy = dqn.DQNPolicy(dqn.QNet(4, 2, 8), 2, seed=0)
    obs = np.zeros((64, 4), np.float32)
    greedy = policy(obs, {})
    assert (greedy == greedy[0]).all()  # one observation, one greedy action
    policy.eps = 1.0
    noisy = policy.exploration_noise(greedy, obs)
    assert set(noisy.tolist()) == {0, 1}
    policy.eps = 0.0
    np.testing.assert_array_equal(policy.exploration_noise(greedy, obs), greedy)


def test_arguments() -> None:
    dqn = load_example()
    args = dqn.parse_args([])
    assert isinstance(args, argparse.Namespace)
    assert args.target == 475 and args.eval_episodes >= 10
