"""`gimdiff synth`: procedural textured multi-part objects with captions (docs/synth.md)."""

from __future__ import annotations

import time

import click

from gimdiff_cli.cli._output import message, written

# Kept here (not imported from gimdiff_cli.synth) so that `gimdiff --help` imports only click;
# tests/test_synth.py checks that it matches synth.CATEGORIES.
CATEGORY_NAMES = ("chair", "table", "mushroom", "mug", "lamp", "tree", "snowman", "rocket", "car", "house",
                  "barrel", "bottle")


def _category(ctx: click.Context, param: click.Parameter, value: str) -> str:
    if value != "all" and value not in CATEGORY_NAMES:
        raise click.BadParameter(f"{value!r} is not a category (choose from all, {', '.join(CATEGORY_NAMES)})")
    return value


@click.command()
@click.argument("category", callback=_category, metavar="CATEGORY")
@click.option("-n", "--count", "count", default=1, show_default=True, type=click.IntRange(1, None),
              help="Objects to make (of each category for 'all').")
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False),
              help="Folder for CATEGORY_NNNN.glb and captions.jsonl.")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0, None),
              help="Object k of a category depends only on (seed, category, k).")
@click.option("--include-held-out", is_flag=True,
              help="Also make the colour-category pairs held out for evaluation (synth.HELD_OUT).")
def synth(category, count, output, seed, include_held_out) -> None:
    """Make COUNT procedural objects of CATEGORY (or 'all'), each a GLB with one named, textured
    part per semantic part, and captions.jsonl describing them (rewritten for this run)."""
    import sys

    from gimdiff_cli.synth import plan, write_dataset

    jobs = plan(category, count)
    start = time.perf_counter()
    with click.progressbar(length=len(jobs), label="gimdiff: synth", file=sys.stderr) as bar:
        paths = write_dataset(jobs, output, seed=seed, include_held_out=include_held_out,
                              progress=lambda obj: bar.update(1))
    message(f"{len(jobs)} objects in {time.perf_counter() - start:.1f} s")
    written(paths)
