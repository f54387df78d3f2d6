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


def output_suffix(allowed: tuple[str, ...]):
    """A click callback that rejects an output path whose suffix is not one of `allowed`."""

    def check(ctx: click.Context, param: click.Parameter, value):
        if value is not None and Path(value).suffix.lower() not in allowed:
            raise click.BadParameter(f"{value}: want a file ending in {' or '.join(allowed)}")
        return value

    return check
