"""`gimdiff init-model`: a fresh, trainable bundle from a local Stable Diffusion folder."""

from __future__ import annotations

import click

from gimdiff_cli.cli._output import message, written


@click.command("init-model")
@click.option("--base", "base", required=True, type=click.Path(exists=True, file_okay=False),
              help="A local diffusers-format Stable Diffusion folder (SD 1.x or 2.x).")
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False), help="The bundle folder to write.")
@click.option("--geometry-cross-attention", is_flag=True,
              help="Keep text cross-attention in the geometry branch (the paper removes it).")
@click.option("--seed", default=0, show_default=True, help="Seed of the fresh geometry branch and VAE.")
@click.option("--geometry-encoding", default="vae", show_default=True, type=click.Choice(["vae", "patch"]),
              help="vae: a geometry VAE (the paper's, trained by a `vae` stage); patch: lossless pixel patches, "
                   "the geometry branch predicting the clean sample (small GIMs, docs/bundle.md).")
@click.option("--geometry-scale", default=1.0, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="patch only: multiply the patches by this before diffusion (lower: the layout is decided over "
                   "more sampling steps; docs/training.md).")
@click.option("--geometry-self-condition", is_flag=True,
              help="patch only: the geometry branch also reads its own previous x0 estimate (self-conditioning; "
                   "docs/training.md).")
@click.option("--geometry-width", default=1, show_default=True, type=click.IntRange(min=1),
              help="The geometry branch this many times as wide as the base (1: the paper's clone; docs/training.md).")
def init_model(base: str, output: str, geometry_cross_attention: bool, seed: int, geometry_encoding: str,
               geometry_scale: float, geometry_self_condition: bool, geometry_width: int) -> None:
    """Pair the base's frozen UNet with a fresh geometry clone, a fresh geometry VAE and zero
    exchange layers, ready for `gimdiff train`."""
    from gimdiff_cli.models.init_model import init_model as build

    path, warnings = build(base, output, geometry_cross_attention=geometry_cross_attention, seed=seed,
                           geometry_encoding=geometry_encoding, geometry_scale=geometry_scale,
                           geometry_self_condition=geometry_self_condition, geometry_width=geometry_width)
    for w in warnings:
        message(f"warning: {base}: {w}")
    import json

    from gimdiff_cli.bundle_index import read_index
    from gimdiff_cli.sampling.schedule import sampling_schedule

    scheduler = json.loads((path / read_index(path)["components"]["scheduler"] / "scheduler_config.json").read_text())
    for note in sampling_schedule(scheduler)[1]:  # the documented departures from the base's config
        message(f"note: sampling: {note}")
    message(f"bundle written to {path} (untrained geometry branch: train it with `gimdiff train`)")
    written([path])
