"""The write-path workloads (issue 21): adds end to end, the add call alone, SB3's adapter.

Two ways of timing an add, side by side:

- *end to end* (workloads 2, 3, 3b): each op builds the library's natural
  input from pre-made columns (a ``Batch``, a dict, a ``TensorDict``) and
  adds it, as an environment loop does;
- *the call only* (2a, 3c): the inputs are built beforehand, a pool of them
  cycled through, and only ``add`` is timed. The difference between the two
  is what building the input costs.

replaybuf has a row for each of its two inputs: the spec's ``Batch``
(``info={}`` for one transition, ``info=np.array([{}] * 8, dtype=object)`` for
8 environments) and a plain dict (``replaybuf (dict)``). SB3's and cpprb's
natural inputs (arrays, keywords) need nothing built, so their two figures
are the same call. Every add case is called :data:`rbbench.libs.ADD_WARMUP`
times before it is calibrated or timed, past replaybuf's compile of the
layout's commit.

3d/3e time ``replaybuf.sb3.ReplayBuffer.add`` against SB3's own
``ReplayBuffer.add`` with the same arrays, from a rollout whose steps chain
(``obs[t + 1] == next_obs[t]`` per environment, except after an episode end,
where the next obs is a reset), as SB3's off-policy loop hands them over.

:func:`targets_markdown` checks the issue's ratios on one run's sections.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from rbbench.data import pool
from rbbench.harness import Case, Cell, TimingConfig, run_rounds
from rbbench.libs import ADD_WARMUP, PROJECT, Built, Library, cycle, import_module
from rbbench.workloads import Context, Section, _cases, _plain, _vector

DICT_ROW = f"{PROJECT} (dict)"

Extra = Callable[[Library, Any], dict[str, Case]]


def _timing(ctx: Context) -> TimingConfig:
    """Twice the rounds, each half as long: an add takes microseconds, so short rounds
    still hold thousands of calls, and on a loaded machine more of them come out
    undisturbed (each row keeps its best)."""
    t = ctx.timing
    return replace(t, rounds=2 * t.rounds, target_s=t.target_s / 2)


def _with_extras(
    ctx: Context,
    bufs: dict[str, Built | BaseException],
    main: Callable[[Library, Any], Case],
    extra: Extra,
) -> dict[str, Case | BaseException]:
    """Each library's main case, followed by its rows for other inputs (on the same buffer)."""
    cases: dict[str, Case | BaseException] = {}
    for name, case in _cases(ctx, bufs, main).items():
        cases[name] = case
        buf = bufs[name]
        if isinstance(buf, BaseException):
            continue
        try:
            cases.update(extra(ctx.libs[name], buf))
        except Exception as exc:
            cases[f"{name} (other inputs)"] = exc
    return cases


def wl_add(ctx: Context) -> list[Section]:
    """2. Single add into a full 1e6 buffer, the input built in the loop."""
    p = pool()
    cases = _with_extras(
        ctx, _plain(ctx), lambda lib, b: lib.case_add(b, p), lambda lib, b: lib.extra_add(b, p)
    )
    return [
        Section(
            "add",
            "2. Single add, end to end",
            f"One transition (obs (4,) float32) added to a full buffer of {ctx.params.capacity:,} "
            "(it overwrites the oldest); building the input is timed with the add: "
            "`Batch(obs=..., act=..., rew=..., terminated=..., truncated=False, obs_next=..., "
            "info={})` (replaybuf, tianshou), a plain dict of the same keys without info "
            "(replaybuf (dict)), a `TensorDict` (torchrl); cpprb's keywords and SB3's arrays "
            "need nothing built.",
            run_rounds(cases, _timing(ctx), ctx.log),
        )
    ]


def wl_add_call(ctx: Context) -> list[Section]:
    """2a. Single add, the input built beforehand: the add call alone."""
    p = pool()
    cases = _with_extras(
        ctx,
        _plain(ctx),
        lambda lib, b: lib.case_add_call(b, p),
        lambda lib, b: lib.extra_add_call(b, p),
    )
    return [
        Section(
            "add_call",
            "2a. Single add, the call only",
            "As 2, with every input built beforehand (a pool of 1,024 cycled through): only "
            "`add` is timed. replaybuf: the spec's `Batch(..., info={})` (its main row) and a "
            "plain dict (replaybuf (dict)); tianshou: its `Batch`; sb3: `add(obs, next_obs, "
            "action, reward, done, infos)` with arrays of leading axis 1; cpprb: "
            "`add(**keywords)`; torchrl: `add(TensorDict)`.",
            run_rounds(cases, _timing(ctx), ctx.log),
        )
    ]


