"""Machine description and the results tables (markdown for the console and results.md, JSON)."""

from __future__ import annotations

import datetime as _dt
import os
import platform
import sys
from collections.abc import Iterable, Sequence
from typing import Any

from rbbench.harness import Cell
from rbbench.libs import PROJECT, REFERENCE, Library, dist_version
from rbbench.workloads import ScalingSection, Section


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _ram_gib() -> str:
    try:
        with open("/proc/meminfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return f"{int(line.split()[1]) / 2**20:.1f} GiB"
    except OSError:
        pass
    return "unknown"


def machine_info(libs: Iterable[Library]) -> dict[str, Any]:
    """CPU, cores, RAM, Python, NumPy and every library's version, plus the date."""
    versions: dict[str, str] = {"numpy": dist_version("numpy")}
    for lib in libs:
        versions.update(lib.versions())
    env = {k: os.environ[k] for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE") if k in os.environ}
    return {
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "ram": _ram_gib(),
        "os": f"{platform.system()} {platform.release()}",
        "python": f"{platform.python_implementation()} {sys.version.split()[0]}",
        "versions": versions,
        "env": env,
    }


def _fmt_us(s: float) -> str:
    us = s * 1e6
    if us >= 100:
        return f"{us:,.0f}"
    if us >= 10:
        return f"{us:.1f}"
    return f"{us:.2f}"


def _fmt_rate(x: float) -> str:
    if x >= 1e6:
        return f"{x / 1e6:.2f} M"
    if x >= 1e3:
        return f"{x / 1e3:.1f} k"
    return f"{x:.1f}"


def _ratio(better: float | None, this: float | None) -> str:
    """``better / this`` as "N.NN×" (how many times faster / smaller ``this`` is)."""
    if better is None or this is None or this <= 0:
        return "n/a"
    return f"{better / this:.2f}×"


def _metric(cell: Cell, metric: str) -> float | None:
    if not cell.ok:
        return None
    return cell.value if metric == "bytes" else cell.seconds


def owner(row: str) -> str:
    """The library a row belongs to: ``"torchrl (strict_length=True)"`` -> ``"torchrl"``."""
    return row.split(" (", 1)[0]


def _best_other(cells: dict[str, Cell], lib: str, metric: str) -> float | None:
    """The best anchor row of another library (the project's rows are never anchors)."""
    vals = [
        v
        for name, c in cells.items()
        if owner(name) not in (owner(lib), PROJECT) and (v := _metric(c, metric)) is not None
    ]
    return min(vals) if vals else None


def row_order(cells: dict[str, Cell], libraries: Sequence[str]) -> list[str]:
    """Each library's row followed by its extra-setting rows, then rows of no library
    (a baseline such as plain NumPy)."""
    rows: list[str] = []
    for lib in libraries:
        rows += [k for k in cells if k == lib]
        rows += [k for k in cells if k != lib and owner(k) == lib]
    rows += [k for k in cells if k not in rows and owner(k) not in libraries]
    return rows


def _status_text(cell: Cell) -> str:
    if cell.status == "error":
        return f"error: {cell.note}"
    return "n/a"


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_md_escape(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def section_markdown(sec: Section, libraries: Sequence[str]) -> str:
    """One workload's table: a row per library."""
    ref = sec.cells.get(REFERENCE)
    ref_v = _metric(ref, sec.metric) if ref else None
    if sec.metric == "bytes":
        header = ["library", "bytes/transition", *sec.extra_columns]
    elif sec.metric == "seconds":
        header = ["library", "s/op", "transitions/s", *sec.extra_columns]
    else:
        header = ["library", "µs/op", "ops/s", "transitions/s"]
    header += [f"vs {REFERENCE}", "vs best other anchor", "notes"]
    rows: list[list[str]] = []
    for lib in row_order(sec.cells, libraries):
        cell = sec.cells[lib]
        n_value_cols = len(header) - 4
        if not cell.ok:
            text = _status_text(cell)
            note = "" if cell.status == "error" else cell.note
            rows.append([lib, text, *([""] * n_value_cols), "", "", note])
            continue
        v = _metric(cell, sec.metric)
        assert v is not None
        if sec.metric == "bytes":
            vals = [f"{v:,.0f}"]
        elif sec.metric == "seconds":
            vals = [f"{v:.3f}", _fmt_rate(cell.items_per_op / v)]
        else:
            vals = [_fmt_us(v), _fmt_rate(1 / v), _fmt_rate(cell.items_per_op / v)]
        vals += [str(cell.extra.get(c, "")) for c in sec.extra_columns if sec.metric != "time"]
        rows.append(
            [
                lib,
                *vals,
                _ratio(ref_v, v),
                _ratio(_best_other(sec.cells, lib, sec.metric), v),
                cell.note,
            ]
        )
    return f"### {sec.title}\n\n{sec.description}\n\n{_table(header, rows)}\n"


def scaling_markdown(sec: ScalingSection, libraries: Sequence[str]) -> str:
    """The scaling table: a row per (operation, library), a column per size."""
    header = ["operation", "library", *[f"{s:,}" for s in sec.sizes]]
    rows: list[list[str]] = []
    notes: dict[str, str] = {}
    for op, by_size in sec.ops.items():
        for lib in libraries:
            row = [op, lib]
            for size in sec.sizes:
                cells = by_size.get(size, {})
                cell = cells.get(lib)
                if cell is None:
                    row.append("")
                elif not cell.ok:
                    row.append(cell.status)
                    notes.setdefault(f"{op}, {lib}", _status_text(cell) if cell.note else "")
                    if cell.status == "n/a" and cell.note:
                        notes[f"{op}, {lib}"] = f"n/a: {cell.note}"
                else:
                    assert cell.seconds is not None
                    ref = cells.get(REFERENCE)
                    ref_s = ref.seconds if ref is not None and ref.ok else None
                    rel = f" ({_ratio(ref_s, cell.seconds)})" if lib != REFERENCE and ref_s else ""
                    row.append(_fmt_us(cell.seconds) + rel)
            rows.append(row)
    foot = "".join(f"- {where}: {what}\n" for where, what in notes.items() if what)
    return f"### {sec.title}\n\n{sec.description}\n\n{_table(header, rows)}\n" + (
        f"\n{foot}" if foot else ""
    )


def _short(cell: Cell | None, metric: str) -> str:
    if cell is None:
        return ""
    if not cell.ok:
        return "error" if cell.status == "error" else "n/a"
    v = _metric(cell, metric)
    assert v is not None
    if metric == "bytes":
        return f"{v:,.0f} B"
    if metric == "seconds":
        return f"{v:.3f} s"
    return f"{_fmt_us(v)} µs"


def summary_markdown(sections: Sequence[Section | ScalingSection], libraries: Sequence[str]) -> str:
    """One row per workload, one column per library, plus the project's two ratios."""
    header = ["workload", *libraries, f"{PROJECT} vs {REFERENCE}", f"{PROJECT} vs best anchor"]
    rows: list[list[str]] = []
    for sec in sections:
        if isinstance(sec, ScalingSection):
            continue
        mine = sec.cells.get(PROJECT)
        mine_v = _metric(mine, sec.metric) if mine is not None else None
        ref = sec.cells.get(REFERENCE)
        ref_v = _metric(ref, sec.metric) if ref is not None else None
        best = _best_other(sec.cells, PROJECT, sec.metric)
        rows.append(
            [
                sec.title,
                *[_short(sec.cells.get(lib), sec.metric) for lib in libraries],
                _ratio(ref_v, mine_v) if mine_v is not None else "n/a",
                _ratio(best, mine_v) if mine_v is not None else "n/a",
            ]
        )
    return _table(header, rows)


def machine_markdown(info: dict[str, Any]) -> str:
    """The machine table."""
    rows = [
        ["date", info["date"]],
        ["CPU", info["cpu"]],
        ["cores", str(info["cores"])],
        ["RAM", info["ram"]],
        ["OS", info["os"]],
        ["Python", info["python"]],
    ]
    for key, label in (
        ("load", "load"),
        ("torch_threads", "torch threads"),
        ("repo", "replaybuf commit"),
    ):
        if key in info:
            rows.append([label, str(info[key])])
    rows += [[k, v] for k, v in info["versions"].items()]
    rows += [[f"env {k}", v] for k, v in info.get("env", {}).items()]
    return _table(["", ""], rows)


def results_markdown(
    info: dict[str, Any],
    sections: Sequence[Section | ScalingSection],
    libraries: Sequence[str],
    settings: dict[str, Any],
    after_summary: str = "",
) -> str:
    """The whole results.md (``after_summary``: more markdown under the summary table)."""
    parts = [
        "# replaybuf benchmarks: results",
        "",
        "Generated by `python benchmarks/run.py"
        + (" " + " ".join(settings["argv"]) if settings.get("argv") else "")
        + "`; see `benchmarks/README.md` for what each workload does.",
        f"Each figure is the best of {settings['rounds']} alternating rounds "
        f"(~{settings['target_s']} s each). `vs {REFERENCE}` and `vs best other anchor` are "
        "speed (or memory) ratios: above 1× means this row is faster (smaller) than that one. "
        f"The anchors are every library except {PROJECT}.",
        "",
        "## Machine",
        "",
        machine_markdown(info),
        "",
        "## Summary",
        "",
        "Per operation (µs), per file operation (s) or per transition (bytes); lower is better.",
        "",
        summary_markdown(sections, libraries),
        "",
        *([after_summary, ""] if after_summary else []),
        "## Results",
        "",
    ]
    for sec in sections:
        if isinstance(sec, ScalingSection):
            parts.append(scaling_markdown(sec, libraries))
        else:
            parts.append(section_markdown(sec, libraries))
    return "\n".join(parts).rstrip() + "\n"


def results_json(
    info: dict[str, Any],
    sections: Sequence[Section | ScalingSection],
    settings: dict[str, Any],
) -> dict[str, Any]:
    """The whole results.json."""
    out: dict[str, Any] = {"machine": info, "settings": settings, "workloads": {}}
    for sec in sections:
        if isinstance(sec, ScalingSection):
            out["workloads"][sec.key] = {
                "title": sec.title,
                "description": sec.description,
                "sizes": list(sec.sizes),
                "ops": {
                    op: {
                        str(size): {lib: c.to_json() for lib, c in cells.items()}
                        for size, cells in by_size.items()
                    }
                    for op, by_size in sec.ops.items()
                },
            }
        else:
            out["workloads"][sec.key] = {
                "title": sec.title,
                "description": sec.description,
                "metric": sec.metric,
                "cells": {lib: c.to_json() for lib, c in sec.cells.items()},
            }
    return out


def inject(path: str, markdown: str, start: str, end: str) -> bool:
    """Replace the text between ``start`` and ``end`` markers in ``path``; False if absent."""
    with open(path, encoding="utf-8") as f:
        text = f.read()
    i, j = text.find(start), text.find(end)
    if i < 0 or j < i:
        return False
    new = text[: i + len(start)] + "\n" + markdown.rstrip() + "\n" + text[j:]
    with open(path, "w", encoding="utf-8") as f:
        f.write(new)
    return True
