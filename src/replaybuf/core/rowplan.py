"""The add fast path: a checker compiled for one input layout.

An environment step hands a buffer the same layout again and again: the same
keys, in the same order, with values of the same types. For such a layout,
:func:`compile_plan` builds a function that checks a whole input against the
existing columns in straight-line code and returns the ``(column, value)``
assignments, or None whenever anything needs the full plan of
:class:`~replaybuf.core.storage.ColumnStorage` (a new key, a missing one, a
conversion, a value to refuse). It never accepts what the full plan refuses.

The generated source holds no user data: keys, columns, shapes and dtypes are
bound as constants by position (``K0``, ``C0``, ...), so any key string is safe.

The fast path takes only values whose write cannot lose anything nor raise,
under any ``np.errstate``: the column's own dtype, safe casts, a single
integer in range of a narrower integer column, Python scalars that fit their
column exactly (a float only into a float64 or wider column, an int only into
an int64, float32-or-wider or complex one, a str without NUL only into an
object column). Float narrowing, text, objects and everything else go to the
full plan, which checks them (overflow to ``inf`` refused, NUL refused) and
casts them itself.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from replaybuf.batch import Batch

__all__ = ["Plan", "compile_plan", "row_node", "schema_of"]

Plan = Callable[[Mapping[str, Any]], "list[tuple[np.ndarray, Any]] | None"]

_INT64 = np.dtype(np.int64)
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1
# Column kinds whose values the full plan always checks (text, bytes, dates, objects).
_SLOW_KINDS = frozenset("OSUMmV")

_fast_ok: dict[tuple[np.dtype, np.dtype], int] = {}
_NO, _YES, _IF_IN_RANGE = 0, 1, 2


def _fast_cast(src: np.dtype, dst: np.dtype) -> int:
    """How the fast path may write ``src`` values into a ``dst`` column.

    ``_YES`` for safe casts (which never overflow, underflow or raise),
    ``_IF_IN_RANGE`` for integer narrowing of a single value, ``_NO``
    otherwise: float narrowing (which may overflow to ``inf``, refused, or
    underflow, which ``np.errstate`` may turn into an error) and the rest go
    to the full plan, which checks, casts and explains.
    """
    key = (src, dst)
    code = _fast_ok.get(key)
    if code is None:
        if src.kind in _SLOW_KINDS or dst.kind in _SLOW_KINDS:
            code = _NO
        elif np.can_cast(src, dst, "safe"):
            code = _YES
        elif src.kind in "iu" and dst.kind in "iu":
            code = _IF_IN_RANGE
        else:
            code = _NO
        _fast_ok[key] = code
    return code


def _cast_fits(value: np.ndarray, dtype: np.dtype, bounds: Any, rows: int | None) -> bool:
    """Whether ``value`` (of another dtype) may go into a ``dtype`` column as it is."""
    code = _fast_cast(value.dtype, dtype)
    if code == _YES:
        return True
    return code == _IF_IN_RANGE and rows is None and bool(bounds[0] <= value <= bounds[1])


def scalar_types(column: np.ndarray) -> frozenset[type]:
    """The Python scalar types the fast path writes into ``column`` as they are.

    Only those whose every value (ints checked against the int64 range) the
    column holds without overflow: a float into float64 or wider (complex128
    or wider), an int into int64, float32-or-wider or complex, a bool into
    any number column, anything but bytes into an object column (str checked
    for NUL). One-dimensional columns only (one scalar per row).
    """
    if column.ndim != 1:
        return frozenset()
    dtype = column.dtype
    kind, size = dtype.kind, dtype.itemsize
    if kind == "O":
        return frozenset({float, int, bool, str})
    if kind not in "biufc":
        return frozenset()
    out: set[type] = {bool}
    if (kind == "f" and size >= 8) or (kind == "c" and size >= 16):
        out.add(float)
    if (kind == "f" and size >= 4) or kind == "c" or dtype == _INT64:
        out.add(int)
    return frozenset(out)


def schema_of(node: Mapping[str, Any]) -> dict[str, Any]:
    """Per key: ``(column, row shape, dtype, scalar types, int bounds)``, or a nested schema."""
    out: dict[str, Any] = {}
    for key, column in node.items():
        if isinstance(column, dict):
            out[key] = schema_of(column)
        else:
            scalars = scalar_types(column)
            info = np.iinfo(column.dtype) if column.dtype.kind in "iu" else None
            bounds = (int(info.min), int(info.max)) if info is not None else None
            out[key] = (column, column.shape[1:], column.dtype, scalars, bounds)
    return out


def row_node(
    schema: Mapping[str, Any], data: Mapping[str, Any], assign: list[Any], rows: int | None
) -> int:
    """Leaves of nested ``data`` that fit existing columns as they are; -1 if any doesn't."""
    touched = 0
    for key, value in data.items():
        spec = schema.get(key)
        if spec is None:
            return -1
        kind = type(value)
        if kind is np.ndarray:
            if type(spec) is dict:
                return -1
            column, row_shape, dtype, _, bounds = spec
            shape = value.shape
            if rows is not None:
                if not shape or shape[0] != rows:
                    return -1
                shape = shape[1:]
            if shape != row_shape or dtype.kind in _SLOW_KINDS:
                return -1
            if value.dtype is not dtype and not _cast_fits(value, dtype, bounds, rows):
                return -1
        elif kind is Batch or kind is dict:
            if type(spec) is not dict:
                return -1
            sub = value.__dict__ if kind is Batch else value
            if sub:
                inner = row_node(spec, sub, assign, rows)
                if inner < 0:
                    return -1
                touched += inner
            continue
        else:
            if type(spec) is dict:
                return -1
            column, _, _, scalars, _ = spec
            if (
                rows is not None
                or kind not in scalars
                or (kind is int and not _INT64_MIN <= value <= _INT64_MAX)
                or (kind is str and "\0" in value)
            ):
                return -1
        assign.append((column, value))
        touched += 1
    return touched


