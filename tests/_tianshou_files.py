"""What the tests of Tianshou's files compare: the fixture script, and a replaybuf buffer
described in the form of its ``describe``."""

from __future__ import annotations

import hashlib
import importlib.util
import sys
from pathlib import Path
from typing import Any

DATA = Path(__file__).parent / "data"


def _maker() -> Any:
    name = "make_tianshou_fixtures"
    if name not in sys.modules:  # registered, so that the reference can pickle her_reward
        spec = importlib.util.spec_from_file_location(name, DATA / f"{name}.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


maker = _maker()


def describe(buf: Any) -> dict[str, Any]:
    """What a replaybuf buffer holds, in the form of the fixture script's ``describe``."""
    state = buf.state_dict()
    lanes, rng = state["lanes"], state["rng"]
    out: dict[str, Any] = {
        "len": len(buf),
        "lanes": [
            {
                **{
                    k: int(lanes[k][j])
                    for k in ("capacity", "cursor", "lengths", "last", "ep_len", "ep_start")
                },
                "ep_return": float(lanes["ep_return"][j]),
            }
            for j in range(len(lanes["capacity"]))
        ],
        "data": maker.flat(state["data"], maker.stored_rows(lanes["capacity"], lanes["lengths"])),
        "rng": [
            [
                hashlib.sha256(rng["keys"][g].astype("<u4").tobytes()).hexdigest(),
                int(rng["pos"][g]),
                int(rng["gauss"][g, 0]),
                float(rng["gauss"][g, 1]),
            ]
            for g in range(len(rng["pos"]))
        ],
    }
    if "priorities" in state["sampler"]:
        sampler = state["sampler"]
        out["sampler"] = {
            "priorities": sampler["priorities"].tolist(),
            **{k: float(sampler[k]) for k in ("beta", "max_prio", "min_prio")},
        }
    return out
