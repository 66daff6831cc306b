"""replaybuf.ray checkpoints and faults on a real local Ray cluster.

A checkpoint is every shard's file plus a manifest, made whole or not at all;
a shard that dies is restarted from the last checkpoint (with a report of
what was lost) or, with restarts off, makes every call fail naming it.
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from _ray_local import local_ray  # noqa: E402
from replaybuf import Batch, BufferFileError, BufferFileNotFoundError  # noqa: E402
from replaybuf.ray import (  # noqa: E402
    DistributedReplayBuffer,
    ShardRestartedWarning,
    ShardUnavailableError,
    _manifest,
)

# A bound on what would otherwise be a hang: a restart starts a new worker process.
HANG = 300.0


@pytest.fixture(scope="module", autouse=True)
def cluster() -> Iterator[None]:
    with local_ray():
        yield


@pytest.fixture(autouse=True)
def patient_restarts(monkeypatch: pytest.MonkeyPatch) -> None:
    """Calls wait for a restarting shard up to HANG, not the library's 60 s: a restart
    starts a worker process that loads a checkpoint, and at load 15 on 2 cores the test of
    one took 91 s in all, too close to 60 s for a bound that only stands for a hang."""
    from replaybuf.ray import _buffer

    monkeypatch.setattr(_buffer, "_RESTART_TIMEOUT", HANG)


LANES = np.arange(4)


def add_steps(buf: DistributedReplayBuffer, start: int, count: int) -> None:
    for t in range(start, start + count):
        buf.add(
            Batch(
                obs=LANES * 1000 + t,
                act=np.zeros(4, dtype=np.int64),
                rew=np.ones(4),
                terminated=np.zeros(4, dtype=bool),
                truncated=np.zeros(4, dtype=bool),
            )
        )


def shard_obs(buf: DistributedReplayBuffer, k: int) -> list[int]:
    """The observations shard ``k`` stores, read from its actor directly."""
    batch, _, _, _ = ray.get(buf.shards[k].sample.remote("sample", 0, {}))
    return sorted(np.asarray(batch.obs).tolist())


def restarted(buf: DistributedReplayBuffer, k: int) -> tuple[int, list[str]]:
    """Kill shard ``k`` (Ray restarts it); ``len(buf)`` once the learner saw the restart.

    ``ray.kill`` lands a moment later, so the learner asks until the shard's
    new incarnation answers; the warnings it gave are returned.
    """
    ray.kill(buf.shards[k], no_restart=False)
    deadline = time.monotonic() + HANG
    with pytest.warns(ShardRestartedWarning) as rec:
        while not len(rec) and time.monotonic() < deadline:
            size = len(buf)
            time.sleep(0.02)
    return size, [str(w.message) for w in rec]


def test_restore_brings_back_contents_priorities_and_the_next_sample(tmp_path: Path) -> None:
    buf = DistributedReplayBuffer(
        60, 4, 2, prioritized=True, alpha=0.7, beta=0.5, weight_norm=False, random_seed=3
    )
    try:
        add_steps(buf, 0, 9)
        _, idx = buf.sample(40)
        buf.update_weight(idx, np.linspace(0.1, 5.0, 40))
        buf.save(tmp_path)
        manifest = json.loads((tmp_path / "manifest.json").read_text())
        assert manifest["format"] == _manifest.FORMAT and manifest["version"] == _manifest.VERSION
        assert sorted(os.listdir(tmp_path)) == sorted(
            ["manifest.json"] + [e["file"] for e in manifest["shards"]]
        )
        want, want_idx = buf.sample(32)
        restored = DistributedReplayBuffer.restore(tmp_path)
        try:
            assert len(restored) == 36
            got, got_idx = restored.sample(32)  # the learner's and the shards' streams are back
            np.testing.assert_array_equal(got_idx, want_idx)
            np.testing.assert_array_equal(got.obs, want.obs)
            np.testing.assert_allclose(got.weight, want.weight, rtol=1e-12)
            add_steps(restored, 9, 1)  # adding continues each lane where it was
            assert len(restored) == 40
        finally:
            restored.close()
    finally:
        buf.close()


def test_a_save_that_crashes_leaves_the_previous_checkpoint_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    buf = DistributedReplayBuffer(40, 4, 2, random_seed=1)
    try:
        add_steps(buf, 0, 3)
        buf.save(tmp_path)
        first = json.loads((tmp_path / "manifest.json").read_text())
        add_steps(buf, 3, 2)

        def crash(folder: str, manifest: dict[str, object]) -> None:
            raise OSError("killed before the manifest was written")

        monkeypatch.setattr(_manifest, "write", crash)
        with pytest.raises(OSError, match="killed"):
            buf.save(tmp_path)
        monkeypatch.undo()
        # the new shard files were written, but the manifest still names the old ones
        assert json.loads((tmp_path / "manifest.json").read_text()) == first
        assert len(os.listdir(tmp_path)) == 5
        restored = DistributedReplayBuffer.restore(tmp_path)
        try:
            assert len(restored) == 12
        finally:
            restored.close()
        buf.save(tmp_path)  # the next save removes the orphans and the old checkpoint
        latest = json.loads((tmp_path / "manifest.json").read_text())
        assert sorted(os.listdir(tmp_path)) == sorted(
            ["manifest.json"] + [e["file"] for e in latest["shards"]]
        )
        assert latest["checkpoint"] != first["checkpoint"]
    finally:
        buf.close()


def test_damaged_checkpoints_are_refused_before_any_shard_starts(tmp_path: Path) -> None:
    with pytest.raises(BufferFileNotFoundError, match="no checkpoint manifest"):
        DistributedReplayBuffer.restore(tmp_path)
    buf = DistributedReplayBuffer(20, 2, 2)
    try:
        step = Batch(
            obs=[1, 2], act=[0, 0], rew=[0.0, 0.0], terminated=[False] * 2, truncated=[False] * 2
        )
        buf.add(step)
        buf.save(tmp_path)
    finally:
        buf.close()
    manifest_path = tmp_path / "manifest.json"
    good = json.loads(manifest_path.read_text())
    shard1 = tmp_path / good["shards"][1]["file"]

    def refused(body: object, match: str) -> None:
        manifest_path.write_text(body if isinstance(body, str) else json.dumps(body))
        with pytest.raises(BufferFileError, match=match):
            DistributedReplayBuffer.restore(tmp_path)

    refused("{not json", "not a JSON manifest")
    refused(dict(good, format="something else"), "not a replaybuf.ray checkpoint")
    refused(dict(good, version=99), "version 99 is newer")
    older = dict(good, shards=[good["shards"][0], dict(good["shards"][1], file="shard-1.0.h5")])
    refused(older, r"shards\[1\].file must be")
    refused(dict(good, layout=dict(good["layout"], num_shards=3)), "layout is not valid")
    manifest_path.write_text(json.dumps(good))
    data = shard1.read_bytes()
    shard1.write_bytes(data[:-10])
    refused(good, "has .* bytes, the manifest")
    shard1.unlink()
    refused(good, "which is missing")


def test_a_dead_shard_is_restarted_from_the_last_checkpoint_with_a_report(tmp_path: Path) -> None:
    buf = DistributedReplayBuffer(40, 4, 2, checkpoint_dir=tmp_path, max_restarts=1)
    try:
        # Before any checkpoint exists, a restarted shard starts empty and says so.
        add_steps(buf, 0, 2)
        assert len(buf) == 8
        size, messages = restarted(buf, 0)
        assert size == 4 and re.search("shard 0 .* empty .*no checkpoint", messages[0])
        assert buf.fault_reports[0]["lost_at_least"] == 4

        add_steps(buf, 2, 3)  # shard 0: steps 2-4 of lanes 0, 1; shard 1: steps 0-4 of 2, 3
        buf.save()
        add_steps(buf, 5, 2)
        assert len(buf) == 10 + 14
        shard0_before = shard_obs(buf, 0)
        size, (message,) = restarted(buf, 1)
        assert size == 10 + 10 and "shard 1 died and Ray restarted it" in message
        assert (
            "from checkpoint" in message and "At least 4 inserted transitions were lost" in message
        )
        report = buf.fault_reports[1]
        assert report["shard"] == 1 and report["lost_at_least"] == 4 and report["transitions"] == 10
        assert shard_obs(buf, 0) == shard0_before  # the other shard lost nothing
        assert shard_obs(buf, 1) == [2000 + t for t in range(5)] + [3000 + t for t in range(5)]
        add_steps(buf, 7, 1)
        assert len(buf) == 20 + 4
    finally:
        buf.close()


def test_with_restarts_off_every_call_names_the_dead_shard() -> None:
    buf = DistributedReplayBuffer(40, 4, 2, prioritized=True, alpha=0.6, beta=0.4)
    try:
        add_steps(buf, 0, 3)
        _, idx = buf.sample(8)
        ray.kill(buf.shards[1])
        deadline = time.monotonic() + HANG  # ray.kill lands a moment later
        with pytest.raises(ShardUnavailableError):
            while time.monotonic() < deadline:
                buf.stats()
                time.sleep(0.02)
        for call in (
            lambda: len(buf),
            lambda: buf.sample(4),
            lambda: (buf.update_weight(idx, np.ones(8)), buf.flush()),
            lambda: (add_steps(buf, 3, 1), buf.flush()),
        ):
            with pytest.raises(ShardUnavailableError, match="shard 1 is unavailable") as err:
                call()
            assert err.value.shard == 1
        # shard 0 kept everything, including its rows of the last add
        assert shard_obs(buf, 0) == [0, 1, 2, 3, 1000, 1001, 1002, 1003]
    finally:
        buf.close()