def compile_plan(
    schema: Mapping[str, Any],
    keys: tuple[str, ...],
    rows: int | None,
    skip: frozenset[str],
    leaf_count: int,
) -> Plan | None:
    """A checker for inputs with exactly ``keys`` (in order), or None if no such input
    can take the fast path (a key with no column, a skipped key that is no leaf column).

    ``rows`` is the leading dimension of every value (None: one unstacked
    transition); ``skip`` names top-level leaf columns the caller checks and
    writes itself; ``leaf_count`` is the number of columns, all of which an
    input must cover.
    """
    if any(not isinstance(schema.get(key), tuple) for key in skip):
        return None
    consts: dict[str, Any] = {
        "nd": np.ndarray,
        "Bt": Batch,
        "cast": _cast_fits,
        "row_node": row_node,
        "LO": _INT64_MIN,
        "HI": _INT64_MAX,
        "NUL": "\0",
        "ROWS": rows,
    }
    body: list[str] = []
    fixed = len(skip)
    nested = False
    for i, key in enumerate(keys):
        if key in skip:
            continue
        spec = schema.get(key)
        if spec is None:
            return None
        consts[f"K{i}"] = key
        body.append(f"v = d[K{i}]")
        body.append("t = type(v)")
        if isinstance(spec, dict):
            nested = True
            consts[f"N{i}"] = spec
            body += [
                "if t is Bt:",
                "    m = v.__dict__",
                "elif t is dict:",
                "    m = v",
                "else:",
                "    return None",
                "if m:",
                f"    c = row_node(N{i}, m, a, ROWS)",
                "    if c < 0:",
                "        return None",
                "    n += c",
            ]
            continue
        column, row_shape, dtype, scalars, bounds = spec
        consts.update({f"C{i}": column, f"D{i}": dtype, f"B{i}": bounds})
        consts[f"S{i}"] = row_shape if rows is None else (rows, *row_shape)
        fixed += 1
        body.append("if t is nd:")
        if dtype.kind in _SLOW_KINDS:
            body.append("    return None")
        else:
            body += [
                f"    if v.shape != S{i}:",
                "        return None",
                f"    if v.dtype is not D{i} and not cast(v, D{i}, B{i}, ROWS):",
                "        return None",
            ]
        if rows is None and scalars:
            consts[f"SC{i}"] = scalars
            body.append(f"elif t in SC{i}:")
            body.append("    pass")
            if int in scalars:
                body += ["    if t is int and not LO <= v <= HI:", "        return None"]
            if str in scalars:
                body += ["    if t is str and NUL in v:", "        return None"]
        body += ["else:", "    return None", f"a.append((C{i}, v))"]
    if nested:
        consts["NEED"] = leaf_count
        body = ["n = FIXED", *body, "if n != NEED:", "    return None"]
        consts["FIXED"] = fixed
    elif fixed != leaf_count:
        return None  # this layout leaves columns out: the full plan zero-fills them
    source = "def plan(d):\n    a = []\n" + "".join(f"    {line}\n" for line in body)
    source += "    return a\n"
    exec(compile(source, "<replaybuf row plan>", "exec"), consts)  # no user data in source
    plan: Plan = consts["plan"]
    return plan
