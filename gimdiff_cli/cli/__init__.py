"""The `gimdiff` command line: a click group whose subcommands load on first use.

Command modules import only click at module level (the heavy imports live inside the command
functions), so `gimdiff --help` lists every command without importing torch or onnxruntime.
"""

from __future__ import annotations

import importlib
import os
import sys

import click

from gimdiff_cli import __version__

# name -> "module:attribute"; one module per command.
COMMANDS = {
    "convert": "gimdiff_cli.cli.convert:convert",
    "export": "gimdiff_cli.cli.export:export",
    "extract": "gimdiff_cli.cli.extract:extract",
    "generate": "gimdiff_cli.cli.generate:generate",
    "info": "gimdiff_cli.cli.info:info",
    "init-model": "gimdiff_cli.cli.init_model:init_model",
    "plot": "gimdiff_cli.cli.plot:plot",
    "precompute": "gimdiff_cli.cli.precompute:precompute",
    "render": "gimdiff_cli.cli.render:render",
    "synth": "gimdiff_cli.cli.synth:synth",
    "train": "gimdiff_cli.cli.train:train",
}

# Exit codes: 0 ok, 1 bad input (one line on stderr), 2 bad usage (click), 3 internal error.
EXIT_INPUT, EXIT_INTERNAL = 1, 3


class LazyGroup(click.Group):
    """A group that imports a subcommand's module only when that command is asked for."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        module, attr = COMMANDS[name].split(":")
        return getattr(importlib.import_module(module), attr)

    def invoke(self, ctx: click.Context):
        import signal

        from gimdiff_cli.errors import InputError

        # `kill` (SIGTERM) unwinds like Ctrl-C, so that temporary files are removed on the way out.
        signal.signal(signal.SIGTERM, _raise_interrupt)
        try:
            return super().invoke(ctx)
        except (click.exceptions.Exit, click.ClickException, click.Abort):
            raise
        except InputError as e:
            _fail(str(e), EXIT_INPUT)
        except OSError as e:  # disk full, permission denied, ...: name the file, no traceback
            _fail(_os_error_line(e), EXIT_INPUT)
        except KeyboardInterrupt:
            _fail("interrupted", 130)
        except Exception as e:
            if os.environ.get("GIMDIFF_DEBUG"):
                raise
            _fail(f"internal error: {type(e).__name__}: {e} (set GIMDIFF_DEBUG=1 for the traceback)", EXIT_INTERNAL)


def _os_error_line(e: OSError) -> str:
    if isinstance(e, (FileExistsError, NotADirectoryError)) and e.filename:
        # An output's folder where a file of that name is: "File exists" / "Not a directory" say too little.
        from pathlib import Path

        blocking = next((p for p in (Path(e.filename), *Path(e.filename).parents) if p.exists()), None)
        if blocking is not None and blocking.is_file():
            return f"{blocking}: is a file, not a folder to write into"
    where = f"{e.filename}: " if e.filename else ""
    return f"{where}{e.strerror or e}"


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _fail(message: str, code: int) -> None:
    click.echo(f"gimdiff: error: {message}", err=True)
    sys.exit(code)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="gimdiff")
def main() -> None:
    """gimdiff: text to 3D through multi-chart geometry images.

    Messages and progress go to stderr; the paths of written files go to stdout.
    """
