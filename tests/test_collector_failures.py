"""Collector after an exception: the next collect() stores only transitions that happened.

Every test makes a collection fail part-way (an environment that raises, a
malformed observation or reward that the vector env or the buffer refuses, a
failing policy), then collects again and compares each lane's stored
transitions with the environments' logs: before the failure, the stored rows
are the first ones each env emitted; after it, they are exactly what each env
emitted from its fresh reset on, starting at the reset observation. The steps
in between (the one in flight, and any an env took that was not stored) are
never stored.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest

from replaybuf import ReplayBuffer, VectorReplayBuffer
from replaybuf.collector import Collector

gym = pytest.importorskip("gymnasium")

from gymnasium.vector import AutoresetMode  # noqa: E402

from _envs import (  # noqa: E402
    CorruptObs,
    CyclingPolicy,
    FaultyCounterEnv,
    assert_matches_log,
    env_log,
    episodes_of,
    lane_rows,
    make_faulty_vec,
)

MODES = [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED]
HOW = ["n_step", "n_episode"]
# What each fault makes escape from collect().
ERRORS: dict[str, Any] = {
    "raise": RuntimeError,
    "raise_after": RuntimeError,
    "obs_shape": ValueError,
    "obs_dtype": TypeError,
    "rew": ValueError,
}

Snapshot = list[tuple[int, int]]


def snapshot(buf: Any, logs: list[list[dict[str, Any]]]) -> Snapshot:
    """Per lane: (stored transitions, steps the env has logged)."""
    return [(len(lane_rows(buf, j)), len(log)) for j, log in enumerate(logs)]


def check_before(buf: Any, logs: list[list[dict[str, Any]]], snap: Snapshot) -> None:
    """What the failed call left: each lane holds the first steps its env emitted."""
    for j, log in enumerate(logs):
        stored, _ = snap[j]
        assert_matches_log(lane_rows(buf, j), log[:stored])


def check_after(
    buf: Any, logs: list[list[dict[str, Any]]], snap: Snapshot, whole: bool
) -> list[tuple[float, int]]:
    """After the failure each lane holds the env's steps from its fresh reset on.

    ``whole``: every step the env took since is stored (``n_step``); else the
    stored ones are the first of them (``n_episode`` discards what follows a
    quota). Returns the (return, length) of the stored episodes since the reset.
    """
    episodes: list[tuple[float, int]] = []
    for j, log in enumerate(logs):
        stored, logged = snap[j]
        rows = lane_rows(buf, j)
        before = list(log[:stored])
        if before and not (before[-1]["terminated"] or before[-1]["truncated"]):
            # The reset cut this episode: the buffer ended it there, as truncated.
            before[-1] = {**before[-1], "truncated": True}
        assert_matches_log(rows[:stored], before)
        new = rows[stored:]
        if whole:
            assert len(new) == len(log) - logged
        assert_matches_log(new, log[logged : logged + len(new)])
        if len(new):
            # The first new transition leaves a reset observation (t = 0) of a new episode.
            first = int(new.obs[0, 0])
            assert first % 1000 == 0
            if stored:
                assert first // 1000 > int(rows.obs_next[stored - 1, 0]) // 1000
        episodes += episodes_of(log[logged : logged + len(new)])
    return episodes


def cut_lanes(buf: Any, snap: Snapshot) -> tuple[int, ...]:
    """Lanes whose last stored transition (as of ``snap``) does not end its episode."""
    return tuple(
        j for j, (stored, _) in enumerate(snap) if stored and not lane_rows(buf, j).done[stored - 1]
    )


@contextmanager
def no_warnings() -> Iterator[None]:
    """Fail on any warning (the opposite of pytest.warns)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def collect(collector: Collector, how: str, n: int) -> Any:
    return collector.collect(n_step=n) if how == "n_step" else collector.collect(n_episode=n)


# -- a single environment ----------------------------------------------------------------------


