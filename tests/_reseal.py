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
