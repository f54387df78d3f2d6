"""A training run as one picture (`gimdiff plot RUN_DIR -o curves.png`; docs/training.md,
"Watching a run"):

    title          RUN_DIR, steps, stages, the last loss
    loss panel     every stage's loss and parts against the global step, log-scaled y, stage
                   boundaries dashed and labelled "i kind"; its legend above it (one colour per
                   name: loss, then the parts: albedo, geometry, ...)
    lr panel       the learning rate against the same steps
    validation     the validation previews (albedo | positions | charts) side by side: a row per
                   validation step (at most `max_rows`, evenly picked, first and last kept), a
                   column per prompt

It reads RUN_DIR/metrics.jsonl (required) and RUN_DIR/validation.jsonl with the previews under
RUN_DIR/validation/step_N/NN.png (optional), the files `gimdiff train` writes (docs/training.md,
"Outputs"). A run may still be writing them: what has been logged is drawn.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gimdiff_cli.errors import InputError
from gimdiff_cli.jsonfile import json_object_line
from gimdiff_cli.render.plot import COLOURS, INK, Axes, Canvas

METRICS, VALIDATION = "metrics.jsonl", "validation.jsonl"
# Row keys that are not parts of the loss (docs/training.md, "Outputs").
NOT_PARTS = frozenset({"step", "stage", "kind", "stage_step", "loss", "lr", "samples_per_s", "grad_norm", "time"})
WIDTH, MAX_ROWS = 1200, 8
# Layout, in output pixels.
LEFT, RIGHT = 80, 30
TITLE_H, LEGEND_H, LOSS_H, GAP_H, LR_H, BOTTOM_H = 36, 30, 420, 60, 170, 50
CURVES_HEIGHT = TITLE_H + LEGEND_H + LOSS_H + GAP_H + LR_H + BOTTOM_H
GRID_TITLE_H, HEADER_H, LABEL_W, PAD, MAX_CELL_H = 36, 24, 110, 8, 240
DECADES = 4  # the loss axis spans at most this many decades below its top: a KL term of 1e-7
             # would otherwise squash every other curve into a band


@dataclass(frozen=True)
class Series:
    """One curve: a stage's loss or part; (N,) steps and (N,) positive finite values."""

    name: str
    stage: int
    steps: np.ndarray
    values: np.ndarray


@dataclass(frozen=True)
class ValidationRow:
    """A validation: its step, prompts and each prompt's preview picture (None: not found)."""

    step: int
    prompts: tuple[str, ...]
    images: tuple[Path | None, ...]


# -- reading ------------------------------------------------------------------------------------


def read_rows(path: Path, required: dict[str, tuple[type, ...]]) -> list[dict]:
    """A JSONL file -> its rows, each a JSON object with the `required` keys of those types;
    otherwise InputError naming the file and line."""
    rows = []
    for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        row = json_object_line(line, f"{path}:{n}")
        for key, types in required.items():
            if not isinstance(row.get(key), types) or isinstance(row.get(key), bool):
                raise InputError(f"{path}:{n}: {key!r} is {json.dumps(row.get(key))[:40]}, want "
                                 f"{' or '.join(t.__name__ for t in types)}")
        rows.append(row)
    return rows


def read_metrics(run_dir: Path) -> list[dict]:
    """RUN_DIR/metrics.jsonl -> its rows by step (InputError when missing, broken or empty)."""
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: not a folder (want the RUN_DIR of `gimdiff train`)")
    path = run_dir / METRICS
    if not path.is_file():
        raise InputError(f"{path}: missing (is {run_dir} a `gimdiff train` RUN_DIR?)")
    number = (int, float)
    rows = read_rows(path, {"step": number, "stage": (int,), "loss": number, "lr": number})
    if not rows:
        raise InputError(f"{path}: no rows yet (the run has not logged a step)")
    return sorted(rows, key=lambda r: r["step"])


def read_validation(run_dir: Path) -> list[ValidationRow]:
    """RUN_DIR/validation.jsonl (absent: []) -> rows by step, each prompt k's preview found as
    RUN_DIR/validation/step_N/kk.png (the run folder may have moved) or at the path the row lists."""
    path = run_dir / VALIDATION
    if not path.is_file():
        return []
    out = []
    for row in read_rows(path, {"step": (int,), "prompts": (list,), "files": (list,)}):
        step, listed = row["step"], [Path(str(f)) for f in row["files"]]
        images = []
        for k in range(len(row["prompts"])):
            name = f"{k:02d}.png"
            candidates = [run_dir / "validation" / f"step_{step:08d}" / name] + [f for f in listed if f.name == name]
            images.append(next((f for f in candidates if f.is_file()), None))
        out.append(ValidationRow(step, tuple(map(str, row["prompts"])), tuple(images)))
    return sorted(out, key=lambda r: r.step)


