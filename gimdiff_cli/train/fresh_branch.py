"""A trained bundle with a fresh geometry branch, to train the pair stages again on its base.

    python -m gimdiff_cli.train.fresh_branch BUNDLE OUT [--width 2] [--seed 0]

The frozen base, both VAEs, the text encoder, the scheduler and the settings stay as BUNDLE has
them; the geometry branch (of `width` times the base's width, models/pair.py) and the exchange
layers start afresh, as init-model makes them, and a pixel head is dropped. A pair stage started
from OUT (`base.path: OUT`) then measures a branch architecture on a trained base without
retraining the base (docs/default-model.md, "Where the proportions go": the width A/B).
Self-conditioning and geometry cross-attention are kept as BUNDLE's pair has them.
"""

from __future__ import annotations

from pathlib import Path


def fresh_branch(bundle: str | Path, out: str | Path, width: int = 1, seed: int = 0) -> Path:
    """Write BUNDLE with a fresh geometry branch of `width` (a whole number >= 1) at `out`."""
    import torch

    from gimdiff_cli.errors import InputError
    from gimdiff_cli.models.pair import CollaborativeUNet
    from gimdiff_cli.train.checkpoint import write_bundle
    from gimdiff_cli.train.stages import open_models

    if int(width) != width or width < 1:
        raise InputError(f"geometry width {width}: want a whole number >= 1")
    models = open_models(Path(bundle), torch.device("cpu"))
    old = models.pair
    torch.manual_seed(seed)  # as init-model seeds the fresh branch
    models.pair = CollaborativeUNet.from_base(old.base, old.geometry_channels,
                                              geometry_cross_attention=old.geometry_cross_attention,
                                              geometry_self_condition=old.geometry_self_condition,
                                              geometry_width=int(width))
    return write_bundle(Path(out), models, (), seed)


def main(argv: list[str] | None = None) -> None:
    """python -m gimdiff_cli.train.fresh_branch BUNDLE OUT [--width W] [--seed S]"""
    import argparse
    import sys

    from gimdiff_cli.errors import InputError

    ap = argparse.ArgumentParser(prog="python -m gimdiff_cli.train.fresh_branch", description=__doc__.splitlines()[0])
    ap.add_argument("bundle", type=Path, help="a trained torch bundle")
    ap.add_argument("out", type=Path, help="the bundle folder to write")
    ap.add_argument("--width", type=int, default=1, help="the fresh branch's width over the base's (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    try:
        print(fresh_branch(args.bundle, args.out, args.width, args.seed))
    except InputError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
