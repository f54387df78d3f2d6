"""`gimdiff render`: a picture of any mesh file or GIM, headless."""

from __future__ import annotations

from pathlib import Path

import click

from gimdiff_cli.cli._output import output_suffix, written


@click.command()
@click.argument("path", metavar="MESH_OR_GIM", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), callback=output_suffix((".png",)))
@click.option("--size", default=512, show_default=True, type=click.IntRange(16, 4096), help="Panel size in pixels.")
@click.option("--azimuth", default=35.0, show_default=True, help="View azimuth about +Y, degrees.")
@click.option("--elevation", default=20.0, show_default=True, help="View elevation, degrees.")
@click.option("--explode", default=0.0, show_default=True, type=click.FloatRange(0, 10),
              help="Also show the parts moved apart by this multiple of their offset from the centre.")
@click.option("--channels", is_flag=True, help="For a GIM: albedo | positions | charts instead of renders.")
def render(path, output, size, azimuth, elevation, explode, channels) -> None:
    """Render MESH_OR_GIM: textured | clay (| exploded) views; a GIM (.npz) also shows its atlas."""
    from exporters import atomic_write_bytes
    from exporters.png import png_bytes
    from gimdiff_cli.render import figure_row, soup_from_mesh_parts, soup_from_source

    atlas = None
    if Path(path).suffix.lower() == ".npz":
        from gimdiff_cli.errors import InputError
        from gimdiff_cli.gim import load_gim
        from gimdiff_cli.mesh import extract_mesh
        from gimdiff_cli.preview import gim_panels

        gim = load_gim(path)
        if channels:
            written([atomic_write_bytes(output, png_bytes(gim_panels(gim)))])
            return
        mesh = extract_mesh(gim)
        if not mesh.parts:
            raise InputError(f"{path}: no surface to render")
        soup, atlas = soup_from_mesh_parts(mesh), gim.albedo
    else:
        from gimdiff_cli.convert.load import load_mesh

        soup = soup_from_source(load_mesh(path))
    image = figure_row(atlas, soup, size, explode=explode, azimuth=azimuth, elevation=elevation)
    written([atomic_write_bytes(output, png_bytes(image))])