@pytest.mark.parametrize("how", HOW)
@pytest.mark.parametrize("fault", list(ERRORS))
def test_single_env_failure_then_a_fresh_start(how: str, fault: str) -> None:
    env = FaultyCounterEnv(5, faults={8: fault})
    buf = ReplayBuffer(100)
    collector = Collector(CyclingPolicy(), env, buf)
    with pytest.raises(ERRORS[fault]):
        collect(collector, how, 20 if how == "n_step" else 3)
    # Steps 1-7 were stored: a whole episode and two steps of the next one.
    snap = snapshot(buf, [env.log])
    assert snap[0][0] == 7
    assert snap[0][1] == (7 if fault == "raise" else 8)  # a malformed step is a real one
    if snap[0][1] == 8:
        assert env.log[7]["fault"] == fault
    check_before(buf, [env.log], snap)
    assert cut_lanes(buf, snap) == (0,)
    assert (collector.collect_step, collector.collect_episode) == (7, 1)

    with no_warnings():
        stats = collect(collector, how, 10 if how == "n_step" else 2)
    assert stats.cut_lanes == (0,)
    episodes = check_after(buf, [env.log], snap, whole=True)
    # The first episode after the failure is counted from its reset: 5 steps, not 7.
    np.testing.assert_array_equal(stats.lens, [5, 5])
    np.testing.assert_allclose(stats.returns, [r for r, _ in episodes])
    assert stats.n_collected_steps == 10 == len(buf) - 7
    assert (collector.collect_step, collector.collect_episode) == (17, 3)
    # Healthy again: the next call neither resets nor warns.
    resets = env.resets
    with no_warnings():
        stats = collector.collect(n_step=3)
    assert env.resets == resets and stats.cut_lanes == ()
    check_after(buf, [env.log], snap, whole=True)


# -- vector environments -------------------------------------------------------------------------

LENGTHS = [2, 3, 4]


@pytest.mark.parametrize("how", HOW)
@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
@pytest.mark.parametrize(
    ("fault", "at"),
    [("raise", 5), ("raise_after", 5), ("raise_after", 6), ("obs_dtype", 5), ("obs_dtype", 6),
     ("obs_shape", 6), ("rew", 4)],
)  # fmt: skip
def test_vector_env_failure_then_a_fresh_start(
    how: str, mode: AutoresetMode, fault: str, at: int
) -> None:
    # Env 1 (episodes of 3) fails at its step `at`: 5 is inside its second episode, 6
    # ends it (SAME_STEP then carries the observation in info["final_obs"]).
    venv = make_faulty_vec(LENGTHS, mode, faults={1: {at: fault}})
    buf = VectorReplayBuffer(300, 3)
    collector = Collector(CyclingPolicy(), venv, buf)
    logs = [env_log(venv, j) for j in range(3)]
    with pytest.raises((RuntimeError, TypeError, ValueError)):
        collect(collector, how, 60 if how == "n_step" else 9)
    snap = snapshot(buf, logs)
    check_before(buf, logs, snap)
    assert snap[1][0] < at  # the failing step was not stored
    cut = cut_lanes(buf, snap)
    assert collector.collect_step == sum(stored for stored, _ in snap)

    with no_warnings():
        stats = collect(collector, how, 24 if how == "n_step" else 6)
    assert stats.cut_lanes == cut
    episodes = check_after(buf, logs, snap, whole=how == "n_step")
    got = sorted(zip(stats.returns.tolist(), stats.lens.tolist(), strict=True))
    assert got == sorted(episodes)
    if how == "n_episode":
        assert sorted(stats.lens.tolist()) == [2, 2, 3, 3, 4, 4]


