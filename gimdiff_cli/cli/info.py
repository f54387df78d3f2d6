"""`gimdiff info`: what a GIM, a mesh file or a model bundle holds."""

from __future__ import annotations

import json

import click


@click.command()
@click.argument("path", metavar="[FILE|BUNDLE]", required=False, type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
def info(path: str | None, as_json: bool) -> None:
    """Describe a geometry image (.npz: resolution, charts, valid pixels, bbox), a mesh file
    (parts, faces, textured or not, bbox) or a model bundle (backend, defaults and its model card:
    what it was trained on). With no argument: the embedded default model."""
    from gimdiff_cli.inspect import describe_file, text_lines

    facts = describe_file(path)
    if as_json:
        click.echo(json.dumps(facts, indent=2))
        return
    for line in text_lines(facts):
        click.echo(line)