def loss_series(rows: list[dict]) -> list[Series]:
    """Metrics rows -> a series per (stage, name): the loss and each part, non-positive and
    non-finite values left out (a log axis cannot show them)."""
    out = []
    for stage in sorted({r["stage"] for r in rows}):
        mine = [r for r in rows if r["stage"] == stage]
        names = ["loss"] + sorted({k for r in mine for k, v in r.items()
                                   if k not in NOT_PARTS and isinstance(v, (int, float)) and not isinstance(v, bool)})
        for name in names:
            pairs = [(r["step"], float(r[name])) for r in mine if isinstance(r.get(name), (int, float))
                     and math.isfinite(r[name]) and r[name] > 0]
            if pairs:
                steps, values = np.array(pairs).T
                out.append(Series(name, stage, steps, values))
    return out


def stage_starts(rows: list[dict]) -> list[tuple[int, float, str]]:
    """(stage, global step at which it started, kind) per stage: a row's step minus its stage_step."""
    starts = {}
    for r in rows:
        start = r["step"] - r.get("stage_step", 0) if isinstance(r.get("stage_step"), (int, float)) else r["step"]
        stage = starts.setdefault(r["stage"], [start, str(r.get("kind", f"stage {r['stage']}"))])
        stage[0] = min(stage[0], start)
    return [(i, s, kind) for i, (s, kind) in sorted(starts.items())]


# -- layout and drawing -------------------------------------------------------------------------


def pick_rows(rows: list[ValidationRow], max_rows: int = MAX_ROWS) -> list[ValidationRow]:
    """At most `max_rows` of `rows`, evenly spaced, the first and the last always among them."""
    if len(rows) <= max_rows:
        return rows
    return [rows[i] for i in sorted({round(x) for x in np.linspace(0, len(rows) - 1, max_rows)})]


def cell_size(width: int, columns: int, aspect: float) -> tuple[int, int]:
    """The (width, height) of one validation picture for `columns` prompts; aspect = h / w."""
    w = (width - LABEL_W - RIGHT - PAD * (columns - 1)) // max(columns, 1)
    return w, min(MAX_CELL_H, round(w * aspect))


def grid_height(rows: int, columns: int, width: int, aspect: float) -> int:
    """Height in pixels of the validation grid below the curves (0 without rows)."""
    if rows == 0:
        return 0
    return GRID_TITLE_H + HEADER_H + rows * (cell_size(width, columns, aspect)[1] + PAD) + PAD


def plot_run(run_dir: str | os.PathLike, width: int = WIDTH, max_rows: int = MAX_ROWS) -> np.ndarray:
    """RUN_DIR -> (CURVES_HEIGHT + grid_height(...), width, 3) uint8: the picture of the module
    docstring. InputError for a missing or broken metrics.jsonl or validation.jsonl."""
    run_dir = Path(run_dir)
    rows = read_metrics(run_dir)
    validation = pick_rows(read_validation(run_dir), max_rows)
    prompts = list(dict.fromkeys(p for v in validation for p in v.prompts))
    first = next((p for v in validation for f in v.images if (p := load_picture(f)) is not None), None)
    aspect = 64 / 200 if first is None else first.shape[0] / first.shape[1]  # 64 / 200: a 64 px GIM's preview
    canvas = Canvas(width, CURVES_HEIGHT + grid_height(len(validation), len(prompts), width, aspect))
    draw_curves(canvas, rows, run_dir, width)
    if validation:
        draw_validation(canvas, validation, prompts, CURVES_HEIGHT, width, aspect)
    return canvas.finish()


def load_picture(path: Path | None) -> np.ndarray | None:
    """A preview PNG -> (h, w, 3) uint8, or None when there is none or it cannot be read (a run
    still writing it): the grid shows a blank cell then, not an error."""
    from PIL import Image

    if path is None:
        return None
    try:
        with Image.open(path) as image:
            return np.asarray(image.convert("RGB"))
    except OSError:
        return None


