"""Buffers: the generic composed buffer and the spec's faces, which are presets of it."""