def wl_vec_add(ctx: Context) -> list[Section]:
    """3. Vector add: one call adds one transition for each of 8 environments."""
    p, k = pool(), ctx.params.n_envs
    cases = _with_extras(
        ctx,
        _vector(ctx),
        lambda lib, b: lib.case_vec_add(b, p, k),
        lambda lib, b: lib.extra_vec_add(b, p, k),
    )
    return [
        Section(
            "vec_add",
            f"3. Vector add ({k} environments), end to end",
            f"One call adds {k} transitions, one per environment, to a full buffer of "
            f"{ctx.params.capacity:,} (`VectorReplayBuffer(total_size, buffer_num={k})"
            f".add(batch, buffer_ids=range({k}))`; cpprb/torchrl: one add/extend of {k} rows; "
            f"sb3: n_envs={k}); the `Batch` (info={{}}), dict or `TensorDict` is built in the "
            "loop from the step's arrays.",
            run_rounds(cases, _timing(ctx), ctx.log),
        )
    ]


def wl_vec_add_spec(ctx: Context) -> list[Section]:
    """3b. Vector add with the spec's info: ``np.array([{}] * n, dtype=object)`` per step."""
    p, k = pool(), ctx.params.n_envs
    cells = run_rounds(
        _cases(ctx, _vector(ctx), lambda lib, b: lib.case_vec_add_spec(b, p, k)),
        _timing(ctx),
        ctx.log,
    )
    return [
        Section(
            "vec_add_spec",
            f"3b. Vector add ({k} environments), info as the spec writes it, end to end",
            f"As 3, with `info=np.array([{{}}] * {k}, dtype=object)` built every step, as the "
            "spec's examples pass it (Batch-based libraries only; the others' figure is "
            "workload 3's).",
            cells,
        )
    ]


def wl_vec_add_call(ctx: Context) -> list[Section]:
    """3c. Vector add of 8 environments, the input built beforehand."""
    p, k = pool(), ctx.params.n_envs
    cases = _with_extras(
        ctx,
        _vector(ctx),
        lambda lib, b: lib.case_vec_add_call(b, p, k),
        lambda lib, b: lib.extra_vec_add_call(b, p, k),
    )
    return [
        Section(
            "vec_add_call",
            f"3c. Vector add ({k} environments), the call only",
            f"As 3, with every input built beforehand (a pool cycled through): only `add` is "
            f"timed. replaybuf (main row) and tianshou: the spec's `Batch(..., info=np.array("
            f"[{{}}] * {k}, dtype=object))`; replaybuf (dict): a plain dict of the step's arrays; "
            f"sb3: its arrays (n_envs={k}); cpprb: `add(**keywords)` of {k} rows; torchrl: "
            f"`extend(TensorDict)` of {k} rows.",
            run_rounds(cases, _timing(ctx), ctx.log),
        )
    ]


# ---- the SB3 adapter ------------------------------------------------------------------------


@dataclass
class Rollout:
    """Steps of ``n_envs`` environments as SB3's off-policy loop passes them to ``add``."""

    steps: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[Any]]]
    episodes: int


def rollout(n_envs: int, steps: int, obs_dim: int = 4, n_actions: int = 4) -> Rollout:
    """A cyclic rollout: ``obs[t + 1]`` is ``next_obs[t]`` (per environment) unless step
    ``t`` ended the episode, where ``next_obs[t]`` is the terminal observation and
    ``obs[t + 1]`` the reset one; the last step chains back to the first, so the pool
    can be cycled without a break in the chain."""
    rng = np.random.default_rng(31)
    state = rng.random((steps, n_envs, obs_dim), dtype=np.float32)
    done = rng.random((steps, n_envs)) < 1 / 200
    timeout = done & (rng.random((steps, n_envs)) < 0.3)
    out = []
    for t in range(steps):
        nxt = state[(t + 1) % steps].copy()
        infos: list[dict[str, Any]] = [{} for _ in range(n_envs)]
        for i in np.flatnonzero(done[t]).tolist():
            nxt[i] = rng.random(obs_dim, dtype=np.float32)  # the terminal observation
            infos[i] = {"terminal_observation": nxt[i].copy(), "TimeLimit.truncated": timeout[t, i]}
        out.append(
            (
                state[t].copy(),
                nxt,
                rng.integers(0, n_actions, n_envs, dtype=np.int64),
                rng.standard_normal(n_envs, dtype=np.float32),
                done[t].copy(),
                infos,
            )
        )
    return Rollout(out, int(done.sum()))


