"""The ``replaybuf`` command: ``demo`` and ``inspect``."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from replaybuf import ReplayBuffer, VectorReplayBuffer
from replaybuf._inspect import find_episodes
from replaybuf.cli import main

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "replaybuf", *args], capture_output=True, text=True, timeout=120
    )


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    pytest.importorskip("gymnasium")
    path = tmp_path_factory.mktemp("demo") / "cartpole.h5"
    proc = run_cli("demo", "--steps", "3000", "--envs", "4", "--rounds", "50", "--out", str(path))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return path, proc.stdout


def test_demo_prints_a_summary(demo_file: tuple[Path, str]) -> None:
    path, out = demo_file
    assert path.exists()
    for label in ("collected", "returns", "lengths", "buffer add", "sample+update", "saved"):
        assert re.search(rf"^{re.escape(label)}\s", out, re.M), label
    assert "check          OK" in out
    steps = int(re.search(r"collected\s+(\d+) transitions", out).group(1))  # type: ignore[union-attr]
    assert 3000 <= steps < 3004
    assert "Traceback" not in out


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_demo_writes_to_the_working_folder_and_says_how_to_look(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("gymnasium")
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(tmp_path)
    code = main(["demo", "--steps", "800", "--envs", "2", "--rounds", "10", "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0 and "check          OK" in out
    assert re.search(r"^saved\s+replaybuf-demo\.h5 \(", out, re.M)
    assert (tmp_path / "replaybuf-demo.h5").is_file()
    last = out.strip().splitlines()[-1]
    assert last == "look inside    replaybuf inspect replaybuf-demo.h5 --plot"
    # The command it prints works, and draws next to the file.
    command = shlex.split(last.split(None, 2)[2])
    assert command[0] == "replaybuf"
    assert main(command[1:]) == 0
    assert "plot         replaybuf-demo.png" in capsys.readouterr().out
    assert png_size(tmp_path / "replaybuf-demo.png")[1] > 0


def test_demo_with_compression_and_a_small_buffer(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("gymnasium")
    path = tmp_path / "small.h5"
    code = main(
        [
            "demo",
            "--steps",
            "600",
            "--envs",
            "2",
            "--buffer-size",
            "200",
            "--rounds",
            "5",
            "--compression",
            "gzip",
            "--out",
            str(path),
            "--no-progress",
        ]
    )
    assert code == 0, capsys.readouterr().out
    loaded = ReplayBuffer.load_hdf5(str(path))
    assert len(loaded) == loaded.maxsize == 200  # wrapped around: 600 steps into 200 slots


def test_demo_unwritable_out(tmp_path: Path) -> None:
    pytest.importorskip("gymnasium")
    proc = run_cli(
        "demo",
        "--steps",
        "50",
        "--envs",
        "2",
        "--rounds",
        "1",
        "--no-progress",
        "--out",
        str(tmp_path / "no" / "such" / "dir.h5"),
    )
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "cannot write" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_inspect_the_demo_file(demo_file: tuple[Path, str]) -> None:
    path, demo_out = demo_file
    proc = run_cli("inspect", str(path))
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "PrioritizedVectorReplayBuffer" in out
    assert re.search(r"lanes\s+4 ", out)
    assert re.search(r"^\s+obs\s+float32\s+\(4,\)", out, re.M)
    assert re.search(r"^\s+act\s+int64\s+\(\)", out, re.M)
    # The episodes found in the file are the ones the demo collected.
    demo_eps = int(re.search(r"transitions, (\d+) episodes", demo_out).group(1))  # type: ignore[union-attr]
    file_eps = int(re.search(r"episodes\s+(\d+) complete", out).group(1))  # type: ignore[union-attr]
    assert file_eps == demo_eps
    assert re.search(r"^return\s+\d", out, re.M) and re.search(r"^length\s+\d", out, re.M)
    assert re.search(r"^priority\s+\d", out, re.M)


def test_inspect_plot(demo_file: tuple[Path, str], tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    png = tmp_path / "episodes.png"
    assert main(["inspect", str(demo_file[0]), "--plot-out", str(png)]) == 0
    with_priorities = png_size(png)
    # A buffer without priorities: two panels (returns, lengths), so a shorter picture.
    plain = ReplayBuffer.load_hdf5(str(demo_file[0]))
    batch = plain[plain.stored_indices()]
    buf = ReplayBuffer.from_data(batch.obs, batch.act, batch.rew, batch.terminated, batch.truncated)
    path = tmp_path / "plain.h5"
    buf.save_hdf5(str(path))
    assert main(["inspect", str(path), "--plot"]) == 0
    without = png_size(tmp_path / "plain.png")  # next to the file
    assert with_priorities[1] > without[1] * 1.2


def test_priorities_of_a_buffer(demo_file: tuple[Path, str]) -> None:
    from replaybuf._inspect import load, plot_path, priorities

    buf = load(str(demo_file[0]))
    prio = priorities(buf)
    assert prio is not None and prio.shape == (len(buf),)
    assert np.all(prio > 0) and prio.std() > 0  # the demo's updates spread them
    assert priorities(ReplayBuffer(4)) is None
    assert plot_path("a/b.h5") == "a/b.png" and plot_path("x.png") == "x.png.png"


def test_inspect_plot_without_matplotlib(
    demo_file: tuple[Path, str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now fails
    code = main(["inspect", str(demo_file[0]), "--plot-out", str(tmp_path / "x.png")])
    err = capsys.readouterr().err
    assert code == 1
    assert "replaybuf[plot]" in err and err.count("\n") == 1


def assert_one_line_error(proc: subprocess.CompletedProcess[str]) -> None:
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.startswith("replaybuf inspect: error:")
    assert "Traceback" not in proc.stderr + proc.stdout


def test_inspect_missing_file(tmp_path: Path) -> None:
    proc = run_cli("inspect", str(tmp_path / "nope.h5"))
    assert_one_line_error(proc)
    assert "nope.h5" in proc.stderr


def test_inspect_non_hdf5_file(tmp_path: Path) -> None:
    path = tmp_path / "junk.h5"
    path.write_bytes(b"this is not an HDF5 file\n" * 10)
    assert_one_line_error(run_cli("inspect", str(path)))


def test_inspect_foreign_and_truncated_hdf5(tmp_path: Path, demo_file: tuple[Path, str]) -> None:
    h5py = pytest.importorskip("h5py")
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f.create_dataset("x", data=np.arange(3))
    assert_one_line_error(run_cli("inspect", str(foreign)))
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(demo_file[0].read_bytes()[:4096])
    assert_one_line_error(run_cli("inspect", str(truncated)))
    assert_one_line_error(run_cli("inspect", str(tmp_path)))  # a directory


TIANSHOU_FILES = ROOT / "tests" / "data" / "tianshou_2.0.1"


def test_inspect_a_tianshou_file_with_numpy_scalars() -> None:
    # Tianshou pickles _max_prio/_min_prio/_ep_return when they are np.float32 (a DQN's
    # float32 TD errors, float32 rewards): inspect reads them as numbers
    proc = run_cli("inspect", str(TIANSHOU_FILES / "prioritized_f32.h5"))
    assert proc.returncode == 0, proc.stderr
    assert re.search(r"^class\s+PrioritizedReplayBuffer$", proc.stdout, re.M)
    assert re.search(r"^transitions\s+12 of maxsize 12", proc.stdout, re.M)
    assert re.search(r"^options\s+stack_num=1, alpha=0.6, beta=0.4$", proc.stdout, re.M)
    assert re.search(r"^priority\s+\d", proc.stdout, re.M)


def test_inspect_drop_unknown_is_the_flag_its_error_advises(tmp_path: Path) -> None:
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "ts.h5"
    path.write_bytes((TIANSHOU_FILES / "plain.h5").read_bytes())
    with h5py.File(path, "r+") as f:
        f.attrs["my_setting"] = 3  # a key Tianshou's buffers do not write
    refused = run_cli("inspect", str(path))
    assert_one_line_error(refused)
    assert "'@my_setting'" in refused.stderr and "--drop-unknown" in refused.stderr
    proc = run_cli("inspect", "--drop-unknown", str(path))
    assert proc.returncode == 0, proc.stderr
    assert re.search(r"^class\s+ReplayBuffer$", proc.stdout, re.M)
    assert re.search(r"^transitions\s+10 of maxsize 10", proc.stdout, re.M)


def test_inspect_counts_episodes_per_lane(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    buf = VectorReplayBuffer(20, 2)

    def add(lane: int, rew: float, done: bool) -> None:
        buf.add(
            {
                "obs": np.array([[0.0]]),
                "act": np.array([0]),
                "rew": np.array([rew]),
                "terminated": np.array([done]),
                "truncated": np.array([False]),
            },
            buffer_ids=[lane],
        )

    for rew, done in [(1, False), (1, False), (1, True), (2, False), (2, True), (5, False)]:
        add(0, rew, done)
    add(1, 3, True)
    episodes = find_episodes(buf)
    np.testing.assert_array_equal(episodes.returns, [3, 4, 3])
    np.testing.assert_array_equal(episodes.lens, [3, 2, 1])
    np.testing.assert_array_equal(episodes.lanes, [0, 0, 1])
    assert (episodes.cut, episodes.unfinished) == (0, 1)
    path = tmp_path / "b.h5"
    buf.save_hdf5(str(path))
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "3 complete (+ 1 unfinished)" in out
    assert re.search(r"^return\s+3\.3 ± 0\.5 \(min 3\.0, max 4\.0\)", out, re.M)


def test_inspect_full_lane_drops_the_cut_episode() -> None:
    buf = ReplayBuffer(4)
    for i, rew in enumerate((1.0, 1.0, 1.0, 2.0, 2.0, 2.0)):
        buf.add({"obs": 0.0, "act": 0, "rew": rew, "terminated": i in (2, 5), "truncated": False})
    episodes = find_episodes(buf)  # holds [1 (end of episode 1), 2, 2, 2 (episode 2)]
    np.testing.assert_array_equal(episodes.returns, [6.0])
    assert episodes.cut == 1 and episodes.unfinished == 0


def test_empty_buffer(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "empty.h5"
    ReplayBuffer(5).save_hdf5(str(path))
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "transitions  0 of maxsize 5" in out and "episodes     0 complete" in out


def test_usage_errors() -> None:
    proc = run_cli()
    assert proc.returncode == 2 and "usage" in proc.stderr
    proc = run_cli("demo", "--steps", "0")
    assert proc.returncode == 2 and "at least 1" in proc.stderr


def test_console_script_is_declared() -> None:
    tomllib = pytest.importorskip("tomllib")
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["scripts"]["replaybuf"] == "replaybuf.cli:main"
