"""A geometry branch wider than the base (models/pair.py `geometry_width`): built by init-model and
`gimdiff train` from an SD folder, refused where a bundle disagrees, trained, exported to ONNX, and
generating alike in both forms."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")

from conftest import REPO  # noqa: E402
from tiny_sd import write_tiny_sd  # noqa: E402
from gimdiff_cli.errors import InputError  # noqa: E402
from gimdiff_cli.train.config import BaseModelConfig, load_config  # noqa: E402

TINY = REPO / "configs" / "tiny.yaml"
PAIR_STAGE = "stages=[{kind: pair, resolution: 16, batch_size: 4, steps: 3, warmup: 1, lr: 1.0e-3}]"


@pytest.fixture(scope="module")
def sd(tmp_path_factory):
    return write_tiny_sd(tmp_path_factory.mktemp("geometry_width") / "sd", "sd21")


def widths(bundle) -> tuple[list[int], list[int]]:
    config = json.loads((bundle / "pair" / "config.json").read_text())
    return config["base"]["block_out_channels"], config["geometry"]["block_out_channels"]


def test_init_model_and_its_command_build_the_wider_branch_and_a_start_must_agree(sd, tmp_path):
    from click.testing import CliRunner

    from gimdiff_cli.cli import main
    from gimdiff_cli.models.init_model import init_model
    from gimdiff_cli.train.stages import start_bundle

    wide, _ = init_model(sd, tmp_path / "wide", geometry_encoding="patch", geometry_width=2)
    base, geometry = widths(wide)
    assert geometry == [2 * c for c in base]
    clone, _ = init_model(sd, tmp_path / "clone", geometry_encoding="patch")
    assert widths(clone)[1] == base
    result = CliRunner().invoke(main, ["init-model", "--base", str(sd), "-o", str(tmp_path / "cli"),
                                       "--geometry-encoding", "patch", "--geometry-width", "3"])
    assert result.exit_code == 0, result.output
    assert widths(tmp_path / "cli")[1] == [3 * c for c in base]
    with pytest.raises(InputError, match="geometry_width 2 is for SD folders"):
        start_bundle(clone, tmp_path / "run", True, lambda: None, geometry_width=2)
    assert start_bundle(wide, tmp_path / "run", True, lambda: None, geometry_width=2) == wide
    with pytest.raises(InputError, match="whole number"):
        init_model(sd, tmp_path / "bad", geometry_width=0)
    for bad in (0, True, 1.5):
        with pytest.raises(ValueError, match="geometry_width"):
            BaseModelConfig(path="x", geometry_width=bad)


def test_a_wide_run_trains_and_both_forms_generate_alike(tmp_path):
    from exporters.onnx import export_onnx
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.runtime import open_backend
    from gimdiff_cli.train.loop import train
    from gimdiff_cli.train.sample_data import make_sample_data

    sample = make_sample_data(tmp_path / "sample", resolution=64)
    cfg = load_config(TINY, [f"data.path={sample['gims']}", f"base.path={sample['tiny_sd']}",
                             "base.geometry_encoding=patch", "base.geometry_width=2", PAIR_STAGE,
                             "log_every=1", "validation=null"])
    model = train(cfg, tmp_path / "run")
    base, geometry = widths(model)
    assert geometry == [2 * c for c in base]
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert any(r.get("kind") == "pair" for r in rows)
    assert all(np.isfinite(r["geometry"]) for r in rows if r.get("kind") == "pair")
    export_onnx(model, tmp_path / "onnx")
    req = GenerateRequest(prompt="a red mushroom", seed=2, steps=4, resolution=16)
    a, b = generate(open_backend(model), req).gims[0], generate(open_backend(tmp_path / "onnx"), req).gims[0]
    assert (a.mask != b.mask).mean() < 0.01
    both = a.mask & b.mask
    assert both.any() and np.abs(a.xyz[both] - b.xyz[both]).max() < 1e-3


def test_a_fresh_branch_keeps_the_base_and_starts_the_geometry_as_init_model_does(sd, tmp_path):
    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.models.init_model import init_model
    from gimdiff_cli.train.checkpoint import write_bundle
    from gimdiff_cli.train.fresh_branch import fresh_branch, main
    from gimdiff_cli.train.stages import open_models

    start, _ = init_model(sd, tmp_path / "start", geometry_encoding="patch")
    trained = load_bundle(start)
    with torch.no_grad():  # stand-ins for training: the base and exchange layers moved off their initial values
        for p in [*trained.pair.base.parameters(), *trained.pair.communication.parameters()]:
            p.add_(0.01)
    models = open_models(start, torch.device("cpu"))
    models.pair = trained.pair
    write_bundle(tmp_path / "trained", models, (), 0)

    same = load_bundle(fresh_branch(tmp_path / "trained", tmp_path / "fresh1", width=1, seed=0))
    original = load_bundle(start)
    for a, b in zip(same.pair.base.state_dict().values(), trained.pair.base.state_dict().values()):
        assert torch.equal(a, b)  # the trained base is kept
    for a, b in zip(same.pair.geometry.state_dict().values(), original.pair.geometry.state_dict().values()):
        assert torch.equal(a, b)  # the branch starts exactly as init-model's of the same seed
    assert all(torch.count_nonzero(p) == 0 for p in same.pair.communication.parameters())

    main([str(tmp_path / "trained"), str(tmp_path / "fresh2"), "--width", "2"])
    base, geometry = widths(tmp_path / "fresh2")
    assert geometry == [2 * c for c in base]
    with pytest.raises(SystemExit, match="whole number"):
        main([str(tmp_path / "trained"), str(tmp_path / "bad"), "--width", "0"])
    assert not (tmp_path / "bad").exists()
