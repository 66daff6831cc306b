"""``replaybuf inspect``: describe a saved buffer, episode statistics and an optional plot."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from replaybuf.buffer.composed import ComposedReplayBuffer as ReplayBuffer


@dataclass(frozen=True)
class Episodes:
    """Episodes found in a buffer's stored ``rew``/``done``, lane by lane, oldest first.

    Attributes
    ----------
    returns, lens, lanes:
        Return, length and lane of every complete episode.
    cut:
        Episodes whose first transitions were overwritten (the oldest episode
        of a full lane: a full lane cannot tell whether its oldest transition
        began an episode, so it is never counted as complete).
    unfinished:
        Lanes whose newest transition does not end an episode.
    """

    returns: np.ndarray
    lens: np.ndarray
    lanes: np.ndarray
    cut: int
    unfinished: int


def lane_orders(buf: ReplayBuffer) -> list[np.ndarray]:
    """The stored slots of each lane, oldest first."""
    order = buf.stored_indices()
    edges = buf.subbuffer_edges
    lane = np.searchsorted(edges, order, side="right") - 1
    return [order[lane == j] for j in range(len(edges) - 1)]


def find_episodes(buf: ReplayBuffer) -> Episodes:
    """Return and length of every complete episode in ``buf`` (see :class:`Episodes`)."""
    edges = buf.subbuffer_edges
    returns: list[np.ndarray] = []
    lens: list[np.ndarray] = []
    lanes: list[np.ndarray] = []
    cut = unfinished = 0
    if len(buf) == 0:
        empty = np.zeros(0)
        return Episodes(empty, empty.astype(np.int64), empty.astype(np.int64), 0, 0)
    rew_col = np.asarray(buf.rew, dtype=np.float64)
    if rew_col.ndim > 1:  # vector rewards: an episode's return is the total
        rew_col = rew_col.reshape(rew_col.shape[0], -1).sum(axis=1)
    done_col = np.asarray(buf.done, dtype=bool)
    for j, order in enumerate(lane_orders(buf)):
        if order.size == 0:
            continue
        done = done_col[order]
        ends = np.flatnonzero(done)
        if not done[-1]:
            unfinished += 1
        if ends.size == 0:
            continue
        starts = np.concatenate([[0], ends[:-1] + 1])
        sums = np.add.reduceat(rew_col[order[: ends[-1] + 1]], starts)
        lengths = ends - starts + 1
        if order.size == int(edges[j + 1] - edges[j]):  # full lane: its oldest episode may be cut
            sums, lengths = sums[1:], lengths[1:]
            cut += 1
        returns.append(sums)
        lens.append(lengths)
        lanes.append(np.full(lengths.size, j, dtype=np.int64))
    if not returns:
        empty = np.zeros(0)
        return Episodes(empty, empty.astype(np.int64), empty.astype(np.int64), cut, unfinished)
    return Episodes(
        np.concatenate(returns),
        np.concatenate(lens).astype(np.int64),
        np.concatenate(lanes),
        cut,
        unfinished,
    )


def _stat(values: np.ndarray, fmt: str = ".1f") -> str:
    if values.size == 0:
        return "n/a"
    return (
        f"{values.mean():{fmt}} ± {values.std():{fmt}} "
        f"(min {values.min():{fmt}}, max {values.max():{fmt}})"
    )


def _size(nbytes: int) -> str:
    size = float(nbytes)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    raise AssertionError  # pragma: no cover


def describe(buf: ReplayBuffer, path: str, episodes: Episodes) -> list[str]:
    """The report lines of ``replaybuf inspect``."""
    edges = buf.subbuffer_edges
    caps = np.diff(edges)
    lengths = np.array([o.size for o in lane_orders(buf)])
    lines = [
        f"file         {path} ({_size(os.path.getsize(path))})",
        f"class        {type(buf).__name__}",
        f"transitions  {len(buf)} of maxsize {buf.maxsize} ({_size(buf.nbytes)} in memory)",
    ]
    if caps.size > 1:
        cap = f"{caps[0]} each" if np.all(caps == caps[0]) else ", ".join(map(str, caps))
        shown = " ".join(map(str, lengths[:16])) + (" ..." if lengths.size > 16 else "")
        lines.append(f"lanes        {caps.size} (capacity {cap}); stored: {shown}")
    else:
        lines.append("lanes        1")
    options = {k: v for k, v in buf.options.items() if k in ("stack_num", "alpha", "beta")}
    if options:
        lines.append("options      " + ", ".join(f"{k}={v:g}" for k, v in options.items()))
    lines.append("keys")
    leaves = buf.columns()
    width = max((len(p) for p, _ in leaves), default=0)
    for key, arr in leaves:
        lines.append(f"  {key:<{width}}  {arr.dtype!s:<8} {tuple(arr.shape[1:])}")
    n = episodes.returns.size
    extra = []
    if episodes.cut:
        extra.append(f"{episodes.cut} cut off by overwriting")
    if episodes.unfinished:
        extra.append(f"{episodes.unfinished} unfinished")
    lines.append(f"episodes     {n} complete" + (f" (+ {', '.join(extra)})" if extra else ""))
    lines.append(f"return       {_stat(episodes.returns)}")
    lines.append(f"length       {_stat(episodes.lens.astype(np.float64))}")
    prio = priorities(buf)
    if prio is not None:
        lines.append(f"priority     {_stat(prio, '.3g')}")
    return lines


def priorities(buf: ReplayBuffer) -> np.ndarray | None:
    """The sampling priorities (``(|td| + eps) ** alpha``) of the stored transitions, oldest
    first lane by lane; None for a buffer that is not prioritized."""
    if "alpha" not in buf.options:
        return None
    return np.asarray(buf.weight[buf.stored_indices()], dtype=np.float64)


def plot_path(path: str) -> str:
    """Where ``--plot`` writes without ``--plot-out``: the file's name with ``.png``."""
    root, ext = os.path.splitext(path)
    return path + ".png" if ext.lower() == ".png" else root + ".png"


