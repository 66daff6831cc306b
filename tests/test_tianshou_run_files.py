"""Files Tianshou 2.0.1 saves after real training load into replaybuf, and training goes on.

Each file comes from a short run of Tianshou's own DQN (double Q, n-step returns),
``Collector`` and ``OffPolicyTrainer`` on CartPole in this test run, saved with
Tianshou's ``save_hdf5``: a prioritized vector buffer (the DQN's float32 TD errors make
``_max_prio``/``_min_prio`` ``np.float32``, which ``save_hdf5`` pickles), a prioritized
buffer of one env with float32 rewards (its ``_ep_return`` is pickled too), a vector
buffer, and an Atari-style frame-stacked one (``stack_num=4``, last frames only, no
``obs_next``). Every buffer wraps around. Loaded, each holds what the reference holds;
then adds, samples and priority updates go as the reference's do, and Tianshou's
training goes on with the loaded buffer.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("tianshou", reason="needs the reference: pip install -e '.[tianshou]'")

import tianshou.data as ts

from _tianshou_dqn import Run
from _tianshou_files import describe, maker
from replaybuf import Batch, ComposedReplayBuffer
from replaybuf import tianshou as rts

# kind -> (Run.make arguments, the reference buffer, the replaybuf.tianshou face)
RUNS: dict[str, tuple[dict[str, Any], Callable[[], Any], str]] = {
    "prioritized_vector": (
        {"n_step": 3},
        lambda: ts.PrioritizedVectorReplayBuffer(240, 4, alpha=0.6, beta=0.4),
        "PrioritizedVectorReplayBuffer",
    ),
    "prioritized_f32": (
        {"envs": 1, "n_step": 1, "f32_rewards": True},
        lambda: ts.PrioritizedReplayBuffer(200, alpha=0.7, beta=0.5),
        "PrioritizedReplayBuffer",
    ),
    "vector": ({"n_step": 3}, lambda: ts.VectorReplayBuffer(240, 4), "VectorReplayBuffer"),
    "frames": (
        {"frames": 4},
        lambda: ts.VectorReplayBuffer(
            240, 4, stack_num=4, ignore_obs_next=True, save_only_last_obs=True
        ),
        "VectorReplayBuffer",
    ),
}
STEPS, WARMUP = 296, 64  # 360 transitions: every lane wraps around
# Tianshou computes priorities (|td| + eps) ** alpha and their running maximum in
# float32 when the TD errors are float32; replaybuf in float64.
F32 = 2e-6


class RunFile:
    """A finished run: its ``Run`` (the trained DQN), the reference buffer and its file."""

    def __init__(self, run: Run, ref: Any, path: Path) -> None:
        self.run, self.ref, self.path = run, ref, path

    def reference(self) -> Any:
        return copy.deepcopy(self.ref)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, RunFile]:
    folder = tmp_path_factory.mktemp("runs")
    out = {}
    for seed, (kind, (options, make_buffer, _)) in enumerate(sorted(RUNS.items())):
        run = Run.make(seed, **options)
        ref = run.train(make_buffer(), STEPS, warmup=WARMUP)
        while any(lane._ep_len == 0 for lane in _lanes(ref)):  # every lane mid-episode
            run.collector.collect(n_step=len(_lanes(ref)))
        path = folder / f"{kind}.h5"
        ref.save_hdf5(str(path))
        out[kind] = RunFile(run, ref, path)
    return out


def _lanes(buf: Any) -> list[Any]:
    return list(buf.buffers) if hasattr(buf, "buffers") else [buf]


def test_the_runs_leave_what_save_hdf5_pickles(runs: dict[str, RunFile]) -> None:
    # Not a check of replaybuf: that the runs make the files this module is about.
    for kind in ("prioritized_vector", "prioritized_f32"):
        ref = runs[kind].ref
        assert type(ref._max_prio) is np.float32 and type(ref._min_prio) is np.float32
    assert type(runs["prioritized_f32"].ref._ep_return) is np.float32
    for run in runs.values():
        assert all(lane._size == lane.maxsize for lane in _lanes(run.ref))  # wrapped
        assert all(lane._ep_len > 0 for lane in _lanes(run.ref))  # running episodes


@pytest.mark.parametrize("kind", sorted(RUNS))
def test_file_of_a_real_run_loads_with_its_whole_state(runs: dict[str, RunFile], kind: str) -> None:
    ref = runs[kind].ref
    buf = ComposedReplayBuffer.load_hdf5(str(runs[kind].path))
    assert type(buf).__name__ == RUNS[kind][2]
    # Columns, pointers, running episodes, generators, priorities: copied, so exact.
    assert describe(buf) == maker.describe(ref)
    assert buf.stack_num == ref.stack_num
    np.testing.assert_array_equal(buf.sample_indices(0), ref.sample_indices(0))


def _step(ref: Any, t: int, rng: np.random.RandomState) -> dict[str, Any]:
    """One step of every lane, shaped as the run's (frame stacks included)."""
    n = len(_lanes(ref)) if hasattr(ref, "buffers") else 1
    frames = ref.stack_num if ref._save_only_last_obs else 0
    obs_shape = (n, frames, 4) if frames else (n, 4)
    # the env's rewards: the buffer's column is float64 either way, its running returns not
    rew_dtype = type(_lanes(ref)[0]._ep_return)
    step = {
        "obs": rng.rand(*obs_shape).astype(np.float32),
        "act": rng.randint(0, 2, n),
        "rew": rng.rand(n).astype(rew_dtype),
        "terminated": rng.rand(n) < 0.15,
        "truncated": np.zeros(n, dtype=bool),
        "info": {"env_id": np.arange(n)},
        "policy": {},
    }
    if ref._save_obs_next:
        step["obs_next"] = rng.rand(*obs_shape).astype(np.float32)
    if not hasattr(ref, "buffers"):
        step = {k: v[0] if isinstance(v, np.ndarray) else v for k, v in step.items()}
        step["info"] = {"env_id": 0}
    return step


