"""A run's checkpoint as a bundle (train/snapshot.py): at the run's last checkpoint it is the run's
own model, mid-stage it carries the stage's EMA average, and it generates."""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")

from conftest import REPO  # noqa: E402
from gimdiff_cli.errors import InputError  # noqa: E402
from gimdiff_cli.train.config import load_config  # noqa: E402

TINY = REPO / "configs" / "tiny.yaml"
STAGES = ("stages=[{kind: albedo_vae, resolution: 16, batch_size: 4, steps: 3, warmup: 1, lr: 1.0e-3},"
          " {kind: pair, resolution: 16, batch_size: 4, steps: 6, warmup: 1, lr: 1.0e-3}]")


def weights(path):
    from gimdiff_cli.models.bundle import load_bundle

    b = load_bundle(path)
    return {**{f"pair.{k}": v for k, v in b.pair.state_dict().items()},
            **{f"albedo.{k}": v for k, v in b.albedo_vae.state_dict().items()}}


def test_a_checkpoint_becomes_the_bundle_the_run_would_have_written(tmp_path):
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.runtime import open_backend
    from gimdiff_cli.train.checkpoint import checkpoints
    from gimdiff_cli.train.loop import train
    from gimdiff_cli.train.sample_data import make_sample_data
    from gimdiff_cli.train.snapshot import bundle_from_checkpoint, main

    sample = make_sample_data(tmp_path / "sample", resolution=64)
    cfg = load_config(TINY, [f"data.path={sample['gims']}", f"base.path={sample['tiny_sd']}",
                             "base.geometry_encoding=patch", STAGES, "checkpoint_every=2", "keep_checkpoints=10",
                             "log_every=1", "validation=null", "ema.decay=0.5"])
    model = train(cfg, tmp_path / "run")
    saved = checkpoints(tmp_path / "run")
    last, middle = saved[-1], next(c for c in saved if c.name.endswith("00000008"))  # pair stage, step 5 of 6

    end = bundle_from_checkpoint(last, tmp_path / "end")
    want, got = weights(model), weights(end)
    assert sorted(want) == sorted(got) and all(torch.equal(want[k], got[k]) for k in want)

    averaged = bundle_from_checkpoint(middle, tmp_path / "averaged")
    live = bundle_from_checkpoint(middle, tmp_path / "live", ema=False)
    a, b = weights(averaged), weights(live)
    moved = [k for k in a if k.startswith("pair.geometry.") and not torch.equal(a[k], b[k])]
    assert moved  # the EMA average differs from the live weights mid-stage
    assert all(torch.equal(a[k], b[k]) for k in a if k.startswith("albedo."))  # an earlier stage's: as it ended
    index = json.loads((averaged / "gimdiff_bundle.json").read_text())
    assert index["training"]["checkpoint"]["stage_step"] == 5 and index["training"]["checkpoint"]["ema"]
    gim = generate(open_backend(averaged), GenerateRequest(prompt="a red box", seed=1, steps=2, resolution=16)).gims[0]
    assert gim.mask.shape == (16, 16)

    with pytest.raises(SystemExit, match="missing"):
        main([str(tmp_path / "nowhere"), str(tmp_path / "x")])
    with pytest.raises(InputError, match="missing"):
        bundle_from_checkpoint(tmp_path / "run", tmp_path / "y")
