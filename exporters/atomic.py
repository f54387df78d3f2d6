"""Atomic file writes: a reader never sees a half-written output.

Each file is written to a temporary name in its own folder, flushed to disk, then renamed over the
target (a rename is atomic on POSIX and Windows within one filesystem). If anything fails, the
temporary files are removed and no target is touched.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


TMP_SUFFIX = ".tmp"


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
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.{os.getpid()}-", suffix=TMP_SUFFIX, dir=target.parent)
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


def replace_folder(finished: str | os.PathLike, target: str | os.PathLike) -> Path:
    """Move a completely written folder `finished` to `target` (same filesystem); an existing
    `target` is moved aside first and deleted only once the new folder is in place."""
    import shutil

    finished, target = Path(finished), Path(target)
    if target.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old.", dir=target.parent))
        os.replace(target, old / target.name)
        os.replace(finished, target)
        shutil.rmtree(old)
    else:
        os.replace(finished, target)
    return target


def remove_stale_temporaries(folder: str | os.PathLike, min_age_s: float = 120.0) -> int:
    """Delete temporary files that a killed writer (kill -9, power loss) left under `folder`:
    ours (`.NAME.PID-XXXX.tmp`), whose process is gone and which are older than `min_age_s`
    (the age guards writers on other hosts of a shared filesystem). Returns how many."""
    import re
    import time

    removed = 0
    pattern = re.compile(r"^\..+\.(\d+)-[^.]+\.tmp$")
    for path in Path(folder).rglob(f".*{TMP_SUFFIX}"):
        m = pattern.match(path.name)
        if not m or time.time() - path.stat().st_mtime < min_age_s or _alive(int(m.group(1))):
            continue
        path.unlink(missing_ok=True)
        removed += 1
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
