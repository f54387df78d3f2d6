"""`gimdiff info`: what a GIM or a mesh file holds."""

from __future__ import annotations

import json

import click


@click.command()
@click.argument("path", metavar="FILE", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
def info(path: str, as_json: bool) -> None:
    """Describe a geometry image (.npz: resolution, charts, valid pixels, bbox) or a mesh file
    (parts, faces, textured or not, bbox)."""
    from gimdiff_cli.inspect import describe_file

    facts = describe_file(path)
    if as_json:
        click.echo(json.dumps(facts, indent=2))
        return
    for key, value in facts.items():
        if isinstance(value, list) and value and isinstance(value[0], dict):
            click.echo(f"{key}:")
            for row in value:
                click.echo("  " + ", ".join(f"{k} {v}" for k, v in row.items()))
        else:
            click.echo(f"{key}: {value}")
