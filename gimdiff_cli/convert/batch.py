"""Batch conversion of a folder of meshes into GIMs, with a manifest.

`OUTDIR/manifest.jsonl` holds one JSON row per input: source (path relative to the input folder),
output, status (ok | skipped | error), reason, charts, hand_uv_fraction, islands_merged,
clusters and area_covered (convert_mesh's report: small islands folded into xatlas clusters, the
charts those became, the share of the surface the GIM holds), warnings, chamfer_pct and
area_ratio (with --report), seconds, and captions when a captions file names the object. Rows are appended with a
single write each as inputs finish, so an interrupted run leaves a readable manifest; a rerun
reads it and skips every input whose row says ok and whose output exists. Outputs mirror the
input tree (`a/chair.glb` -> `OUTDIR/a/chair.npz`) so that equal names in different folders
never collide.

Every input is converted in a child process (`--workers` of them, each reused for input after
input): an input that runs past `--timeout` seconds (xatlas-python has an open report of
parametrize never returning on a scanned mesh) or takes its process down (a crash in a C library,
the kernel's out-of-memory killer) becomes an error row naming the file and why, and the batch
goes on in a fresh process.

Sharding: `--shard I/N` keeps the inputs whose relative path hashes (SHA-1) to I modulo N, so
the N jobs of a cluster array split any folder without coordination, and adding files to the
folder never moves an existing file to another shard.
"""

from __future__ import annotations

import csv
import hashlib
import json
import multiprocessing
import os
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from pathlib import Path
from typing import Callable

from gimdiff_cli.convert.isolate import die_with_parent, signal_text
from gimdiff_cli.convert.load import MESH_SUFFIXES
from gimdiff_cli.errors import InputError
from gimdiff_cli.jsonfile import last_rows

MANIFEST = "manifest.jsonl"
# Seconds an input may take before its process is stopped: the slowest shared mesh converts at
# 768 px in a few seconds here, and a 2,000,000-face mesh in about a minute.
DEFAULT_TIMEOUT = 600.0


@dataclass
class BatchSummary:
    ok: int = 0
    skipped: int = 0
    errors: int = 0
    already_done: int = 0
    rows: list[dict] = field(default_factory=list)

    def count(self, status: str) -> None:
        if status == "ok":
            self.ok += 1
        elif status == "skipped":
            self.skipped += 1
        else:
            self.errors += 1

    @property
    def exit_code(self) -> int:
        """0 when no input failed, 1 otherwise (skipped inputs are not failures)."""
        return 1 if self.errors else 0


def find_meshes(root: Path, shard: tuple[int, int] = (0, 1)) -> list[Path]:
    """Mesh files under `root`, sorted, restricted to shard (I, N)."""
    index, count = shard
    found = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES
                   and not any(part.startswith(".") for part in p.relative_to(root).parts))
    if count == 1:
        return found
    return [p for p in found if shard_of(p.relative_to(root).as_posix(), count) == index]


def shard_of(relative_path: str, count: int) -> int:
    return int.from_bytes(hashlib.sha1(relative_path.encode()).digest()[:8], "big") % count