def _sb3_buffer(cls: Any, capacity: int, n_envs: int, obs_dim: int = 4, n_actions: int = 4) -> Any:
    spaces = import_module("gymnasium.spaces")
    return cls(
        capacity,
        spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
        spaces.Discrete(n_actions),
        device="cpu",
        n_envs=n_envs,
    )


def _sb3_case(buf: Any, roll: Rollout, capacity: int, n_envs: int, note: str) -> Case:
    """Fill ``buf`` past its capacity from the rollout (untimed), then time ``add``."""
    add = buf.add
    steps = roll.steps
    for i in range(capacity // n_envs + len(steps)):
        add(*steps[i % len(steps)])
    if not buf.full:
        raise RuntimeError("the buffer is not full after filling")
    it = cycle(steps)
    return Case(lambda: add(*next(it)), items_per_op=n_envs, note=note, warmup_calls=ADD_WARMUP)


def _adapter_episodes(buf: Any) -> int:
    """Episode ends the adapter's underlying buffer holds (cuts at resets would add to them)."""
    inner = buf._buffer
    return int(np.count_nonzero(inner.done[: len(inner)]))


def wl_sb3_add(ctx: Context) -> list[Section]:
    """3d/3e. ``replaybuf.sb3.ReplayBuffer.add`` against SB3's ``ReplayBuffer.add``."""
    cap, n = ctx.params.sb3_capacity, ctx.params.n_envs
    out = []
    for k, key, title in (
        (1, "sb3_add", "3d. SB3 adapter add (1 environment)"),
        (n, "sb3_vec_add", f"3e. SB3 adapter add ({n} environments)"),
    ):
        roll = rollout(k, 1024)
        cases: dict[str, Case | BaseException] = {}
        if PROJECT in ctx.libs:
            try:
                ours = _sb3_buffer(import_module("replaybuf.sb3").ReplayBuffer, cap, k)
                cases[PROJECT] = _sb3_case(ours, roll, cap, k, "replaybuf.sb3.ReplayBuffer.add")
                # A rollout that chains ends an episode only where done is set: more episode
                # ends than the rollout's would mean the adapter saw resets that are not there.
                held = _adapter_episodes(ours)
                cycles = -(-(cap // k) // len(roll.steps)) + 1
                if held > roll.episodes * cycles:
                    raise RuntimeError(f"the adapter ended {held} episodes: the steps do not chain")
            except Exception as exc:
                cases[PROJECT] = exc
        if "sb3" in ctx.libs:
            try:
                theirs = _sb3_buffer(
                    import_module("stable_baselines3.common.buffers").ReplayBuffer, cap, k
                )
                cases["sb3"] = _sb3_case(theirs, roll, cap, k, "SB3's own ReplayBuffer.add")
            except Exception as exc:
                cases["sb3"] = exc
        out.append(
            Section(
                key,
                title,
                f"`add(obs, next_obs, action, reward, done, infos)` with the same arrays for both "
                f"(n_envs={k}, obs (4,) float32, Discrete(4) actions, float32 rewards, bool "
                f"dones), into a full buffer of {cap:,}, from a rollout of 1,024 steps whose "
                "steps chain (obs[t+1] == next_obs[t] per environment; about one episode end in "
                "200 steps, 30 % of them time-limit truncations with terminal_observation in "
                "infos): replaybuf's row is `replaybuf.sb3.ReplayBuffer`, sb3's is "
                "`stable_baselines3.common.buffers.ReplayBuffer`.",
                run_rounds(cases, _timing(ctx), ctx.log),
            )
        )
    return out


# ---- the targets ----------------------------------------------------------------------


def _secs(sections: dict[str, Section], key: str, row: str) -> float | None:
    sec = sections.get(key)
    cell: Cell | None = sec.cells.get(row) if sec is not None else None
    return cell.seconds if cell is not None and cell.ok else None


def _us(x: float | None) -> str:
    return "n/a" if x is None else f"{x * 1e6:.2f}" if abs(x) < 1e-4 else f"{x * 1e6:.1f}"


def write_path_markdown(sections: dict[str, Section]) -> str:
    """The add call, the end-to-end add and their difference (building the input), per row
    (a difference below 0 is the two measurements' noise: the same call for sb3 and cpprb)."""
    rows = [
        ("replaybuf, spec's Batch", PROJECT, PROJECT, "vec_add_spec"),
        ("replaybuf, dict", DICT_ROW, DICT_ROW, "vec_add"),
        ("tianshou, Batch", "tianshou", "tianshou", "vec_add_spec"),
        ("sb3, arrays", "sb3", "sb3", "vec_add"),
        ("cpprb, keywords", "cpprb", "cpprb", "vec_add"),
        ("torchrl, TensorDict", "torchrl", "torchrl", "vec_add"),
    ]
    lines = [
        "| library, input | 1 env: add call µs | end to end µs | building the input µs | "
        "8 envs: add call µs | end to end µs | building the input µs |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, one, vec, vec_e2e in rows:
        c1, e1 = _secs(sections, "add_call", one), _secs(sections, "add", one)
        c8, e8 = _secs(sections, "vec_add_call", vec), _secs(sections, vec_e2e, vec)
        if all(x is None for x in (c1, e1, c8, e8)):
            continue
        d1 = None if c1 is None or e1 is None else e1 - c1
        d8 = None if c8 is None or e8 is None else e8 - c8
        lines.append(
            f"| {label} | {_us(c1)} | {_us(e1)} | {_us(d1)} | {_us(c8)} | {_us(e8)} | {_us(d8)} |"
        )
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class Target:
    """One of the issue's ratios: ``theirs / ours`` time (speed) must be ``>= need``
    (or, for ``at_most``, ``ours / theirs`` time must be ``<= need``)."""

    what: str
    ours: tuple[str, str]
    theirs: tuple[str, str]
    need: float
    at_most: bool = False


TARGETS = (
    Target("add call, 1 transition, dict vs SB3", ("add_call", DICT_ROW), ("add_call", "sb3"), 1.0),
    Target(
        "add call, 1 transition, spec's Batch (info={}) vs SB3",
        ("add_call", PROJECT),
        ("add_call", "sb3"),
        0.8,
    ),
    Target(
        "add call, 8 environments, spec's Batch (info object array) vs SB3, rows/s",
        ("vec_add_call", PROJECT),
        ("vec_add_call", "sb3"),
        0.8,
    ),
    Target(
        "add call, 1 transition, spec's Batch vs Tianshou",
        ("add_call", PROJECT),
        ("add_call", "tianshou"),
        8.0,
    ),
    Target(
        "add call, 8 environments, spec's Batch vs Tianshou",
        ("vec_add_call", PROJECT),
        ("vec_add_call", "tianshou"),
        8.0,
    ),
    Target(
        "end to end, 1 transition, spec's Batch built in the loop vs SB3",
        ("add", PROJECT),
        ("add", "sb3"),
        0.8,
    ),
    Target(
        "end to end, 8 environments, spec's Batch built in the loop vs SB3",
        ("vec_add_spec", PROJECT),
        ("vec_add", "sb3"),
        0.7,
    ),
    Target(
        "SB3 adapter add time / SB3's add time, 1 env",
        ("sb3_add", PROJECT),
        ("sb3_add", "sb3"),
        1.2,
        at_most=True,
    ),
    Target(
        "SB3 adapter add time / SB3's add time, 8 envs",
        ("sb3_vec_add", PROJECT),
        ("sb3_vec_add", "sb3"),
        1.2,
        at_most=True,
    ),
)


def targets_markdown(sections: dict[str, Section]) -> str:
    """Each of the issue's add-path targets this run measured: the ratio and whether it is met."""
    lines = [
        "| target (issue 21) | replaybuf µs | anchor µs | measured | needed | met |",
        "|---|---|---|---|---|---|",
    ]
    for t in TARGETS:
        ours, theirs = _secs(sections, *t.ours), _secs(sections, *t.theirs)
        if ours is None or theirs is None:
            continue
        if t.at_most:
            got, need, ok = ours / theirs, f"≤ {t.need:.1f}×", ours / theirs <= t.need
        else:
            got, need, ok = theirs / ours, f"≥ {t.need:.1f}×", theirs / ours >= t.need
        lines.append(
            f"| {t.what} | {_us(ours)} | {_us(theirs)} | {got:.2f}× | {need} | "
            f"{'yes' if ok else 'no'} |"
        )
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""