def draw_curves(canvas: Canvas, rows: list[dict], run_dir: Path, width: int) -> None:
    """The title, the loss panel with its legend, and the lr panel (module docstring)."""
    series = loss_series(rows)
    names = list(dict.fromkeys(s.name for s in series))
    colour = {name: COLOURS[i % len(COLOURS)] for i, name in enumerate(names)}
    top = max((float(s.values.max()) for s in series), default=1.0)
    floor = top / 10 ** DECADES
    shown = [s for s in series if s.values.max() >= floor]
    hidden = sorted({s.name for s in series} - {s.name for s in shown})
    bottom = max(min((float(s.values.min()) for s in shown), default=top / 10), floor)
    starts = stage_starts(rows)
    last = rows[-1]
    kinds = ", ".join(kind for _, _, kind in starts)
    canvas.text((LEFT, 12), f"{run_dir}: step {last['step']}, {len(starts)} stages ({kinds}); "
                f"last loss {last['loss']:.4g} ({last.get('kind', '')})", 15)
    pad = (math.log10(top) - math.log10(bottom)) * 0.05 or 0.1
    loss_top = TITLE_H + LEGEND_H
    x_range = (0.0, float(max(last["step"], 1)))
    loss = Axes((LEFT, loss_top, width - RIGHT, loss_top + LOSS_H), x_range,
                (bottom / 10 ** pad, top * 10 ** pad), log_y=True)
    canvas.axes(loss, "loss (log scale)")
    draw_legend(canvas, [n for n in names if n not in hidden], colour, hidden, floor,
                LEFT + canvas.text_width("loss (log scale)", 12) + 30, loss_top - 12)
    # Parts first, the total on top: in a one-part stage they coincide and the total should show.
    for s in sorted(shown, key=lambda s: s.name == "loss"):
        canvas.polyline(loss.to_pixels(s.steps, np.maximum(s.values, loss.y_range[0])), colour[s.name],
                        2.0 if s.name == "loss" else 1.3)
    lr_top = loss_top + LOSS_H + GAP_H
    lr_max = max(float(r["lr"]) for r in rows) or 1.0
    lr = Axes((LEFT, lr_top, width - RIGHT, lr_top + LR_H), x_range, (0.0, lr_max * 1.1))
    canvas.axes(lr, "learning rate", "global step")
    for stage, _, _ in starts:
        mine = [r for r in rows if r["stage"] == stage]
        canvas.polyline(lr.to_pixels(np.array([r["step"] for r in mine]), np.array([r["lr"] for r in mine])), INK, 1.5)
    for stage, start, kind in starts:
        x = float(loss.to_pixels(np.array([start]), np.array([top]))[0, 0])
        if stage > 0:
            for axes in (loss, lr):
                canvas.polyline(np.array([[x, axes.box[1]], [x, axes.box[3]]]), (110, 110, 110), 1.0, dash=5)
        canvas.text((x + 4, loss_top + 6), f"{stage} {kind}", 12, fill=(90, 90, 90))


def draw_legend(canvas: Canvas, names: list[str], colour: dict, hidden: list[str], floor: float, x: float,
                y: float) -> None:
    """A row of (line, name) pairs from (x, y), then the names of series too small to show."""
    for name in names:
        canvas.polyline(np.array([[x, y], [x + 22, y]]), colour[name], 2.5)
        canvas.text((x + 28, y), name, 12, anchor="lm")
        x += 50 + canvas.text_width(name, 12)
    if hidden:
        canvas.text((x, y), f"not shown, under {floor:.1e}: " + ", ".join(hidden), 12, fill=(120, 120, 120),
                    anchor="lm")


def draw_validation(canvas: Canvas, rows: list[ValidationRow], prompts: list[str], y0: int, width: int,
                    aspect: float) -> None:
    """The validation grid (module docstring) with its top at `y0`."""
    cw, ch = cell_size(width, len(prompts), aspect)
    canvas.text((LEFT, y0 + 8), "validation samples (albedo | positions | charts), by step", 15)
    header = y0 + GRID_TITLE_H
    for j, prompt in enumerate(prompts):
        canvas.text((LABEL_W + j * (cw + PAD) + cw / 2, header + 2), canvas.fit_text(prompt, cw, 12), 12, anchor="ma")
    for i, row in enumerate(rows):
        top = header + HEADER_H + i * (ch + PAD)
        canvas.text((LABEL_W - 10, top + ch / 2), f"step {row.step}", 12, anchor="rm")
        for j, prompt in enumerate(prompts):
            box = (LABEL_W + j * (cw + PAD), top, LABEL_W + j * (cw + PAD) + cw, top + ch)
            image = load_picture(row.images[row.prompts.index(prompt)]) if prompt in row.prompts else None
            if image is None:
                canvas.rectangle(box, fill=(240, 240, 240), outline=(200, 200, 200))
                canvas.text(((box[0] + box[2]) / 2, (box[1] + box[3]) / 2), "no picture", 11,
                            fill=(130, 130, 130), anchor="mm")
            else:
                canvas.paste(image, box)
