"""Plain data in object columns: the values a buffer file stores as JSON text.

An object column (``info`` values that are not arrays, ragged lists) may hold
any Python object while in memory, as the reference's do. A file holds it only
when every value is *plain data*: ``None``, bools, numbers (Python or NumPy
scalars), strings, and lists, tuples and dicts (with string keys) of these.
Each row is written as one JSON text, so nothing is pickled and loading runs
no code; tuples come back as lists and NumPy scalars as Python numbers.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

__all__ = ["PLAIN", "PlainCheck", "decode", "encode", "first_unplain"]

# Nesting a file may declare; deeper JSON is refused rather than recursed into.
MAX_DEPTH = 64


def first_unplain(value: Any) -> Any:
    """The first part of ``value`` that is not plain data, or :data:`PLAIN` when it all is.

    A value nested more than :data:`MAX_DEPTH` containers deep is not plain (the
    container at that depth is returned), nor is one that contains itself.
    """
    return PlainCheck().first_unplain(value)


class PlainCheck:
    """Checks values for plain data; parts shared between them are checked once.

    So the time is linear in the distinct parts, while a value that shares its
    parts may expand to exponentially many (as its JSON text would): ``parts``
    counts them for the values checked so far, each shared part as often as it
    occurs.
    """

    def __init__(self) -> None:
        # Checked containers by id: (levels they nest, parts they expand to).
        self._done: dict[int, tuple[int, int]] = {}
        self._keep: list[Any] = []  # the checked containers, so that their ids stay theirs
        self.parts = 0

    def first_unplain(self, value: Any) -> Any:
        """As :func:`first_unplain`, adding what ``value`` expands to to ``parts``."""
        open_ids: set[int] = set()  # containers on the current path
        # Frames: [container, depth, its children, levels below, parts so far].
        frames: list[list[Any]] = []
        item, depth = value, 0
        while True:
            bad = self._enter(item, depth, open_ids, frames)
            if bad is not None:
                return bad
            while frames:  # finish the frames whose children are all checked
                frame = frames[-1]
                child = next(frame[2], _DONE)
                if child is not _DONE:
                    item, depth = child, frame[1] + 1
                    break
                frames.pop()
                done = (frame[3] + 1, frame[4] + 1)
                self._done[id(frame[0])] = done
                self._keep.append(frame[0])
                open_ids.discard(id(frame[0]))
                self._count(frames, *done)
            else:
                return PLAIN

    def _count(self, frames: list[list[Any]], height: int, parts: int) -> None:
        if frames:
            frames[-1][3] = max(frames[-1][3], height)
            frames[-1][4] += parts
        else:
            self.parts += parts

    def _enter(self, item: Any, depth: int, open_ids: set[int], frames: list[list[Any]]) -> Any:
        """Check ``item`` at ``depth``: the unplain part, or None (a container is entered)."""
        if item is None or isinstance(item, bool | int | float | str | np.bool_ | np.number):
            if isinstance(item, np.complexfloating | complex):
                return item
            self._count(frames, 0, 1)
            return None
        if not isinstance(item, list | tuple | dict):
            return item
        key = id(item)
        if key in open_ids:
            return item  # contains itself
        if key in self._done:  # shared: checked before, maybe at another depth
            height, parts = self._done[key]
            if depth + height > MAX_DEPTH:
                return item
            self._count(frames, height, parts)
            return None
        if depth >= MAX_DEPTH:
            return item
        if isinstance(item, dict):
            for k in item:
                if not isinstance(k, str):
                    return k
            children = iter(item.values())
        else:
            children = iter(item)
        open_ids.add(key)
        frames.append([item, depth, children, 0, 0])
        return None


_DONE: Any = object()


class _Plain:
    """Marker returned by :func:`first_unplain` when everything is plain."""

    def __repr__(self) -> str:
        return "<plain>"


PLAIN: Any = _Plain()


def _default(value: Any) -> Any:
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    raise TypeError(f"value of type {type(value).__name__} is not plain data")


def encode(value: Any) -> str:
    """One plain value as JSON text (NaN and infinities included, as Python's json writes them)."""
    return json.dumps(value, default=_default, allow_nan=True, separators=(",", ":"))


def _constant(name: str) -> float:
    return {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}[name]


def decode(text: str) -> Any:
    """The value :func:`encode` wrote; ValueError for text that is not such JSON."""
    try:
        value = json.loads(text, parse_constant=_constant)
    except RecursionError:
        raise ValueError("JSON value nested too deeply") from None
    if first_unplain(value) is not PLAIN:
        raise ValueError("JSON value nested too deeply")
    return value
