"""`gimdiff train CONFIG`: train the geometry VAE, the model pair (and a tiny base) from a YAML config."""

from __future__ import annotations

import os
import time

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
    progress = StageProgress(cfg.stages)

    def event(e: dict) -> None:
        nonlocal bar
        kind = e["type"]
        if kind == "message":
            if bar is not None and click.get_text_stream("stderr").isatty():
                click.echo("", err=True)  # leave the bar's line before writing below it
            message(e["text"])
        elif kind == "start":
            # The ETA is the item text's (StageProgress): click's own counts resumed steps as done in no time.
            bar = click.progressbar(length=e["total_steps"], label="gimdiff: training", width=16, show_eta=False,
                                    item_show_func=progress.text, file=click.get_text_stream("stderr"))
            bar.__enter__()
            bar.update(e["step"])
        elif kind == "step" and bar is not None:
            bar.update(1, e)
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


class StageProgress:
    """The progress bar's text: the stage (index and kind, as metrics.jsonl numbers them), its step,
    the last logged loss, the time the stage has left at its rate so far in this process, and the
    run's: later stages at that rate scaled by batch x resolution^2 (so "~")."""

    def __init__(self, stages) -> None:
        self.stages = list(stages)
        self.offsets = [sum(s.steps for s in self.stages[:i]) for i in range(len(self.stages))]
        self.since: tuple[int, int, float] | None = None  # (stage, step, time) of the stage's first step event

    def text(self, e: dict | None, now: float | None = None) -> str:
        """A "step" event (train.loop) -> e.g. "stage 2 (pair) 1200/6000, loss 0.1234, 0:21:05 left
        (all ~0:48:10)"; `now` (time.monotonic seconds) for tests."""
        if e is None:
            return ""
        i, step, now = e["stage"], e["step"], time.monotonic() if now is None else now
        if self.since is None or self.since[0] != i:
            self.since = (i, step, now)  # from the first step on: the stage's setup is not its rate
        stage = self.stages[i]
        done = step - self.offsets[i]
        parts = [f"stage {i} ({e['kind']}) {done}/{stage.steps}"]
        if e.get("loss") is not None:
            parts.append(f"loss {e['loss']:.4f}")
        _, first, t0 = self.since
        if step > first and now > t0:
            per_step = (now - t0) / (step - first)
            left = (stage.steps - done) * per_step
            later = sum(s.steps * _cost(s) for s in self.stages[i + 1:]) / _cost(stage) * per_step
            parts.append(f"{_clock(left)} left" + (f" (all ~{_clock(left + later)})" if later else ""))
        return ", ".join(parts)


def _cost(stage) -> float:
    """Relative time of one step of `stage`: samples x pixels."""
    return stage.batch_size * stage.resolution ** 2


def _clock(seconds: float) -> str:
    """Seconds -> h:mm:ss."""
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
