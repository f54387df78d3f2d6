"""`gimdiff precompute BUNDLE DATA -o LATENTS`: encode a converted data set once for training."""

from __future__ import annotations

import click

from gimdiff_cli.cli._output import message, parse_shard, written


def _rotations(ctx, param, value: str) -> tuple[int, ...]:
    try:
        out = tuple(int(x) for x in value.split(","))
    except ValueError:
        raise click.BadParameter(f"{value}: want degrees separated by commas, e.g. 0,90,180,270") from None
    if any(r not in (0, 90, 180, 270) for r in out) or len(set(out)) != len(out):
        raise click.BadParameter(f"{value}: want distinct values of 0, 90, 180, 270")
    return out


@click.command()
@click.argument("bundle", type=click.Path(exists=True, file_okay=False))
@click.argument("data", type=click.Path(exists=True, file_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False), help="LATENTS folder.")
@click.option("--resolution", required=True, type=click.IntRange(8, 4096), help="The training stage's size in pixels.")
@click.option("--rotations", default="0,90,180,270", show_default=True, callback=_rotations,
              help="Atlas rotations to encode (degrees): those data.rotations draws.")
@click.option("--contexts", is_flag=True, help="Also store the text contexts of every caption (and of \"\").")
@click.option("--shard", default=None, callback=parse_shard, metavar="I/N", help="Encode only shard I of N.")
@click.option("--chunk-size", default=256, show_default=True, type=click.IntRange(1, 65536),
              help="Objects per file (the unit of sharding and resuming).")
@click.option("--batch-size", default=8, show_default=True, type=click.IntRange(1, 4096),
              help="Objects per encoder call (1: exactly the in-memory caches' values).")
@click.option("--device", default="auto", show_default=True, type=click.Choice(["auto", "cpu", "cuda"]))
@click.option("--dtype", default="float32", show_default=True, type=click.Choice(["float32", "float16"]),
              help="Storage precision (float16 halves the files, about 1e-3 relative error).")
@click.option("--albedo-background", default="black", show_default=True, type=click.Choice(["black", "bleed"]),
              help="The atlases' background as the run's data.albedo_background sets it.")
def precompute(bundle, data, output, resolution, rotations, contexts, shard, chunk_size, batch_size, device,
               dtype, albedo_background) -> None:
    """Encode every GIM of DATA (a `gimdiff convert DIR -o OUTDIR` folder) with BUNDLE's frozen VAEs
    into sharded posterior files that `gimdiff train` reads through `data.latents` (docs/training.md).
    Deterministic, resumable (a second run skips finished chunks) and shardable like `convert --shard`."""
    import torch

    from gimdiff_cli.train.latents import precompute as run

    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    with click.progressbar(length=1, label="gimdiff: encoding", show_eta=True,
                           file=click.get_text_stream("stderr")) as bar:
        def progress(done: int, total: int) -> None:
            bar.length = total
            bar.update(1)

        summary = run(bundle, data, output, resolution=resolution, rotations=rotations, contexts=contexts,
                      shard=shard, chunk_size=chunk_size, batch_size=batch_size, device=device, dtype=dtype,
                      albedo_background=albedo_background, progress=progress)
    message(f"{summary.objects} objects: {summary.written} chunks encoded, {summary.skipped} already done"
            + (f", {summary.others} left to other shards" if summary.others else ""))
    written([summary.out])
