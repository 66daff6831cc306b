"""Collector info: a mask ``_k`` is True only where ``k`` holds the step's own, stored value.

Every test gives the environments info entries at chosen steps (some that
cannot be stored) and checks, row by row, each stored value and its mask
against what the environment gave.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from replaybuf import ReplayBuffer, VectorReplayBuffer
from replaybuf.collector import Collector

gym = pytest.importorskip("gymnasium")

from gymnasium.vector import AutoresetMode  # noqa: E402

from _envs import (  # noqa: E402
    CyclingPolicy,
    FaultyCounterEnv,
    assert_matches_log,
    env_log,
    lane_rows,
    make_faulty_vec,
)

MODES = [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED]
# None: a single Env; else a SyncVectorEnv of two in that mode.
SETUPS = [None, *MODES]


def setup_id(mode: Any) -> str:
    return "single" if mode is None else mode.value


def build(
    mode: Any, extra: list[dict[int, dict[str, Any]]], length: int = 3, **kw: Any
) -> tuple[Collector, Any, list[list[dict[str, Any]]]]:
    """A collector over one env (``mode`` None) or a vector of ``len(extra)`` envs."""
    if mode is None:
        env = FaultyCounterEnv(length, extra_info=extra[0], **kw)
        return Collector(CyclingPolicy(), env, ReplayBuffer(100)), env, [env.log]
    n = len(extra)
    venv = make_faulty_vec([length] * n, mode, extra_info=dict(enumerate(extra)))
    collector = Collector(CyclingPolicy(), venv, VectorReplayBuffer(100 * n, n))
    return collector, venv, [env_log(venv, j) for j in range(n)]


def column(rows: Any, *path: str) -> Any:
    """The stored column at ``info/<path>``, or None when no such column exists."""
    node = rows.info
    for key in path:
        if key not in node:
            return None
        node = node[key]
    return node


@pytest.mark.parametrize("mode", SETUPS, ids=setup_id)
def test_a_value_that_cannot_be_stored_is_dropped_with_its_mask(mode: Any) -> None:
    env0 = {
        1: {"x": 7},
        2: {"x": "n/a"},  # a string: an object array, not storable
        3: {"x": 9},  # ends the first episode (SAME_STEP: from final_info)
        4: {"note": "hello"},  # never storable: neither "note" nor "_note" is stored
        5: {"meta": {"name": "a"}},  # a dict with nothing numeric: dropped, "_meta" too
        6: {"meta": {"name": "b", "n": 4}},  # "meta/n" stored; "meta/_name" is not
    }
    # Env 1's x at step 2 is a real int, but the batch of step 2 is an object array (env 0
    # gave a string first): it cannot be stored, so its mask is False too.
    env1 = {2: {"x": 5}, 3: {"x": 6}}
    extra = [env0] if mode is None else [env0, env1]
    collector, _, logs = build(mode, extra)
    collector.collect(n_episode=2 * len(extra))
    expected_x = [[7, 0, 9, 0, 0, 0], [0, 0, 6, 0, 0, 0]]
    for j, log in enumerate(logs):
        rows = lane_rows(collector.buffer, j)
        assert_matches_log(rows, log)
        x, mask = column(rows, "x"), column(rows, "_x")
        np.testing.assert_array_equal(x, expected_x[j])
        np.testing.assert_array_equal(mask, x != 0)
        assert column(rows, "note") is None and column(rows, "_note") is None
        assert column(rows, "meta", "name") is None and column(rows, "meta", "_name") is None
        if j == 0:
            np.testing.assert_array_equal(column(rows, "_meta"), [0, 0, 0, 0, 0, 1])
            np.testing.assert_array_equal(column(rows, "meta", "n"), [0, 0, 0, 0, 0, 4])
            np.testing.assert_array_equal(column(rows, "meta", "_n"), [0, 0, 0, 0, 0, 1])
        else:
            assert not column(rows, "_meta").any()


@pytest.mark.parametrize("mode", SETUPS, ids=setup_id)
@pytest.mark.parametrize(
    ("first", "refused"),
    [(1, 0.5), (np.zeros(2), np.ones(3))],
    ids=["float-into-int", "another-shape"],
)
def test_an_info_value_the_buffer_refuses_stores_the_step_without_info(
    mode: Any, first: Any, refused: Any
) -> None:
    # Step 2's x does not fit the column that step 1's x made: that step's transitions
    # are stored (they happened) with no info at all, every mask False.
    env = {1: {"x": first}, 2: {"x": refused}, 3: {"x": first}}
    extra = [env] if mode is None else [env, env]
    collector, _, logs = build(mode, extra)
    with pytest.warns(RuntimeWarning, match="refused this step's info"):
        stats = collector.collect(n_step=3 * len(extra))
    assert stats.n_collected_steps == 3 * len(extra)
    for j, log in enumerate(logs):
        rows = lane_rows(collector.buffer, j)
        assert_matches_log(rows, log, info=False)
        np.testing.assert_array_equal(column(rows, "t"), [1, 0, 3])
        np.testing.assert_array_equal(column(rows, "_t"), [True, False, True])
        np.testing.assert_array_equal(column(rows, "_x"), [True, False, True])
        assert not column(rows, "episode")[1] and not column(rows, "_episode")[1]
        np.testing.assert_array_equal(column(rows, "x")[1], np.zeros_like(first))


def test_a_refused_info_and_a_refused_observation_refuse_the_whole_step() -> None:
    env = FaultyCounterEnv(3, faults={2: "obs_dtype"}, extra_info={1: {"x": 1}, 2: {"x": 0.5}})
    buf = ReplayBuffer(100)
    with pytest.raises(TypeError, match="obs"):
        Collector(CyclingPolicy(), env, buf).collect(n_step=3)
    assert len(buf) == 1  # nothing of step 2 is stored, and no warning says otherwise


# -- SAME_STEP: the ended rows' info comes from final_info -----------------------------------------


def test_same_step_final_info_is_promoted_not_cast_down() -> None:
    # The top level holds the reset's y (an int), final_info the step's own (a float).
    env = {0: {"y": 0}, 3: {"y": 0.5}}
    collector, _, logs = build(AutoresetMode.SAME_STEP, [env, env])
    collector.collect(n_episode=4)
    for j, log in enumerate(logs):
        rows = lane_rows(collector.buffer, j)
        assert_matches_log(rows, log)
        np.testing.assert_array_equal(column(rows, "y"), [0, 0, 0.5, 0, 0, 0])
        np.testing.assert_array_equal(column(rows, "_y"), [0, 0, 1, 0, 0, 0])


def test_same_step_final_info_in_another_layout_is_unknown() -> None:
    # The reset's z is an array of 2, the last step's a number: the step's own value cannot
    # be put in the top level's layout, so the ended rows' z is unknown: zero, mask False.
    env = {0: {"z": np.array([1, 2])}, 3: {"z": 5}}
    collector, _, logs = build(AutoresetMode.SAME_STEP, [env, env])
    collector.collect(n_episode=2)
    for j, log in enumerate(logs):
        rows = lane_rows(collector.buffer, j)
        assert_matches_log(rows, log)
        assert not column(rows, "_z").any()
        assert not column(rows, "z").any()


class DropFinalInfo(gym.vector.VectorWrapper):
    """A SAME_STEP vector env that hands over ``final_obs`` but no ``final_info``."""

    def step(self, actions: Any) -> Any:
        obs, rew, term, trunc, info = self.env.step(actions)
        info = {k: v for k, v in info.items() if k not in ("final_info", "_final_info")}
        return obs, rew, term, trunc, info


def test_same_step_without_final_info_the_ended_rows_info_is_unknown() -> None:
    venv = make_faulty_vec([2, 3], AutoresetMode.SAME_STEP)
    buf = VectorReplayBuffer(100, 2)
    Collector(CyclingPolicy(), DropFinalInfo(venv), buf).collect(n_step=12)
    for j in range(2):
        rows, log = lane_rows(buf, j), env_log(venv, j)
        assert_matches_log(rows, log, info=False)
        # The top level's info of an ended row is its reset's (t = 0): not the step's.
        np.testing.assert_array_equal(column(rows, "_t"), ~rows.done)
        np.testing.assert_array_equal(
            column(rows, "t"), np.where(rows.done, 0, rows.obs_next[:, 0] % 1000)
        )
        assert not column(rows, "_episode")[rows.done].any()


@pytest.mark.parametrize("mode", SETUPS, ids=setup_id)
def test_an_underscore_key_without_its_partner_is_an_entry_of_its_own(mode: Any) -> None:
    env = {1: {"_private": 3}}
    collector, _, _ = build(mode, [env] if mode is None else [env, env])
    collector.collect(n_step=2 if mode is None else 4)
    rows = lane_rows(collector.buffer, 0)
    np.testing.assert_array_equal(column(rows, "_private")[:2], [3, 0])
    np.testing.assert_array_equal(column(rows, "__private")[:2], [True, False])
