"""`gimdiff extract`: geometry image -> textured mesh file."""

from __future__ import annotations

import time

import click

from exporters import MESH_SUFFIXES
from gimdiff_cli.cli._output import message, output_suffix, written


@click.command()
@click.argument("gim_path", metavar="GIM", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              callback=output_suffix(MESH_SUFFIXES), help="OUT.glb or OUT.obj (with .mtl and .png beside it).")
@click.option("--merge-parts", is_flag=True, help="Write one mesh instead of one part per chart.")
@click.option("--stitch/--no-stitch", default=True, show_default=True,
              help="Close the cracks between charts by snapping their seams together.")
@click.option("--crease-angle", default=60.0, show_default=True, type=click.FloatRange(0, 180),
              help="Normals: keep edges sharper than this (degrees) hard; 180 smooths everything.")
@click.option("--max-faces", type=click.IntRange(1, None), help="Polygon budget: decimate the parts in proportion.")
@click.option("--preview", type=click.Path(dir_okay=False), callback=output_suffix((".png",)),
              help="Also write a PNG: albedo atlas | textured render | clay render.")
@click.option("--explode", default=0.0, type=click.FloatRange(0, 10), help="Add an exploded view to --preview.")
def extract(gim_path: str, output: str, merge_parts: bool, stitch: bool, crease_angle: float, max_faces: int | None, preview: str | None, explode: float) -> None:
    """Triangulate a geometry image (.npz) into a mesh with one part per chart."""
    from exporters import export_mesh
    from gimdiff_cli.errors import InputError
    from gimdiff_cli.gim import load_gim
    from gimdiff_cli.mesh import extract_mesh

    start = time.perf_counter()
    gim = load_gim(gim_path)
    mesh = extract_mesh(gim, merge_parts=merge_parts, stitch=stitch,
                            crease_angle=None if crease_angle >= 180 else crease_angle, max_faces=max_faces)
    if not mesh.parts:
        raise InputError(f"{gim_path}: no surface: no 2x2 block of valid pixels within one chart")
    paths = export_mesh(mesh, output)
    if preview:
        from exporters import atomic_write_bytes
        from exporters.png import png_bytes
        from gimdiff_cli.preview import gim_figure

        paths.append(atomic_write_bytes(preview, png_bytes(gim_figure(gim, explode=explode, mesh=mesh))))
    message(f"{len(mesh.parts)} parts, {mesh.num_vertices:,} vertices, {mesh.num_faces:,} faces "
            f"-> {output} ({time.perf_counter() - start:.2f} s)")
    written(paths)
