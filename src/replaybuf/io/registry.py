"""The buffer classes a file may name: loading never imports anything else."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from replaybuf.buffer.composed import ComposedReplayBuffer


def buffer_class(name: str) -> type[ComposedReplayBuffer] | None:
    """The replaybuf buffer class called ``name``, or None."""
    from replaybuf.buffer import composed, presets

    known: dict[str, type[ComposedReplayBuffer]] = {
        cls.__name__: cls
        for cls in (
            composed.ComposedReplayBuffer,
            composed.LaneView,
            *(getattr(presets, face) for face in presets.__all__),
        )
    }
    return known.get(name)
