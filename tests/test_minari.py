"""Minari datasets in and out of buffers (``replaybuf.from_minari`` / ``replaybuf.to_minari``).

Datasets are recorded here with Minari's own ``DataCollector`` into a
temporary ``MINARI_DATASETS_PATH``; nothing is downloaded.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import replaybuf
from replaybuf import (
    Batch,
    CachedReplayBuffer,
    PrioritizedReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)

minari = pytest.importorskip("minari", reason="the minari extra is not installed")
gym = pytest.importorskip("gymnasium")
pytest.importorskip("jax", reason="Minari's DataCollector needs jax (minari[create])")

# Minari's reminders about metadata a test dataset does not need.
pytestmark = [
    pytest.mark.filterwarnings("ignore:`eval_env` is set to None:UserWarning"),
    pytest.mark.filterwarnings("ignore:env_spec is None:UserWarning"),
]

_META = {
    "algorithm_name": "random",
    "author": "replaybuf tests",
    "author_email": "tests@example.org",
    "code_permalink": "https://example.org",
    "description": "recorded by tests/test_minari.py",
}


class GoalWalk(gym.Env):
    """A small goal-conditioned env: dict observations, infos of two kinds, random ends."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Dict(
            {
                "observation": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
                "desired_goal": gym.spaces.Box(-1.0, 1.0, (2,), np.float32),
            }
        )
        self.action_space = gym.spaces.Discrete(4)
        self._t = 0

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": self.np_random.normal(size=3).astype(np.float32),
            "desired_goal": self.np_random.uniform(-1, 1, size=2).astype(np.float32),
        }

    def _info(self) -> dict[str, Any]:
        return {"t": np.int64(self._t), "dist": np.float64(self.np_random.uniform())}

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        super().reset(seed=seed)
        self._t = 0
        return self._obs(), self._info()

    def step(self, action: Any) -> Any:
        self._t += 1
        terminated = bool(self.np_random.uniform() < 0.15)
        reward = float(action) - 1.5
        return self._obs(), reward, terminated, False, self._info()


def _record(dataset_id: str, env: Any, steps: int, cut_at: int | None = None) -> Any:
    """Step ``env`` under a DataCollector; reset mid-episode at step ``cut_at``."""
    collector = minari.DataCollector(env, record_infos=True)
    collector.reset(seed=3)
    collector.action_space.seed(5)
    for t in range(steps):
        _, _, term, trunc, _ = collector.step(collector.action_space.sample())
        if term or trunc or t == cut_at:
            collector.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        dataset = collector.create_dataset(dataset_id, **_META)
    collector.close()
    return dataset


@pytest.fixture(scope="module")
def minari_home(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    home = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(home))
        # The goal walk ends at random and after 7 steps; step 40 resets mid-episode,
        # which the collector records as a truncation; the last episode is cut short.
        _record("walk/random-v0", gym.wrappers.TimeLimit(GoalWalk(), 7), 150, cut_at=40)
        _record("cartpole/random-v0", gym.make("CartPole-v1", max_episode_steps=25), 120)
        yield home


def _episodes(dataset_id: str) -> list[Any]:
    return list(minari.load_dataset(dataset_id).iterate_episodes())


def _leaf_equal(got: Any, want: Any) -> bool:
    if isinstance(want, dict):
        return isinstance(got, Batch) and all(_leaf_equal(got[k], want[k]) for k in want)
    return np.array_equal(np.asarray(got), np.asarray(want))


def _rows(tree: Any, index: Any) -> Any:
    if isinstance(tree, dict):
        return {k: _rows(v, index) for k, v in tree.items()}
    return np.asarray(tree)[index]


def _episode_slots(buf: Any) -> list[np.ndarray]:
    """Slots of each stored episode, lane by lane, oldest first."""
    order = buf.stored_indices()
    edges = buf.subbuffer_edges
    out = []
    for lane in range(buf.buffer_num):
        slots = order[(order >= edges[lane]) & (order < edges[lane + 1])]
        ends = np.flatnonzero(buf.done[slots])
        starts = np.concatenate(([0], ends + 1))[: ends.size]
        out += [slots[a : b + 1] for a, b in zip(starts, ends, strict=True)]
    return out


def _check_episode(buf: Any, slots: np.ndarray, ep: Any, obs_next: bool = True) -> None:
    batch = buf[slots]
    n = len(ep)
    assert slots.size == n
    assert _leaf_equal(batch.obs, _rows(ep.observations, slice(0, n)))
    if obs_next:
        assert _leaf_equal(batch.obs_next, _rows(ep.observations, slice(1, n + 1)))
    assert np.array_equal(batch.act, ep.actions)
    assert np.array_equal(batch.rew, ep.rewards)
    assert np.array_equal(batch.terminated, ep.terminations)
    assert np.array_equal(batch.truncated, ep.truncations)
    # A step's info is the one that step returned: rows 1.. of Minari's T + 1.
    assert _leaf_equal(batch.info, _rows(ep.infos, slice(1, n + 1)))