def plot(episodes: Episodes, out: str, title: str, priorities: np.ndarray | None = None) -> None:
    """Draw episode returns and lengths, and the priority distribution when given, to a PNG.

    Needs matplotlib (the ``plot`` extra), drawn headless (the Agg backend).
    """
    try:
        import matplotlib
    except ImportError:
        raise ModuleNotFoundError(
            '--plot needs matplotlib: pip install "replaybuf[plot]"'
        ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if priorities is not None:
        fig = plt.figure(figsize=(8, 8))
        grid = fig.add_gridspec(3, 1, height_ratios=(1, 1, 0.9), hspace=0.45)
        ax_r = fig.add_subplot(grid[0])
        ax_l = fig.add_subplot(grid[1], sharex=ax_r)
        _priority_histogram(fig.add_subplot(grid[2]), priorities)
    else:
        fig, (ax_r, ax_l) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    x = np.arange(episodes.returns.size)
    ax_r.plot(x, episodes.returns, ".", ms=3)
    ax_l.plot(x, episodes.lens, ".", ms=3, color="tab:orange")
    bounds = np.flatnonzero(np.diff(episodes.lanes)) + 0.5
    for ax in (ax_r, ax_l):
        for b in bounds:
            ax.axvline(b, color="0.85", lw=0.8, zorder=0)
    ax_r.set_ylabel("return")
    ax_l.set_ylabel("length")
    ax_l.set_xlabel("episode (lane by lane, oldest first)")
    ax_r.set_title(title)
    if priorities is None:
        fig.tight_layout()
    fig.savefig(out, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)


def _priority_histogram(ax: Any, priorities: np.ndarray) -> None:
    values = priorities[priorities > 0]
    if values.size:
        lo, hi = float(values.min()), float(values.max())
        bins = np.geomspace(lo, hi, 50) if hi > lo else np.array([lo * 0.9, hi * 1.1])
        ax.hist(values, bins=bins, color="tab:green")
        ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("sampling priority (|TD error| + eps) ** alpha")
    ax.set_ylabel("transitions")
    ax.set_title(f"priorities of the {values.size} stored transitions", fontsize=10)


def load(path: str, drop_unknown: bool = False) -> Any:
    """Load any buffer file (raises :class:`~replaybuf.errors.BufferFileError`);
    ``drop_unknown`` as for ``load_hdf5``."""
    from replaybuf.buffer.composed import ComposedReplayBuffer as ReplayBuffer

    return ReplayBuffer.load_hdf5(path, drop_unknown=drop_unknown)
