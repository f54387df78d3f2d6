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
def extract(gim_path: str, output: str, merge_parts: bool) -> None:
    """Triangulate a geometry image (.npz) into a mesh with one part per chart."""
    from exporters import export_mesh
    from gimdiff_cli.errors import InputError
    from gimdiff_cli.gim import load_gim
    from gimdiff_cli.mesh import extract_mesh

    start = time.perf_counter()
    gim = load_gim(gim_path)
    mesh = extract_mesh(gim, merge_parts=merge_parts)
    if not mesh.parts:
        raise InputError(f"{gim_path}: no surface: no 2x2 block of valid pixels within one chart")
    paths = export_mesh(mesh, output)
    message(f"{len(mesh.parts)} parts, {mesh.num_vertices:,} vertices, {mesh.num_faces:,} faces "
            f"-> {output} ({time.perf_counter() - start:.2f} s)")
    written(paths)
