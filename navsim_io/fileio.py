"""Atomic file writes: every long job writes its outputs through here, so an interruption never leaves a
half-written file behind and concurrent writers (shards, worker processes) never share a temporary name.

Kept free of heavy imports (no OpenCV, no torch) so scoring workers can use it cheaply.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import BinaryIO, Callable


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None], fsync: bool = False) -> None:
    """Call `write(fh)` on a per-process temporary file next to `path`, then rename it onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            write(fh)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` atomically."""
    atomic_write(path, lambda fh: fh.write(data))
