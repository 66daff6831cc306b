"""The checkpoint of a sharded buffer: one HDF5 file per shard and a JSON manifest naming them.

A checkpoint is made whole or not at all:

1. every shard writes ``shard-<k>.<checkpoint>.h5`` (each atomically, through
   :mod:`replaybuf.core.atomic`), under a checkpoint id no earlier save used;
2. the manifest ``manifest.json`` is replaced atomically, naming those files,
   their sizes and the learner's state;
3. only then are shard files that the manifest does not name removed.

A crash before step 2 leaves the previous manifest and the files it names
untouched (the new shard files are orphans, removed by the next save); a crash
after it leaves the new checkpoint whole. So a manifest never names a missing
or an older shard file, and :func:`read` checks that every file it names is
there with the recorded size before anything is restored.

The manifest is plain JSON (no pickles) with a format name and version.
"""

from __future__ import annotations

import json
import os
import re
import secrets
from typing import Any

from replaybuf.core.atomic import replace_atomically
from replaybuf.errors import BufferFileError, BufferFileNotFoundError

__all__ = [
    "FORMAT",
    "MANIFEST",
    "VERSION",
    "new_checkpoint_id",
    "read",
    "remove_unnamed",
    "shard_file",
    "write",
]

FORMAT = "replaybuf.ray/checkpoint"
VERSION = 1
MANIFEST = "manifest.json"
_SHARD_FILE = re.compile(r"^shard-(?P<k>\d+)\.(?P<ckpt>[0-9a-f]{16})\.h5$")
_MAX_MANIFEST_BYTES = 16 << 20


def new_checkpoint_id() -> str:
    """A checkpoint id that no earlier save chose (random, 64 bits)."""
    return secrets.token_hex(8)


def shard_file(shard: int, checkpoint: str) -> str:
    """The file name of shard ``shard`` in checkpoint ``checkpoint``."""
    return f"shard-{shard}.{checkpoint}.h5"


def write(folder: str, manifest: dict[str, Any]) -> None:
    """Replace ``folder/manifest.json`` atomically by ``manifest`` (plus format and version)."""
    body = {"format": FORMAT, "version": VERSION, **manifest}
    text = json.dumps(body, indent=1, sort_keys=True, allow_nan=False)

    def put(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)

    replace_atomically(os.path.join(folder, MANIFEST), put)


def remove_unnamed(folder: str, manifest: dict[str, Any]) -> list[str]:
    """Remove the shard files in ``folder`` that ``manifest`` does not name; return them."""
    named = {entry["file"] for entry in manifest["shards"]}
    removed = []
    for name in sorted(os.listdir(folder)):
        if _SHARD_FILE.match(name) and name not in named:
            try:
                os.unlink(os.path.join(folder, name))
            except FileNotFoundError:
                continue
            removed.append(name)
    return removed


def _fail(path: str, why: str) -> BufferFileError:
    return BufferFileError(f"{path}: {why}")


def read(folder: str, check_files: bool = True) -> dict[str, Any]:
    """The manifest of the checkpoint in ``folder``, checked.

    Raises :class:`~replaybuf.BufferFileNotFoundError` when there is no
    manifest and :class:`~replaybuf.BufferFileError` naming the field for a
    damaged, foreign or newer one, or (``check_files``) when a shard file it
    names is missing or not of the recorded size.
    """
    path = os.path.join(folder, MANIFEST)
    try:
        size = os.path.getsize(path)
    except FileNotFoundError:
        raise BufferFileNotFoundError(f"{path}: no checkpoint manifest in {folder!r}") from None
    if size > _MAX_MANIFEST_BYTES:
        raise _fail(path, f"a manifest of {size} bytes is not one replaybuf wrote")
    try:
        with open(path, encoding="utf-8") as fh:
            body = json.load(fh)
    except (ValueError, UnicodeDecodeError) as exc:
        raise _fail(path, f"not a JSON manifest ({exc})") from None
    if not isinstance(body, dict) or body.get("format") != FORMAT:
        raise _fail(path, f"not a replaybuf.ray checkpoint manifest (format {FORMAT!r})")
    version = body.get("version")
    if type(version) is not int or version < 1:
        raise _fail(path, f"field 'version' must be a positive int, got {version!r}")
    if version > VERSION:
        raise _fail(path, f"version {version} is newer than this replaybuf reads ({VERSION})")
    for key, kind in (("checkpoint", str), ("layout", dict), ("shards", list), ("learner", dict)):
        if not isinstance(body.get(key), kind):
            raise _fail(path, f"field '{key}' must be a {kind.__name__}")
    checkpoint = body["checkpoint"]
    for k, entry in enumerate(body["shards"]):
        if not isinstance(entry, dict):
            raise _fail(path, f"shards[{k}] must be an object")
        name = entry.get("file")
        match = _SHARD_FILE.match(name) if isinstance(name, str) else None
        if match is None or int(match["k"]) != k or match["ckpt"] != checkpoint:
            expected = shard_file(k, checkpoint)
            raise _fail(path, f"shards[{k}].file must be {expected!r}, got {name!r}")
        for field in ("bytes", "transitions", "inserted"):
            value = entry.get(field)
            if type(value) is not int or value < 0:
                raise _fail(path, f"shards[{k}].{field} must be a count, got {value!r}")
        if check_files:
            shard_path = os.path.join(folder, str(name))
            try:
                found = os.path.getsize(shard_path)
            except FileNotFoundError:
                raise _fail(path, f"names shard file {name!r}, which is missing") from None
            if found != entry["bytes"]:
                raise _fail(
                    path, f"shard file {name!r} has {found} bytes, the manifest {entry['bytes']}"
                )
    return body