@pytest.mark.parametrize("kind", sorted(RUNS))
def test_loaded_run_goes_on_as_the_reference_does(runs: dict[str, RunFile], kind: str) -> None:
    ref = runs[kind].reference()
    buf = ComposedReplayBuffer.load_hdf5(str(runs[kind].path))
    prioritized = hasattr(ref, "weight")
    many = hasattr(ref, "buffers")
    rng = np.random.RandomState(11)
    # float32 running returns add in float32 in the reference, in float64 here
    rtol = F32 if type(_lanes(ref)[0]._ep_return) is np.float32 else 1e-12
    for t in range(40):  # through episode ends and wrap-arounds
        step = _step(ref, t, rng)
        if many:
            ids = np.arange(len(ref.buffers))
            got, want = buf.add(Batch(step), buffer_ids=ids), ref.add(ts.Batch(step), ids)
        else:
            got, want = buf.add(Batch(step)), ref.add(ts.Batch(step))
        np.testing.assert_array_equal(got[0], want[0])  # slots
        np.testing.assert_allclose(got[1], want[1], rtol=rtol)  # returns of ended episodes
        np.testing.assert_array_equal(got[2], want[2])  # their lengths
        np.testing.assert_array_equal(got[3], want[3])  # their starts
        if prioritized:
            index = buf.sample_indices(16)
            td = rng.standard_normal(16).astype(np.float32)  # what Tianshou's DQN passes
            buf.update_weight(index, td)
            ref.update_weight(index, td)
        else:  # uniform draws come from the loaded generators: the reference's own
            np.testing.assert_array_equal(buf.sample_indices(16), ref.sample_indices(16))
    stored = ref.sample_indices(0)
    np.testing.assert_array_equal(np.sort(buf.sample_indices(0)), np.sort(stored))
    for key in ("obs", "act", "rew", "terminated", "done"):  # stacked frames included
        np.testing.assert_array_equal(buf[stored][key], ref[stored][key], err_msg=key)
    np.testing.assert_array_equal(buf[stored].obs_next, ref[stored].obs_next)
    np.testing.assert_array_equal(buf.prev(stored), ref.prev(stored))
    np.testing.assert_array_equal(buf.next(stored), ref.next(stored))
    if prioritized:
        np.testing.assert_allclose(buf.weight[stored], ref.weight[stored], rtol=F32)
        sampler = buf.state_dict()["sampler"]
        np.testing.assert_allclose(sampler["max_prio"], ref._max_prio, rtol=F32)
        np.testing.assert_allclose(sampler["min_prio"], ref._min_prio, rtol=F32)
        batch, index = buf.sample(64)  # importance weights as the reference computes them
        np.testing.assert_allclose(batch.weight, ref[index].weight, rtol=1e-5)


@pytest.mark.parametrize("kind", sorted(RUNS))
def test_tianshou_training_goes_on_with_the_loaded_buffer(
    runs: dict[str, RunFile], kind: str, tmp_path: Path
) -> None:
    face = getattr(rts, RUNS[kind][2])
    buf = face.load_hdf5(str(runs[kind].path))
    assert type(buf) is face
    before = buf.state_dict()
    run = runs[kind].run
    run.train(buf, 48)  # Tianshou's Collector and DQN, on the loaded buffer
    after = buf.state_dict()
    lanes, caps = len(before["lanes"]["capacity"]), before["lanes"]["capacity"]
    added = run.collector.collect_step  # the env steps the trainer collected
    assert added >= 48 and added % lanes == 0
    # each lane's cursor moved on by its share, wrapping around
    np.testing.assert_array_equal(
        after["lanes"]["cursor"], (before["lanes"]["cursor"] + added // lanes) % caps
    )
    assert len(buf) == buf.maxsize
    if hasattr(runs[kind].ref, "weight"):  # the DQN's updates landed in the priorities
        prio, old = after["sampler"]["priorities"], before["sampler"]["priorities"]
        assert np.isfinite(prio).all() and (prio > 0).all()
        assert (prio != old).sum() > 48  # new slots, and sampled ones updated
        assert after["sampler"]["max_prio"] >= before["sampler"]["max_prio"]
    buf.save_hdf5(str(tmp_path / "again.h5"))  # saved as a replaybuf file, it loads back
    again = face.load_hdf5(str(tmp_path / "again.h5"))
    np.testing.assert_array_equal(again.sample_indices(0), buf.sample_indices(0))
