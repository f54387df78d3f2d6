"""Many prompts through one model, in sampler batches, with a manifest and resume
(`gimdiff generate --prompts FILE -o OUTDIR`; convert/batch.py is the same for meshes).

The prompts file: one prompt a line (surrounding space stripped; blank lines and lines starting
with `#` skipped), or JSONL (`.jsonl`): one JSON object a line with `prompt` and optional `seed`
(an integer), `negative` and `name` (the output's stem). A bad line stops everything before the
model is opened, with an InputError naming the file and the line.

Names and seeds, fixed by the file alone so that a rerun finds what it made:
- a prompt's name is its `name`, else its slug (`slugify`); a name taken already (ignoring case,
  for case-insensitive file systems) gets `_2`, `_3`, ... in file order; explicit names are
  placed first and must be unique;
- a prompt without a `seed` takes the run's seed plus the number of times the same prompt (text
  and negative) came before it without one: a repeated line makes another object, and a prompt's
  seed never depends on the lines around it.

Outputs under OUTDIR: NAME.glb, or NAME.obj with NAME.mtl and NAME.png; NAME.npz with the GIM
and NAME.png with the preview when asked (NAME.preview.png beside an OBJ, whose texture takes
NAME.png). `manifest.jsonl` holds one row per prompt as it finishes: name, prompt, negative, seed,
status (ok | error), file (relative to OUTDIR; null when it failed), gim and preview when written,
seconds (its share of its sampler batch plus its own meshing and writing) and error (the reason)
when it failed. Every file is written to a temporary name and renamed; the row is appended with
one write once the files are in place, so an interrupted run leaves no half-written file and no
row without its files. A rerun skips every prompt whose last row is ok, for the same prompt,
negative, seed and outputs, and whose files exist.
"""

from __future__ import annotations

import json
import os
import re
import time
import unicodedata
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from gimdiff_cli.errors import InputError
from gimdiff_cli.generate import Prompt
from gimdiff_cli.jsonfile import json_object_line, last_rows

MANIFEST = "manifest.jsonl"
JSONL_KEYS = ("prompt", "seed", "negative", "name")
SLUG_LENGTH = 60  # characters: long enough to tell prompts apart, short enough for any file system
NAME = re.compile(r"\w[\w.-]*")  # a stem: letters (any script), digits, _, . and -, not a leading dot


@dataclass(frozen=True)
class Job:
    """One prompt of a prompts file: what to sample, the outputs' stem, and the file line (1-based)."""

    prompt: Prompt
    name: str
    line: int

    def outputs(self, fmt: str, gim: bool, preview: bool) -> dict[str, str]:
        """-> manifest key -> file name under OUTDIR: file (the mesh), gim, preview (as asked)."""
        out = {"file": f"{self.name}.{fmt}"}
        if gim:
            out["gim"] = f"{self.name}.npz"
        if preview:
            out["preview"] = companion(Path(out["file"]), ".png").name
        return out


def companion(mesh_path: Path, suffix: str) -> Path:
    """The file beside a mesh with its stem: OUT.npz, OUT.png; OUT.preview.png for a picture
    beside an OBJ, whose texture is OUT.png already."""
    if suffix == ".png" and mesh_path.suffix.lower() == ".obj":
        return mesh_path.with_name(f"{mesh_path.stem}.preview.png")
    return mesh_path.with_suffix(suffix)


def slugify(text: str, max_length: int = SLUG_LENGTH) -> str:
    """A prompt -> a file stem: its words, case-folded, accents dropped, joined by "_", cut at a
    word boundary to max_length characters ("A red mug!" -> "a_red_mug"); "prompt" when nothing
    is left."""
    # NFKD splits accents off as combining marks, which are not word characters: café -> cafe.
    words = re.findall(r"\w+", unicodedata.normalize("NFKD", text).casefold())
    slug = ""
    for word in words:
        if slug and len(slug) + 1 + len(word) > max_length:
            break
        slug = f"{slug}_{word}" if slug else word[:max_length]
    return slug or "prompt"


