"""`gimdiff extract`: geometry image -> textured mesh file."""

from __future__ import annotations

import time

import click

from exporters import MESH_SUFFIXES
from gimdiff_cli.cli._output import mesh_options, mesh_settings, message, output_suffix, written


@click.command()
@click.argument("gim_path", metavar="GIM", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              callback=output_suffix(MESH_SUFFIXES), help="OUT.glb or OUT.obj (with .mtl and .png beside it).")
@mesh_options
def extract(gim_path: str, output: str, **options) -> None:
    """Triangulate a geometry image (.npz) into a mesh with one part per chart."""
    from gimdiff_cli.api import MeshOptions, export, extract as extract_gim, load_gim, save_preview
    from gimdiff_cli.errors import InputError

    start = time.perf_counter()
    gim = load_gim(gim_path)
    settings, preview, explode = mesh_settings(options)
    mesh = extract_gim(gim, MeshOptions(**settings))
    if not mesh.parts:
        raise InputError(f"{gim_path}: no surface: no 2x2 block of valid pixels within one chart")
    paths = export(mesh, output)
    if preview:
        paths.append(save_preview(gim, preview, mesh=mesh, explode=explode))
    message(f"{len(mesh.parts)} parts, {mesh.num_vertices:,} vertices, {mesh.num_faces:,} faces "
            f"-> {output} ({time.perf_counter() - start:.2f} s)")
    written(paths)
