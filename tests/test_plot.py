"""`gimdiff plot RUN_DIR`: a run's curves and validation samples in one PNG, from the files
`gimdiff train` writes; bad run folders are one-line errors. And the training progress text."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from conftest import REPO
from gimdiff_cli.cli import main
from gimdiff_cli.plot import CURVES_HEIGHT, ValidationRow, grid_height, pick_rows

RED, GREEN = (230, 20, 20), (20, 200, 40)


def plot(*args) -> object:
    return CliRunner().invoke(main, ["plot", *map(str, args)])


def write_run(run: Path, validation: bool = True) -> Path:
    """A run folder as `gimdiff train` leaves it: a vae stage (positions, mask, kl) and a pair stage
    (albedo, geometry) of metrics rows, and one validation with 30 x 10 previews of two prompts."""
    run.mkdir(parents=True)
    rows = []
    for step in range(10, 210, 10):
        stage, kind, start = (0, "vae", 0) if step <= 100 else (1, "pair", 100)
        parts = {"positions": 0.5 / step ** 0.5, "mask": 0.2 / step ** 0.5, "kl": 1e-7} if kind == "vae" else \
            {"albedo": 0.3 / step ** 0.3, "geometry": 0.6 / step ** 0.4}
        rows.append({"step": step, "stage": stage, "kind": kind, "stage_step": step - start,
                     "loss": sum(parts.values()), "lr": 1e-4 * min(1.0, (step - start) / 30), "samples_per_s": 40.0,
                     **parts, "grad_norm": 0.5, "time": 1.7e9 + step})
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if validation:
        out = run / "validation" / "step_00000200"
        out.mkdir(parents=True)
        files = []
        for k, colour in enumerate((RED, GREEN)):
            picture = np.zeros((10, 30, 3), np.uint8)
            picture[:, :10] = colour
            Image.fromarray(picture).save(out / f"{k:02d}.png")
            files.append(f"elsewhere/validation/step_00000200/{k:02d}.png")  # as written from another cwd
        (run / "validation.jsonl").write_text(json.dumps({"step": 200, "prompts": ["a red box", "a green box"],
                                                          "files": files}) + "\n")
    return run


def read_png(path: Path) -> np.ndarray:
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def test_plot_draws_curves_and_validation(tmp_path):
    run = write_run(tmp_path / "run")
    result = plot(run, "-o", tmp_path / "curves.png")
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == str(tmp_path / "curves.png")
    picture = read_png(tmp_path / "curves.png")
    assert picture.shape == (CURVES_HEIGHT + grid_height(1, 2, 1200, 10 / 30), 1200, 3)
    curves, grid = picture[:CURVES_HEIGHT], picture[CURVES_HEIGHT:]
    assert len(np.unique(curves.reshape(-1, 3), axis=0)) > 50  # lines, text, antialiasing: not blank
    blue = np.abs(curves.astype(int) - (31, 119, 180)).sum(-1) < 30  # the loss series' colour
    assert blue.sum() > 500
    for colour in (RED, GREEN):  # both previews made it into the grid
        assert (np.abs(grid.astype(int) - colour).sum(-1) < 10).sum() > 1000


def test_plot_width_and_a_run_without_validation(tmp_path):
    run = write_run(tmp_path / "run", validation=False)
    result = plot(run, "-o", tmp_path / "c.png", "--width", 800)
    assert result.exit_code == 0, result.output
    assert read_png(tmp_path / "c.png").shape == (CURVES_HEIGHT, 800, 3)


@pytest.mark.skipif(not (REPO / "runs" / "default" / "run" / "metrics.jsonl").is_file(),
                    reason="no runs/default/run here (docs/default-model.md makes it)")
def test_plot_on_the_default_models_run(tmp_path):
    result = plot(REPO / "runs" / "default" / "run", "-o", tmp_path / "default.png")
    assert result.exit_code == 0, result.output
    picture = read_png(tmp_path / "default.png")
    assert picture.shape[1] == 1200 and picture.shape[0] > CURVES_HEIGHT  # it has validation samples


@pytest.mark.parametrize("breakage, message", [
    ("none", "metrics.jsonl: missing (is "),
    ("empty", "metrics.jsonl: no rows yet"),
    ("json", "metrics.jsonl:3: not valid JSON"),
    ("key", "metrics.jsonl:2: 'loss' is null, want int or float"),
    ("list", "metrics.jsonl:1: want a JSON object, found a list"),
    ("validation", "validation.jsonl:1: 'prompts' is \"a red box\", want list"),
])
def test_bad_run_folders_are_one_line_errors(tmp_path, breakage, message):
    run = write_run(tmp_path / "run")
    metrics = run / "metrics.jsonl"
    lines = metrics.read_text().splitlines()
    if breakage == "none":
        metrics.unlink()
    elif breakage == "empty":
        metrics.write_text("\n")
    elif breakage == "json":
        metrics.write_text("\n".join(lines[:2] + ['{"step": 30, "stage"'] + lines[3:]))
    elif breakage == "key":
        metrics.write_text("\n".join(lines[:1] + [json.dumps({**json.loads(lines[1]), "loss": None})] + lines[2:]))
    elif breakage == "list":
        metrics.write_text("[1, 2]\n")
    elif breakage == "validation":
        (run / "validation.jsonl").write_text(json.dumps({"step": 200, "prompts": "a red box", "files": []}) + "\n")
    out = tmp_path / "curves.png"
    out.write_bytes(b"old")
    result = plot(run, "-o", out)
    assert result.exit_code == 1, result.output
    assert result.stderr.startswith("gimdiff: error: ") and message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert out.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["curves.png", "run"]


def test_plot_usage_errors(tmp_path):
    assert plot(tmp_path / "nowhere", "-o", tmp_path / "c.png").exit_code == 1
    assert "nowhere: not a folder" in plot(tmp_path / "nowhere", "-o", tmp_path / "c.png").stderr
    assert plot(write_run(tmp_path / "run"), "-o", tmp_path / "c.jpg").exit_code == 2


def test_missing_previews_leave_a_blank_cell(tmp_path):
    run = write_run(tmp_path / "run")
    (run / "validation" / "step_00000200" / "01.png").write_bytes(b"not a png")
    (run / "validation" / "step_00000200" / "00.png").unlink()
    result = plot(run, "-o", tmp_path / "c.png")
    assert result.exit_code == 0, result.output
    grid = read_png(tmp_path / "c.png")[CURVES_HEIGHT:]
    assert not (np.abs(grid.astype(int) - RED).sum(-1) < 10).any()


def test_pick_rows_keeps_the_first_and_last():
    rows = [ValidationRow(step, ("p",), (None,)) for step in range(0, 2000, 100)]
    picked = pick_rows(rows, 8)
    assert len(picked) == 8 and picked[0].step == 0 and picked[-1].step == 1900
    assert pick_rows(rows[:3], 8) == rows[:3]


def test_training_progress_names_the_stage_and_its_eta():
    from gimdiff_cli.cli.train import StageProgress
    from gimdiff_cli.train.config import StageConfig

    progress = StageProgress([StageConfig(kind="vae", steps=100, batch_size=8, resolution=64),
                              StageConfig(kind="pair", steps=300, batch_size=8, resolution=128)])
    assert progress.text(None) == ""
    assert progress.text({"stage": 0, "kind": "vae", "step": 10, "loss": None}, now=0.0) == "stage 0 (vae) 10/100"
    # 10 steps in 5 s: 80 left = 40 s; the pair stage costs 4x a step: 300 x 4 x 0.5 s = 600 s more.
    assert progress.text({"stage": 0, "kind": "vae", "step": 20, "loss": 0.25}, now=5.0) == \
        "stage 0 (vae) 20/100, loss 0.2500, 0:00:40 left (all ~0:10:40)"
    assert progress.text({"stage": 1, "kind": "pair", "step": 101, "loss": 0.5}, now=60.0).startswith(
        "stage 1 (pair) 1/300, loss 0.5000")
    assert progress.text({"stage": 1, "kind": "pair", "step": 111, "loss": 0.5}, now=70.0).endswith("0:04:49 left")