def read_prompts(path: str | os.PathLike, seed: int = 0, negative: str = "") -> list[Job]:
    """A prompts file (module docstring) -> its jobs, in file order. `seed` and `negative` are the
    defaults of prompts that name none. Raises InputError naming the file and line."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        raise InputError(f"{path}: line {line} is not UTF-8 text") from None
    parse = _jsonl_row if path.suffix.lower() == ".jsonl" else _text_row
    rows = [(n, row) for n, line in enumerate(text.splitlines(), 1) if (row := parse(path, n, line.strip()))]
    if not rows:
        raise InputError(f"{path}: no prompts (one a line; blank lines and # comments are skipped)")
    names = _names(path, rows)
    repeats: Counter = Counter()
    jobs = []
    for (n, row), name in zip(rows, names):
        text, neg = row["prompt"], row.get("negative", negative)
        if "seed" in row:
            s = row["seed"]
        else:
            s, repeats[text, neg] = seed + repeats[text, neg], repeats[text, neg] + 1
        jobs.append(Job(Prompt(text, s, neg), name, n))
    return jobs


def _text_row(path: Path, n: int, line: str) -> dict | None:
    return None if not line or line.startswith("#") else {"prompt": line}


def _jsonl_row(path: Path, n: int, line: str) -> dict | None:
    """One JSONL line -> {prompt, seed?, negative?, name?}, checked; None for a blank line."""
    if not line:
        return None
    where = f"{path}: line {n}"
    row = json_object_line(line, where)
    unknown = sorted(set(row) - set(JSONL_KEYS))
    if unknown:
        raise InputError(f"{where}: unknown key {', '.join(map(repr, unknown))} (want {', '.join(JSONL_KEYS)})")
    prompt = row.get("prompt")
    if not isinstance(prompt, str) or not prompt.strip():
        raise InputError(f"{where}: prompt is {prompt!r}, want a non-empty string")
    row["prompt"] = prompt.strip()
    if "seed" in row and (not isinstance(row["seed"], int) or isinstance(row["seed"], bool)):
        raise InputError(f"{where}: seed is {row['seed']!r}, want an integer")
    if not isinstance(row.get("negative", ""), str):
        raise InputError(f"{where}: negative is {row['negative']!r}, want a string")
    name = row.get("name")
    if name is not None and (not isinstance(name, str) or not NAME.fullmatch(name) or len(name) > 200):
        raise InputError(f"{where}: name is {name!r}, want a file stem (letters, digits, _, . and -; "
                         "no leading dot)")
    return row


def _names(path: Path, rows: list[tuple[int, dict]]) -> list[str]:
    """Unique output stems for the rows (module docstring): explicit names first, then slugs."""
    taken: dict[str, int] = {}
    for n, row in rows:
        if "name" in row:
            key = row["name"].casefold()
            if key in taken:
                raise InputError(f"{path}: line {n}: name {row['name']!r} is used on line {taken[key]} already")
            taken[key] = n
    names = []
    for n, row in rows:
        name = row.get("name")
        if name is None:
            base = name = slugify(row["prompt"])
            k = 2
            while name.casefold() in taken:
                name, k = f"{base}_{k}", k + 1
            taken[name.casefold()] = n
        names.append(name)
    return names


@dataclass
class BatchPlan:
    """What a run will do: the jobs still to make, and how many are finished already."""

    outdir: Path
    fmt: str
    save_gim: bool
    preview: bool
    todo: list[Job]
    already_done: int


@dataclass
class BatchSummary:
    ok: int = 0
    failed: int = 0
    already_done: int = 0
    rows: list[dict] = field(default_factory=list)
    written: list[Path] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        """0 when every prompt made its mesh, 1 when one failed (as `gimdiff convert DIR`)."""
        return 1 if self.failed else 0


def plan_batch(jobs: list[Job], outdir: str | os.PathLike, fmt: str = "glb", save_gim: bool = False,
               preview: bool = False) -> BatchPlan:
    """Compare the jobs with OUTDIR's manifest -> BatchPlan (done: last row ok, same prompt,
    negative, seed and outputs, files present)."""
    outdir = Path(outdir)
    if fmt not in ("glb", "obj"):
        raise ValueError(f"format {fmt!r}: want glb or obj")
    last = _read_manifest(outdir / MANIFEST)
    todo = [job for job in jobs if not _finished(last.get(job.name), job, outdir, job.outputs(fmt, save_gim, preview))]
    return BatchPlan(outdir, fmt, save_gim, preview, todo, len(jobs) - len(todo))


def _read_manifest(path: Path) -> dict[str, dict]:
    """name -> its last row; unreadable lines (a foreign file, a torn copy) are passed over."""
    return last_rows(path, "name")


def _finished(row: dict | None, job: Job, outdir: Path, outputs: dict[str, str]) -> bool:
    if row is None or row.get("status") != "ok":
        return False
    p = job.prompt
    same = (row.get("prompt"), row.get("negative", ""), row.get("seed")) == (p.text, p.negative, p.seed)
    return same and all(row.get(k) == v and (outdir / v).is_file() for k, v in outputs.items())


def run_batch(model, plan: BatchPlan, *, batch_size: int = 8, mesh=None, explode: float = 0.0,
              progress: Callable[[dict], None] | None = None, **settings) -> BatchSummary:
    """Make the plan's jobs with `model` (an api.Model), `batch_size` prompts per sampler batch,
    writing each job's files and then its manifest row (module docstring). mesh: api.MeshOptions;
    settings: sampling settings of Model.generate_batch (steps, guidance, ...). progress(row)
    after each job. A job that fails (no surface, a write error) is recorded and the run goes on."""
    from exporters.atomic import remove_stale_temporaries

    plan.outdir.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(plan.outdir)
    summary = BatchSummary(already_done=plan.already_done)
    manifest = os.open(plan.outdir / MANIFEST, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        for i in range(0, len(plan.todo), batch_size):
            chunk = plan.todo[i:i + batch_size]
            start = time.perf_counter()
            samples = model.generate_batch([job.prompt for job in chunk], **settings)
            share = (time.perf_counter() - start) / len(chunk)
            for job, sample in zip(chunk, samples):
                row, paths = _write_job(sample, job, plan, mesh, explode, share)
                # One write per row, after the files: an interrupted run never leaves half a line.
                os.write(manifest, (json.dumps(row, ensure_ascii=False) + "\n").encode())
                summary.rows.append(row)
                summary.written += paths
                summary.ok += row["status"] == "ok"
                summary.failed += row["status"] != "ok"
                if progress:
                    progress(row)
    finally:
        os.close(manifest)
    return summary


def _write_job(sample, job: Job, plan: BatchPlan, mesh, explode: float, share: float) -> tuple[dict, list[Path]]:
    """Write one job's GIM, preview and mesh -> (its manifest row, the paths written). Never
    raises for a failure of this job alone (KeyboardInterrupt still stops the run)."""
    from gimdiff_cli.api import NoSurface

    start = time.perf_counter()
    p = job.prompt
    outputs = job.outputs(plan.fmt, plan.save_gim, plan.preview)
    row: dict = {"name": job.name, "prompt": p.text, "negative": p.negative, "seed": p.seed, "status": "error",
                 "file": None}
    paths: list[Path] = []
    try:
        if plan.save_gim:
            paths.append(sample.save_gim(plan.outdir / outputs["gim"]))
            row["gim"] = outputs["gim"]
        if plan.preview:
            paths.append(sample.preview(plan.outdir / outputs["preview"], explode=explode, options=mesh))
            row["preview"] = outputs["preview"]
        paths += sample.save(plan.outdir / outputs["file"], mesh)
        row.update(status="ok", file=outputs["file"])
    except NoSurface:
        row["error"] = "no surface survived extraction (no 2x2 block of valid pixels within one chart)"
    except InputError as e:
        row["error"] = str(e)
    except MemoryError:
        row["error"] = "out of memory"
    except Exception as e:  # a bug or a library failure on one object must not stop the batch
        row["error"] = f"internal error: {type(e).__name__}: {e}"
    row["seconds"] = round(share + time.perf_counter() - start, 3)
    return row, paths