@pytest.mark.parametrize("how", HOW)
@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
@pytest.mark.parametrize("kind", ["shape", "dtype"])
def test_vector_step_the_buffer_refuses(how: str, mode: AutoresetMode, kind: str) -> None:
    # The vector env's 4th step returns observations that do not fit the buffer's column:
    # the add is refused whole, so no env's 4th step is stored, though each happened.
    venv = make_faulty_vec(LENGTHS, mode)
    buf = VectorReplayBuffer(300, 3)
    collector = Collector(CyclingPolicy(), CorruptObs(venv, 4, kind), buf)
    logs = [env_log(venv, j) for j in range(3)]
    with pytest.raises(ValueError if kind == "shape" else TypeError):
        collect(collector, how, 60 if how == "n_step" else 9)
    snap = snapshot(buf, logs)
    check_before(buf, logs, snap)
    # One real step each, not stored (none for a lane whose NEXT_STEP autoreset it was).
    lost = [logged - stored for stored, logged in snap]
    assert lost == ([1, 0, 1] if mode == AutoresetMode.NEXT_STEP else [1, 1, 1])
    with no_warnings():
        stats = collect(collector, how, 24 if how == "n_step" else 6)
    episodes = check_after(buf, logs, snap, whole=how == "n_step")
    got = sorted(zip(stats.returns.tolist(), stats.lens.tolist(), strict=True))
    assert got == sorted(episodes)


def test_pending_autoreset_does_not_leak_past_a_failure() -> None:
    # NEXT_STEP: env 0 ends its episode at step 2, so step 3 would be its autoreset (not a
    # transition); env 1 fails in step 3. After the fresh reset env 0's first step is real
    # and must be stored, not skipped as the autoreset that no longer comes.
    venv = make_faulty_vec([2, 5], AutoresetMode.NEXT_STEP, faults={1: {3: "raise"}})
    buf = VectorReplayBuffer(100, 2)
    collector = Collector(CyclingPolicy(), venv, buf)
    logs = [env_log(venv, j) for j in range(2)]
    with pytest.raises(RuntimeError):
        collector.collect(n_step=20)
    snap = snapshot(buf, logs)
    assert snap == [(2, 2), (2, 2)]
    with no_warnings():  # lane 0 ended its episode
        stats = collector.collect(n_step=2)
    assert stats.cut_lanes == (1,)
    check_after(buf, logs, snap, whole=True)
    assert int(lane_rows(buf, 0).obs[2, 0]) == 2000  # episode 2 (after 1 and the reset's)


def test_same_step_final_observation_that_does_not_fit() -> None:
    # SAME_STEP hands the last observation over in info["final_obs"], unbatched: the
    # collector must refuse a float there, not cut 6.5 down to 6 in the int batch.
    venv = make_faulty_vec([3, 3], AutoresetMode.SAME_STEP, faults={0: {3: "obs_dtype"}})
    buf = VectorReplayBuffer(100, 2)
    collector = Collector(CyclingPolicy(), venv, buf)
    with pytest.raises(TypeError, match="same_kind"):
        collector.collect(n_step=20)
    assert len(buf) == 4 and not buf.done[buf.last_index].any()
    venv2 = make_faulty_vec([3, 3], AutoresetMode.SAME_STEP, faults={1: {3: "obs_shape"}})
    with pytest.raises(ValueError, match="final_obs"):
        Collector(CyclingPolicy(), venv2, VectorReplayBuffer(100, 2)).collect(n_step=20)


# -- other failures ---------------------------------------------------------------------------


class FailingPolicy(CyclingPolicy):
    """Raises ``error`` on its call number ``at``."""

    def __init__(self, at: int, error: type[BaseException] = RuntimeError) -> None:
        super().__init__()
        self.at, self.error = at, error

    def __call__(self, obs: Any, info: Any) -> np.ndarray:
        if self.calls + 1 == self.at:
            self.calls += 1
            raise self.error("policy failed")
        return super().__call__(obs, info)


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_policy_failure_in_n_step_resets_next_time(error: type[BaseException]) -> None:
    venv = make_faulty_vec([3, 5], AutoresetMode.SAME_STEP)
    buf = VectorReplayBuffer(100, 2)
    collector = Collector(FailingPolicy(5, error), venv, buf)
    logs = [env_log(venv, j) for j in range(2)]
    with pytest.raises(error):
        collector.collect(n_step=40)
    snap = snapshot(buf, logs)
    assert snap == [(4, 4), (4, 4)]
    with no_warnings():
        stats = collector.collect(n_step=12)
    assert stats.cut_lanes == (0, 1)
    episodes = check_after(buf, logs, snap, whole=True)
    assert sorted(zip(stats.returns.tolist(), stats.lens.tolist(), strict=True)) == sorted(episodes)


