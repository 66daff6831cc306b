"""Re-seal an edited buffer file: recompute its checksum header as a forger would.

Tests that edit a file to probe one check use this, so that the check under
test (not the checksum, which catches every unsealed edit) is what refuses it.
"""

from __future__ import annotations

from pathlib import Path

from replaybuf.io.safety import seal


def reseal(path: Path) -> Path:
    """Recompute the checksum header of the (format 2) file at ``path``."""
    seal(str(path))
    return path


def write_manifest(folder: str, doc: dict) -> None:  # type: ignore[type-arg]
    """Write ``doc`` as the manifest of the buffer directory ``folder``, with the
    checksum a forger would compute (any ``crc32`` in ``doc`` is replaced)."""
    from replaybuf.core.dirfiles import MANIFEST, encode_manifest

    body = {k: v for k, v in doc.items() if k != "crc32"}
    with open(f"{folder}/{MANIFEST}", "wb") as fh:
        fh.write(encode_manifest(body))
