"""`gimdiff plot RUN_DIR -o curves.png`: a training run's losses, learning rate and validation samples."""

from __future__ import annotations

import click

from gimdiff_cli.cli._output import output_suffix, written


@click.command()
@click.argument("run_dir", metavar="RUN_DIR", type=click.Path(file_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), callback=output_suffix((".png",)),
              help="The picture to write (.png).")
@click.option("--width", type=click.IntRange(600, 4000), default=1200, show_default=True, help="Width in pixels.")
@click.option("--max-rows", type=click.IntRange(1, 64), default=8, show_default=True,
              help="Validation steps shown at most (evenly picked, the first and last kept).")
def plot(run_dir: str, output: str, width: int, max_rows: int) -> None:
    """Draw RUN_DIR's metrics.jsonl (every stage's loss and its parts against the global step, log
    scale, stage boundaries marked; the learning rate below) and, under them, its validation
    previews: a row per validation step, a column per prompt (docs/training.md, "Watching a run").
    Works on a run that is still training."""
    from exporters.atomic import atomic_write_bytes
    from exporters.png import png_bytes
    from gimdiff_cli.plot import plot_run

    written([atomic_write_bytes(output, png_bytes(plot_run(run_dir, width, max_rows)))])
