"""A run's checkpoint as a bundle: the model as the run would have written it had it ended there.

Checkpoints (train/checkpoint.py) hold the live weights of every module the run trains and, per
stage, the optimiser and EMA state; `gimdiff generate` reads bundles. To measure a run mid-way
(benchmarks on a stage's checkpoint against another run's), `bundle_from_checkpoint` opens the
run's start bundle, grows what the run's stages had grown by then, loads the weights, puts the
stage's EMA average in place of the live weights where the run keeps one (as the run's end does),
and writes a bundle with `write_bundle`.
"""

from __future__ import annotations

from pathlib import Path

from gimdiff_cli.errors import InputError


def models_at(checkpoint: str | Path, device: str = "cpu"):
    """checkpoint: a RUN_DIR/checkpoints/step_* folder -> (stages.Models with the checkpoint's live
    weights and latent scales, the run's TrainConfig, the checkpoint's state dict)."""
    import torch

    from gimdiff_cli.train import checkpoint as ckpt
    from gimdiff_cli.train import stages
    from gimdiff_cli.train.config import config_from_dict

    checkpoint = Path(checkpoint)
    weights, state = ckpt.load_checkpoint(checkpoint)
    cfg = config_from_dict(state["config"], str(checkpoint / "state.pt"))
    start = Path(state["start_bundle"])
    if not start.is_dir():
        raise InputError(f"{checkpoint}: its run started from {start}, which is missing")
    models = stages.open_models(start, torch.device(device))
    stages.grow(models, cfg.stages[: state["stage"] + 1], cfg.seed)
    stages.load_mutable_weights(models, weights, str(checkpoint))
    for name in stages.VAE_KINDS.values():
        if name in state:
            models.module(name).register_to_config(**state[name])
    return models, cfg, state


def bundle_from_checkpoint(checkpoint: str | Path, out: str | Path, ema: bool = True, device: str = "cpu") -> Path:
    """checkpoint: a RUN_DIR/checkpoints/step_* folder -> the bundle written at `out`.

    ema: the averaged weights of the checkpoint's stage where it kept them (the live ones
    otherwise, and for modules earlier stages trained, whose averages were copied in when those
    stages ended). The bundle's `training` summary lists the config's stages as the run planned
    them, not how far it got: its index says where it was cut (`training.checkpoint`)."""
    import torch

    from gimdiff_cli.train import checkpoint as ckpt
    from gimdiff_cli.train import stages

    checkpoint = Path(checkpoint)
    models, cfg, state = models_at(checkpoint, device)
    averaged = (state.get("ema") or {}).get("shadow", {}) if ema else {}
    if averaged:
        objective = stages.objective(cfg.stages[state["stage"]].kind, models, cfg.stages[state["stage"]].decoder_only)
        params = dict(objective.named_parameters())
        missing = sorted(set(averaged) - set(params))
        if missing:
            raise InputError(f"{checkpoint}: EMA entries {missing[:3]} name no parameter of stage {state['stage']}")
        with torch.no_grad():
            for name, value in averaged.items():
                params[name].copy_(value)
    models.freeze_all()
    cut = {"path": str(checkpoint), "step": int(state["step"]), "stage": int(state["stage"]),
           "stage_step": int(state["stage_step"]), "ema": bool(averaged)}
    return ckpt.write_bundle(Path(out), models, cfg.stages, cfg.seed, checkpoint=cut)


def main(argv: list[str] | None = None) -> None:
    """python -m gimdiff_cli.train.snapshot CHECKPOINT OUT [--live]"""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m gimdiff_cli.train.snapshot", description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, help="RUN_DIR/checkpoints/step_NNNNNNNN")
    ap.add_argument("out", type=Path, help="the bundle folder to write")
    ap.add_argument("--live", action="store_true", help="the live weights, not the stage's EMA average")
    args = ap.parse_args(argv)
    try:
        print(bundle_from_checkpoint(args.checkpoint, args.out, ema=not args.live))
    except InputError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
