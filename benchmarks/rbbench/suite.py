"""The suite: every workload of ``run.py``, in execution and in presentation order."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from rbbench.workloads import (
    Context,
    wl_batch,
    wl_epoch,
    wl_framestack,
    wl_framestack_small,
    wl_hdf5,
    wl_memory,
    wl_nstep,
    wl_prio,
    wl_sample,
    wl_scaling,
    wl_sequences,
    wl_vec_sample,
)
from rbbench.write_path import (
    wl_add,
    wl_add_call,
    wl_sb3_add,
    wl_vec_add,
    wl_vec_add_call,
    wl_vec_add_spec,
)


@dataclass(frozen=True)
class Workload:
    """A named workload, the buffer families it uses, and its function."""

    name: str
    families: frozenset[str]
    fn: Callable[[Context], list[Any]]


#: execution order (grouped so that shared buffers are built once)
WORKLOADS: tuple[Workload, ...] = (
    Workload("batch", frozenset(), wl_batch),
    Workload("add", frozenset({"plain", "data"}), wl_add),
    Workload("add_call", frozenset({"plain", "data"}), wl_add_call),
    Workload("sample", frozenset({"plain", "data"}), wl_sample),
    Workload("hdf5", frozenset({"plain", "hdf5", "data"}), wl_hdf5),
    Workload("vec_add", frozenset({"vector", "data"}), wl_vec_add),
    Workload("vec_add_spec", frozenset({"vector", "data"}), wl_vec_add_spec),
    Workload("vec_add_call", frozenset({"vector", "data"}), wl_vec_add_call),
    Workload("vec_sample", frozenset({"vector", "data"}), wl_vec_sample),
    Workload("sb3_add", frozenset({"data"}), wl_sb3_add),
    Workload("prio", frozenset({"data"}), wl_prio),
    Workload("nstep", frozenset({"data"}), wl_nstep),
    Workload("sequences", frozenset({"data"}), wl_sequences),
    Workload("epoch", frozenset({"data"}), wl_epoch),
    Workload("framestack", frozenset({"frames", "frames_bytes"}), wl_framestack),
    Workload("framestack_small", frozenset({"frames", "frames_bytes"}), wl_framestack_small),
    Workload("memory", frozenset({"frames", "frames_bytes"}), wl_memory),
    Workload("scaling", frozenset(), wl_scaling),
)

#: presentation order (the issue's numbering)
PRESENTATION = (
    "batch",
    "add",
    "add_call",
    "vec_add",
    "vec_add_spec",
    "vec_add_call",
    "sb3_add",
    "sb3_vec_add",
    "sample",
    "vec_sample",
    "prio",
    "framestack",
    "framestack_small",
    "hdf5_save",
    "hdf5_load",
    "memory",
    "scaling",
    "nstep",
    "sequences",
    "epoch",
)