def test_every_transition_is_the_datasets(minari_home: Path) -> None:
    episodes = _episodes("walk/random-v0")
    truncated = [bool(ep.truncations[-1]) for ep in episodes]
    assert any(truncated) and not all(truncated)  # the data has both kinds of ends
    buf = replaybuf.from_minari("walk/random-v0")
    assert type(buf) is ReplayBuffer
    assert len(buf) == buf.maxsize == sum(len(ep) for ep in episodes)
    got = _episode_slots(buf)
    assert len(got) == len(episodes)
    for slots, ep in zip(got, episodes, strict=True):
        _check_episode(buf, slots, ep)
    # Episodes are whole: navigation stops at their edges.
    first, last = got[1][0], got[1][-1]
    assert buf.prev(first) == first and buf.next(last) == last
    # Running statistics start afresh: the next add begins an episode at the cursor.
    step = buf[0]
    _, ep_rew, ep_len, ep_start = buf.add(
        Batch(obs=step.obs, act=1, rew=2.0, terminated=True, truncated=False, info=step.info)
    )
    assert (ep_rew.tolist(), ep_len.tolist(), ep_start.tolist()) == ([2.0], [1], [0])


def test_matches_adding_the_steps_one_by_one(minari_home: Path) -> None:
    # A capacity smaller than the data keeps the newest steps, as add does.
    episodes = _episodes("cartpole/random-v0")
    loaded = replaybuf.from_minari("cartpole/random-v0", size=50, stack_num=2)
    added = ReplayBuffer(50, stack_num=2)
    for ep in episodes:
        for t in range(len(ep)):
            added.add(
                Batch(
                    obs=ep.observations[t], act=ep.actions[t], rew=ep.rewards[t],
                    terminated=ep.terminations[t], truncated=ep.truncations[t],
                    obs_next=ep.observations[t + 1],
                )
            )  # fmt: skip
    want, got = added.state_dict(), loaded.state_dict()
    for key in ("cursor", "lengths", "last", "ep_len", "ep_start", "ep_return"):
        assert np.array_equal(got["lanes"][key], want["lanes"][key]), key
    for key in ("obs", "obs_next", "act", "rew", "terminated", "truncated", "done"):
        assert np.array_equal(got["data"][key], want["data"][key]), key
    indices = np.arange(50)
    assert np.array_equal(loaded[indices].obs, added[indices].obs)  # stacked frames


def test_ignore_obs_next_stores_each_observation_once(minari_home: Path) -> None:
    episodes = _episodes("walk/random-v0")
    buf = replaybuf.from_minari("walk/random-v0", PrioritizedReplayBuffer, alpha=0.6, beta=0.4,
                                ignore_obs_next=True)  # fmt: skip
    assert not any(path.startswith("obs_next") for path, _ in buf.columns())
    obs_bytes = sum(col.nbytes for path, col in buf.columns() if path.startswith("obs/"))
    assert obs_bytes == sum(len(ep) for ep in episodes) * (3 + 2) * 4
    for slots, ep in zip(_episode_slots(buf), episodes, strict=True):
        _check_episode(buf, slots, ep, obs_next=False)
        n = len(ep)
        # obs_next is the next step's obs; at the episode's end, its own obs.
        rebuilt = buf[slots].obs_next
        assert _leaf_equal(rebuilt[: n - 1], _rows(ep.observations, slice(1, n)))
        assert _leaf_equal(rebuilt[n - 1 :], _rows(ep.observations, slice(n - 1, n)))
    # Every loaded step has the initial priority, and sampling works as after adds.
    batch, indices = buf.sample(64)
    assert np.allclose(batch.weight, 1.0)
    buf.update_weight(indices, np.full(64, 3.0))
    assert buf.weight[indices].min() > 1.0


