"""examples/apex_cartpole.py: actor processes fill one shared buffer, the learner trains, and
every way out (the end, Ctrl-C, SIGTERM, a dead actor, a dead learner) stops the actors and
leaves /dev/shm clean."""

from __future__ import annotations

import importlib.util
import multiprocessing as mp
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("gymnasium")

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
EXAMPLE = EXAMPLES / "apex_cartpole.py"
TINY = ["--learning-starts", "300", "--eval-episodes", "2", "--eval-envs", "2"]
TINY += ["--envs-per-actor", "2", "--batch-size", "32", "--hidden", "16"]
TINY += ["--samples-per-insert", "8", "--target", "1000"]
LONG = ["--total-steps", "10000000", "--eval-every", "10000000"]  # until stopped
# Bounds on what would otherwise be a hang; a loaded machine takes many times the usual.
HANG = 300.0


def load_example() -> ModuleType:
    sys.path.insert(0, str(EXAMPLES))  # it imports the DQN example's learner
    try:
        spec = importlib.util.spec_from_file_location("apex_cartpole", EXAMPLE)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(EXAMPLES))
    return module


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not reaped, counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


def wait_until(predicate: Callable[[], bool], seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


class Run:
    """The example in a subprocess, with its actor pids and buffer folder read from its header."""

    def __init__(self, *argv: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(EXAMPLE), *argv],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,  # its own process group, as a terminal gives it
        )
        assert self.proc.stdout is not None
        self.lines: list[str] = []
        header = self.read_until("Ape-X on")
        pids = re.search(r"pids ([\d ]+)\)", header)
        folder = re.search(r"shared buffer in (\S+);", header)
        assert pids is not None and folder is not None, header
        self.actors = [int(p) for p in pids.group(1).split()]
        self.folder = folder.group(1)

    def read_until(self, words: str) -> str:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)
            if words in line:
                return line
        assert self.proc.stderr is not None
        raise AssertionError(f"no line with {words!r}: {self.lines}, {self.proc.stderr.read()}")

    def finish(self, timeout: float = HANG) -> tuple[int, str, str]:
        out, err = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, "".join(self.lines) + out, err

    def kill(self) -> None:
        for pid in [self.proc.pid, *self.actors]:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
        self.proc.wait()


@pytest.fixture
def runs() -> Iterator[Callable[..., Run]]:
    started: list[Run] = []

    def start(*argv: str) -> Run:
        started.append(Run(*argv))
        return started[-1]

    yield start
    for run in started:
        run.kill()  # only what a failed test left running


def assert_cleaned_up(run: Run) -> None:
    assert wait_until(lambda: not any(alive(p) for p in run.actors), HANG), run.actors
    assert not os.path.exists(run.folder)


def test_apex_epsilons() -> None:
    apex = load_example()
    eps = apex.actor_epsilons(4, 0.4, 7.0)
    np.testing.assert_allclose(eps, [0.4 ** (1 + 7 * i / 3) for i in range(4)])
    assert eps[0] == 0.4 and eps[-1] == pytest.approx(0.4**8)
    assert apex.actor_epsilons(1, 0.3, 7.0) == [0.3]


def test_shared_weights_reach_another_network_and_a_torn_copy_is_dropped() -> None:
    apex = load_example()
    source, copy = apex.QNet(4, 2, 8), apex.QNet(4, 2, 8)
    weights = apex.SharedWeights(
        mp.get_context("fork"), sum(p.numel() for p in source.parameters())
    )
    weights.publish(source)
    version = weights.fetch(copy, -1)
    assert version == 2
    for a, b in zip(source.parameters(), copy.parameters(), strict=True):
        assert np.array_equal(a.detach().numpy(), b.detach().numpy())
    assert weights.fetch(copy, version) == version  # nothing new
    weights.version.value += 1  # a publish under way: the copy waits for it
    assert weights.fetch(apex.QNet(4, 2, 8), version) == version


def test_tiny_run_trains_and_cleans_up(runs: Callable[..., Run]) -> None:
    run = runs(*TINY, "--total-steps", "1500", "--eval-every", "600")
    rc, out, err = run.finish()
    assert rc == 0, out + err
    assert len(run.actors) == 2 and "Traceback" not in err
    progress = re.findall(r"^step\s+(\d+) .*updates\s+(\d+) .*eval return\s+([\d.]+)", out, re.M)
    assert len(progress) >= 2 and int(progress[-1][1]) > 0, out  # the learner updated
    final = re.search(r"did not reach the target 1000: .* after (\d+) steps, (\d+) updates", out)
    assert final is not None and int(final.group(1)) >= 1500, out
    # The limiter kept about 8 sampled rows of 32 per added row past learning_starts.
    steps, updates = int(final.group(1)), int(final.group(2))
    assert 0.5 < updates * 32 / (8 * (steps - 300)) < 1.5, out
    assert re.search(r"the limiter held the learner back [\d.]+ s, the actors [\d.]+ s", out)
    assert_cleaned_up(run)


def test_ctrl_c_stops_spawned_actors_without_a_limiter(runs: Callable[..., Run]) -> None:
    run = runs(*TINY, *LONG, "--samples-per-insert", "0", "--start-method", "spawn")
    run.read_until("the learner starts")  # spawned actors added what learning_starts asks
    os.killpg(run.proc.pid, signal.SIGINT)  # Ctrl-C at a terminal reaches the whole group
    rc, _, err = run.finish()
    assert rc == 130, err
    assert "interrupted: actors stopped, buffer closed" in err
    assert "Traceback" not in err  # the actors ignore it: the learner stops them in order
    assert_cleaned_up(run)


def test_sigterm_to_the_learner_stops_everything(runs: Callable[..., Run]) -> None:
    run = runs(*TINY, *LONG)
    run.read_until("the learner starts")
    run.proc.send_signal(signal.SIGTERM)
    rc, _, err = run.finish()
    assert rc == 128 + signal.SIGTERM, err
    assert "Traceback" not in err
    assert_cleaned_up(run)


def test_a_dead_actor_ends_the_run_with_its_name(runs: Callable[..., Run]) -> None:
    run = runs(*TINY, *LONG)
    run.read_until("the learner starts")
    os.kill(run.actors[1], signal.SIGKILL)
    rc, _, err = run.finish()
    assert rc == 1
    assert re.search(rf"apex-actor-1 \(pid {run.actors[1]}\) exited with code -9", err), err
    assert_cleaned_up(run)


def test_actors_of_a_killed_learner_exit_and_the_last_removes_the_buffer(
    runs: Callable[..., Run],
) -> None:
    run = runs(*TINY, *LONG)
    run.read_until("the learner starts")
    run.proc.kill()  # no clean-up of its own: the actors notice and close their handles
    run.proc.wait()
    assert_cleaned_up(run)
