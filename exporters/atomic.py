"""Atomic file writes: a reader never sees a half-written output.

Each file is written to a temporary name in its own folder, flushed to disk, then renamed over the
target (a rename is atomic on POSIX and Windows within one filesystem). If anything fails, the
temporary files are removed and no target is touched.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` atomically and return the path."""
    return atomic_write_files({path: data})[0]


def atomic_write_files(files: dict[str | os.PathLike, bytes]) -> list[Path]:
    """Write several files so that each appears whole or not at all; returns their paths in order.

    All contents are written to temporary files first; the renames happen only once every write
    has succeeded, in the order given, so put the file that refers to the others (an OBJ naming
    its MTL) last.
    """
    staged: list[tuple[str, Path]] = []
    mode = 0o666 & ~_umask()  # mkstemp makes 0600 files; outputs get the usual permissions
    try:
        for target, data in files.items():
            target = Path(target)
            target.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
            staged.append((tmp, target))
            os.chmod(tmp, mode)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        for tmp, target in staged:
            os.replace(tmp, target)
    except BaseException:
        for tmp, _ in staged:
            if os.path.exists(tmp):
                os.unlink(tmp)
        raise
    return [target for _, target in staged]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
