"""`gimdiff train CONFIG`: train the geometry VAE, the model pair (and a tiny base) from a YAML config."""

from __future__ import annotations

import os

import click

from gimdiff_cli.cli._output import message, written


@click.command()
@click.argument("config", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False),
              help="RUN_DIR: metrics.jsonl, checkpoints/, model/ (the trained bundle).")
@click.option("--resume", is_flag=True, help="Continue from RUN_DIR's newest checkpoint (from the start if none).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a config value, e.g. --set stages.0.steps=100 --set stages.*.lr=1e-4 (repeatable).")
def train(config: str, output: str, resume: bool, overrides: tuple[str, ...]) -> None:
    """Train from CONFIG (YAML; docs/training.md). Under torchrun every process runs this command:
    `torchrun --nproc_per_node 8 -m gimdiff_cli train CONFIG -o RUN_DIR`. Rank 0 reports."""
    from gimdiff_cli.errors import InputError
    from gimdiff_cli.train.config import apply_override, load_config
    from gimdiff_cli.train.loop import train as run

    cfg = load_config(config)
    for item in overrides:
        try:
            cfg = apply_override(cfg, item)
        except InputError as e:
            raise click.BadParameter(str(e).removeprefix(f"--set {item}: "), param_hint=f"--set {item}") from None
    main = int(os.environ.get("RANK", "0")) == 0
    bar = None
    state = {"loss": None}

    def show(item) -> str:
        return "" if state["loss"] is None else f"loss {state['loss']:.4f}"

    def event(e: dict) -> None:
        nonlocal bar
        kind = e["type"]
        if kind == "message":
            if bar is not None and click.get_text_stream("stderr").isatty():
                click.echo("", err=True)  # leave the bar's line before writing below it
            message(e["text"])
        elif kind == "start":
            bar = click.progressbar(length=e["total_steps"], label="gimdiff: training", show_eta=True,
                                    item_show_func=show, file=click.get_text_stream("stderr"))
            bar.__enter__()
            bar.update(e["step"])
        elif kind == "step" and bar is not None:
            state["loss"] = e["loss"]
            bar.update(1, e["step"])
        elif kind == "checkpoint" and bar is None:
            message(f"checkpoint {e['path']}")

    try:
        model = run(cfg, output, resume=resume, callback=event if main else None)
    finally:
        if bar is not None:
            bar.__exit__(None, None, None)
    if main:
        message(f"trained bundle written to {model} (metrics in {os.path.join(output, 'metrics.jsonl')})")
        written([model])
