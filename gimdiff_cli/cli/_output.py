"""Output conventions shared by the commands: messages on stderr, written paths on stdout."""

from __future__ import annotations

import os
from pathlib import Path

import click


def message(text: str) -> None:
    """A message for the person at the terminal (stderr)."""
    click.echo(f"gimdiff: {text}", err=True)


def written(paths: list[Path] | list[str]) -> None:
    """Report written files, one path a line on stdout, so commands compose in pipelines."""
    for p in paths:
        click.echo(os.fspath(p))


# The value of an output option that may be given without a path (`generate --preview`): the
# file then goes next to the mesh, with its stem.
BESIDE = ""


def output_suffix(allowed: tuple[str, ...], beside: bool = False):
    """A click callback that rejects an output path whose suffix is not one of `allowed`
    (`beside`: an option that may come without a path lets BESIDE through)."""

    def check(ctx: click.Context, param: click.Parameter, value):
        if value is not None and not (beside and value == BESIDE) and Path(value).suffix.lower() not in allowed:
            raise click.BadParameter(f"{value}: want a file ending in {' or '.join(allowed)}")
        return value

    return check


def mesh_options(command=None, smooth_default: int | None = 0, preview_beside: bool = False):
    """The options every command that writes a mesh shares: parts, stitching, normals, budget,
    smoothing, the jump guard, the diagonal rule and the preview picture. Read them back with `mesh_settings`.
    `smooth_default` None leaves --smooth unset unless given (generate takes the bundle's);
    `preview_beside` lets --preview come without a path (the value is then BESIDE)."""
    if command is None:
        return lambda f: mesh_options(f, smooth_default, preview_beside)
    beside = {"is_flag": False, "flag_value": BESIDE, "metavar": "[PNG]"} if preview_beside else {}
    smooth_help = "Smooth positions within each chart for N iterations before triangulating (0 = off; docs/mesh.md)"
    smooth_help += "." if smooth_default is not None else "; default: the model's, else 0."
    radius_help = "Smoothing window: (2R + 1) x (2R + 1) pixels"
    radius_help += "." if smooth_default is not None else "; default: the model's, else 2."
    options = [
        click.option("--merge-parts", is_flag=True, help="Write one mesh instead of one part per chart."),
        click.option("--stitch/--no-stitch", default=True, show_default=True,
                     help="Close the cracks between charts by snapping their seams together."),
        click.option("--crease-angle", default=60.0, show_default=True, type=click.FloatRange(0, 180),
                     help="Normals: keep edges sharper than this (degrees) hard; 180 smooths everything."),
        click.option("--max-faces", type=click.IntRange(1, None), help="Polygon budget: decimate the parts in proportion."),
        click.option("--smooth", type=click.IntRange(0, 100), default=smooth_default, metavar="N",
                     show_default=smooth_default is not None, help=smooth_help),
        click.option("--smooth-radius", type=click.IntRange(1, 16), metavar="R",  # mesh.smooth.DEFAULT_RADIUS
                     default=2 if smooth_default is not None else None, show_default=smooth_default is not None,
                     help=radius_help),
        click.option("--max-edge-ratio", default=16.0,  # mesh.triangulate.DEFAULT_MAX_EDGE_RATIO (a test checks)
                     show_default=True, type=click.FloatRange(0, None), metavar="K",
                     help="Drop faces with an edge over K times the chart's median pixel spacing (jumps; 0 = off)."),
        # The choices and default are mesh.triangulate's DIAGONALS and DEFAULT_DIAGONAL (a test checks).
        click.option("--diagonal", default="crease", show_default=True,
                     type=click.Choice(["fixed", "shorter", "longer", "planar", "crease"]),
                     help="How each 2x2 pixel block is split into two triangles (docs/mesh.md)."),
        click.option("--preview", type=click.Path(dir_okay=False), callback=output_suffix((".png",), preview_beside),
                     **beside,
                     help="Also write a PNG: albedo atlas | textured render | clay render"
                          + ("; without PNG: next to each mesh, with its stem." if preview_beside else ".")),
        click.option("--explode", default=0.0, type=click.FloatRange(0, 10), help="Add an exploded view to --preview."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


def mesh_settings(options: dict) -> tuple[dict, str | None, float]:
    """Pop the `mesh_options` values -> (extract_mesh keyword arguments, preview path, explode).
    `smooth` and `smooth_radius` are None when the command left them unset (generate fills in the
    model's defaults)."""
    crease = options.pop("crease_angle")
    extract = {"merge_parts": options.pop("merge_parts"), "stitch": options.pop("stitch"),
               "crease_angle": None if crease >= 180 else crease, "max_faces": options.pop("max_faces"),
               "smooth": options.pop("smooth"), "smooth_radius": options.pop("smooth_radius"),
               "max_edge_ratio": options.pop("max_edge_ratio"),
               "diagonal": options.pop("diagonal")}
    return extract, options.pop("preview"), options.pop("explode")


def parse_shard(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[int, int]:
    """A click callback for `--shard I/N` -> (I, N); (0, 1) when not given."""
    if value is None:
        return (0, 1)
    try:
        index, count = (int(x) for x in value.split("/"))
    except ValueError:
        raise click.BadParameter(f"{value}: want I/N, e.g. 3/16") from None
    if count < 1 or not 0 <= index < count:
        raise click.BadParameter(f"{value}: want 0 <= I < N")
    return (index, count)
