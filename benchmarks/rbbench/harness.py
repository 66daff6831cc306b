"""Timing harness: cells, best-of-rounds timing, and library alternation.

Every library's operation for one workload is set up first, then timed in
``rounds`` rounds. In each round every library runs its operation ``number``
times back to back (timeit-style: garbage collection off inside the timed loop,
``gc.collect()`` before it), and the libraries take turns in a rotating order so
none is always first or last. Each library keeps its best round.
"""

from __future__ import annotations

import gc
import itertools
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

Op = Callable[[], Any]


class NotAvailable(Exception):
    """Raised by an adapter whose library lacks the feature a workload needs."""


@dataclass
class Cell:
    """One library's result for one workload (or one size of a scaling workload).

    ``status`` is ``"ok"``, ``"n/a"`` (the library lacks the feature) or
    ``"error"`` (setup or the operation raised). ``seconds`` is the best
    round's time per operation; ``value`` holds a non-time figure
    (for example bytes per transition) where the workload measures one.
    """

    library: str
    status: str = "ok"
    seconds: float | None = None
    value: float | None = None
    rounds: list[float] = field(default_factory=list)
    number: int = 0
    items_per_op: int = 1
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Whether this cell holds a measurement."""
        return self.status == "ok"

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict of this cell."""
        out: dict[str, Any] = {"library": self.library, "status": self.status}
        if self.seconds is not None:
            out["us_per_op"] = self.seconds * 1e6
            out["ops_per_s"] = 1.0 / self.seconds if self.seconds > 0 else None
            out["items_per_op"] = self.items_per_op
            out["items_per_s"] = self.items_per_op / self.seconds if self.seconds > 0 else None
            out["rounds_us"] = [r * 1e6 for r in self.rounds]
            out["number_per_round"] = self.number
        if self.value is not None:
            out["value"] = self.value
        if self.note:
            out["note"] = self.note
        if self.extra:
            out["extra"] = self.extra
        return out


def error_cell(library: str, exc: BaseException) -> Cell:
    """A cell for a library whose setup or operation raised ``exc``."""
    if isinstance(exc, NotAvailable):
        return Cell(library, status="n/a", note=str(exc))
    msg = f"{type(exc).__name__}: {exc}".strip().replace("\n", " ")
    if len(msg) > 160:
        msg = msg[:157] + "..."
    return Cell(library, status="error", note=msg, extra={"traceback": traceback.format_exc()})


@dataclass
class Case:
    """One library's prepared operation for one workload.

    ``op`` is called once per iteration. ``items_per_op`` is how many
    transitions one call handles (for transitions/s). ``number`` fixes the
    iterations per round; ``None`` calibrates it to the round target.
    ``keep`` holds whatever must stay alive (the buffer) while ``op`` runs.
    ``warmup_calls`` calls of ``op`` run before anything is calibrated or timed
    (the add workloads: replaybuf compiles a layout's commit after its first
    64 adds, so a timed add must come after more than that).
    """

    op: Op
    items_per_op: int = 1
    number: int | None = None
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    keep: Any = None
    warmup_calls: int = 0


def _time_loop(op: Op, number: int) -> float:
    """Seconds per call of ``op`` over ``number`` back-to-back calls, gc disabled."""
    gc.collect()
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        loop = itertools.repeat(None, number)
        start = time.perf_counter()
        for _ in loop:
            op()
        elapsed = time.perf_counter() - start
    finally:
        if was_enabled:
            gc.enable()
    return elapsed / number


def calibrate(op: Op, target_s: float, warmup_s: float) -> int:
    """Warm ``op`` up for about ``warmup_s`` and return iterations for a ``target_s`` round."""
    # warm-up: at least 3 calls, then keep going until warmup_s has passed
    start = time.perf_counter()
    calls = 0
    while calls < 3 or (time.perf_counter() - start) < warmup_s:
        op()
        calls += 1
        if calls >= 100_000:
            break
    per_call = (time.perf_counter() - start) / calls
    # a second, tighter estimate from a short gc-free loop
    probe = max(1, min(calls, int(0.02 / max(per_call, 1e-9))))
    per_call = min(per_call, _time_loop(op, probe))
    return max(1, int(target_s / max(per_call, 1e-9)))


@dataclass
class TimingConfig:
    """How long and how often to time."""

    rounds: int = 5
    target_s: float = 0.2
    warmup_s: float = 0.1


def run_rounds(
    cases: dict[str, Case | BaseException],
    cfg: TimingConfig,
    log: Callable[[str], None] = print,
) -> dict[str, Cell]:
    """Time every case in alternating rounds and return each library's best-round cell.

    A library whose entry is an exception (setup failed, or the feature is
    missing) gets an ``error``/``n/a`` cell without being timed.
    """
    # Collect once, then freeze everything alive (imports, buffers) into the permanent
    # generation, so that the gc.collect() before each timed loop only scans what the
    # operations themselves allocated (a full collection here takes ~0.3 s).
    gc.collect()
    gc.freeze()
    try:
        return _run_rounds(cases, cfg, log)
    finally:
        gc.unfreeze()


def _run_rounds(
    cases: dict[str, Case | BaseException],
    cfg: TimingConfig,
    log: Callable[[str], None],
) -> dict[str, Cell]:
    cells: dict[str, Cell] = {}
    numbers: dict[str, int] = {}
    live: list[str] = []
    for lib, case in cases.items():
        if isinstance(case, BaseException):
            cells[lib] = error_cell(lib, case)
            continue
        try:
            for _ in range(case.warmup_calls):
                case.op()
            if case.number:
                case.op()  # one warm-up call for fixed-count (slow) operations
                numbers[lib] = case.number
            else:
                numbers[lib] = calibrate(case.op, cfg.target_s, cfg.warmup_s)
        except Exception as exc:
            cells[lib] = error_cell(lib, exc)
            continue
        cells[lib] = Cell(
            lib,
            items_per_op=case.items_per_op,
            number=numbers[lib],
            note=case.note,
            extra=dict(case.extra),
        )
        live.append(lib)

    for r in range(cfg.rounds):
        if not live:
            break
        k = r % len(live)
        order = live[k:] + live[:k]
        for lib in order:
            cell = cells[lib]
            if not cell.ok:
                continue
            case = cases[lib]
            assert isinstance(case, Case)
            try:
                cell.rounds.append(_time_loop(case.op, numbers[lib]))
            except Exception as exc:
                cells[lib] = error_cell(lib, exc)
        log(f"    round {r + 1}/{cfg.rounds} done")

    for cell in cells.values():
        if cell.ok and cell.rounds:
            cell.seconds = min(cell.rounds)
    return cells


def ordered(libraries: Sequence[str], cells: dict[str, Cell]) -> list[Cell]:
    """The cells in the canonical library order (libraries with no cell are skipped)."""
    return [cells[lib] for lib in libraries if lib in cells]