def load_captions(path: Path) -> dict[str, list[str]]:
    """Captions by object id from a CSV (columns id/source/uid/file and caption/text) or a JSONL
    file (rows with id and caption or captions). An object id is matched against the input's
    relative path without suffix, then its stem. Several rows per object are allowed."""
    out: dict[str, list[str]] = {}
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise InputError(f"{path}: cannot read captions ({e.strerror})") from None
    if path.suffix.lower() == ".jsonl":
        rows = []
        for n, line in enumerate(text.splitlines(), 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as e:
                    raise InputError(f"{path}: line {n} is not JSON ({e.msg})") from None
    else:
        rows = list(csv.DictReader(text.splitlines()))
    for n, row in enumerate(rows, 1):
        key = next((row[k] for k in ("id", "uid", "source", "file", "object") if k in row), None)
        caps = row.get("captions", row.get("caption", row.get("text")))
        if key is None or caps is None:
            raise InputError(f"{path}: row {n} has no id and caption columns (want id,caption)")
        caps = [caps] if isinstance(caps, str) else list(caps)
        out.setdefault(str(Path(str(key)).with_suffix("")), []).extend(c.strip() for c in caps if c.strip())
    return out


def read_manifest(outdir: Path) -> dict[str, dict]:
    """The last row per source of an existing manifest (malformed lines are ignored)."""
    return last_rows(outdir / MANIFEST, "source")


def row_gim(outdir: Path, source: str, row: dict) -> Path:
    """The GIM a manifest row names: the folder layout first (the folder may have moved since it
    was written), then the row's recorded `output`. The path may not exist; callers check."""
    path = Path(outdir) / Path(source).with_suffix(".npz")
    if not path.is_file() and row.get("output") and Path(row["output"]).is_file():
        return Path(row["output"])
    return path


def convert_one(task: tuple[str, str, str, int, float, bool, int]) -> dict:
    """Convert one input in a worker process -> its manifest row (never raises)."""
    src, rel, out, resolution, min_manual_uv, report, gap = task
    from gimdiff_cli.convert.pipeline import Rejected, convert_mesh
    from gimdiff_cli.gim import save_gim

    start = time.perf_counter()
    row: dict = {"source": rel, "output": None, "status": "error", "reason": None}
    try:
        result = convert_mesh(src, resolution=resolution, min_manual_uv=min_manual_uv, gap=gap)
        if report:
            from gimdiff_cli.convert.quality import conversion_quality

            result.report.update(conversion_quality(src, result.gim))
        save_gim(result.gim, out)
        r = result.report
        row.update(status="ok", output=out, charts=r["charts"], hand_uv_fraction=r["hand_uv_fraction"],
                   islands_merged=r["islands_merged"], clusters=r["clusters"], area_covered=r["area_covered"],
                   warnings=r["warnings"] or None)
        if report:
            row.update(chamfer_pct=r["chamfer_pct"], area_ratio=r["area_ratio"])
    except Rejected as e:
        row.update(status="skipped", reason=str(e))
    except InputError as e:
        row.update(reason=str(e))
    except MemoryError:
        row.update(reason=f"{src}: out of memory")
    except Exception as e:  # a bug or a library failure on this input must not stop the batch
        row.update(reason=f"{src}: internal error: {type(e).__name__}: {e}")
    row["seconds"] = round(time.perf_counter() - start, 3)
    return {k: v for k, v in row.items() if v is not None or k in ("output", "reason")}


def run_batch(root: Path, outdir: Path, *, resolution: int = 768, workers: int = 1,
              shard: tuple[int, int] = (0, 1), captions: Path | None = None, report: bool = False,
              min_manual_uv: float = 0.0, progress: Callable[[int, int, dict], None] | None = None,
              gap: int | None = None, timeout: float | None = DEFAULT_TIMEOUT) -> BatchSummary:
    """Convert every mesh under `root` into `outdir` (module docstring); returns the counts.
    gap: empty pixels between charts (None: convert_mesh's default); timeout: seconds (wall
    clock) an input may take before it is stopped and recorded as failed (None: no limit)."""
    from gimdiff_cli.convert.pipeline import GAP_PIXELS

    from exporters.atomic import remove_stale_temporaries

    outdir.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(outdir)
    caps = load_captions(captions) if captions else {}
    done = read_manifest(outdir)
    summary = BatchSummary()
    tasks = []
    for src in find_meshes(root, shard):
        rel = src.relative_to(root).as_posix()
        out = outdir / Path(rel).with_suffix(".npz")
        prev = done.get(rel)
        if prev and prev.get("status") == "ok" and out.is_file():
            summary.already_done += 1
            continue
        tasks.append((str(src), rel, str(out), resolution, min_manual_uv, report, GAP_PIXELS if gap is None else gap))
    manifest = os.open(outdir / MANIFEST, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        for n, row in enumerate(_run(tasks, workers, timeout), 1):
            key = str(Path(row["source"]).with_suffix(""))
            found = caps.get(key) or caps.get(Path(key).name)
            if found:
                row["captions"] = found
            # One write per row: an interrupted run never leaves half a line behind.
            os.write(manifest, (json.dumps(row) + "\n").encode())
            summary.rows.append(row)
            summary.count(row["status"])
            if progress:
                progress(n, len(tasks), row)
    finally:
        os.close(manifest)
    return summary


def _run(tasks: list, workers: int, timeout: float | None):
    """The manifest rows of `tasks` as they finish, each converted by one of `workers` child
    processes (module docstring: time limit, crashes)."""
    pending, busy, idle = deque(tasks), {}, []
    try:
        while pending or busy:
            while pending and len(busy) < workers:
                worker = idle.pop() if idle else _Worker()
                worker.start(pending.popleft())
                busy[worker.conn] = worker
            first_due = None if timeout is None else max(0.0, min(w.started for w in busy.values()) + timeout - time.monotonic())
            for conn in wait(list(busy), timeout=first_due):
                worker = busy.pop(conn)
                try:
                    row = conn.recv()
                except (EOFError, OSError):  # the process is gone: a crash or a kill from outside
                    yield _error_row(worker.task, f"the converting process died ({worker.stop()})", worker.seconds)
                else:
                    idle.append(worker)
                    yield row
            for conn, worker in list(busy.items()):
                if timeout is not None and worker.seconds >= timeout:
                    del busy[conn]
                    seconds = worker.seconds
                    worker.stop()
                    yield _error_row(worker.task, f"timed out after {timeout:g} s (stopped)", seconds)
    finally:
        for worker in [*busy.values(), *idle]:
            worker.stop()


class _Worker:
    """A child process that converts the tasks sent down its pipe, one at a time."""

    def __init__(self):
        # fork where it is safe and cheap (the child has every module already imported); spawn elsewhere
        ctx = multiprocessing.get_context("fork" if sys.platform.startswith("linux") else "spawn")
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_serve, args=(child,), daemon=True)
        self.process.start()
        child.close()
        self.task, self.started = None, 0.0

    def start(self, task: tuple) -> None:
        self.task, self.started = task, time.monotonic()
        self.conn.send(task)

    @property
    def seconds(self) -> float:
        return time.monotonic() - self.started

    def stop(self) -> str:
        """End the process (at once) -> how it ended, for a manifest row."""
        if self.process.is_alive():
            self.process.kill()
        self.process.join()
        self.conn.close()
        code = self.process.exitcode
        if code is not None and code < 0:
            return signal_text(-code)
        return f"exit code {code}"


def _serve(conn) -> None:
    """A worker's loop: convert_one for every task received, until the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent stops the batch
    die_with_parent()
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        conn.send(convert_one(task))


def _error_row(task: tuple, why: str, seconds: float) -> dict:
    src, rel = task[0], task[1]
    return {"source": rel, "output": None, "status": "error", "reason": f"{src}: {why}", "seconds": round(seconds, 3)}