def test_reset_that_fails_is_tried_again() -> None:
    # Step 4 fails; the reset that follows (the env's second) fails too; the third works.
    env = FaultyCounterEnv(5, faults={4: "raise_after"}, reset_faults=frozenset({2}))
    buf = ReplayBuffer(100)
    collector = Collector(CyclingPolicy(), env, buf)
    with pytest.raises(RuntimeError, match="step 4"):
        collector.collect(n_step=10)
    snap = snapshot(buf, [env.log])
    assert snap == [(3, 4)]
    with no_warnings(), pytest.raises(RuntimeError):
        collector.collect(n_step=10)
    assert len(buf) == 3
    with no_warnings():  # the cut was reported once, by the failed reset
        stats = collector.collect(n_step=5)
    assert env.resets == 4 and stats.cut_lanes == ()  # the 4th: after the episode ended
    check_after(buf, [env.log], snap, whole=True)
    np.testing.assert_array_equal(stats.lens, [5])


def test_failure_in_disabled_mode_partial_reset() -> None:
    # DISABLED: the collector resets env 0 itself when its episode ends; that reset fails.
    venv = make_faulty_vec([2, 4], AutoresetMode.DISABLED, reset_faults={0: frozenset({2})})
    buf = VectorReplayBuffer(100, 2)
    collector = Collector(CyclingPolicy(), venv, buf)
    logs = [env_log(venv, j) for j in range(2)]
    with pytest.raises(RuntimeError, match="reset 2"):
        collector.collect(n_step=20)
    snap = snapshot(buf, logs)
    assert snap == [(2, 2), (2, 2)]  # the step was stored; the reset after it failed
    with no_warnings():
        stats = collector.collect(n_step=8)
    check_after(buf, logs, snap, whole=True)
    assert sorted(stats.lens.tolist()) == [2, 2, 4]


def test_invalid_arguments_need_no_reset() -> None:
    env = FaultyCounterEnv(5)
    buf = ReplayBuffer(100)
    collector = Collector(CyclingPolicy(), env, buf)
    collector.collect(n_step=2)
    with pytest.raises(ValueError):
        collector.collect(n_step=0)
    with no_warnings():
        stats = collector.collect(n_step=3)  # the episode goes on
    assert env.resets == 2  # the first, and the one after the episode ended
    np.testing.assert_array_equal(stats.lens, [5])
    assert_matches_log(buf[:], env.log)


def test_the_buffer_ends_a_cut_episode_as_documented() -> None:
    # What the module documents under "Failures": the reset ends the cut episode in the
    # buffer too (its newest transition truncated), so the buffer's own episode
    # bookkeeping and navigation start afresh, as the collector's statistics do.
    env = FaultyCounterEnv(5, faults={3: "raise"})
    buf = ReplayBuffer(100)
    seen: list[tuple[int, float]] = []
    add = buf.add

    def spy(batch: Any, buffer_ids: Any = None) -> Any:
        out = add(batch, buffer_ids=buffer_ids)
        seen.append((int(out[2][0]), float(out[1][0])))  # (episode length, return)
        return out

    buf.add = spy  # type: ignore[method-assign]
    collector = Collector(CyclingPolicy(), env, buf)
    with pytest.raises(RuntimeError):
        collector.collect(n_step=10)
    assert len(buf) == 2
    with no_warnings():
        stats = collector.collect(n_step=5)
    (ret, n), *_ = episodes_of(env.log[2:])
    np.testing.assert_array_equal(stats.lens, [n])
    np.testing.assert_allclose(stats.returns, [ret])
    assert seen[-1][0] == 5  # the buffer counts the new episode from its reset
    assert bool(buf.truncated[1]) and bool(buf.done[1])  # the cut one ends at its 2nd step
    assert buf.next(1) == 1 and buf.prev(2) == 2  # navigation does not join them
    assert buf.unfinished_index().size == 0