def test_lanes_take_whole_episodes(minari_home: Path) -> None:
    episodes = _episodes("walk/random-v0")
    buf = replaybuf.from_minari("walk/random-v0", VectorReplayBuffer, buffer_num=3)
    lengths = [len(ep) for ep in episodes]
    # Each episode went to the lane with the fewest steps so far; none was overwritten.
    load, lane_of = [0, 0, 0], []
    for n in lengths:
        lane_of.append(int(np.argmin(load)))
        load[lane_of[-1]] += n
    assert buf.maxsize == 3 * max(load) and len(buf) == sum(lengths)
    slots = _episode_slots(buf)
    by_lane = [k for lane in range(3) for k, j in enumerate(lane_of) if j == lane]
    for k, ep_slots in zip(by_lane, slots, strict=True):
        lane = np.searchsorted(buf.subbuffer_edges, ep_slots, side="right") - 1
        assert set(lane.tolist()) == {lane_of[k]}
        _check_episode(buf, ep_slots, episodes[k])


def test_cached_buffer_gets_episodes_in_its_main_lane(minari_home: Path) -> None:
    episodes = _episodes("cartpole/random-v0")
    buf = replaybuf.from_minari(
        "cartpole/random-v0", CachedReplayBuffer, main_buffer=ReplayBuffer(500),
        cached_buffer_num=2, max_episode_length=30,
    )  # fmt: skip
    assert len(buf.main_buffer) == len(buf) == sum(len(ep) for ep in episodes)
    for slots, ep in zip(_episode_slots(buf), episodes, strict=True):
        assert slots.max() < 500
        _check_episode(buf, slots, ep)


def test_round_trip_through_minari(minari_home: Path) -> None:
    original = _episodes("walk/random-v0")
    buf = replaybuf.from_minari("walk/random-v0")
    dataset = replaybuf.to_minari(buf, "walk/roundtrip-v0", **_META)
    assert isinstance(dataset, minari.MinariDataset)
    loaded = minari.load_dataset("walk/roundtrip-v0")  # Minari reads what was written
    assert loaded.observation_space["observation"].shape == (3,)
    assert loaded.action_space == gym.spaces.Discrete(4)
    assert loaded.total_steps == len(buf)
    back = list(loaded.iterate_episodes())
    assert len(back) == len(original)
    for a, b in zip(original, back, strict=True):
        assert _leaf_equal(Batch(b.observations), a.observations)
        for key in ("actions", "rewards", "terminations", "truncations"):
            assert np.array_equal(getattr(a, key), getattr(b, key)), key
        # The buffer keeps no reset info: its row is written as zeros.
        for key in ("t", "dist"):
            assert np.array_equal(b.infos[key][1:], a.infos[key][1:])
            assert b.infos[key][0] == 0
    again = replaybuf.from_minari(loaded)
    assert np.array_equal(again.obs.observation, buf.obs.observation)
    assert np.array_equal(again.info.dist, buf.info.dist)


def test_to_minari_writes_only_complete_episodes(minari_home: Path) -> None:
    buf = VectorReplayBuffer(16, 2)
    rng = np.random.default_rng(0)
    for t in range(20):
        # Lane 0 gets every step (8 slots: it overwrites); lane 1 only the first 6.
        lanes = np.array([0, 1] if t < 6 else [0])
        buf.add(
            Batch(obs=rng.normal(size=(lanes.size, 2)), act=np.full(lanes.size, t),
                  rew=np.ones(lanes.size),
                  terminated=np.array([t in (3, 9, 12, 14), t == 4][: lanes.size]),
                  truncated=np.array([t == 17, False][: lanes.size])),
            buffer_ids=lanes,
        )  # fmt: skip
    # Lane 0 holds steps 12..19: 12 ends a cut episode, 13-14 is whole, 15-17 is
    # whole (truncated), 18-19 runs on. Lane 1 holds steps 0..5: 0-4 is whole.
    dataset = replaybuf.to_minari(buf, "toy/complete-v0", **_META)
    back = list(dataset.iterate_episodes())
    assert [ep.actions.tolist() for ep in back] == [[13, 14], [15, 16, 17], [0, 1, 2, 3, 4]]
    assert [ep.truncations[-1] for ep in back] == [False, True, False]
    assert back[0].observations.shape == (3, 2)
    # Without obs_next the last observation is the last step's obs.
    assert np.array_equal(back[0].observations[-1], back[0].observations[-2])
    assert dataset.action_space == gym.spaces.Discrete(18)


def test_bad_input_is_refused(minari_home: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no/such-v0"):
        replaybuf.from_minari("no/such-v0")
    with pytest.raises(TypeError, match="MinariDataset or a dataset id"):
        replaybuf.from_minari(42)
    with pytest.raises(TypeError, match="buffer class"):
        replaybuf.from_minari("walk/random-v0", dict)
    with pytest.raises(ValueError, match="no complete episode"):
        replaybuf.to_minari(ReplayBuffer(4), "toy/empty-v0")
    buf = replaybuf.from_minari("cartpole/random-v0")
    with pytest.raises(ValueError, match="already exists"):
        replaybuf.to_minari(buf, "cartpole/random-v0")
    assert minari.load_dataset("cartpole/random-v0").total_steps == len(buf)  # untouched
    with pytest.raises(ValueError, match="does not hold"):
        replaybuf.to_minari(buf, "toy/wrong-v0", observation_space=gym.spaces.Discrete(2))
    assert not os.path.exists(minari_home / "toy" / "wrong-v0")  # nothing left behind


def test_import_replaybuf_does_not_import_minari() -> None:
    code = (
        "import sys, replaybuf\n"
        "f = replaybuf.from_minari, replaybuf.to_minari\n"
        "assert 'minari' not in sys.modules and 'gymnasium' not in sys.modules\n"
    )
    src = str(Path(replaybuf.__file__).parent.parent)
    env = dict(os.environ, PYTHONPATH=src)
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


# -- malformed datasets --------------------------------------------------------------------------


def _broken(home: Path, name: str, edit: Any, source: str = "cartpole/random-v0") -> str:
    """A copy of ``source`` as ``cartpole/<name>-v0``, its HDF5 file changed by ``edit(f)``."""
    import h5py

    dataset_id = f"cartpole/{name}-v0"
    target = home / dataset_id
    if target.exists():
        import shutil

        shutil.rmtree(target)
    import shutil

    shutil.copytree(home / source, target)
    with h5py.File(target / "data" / "main_data.hdf5", "r+") as f:
        edit(f)
    return dataset_id


def _replace(f: Any, path: str, value: Any) -> None:
    del f[path]
    f[path] = value


LAYOUT_CASES: dict[str, tuple[Any, str]] = {
    **{
        f"no {key}": (
            lambda f, key=key: f.__delitem__(f"episode_1/{key}"),
            f"episode 1 has no '{key}'",
        )
        for key in ("observations", "actions", "rewards", "terminations", "truncations")
    },
    "missing episode": (lambda f: f.__delitem__("episode_2"), r"episode 2 is missing"),
    "external link": (
        lambda f: _replace(f, "episode_1", __import__("h5py").ExternalLink("x.h5", "/episode_1")),
        "episode 1 is a ExternalLink",
    ),
    "episode as a dataset": (
        lambda f: _replace(f, "episode_1", np.arange(3)),
        "episode 1 is stored as a Dataset",
    ),
    "soft-linked duplicate": (
        lambda f: _replace(f, "episode_3", __import__("h5py").SoftLink("/episode_1")),
        "episode 3 is a SoftLink",
    ),
    "hard-linked duplicate": (
        lambda f: _replace(f, "episode_3", f["episode_1"]),
        "episode 3 is a second name of episode 1",
    ),
    "member soft link": (
        lambda f: _replace(
            f, "episode_0/rewards", __import__("h5py").SoftLink("/episode_1/rewards")
        ),
        r"'/episode_0/rewards' is a SoftLink",
    ),
    "total_steps attribute": (
        lambda f: f["episode_0"].attrs.__setitem__("total_steps", 999),
        "'total_steps' attribute says 999",
    ),
}


@pytest.mark.parametrize("case", sorted(LAYOUT_CASES))
def test_a_malformed_dataset_is_a_buffer_file_error_naming_the_episode(
    minari_home: Path, case: str
) -> None:
    edit, match = LAYOUT_CASES[case]
    dataset_id = _broken(minari_home, case.replace(" ", "-"), edit)
    with pytest.raises(replaybuf.BufferFileError, match=match):
        replaybuf.from_minari(dataset_id)


def _set(f: Any, path: str, index: int, value: Any, dtype: Any = None) -> None:
    data = f[path][()]
    data = data.astype(dtype) if dtype is not None else data
    data[index] = value
    _replace(f, path, data)


VALUE_CASES: dict[str, tuple[Any, str]] = {
    "action outside Discrete(2)": (
        lambda f: _set(f, "episode_0/actions", 1, 7),
        r"episode 0: actions holds 7 at step 1, outside its space's \[0, 2\)",
    ),
    "negative action": (
        lambda f: _set(f, "episode_2/actions", 0, -1),
        r"episode 2: actions holds -1 at step 0",
    ),
    "fractional action": (
        lambda f: _set(f, "episode_1/actions", 2, 0.5, np.float64),
        r"episode 1: actions holds 0.5 at step 2: a discrete space holds whole numbers",
    ),
    "NaN reward": (
        lambda f: _set(f, "episode_0/rewards", 3, np.nan),
        r"episode 0: rewards hold nan at step 3",
    ),
    "infinite reward": (
        lambda f: _set(f, "episode_1/rewards", 0, -np.inf),
        r"episode 1: rewards hold -inf at step 0",
    ),
    "termination 2": (
        lambda f: _set(f, "episode_0/terminations", 0, 2, np.int64),
        r"episode 0: terminations must be .* flags \(0 or 1\)",
    ),
    "observations one row short": (
        lambda f: _replace(f, "episode_0/observations", f["episode_0/observations"][:-1]),
        r"episode 0: observations has the shape \(\d+, 4\), its Box.* needs \(\d+, 4\)",
    ),
    "observation shape": (
        lambda f: _replace(f, "episode_0/observations", f["episode_0/observations"][:, :3]),
        r"episode 0: observations has the shape \(\d+, 3\), its Box.* needs \(\d+, 4\)",
    ),
    "observation dtype": (
        lambda f: _replace(
            f, "episode_0/observations", f["episode_0/observations"][()].astype(np.float64)
        ),
        r"episode 0: observations holds float64, which its Box.* cannot hold",
    ),
}


@pytest.mark.parametrize("case", sorted(VALUE_CASES))
def test_values_outside_the_datasets_spaces_are_a_value_error_naming_episode_and_key(
    minari_home: Path, case: str
) -> None:
    edit, match = VALUE_CASES[case]
    dataset_id = _broken(
        minari_home, case.replace(" ", "-").replace("(", "").replace(")", ""), edit
    )
    with pytest.raises(ValueError, match=match):
        replaybuf.from_minari(dataset_id)


def test_whole_float_actions_of_a_discrete_space_load_as_integers(minari_home: Path) -> None:
    want = replaybuf.from_minari("cartpole/random-v0")
    dataset_id = _broken(
        minari_home,
        "float-actions",
        lambda f: [
            _replace(f, f"{name}/actions", f[f"{name}/actions"][()].astype(np.float32))
            for name in list(f)
        ],
    )
    got = replaybuf.from_minari(dataset_id)
    assert got.act.dtype == np.int64
    assert np.array_equal(got.act, want.act)


def test_damaged_metadata_is_a_buffer_file_error(minari_home: Path) -> None:
    import json

    dataset_id = _broken(minari_home, "metadata", lambda f: None)
    meta = minari_home / dataset_id / "data" / "metadata.json"
    doc = json.loads(meta.read_text())
    doc["observation_space"] = 3  # Minari asserts it is a str
    meta.write_text(json.dumps(doc))
    with pytest.raises(replaybuf.BufferFileError, match="cannot be read: AssertionError"):
        replaybuf.from_minari(dataset_id)


def test_to_minari_refuses_what_minaris_loader_would_reject(minari_home: Path) -> None:
    buf = ReplayBuffer(10)
    for t in range(4):
        buf.add(Batch(obs=np.zeros(2, np.float32), act=t * 3, rew=1.0, terminated=t == 3,
                      truncated=False))  # fmt: skip
    with pytest.raises(
        ValueError, match=r"action space Discrete\(2\) does not hold .* 3 at step 1"
    ):
        replaybuf.to_minari(buf, "toy/bad-actions-v0", action_space=gym.spaces.Discrete(2))
    nan = ReplayBuffer(10)
    for t in range(3):
        nan.add(Batch(obs=np.zeros(2, np.float32), act=0, rew=np.nan if t == 1 else 0.0,
                      terminated=t == 2, truncated=False))  # fmt: skip
    with pytest.raises(ValueError, match="rewards hold nan at step 1"):
        replaybuf.to_minari(nan, "toy/nan-v0")

    class Odd(gym.spaces.Space):  # type: ignore[type-arg]
        def contains(self, x: Any) -> bool:
            return True

    with pytest.raises(ValueError, match="Minari cannot record the observation space"):
        replaybuf.to_minari(buf, "toy/odd-v0", observation_space=Odd())
    for name in ("bad-actions-v0", "nan-v0", "odd-v0"):
        assert not (minari_home / "toy" / name).exists()  # nothing left behind


def test_a_seeded_sample_of_the_minari_fuzz_holds() -> None:
    """``benchmarks/minari_fuzz.py`` with 2 cases of each of its 11 mutations: every damaged
    dataset is replaybuf's own error, every valid change loads the same transitions."""
    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(repo / "src"))
    done = subprocess.run(
        [sys.executable, str(repo / "benchmarks" / "minari_fuzz.py"), "--per", "2", "--seed", "3"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "| **layout** | **all** | **10** | **10** |" in done.stdout, done.stdout
    assert "| **values** | **all** | **8** | **8** |" in done.stdout, done.stdout
    assert "| **valid** | **all** | **4** | **0** |" in done.stdout, done.stdout
