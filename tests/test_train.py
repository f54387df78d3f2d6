"""`gimdiff train`: config, data, every stage on the tiny sample set, resume, DDP on gloo.

The runs use configs/tiny.yaml on the data `gimdiff_cli.train.sample_data` makes with the real
converter, shortened with --set. CPU only, one thread per process (conftest).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")

from conftest import REPO  # noqa: E402
from gimdiff_cli.errors import InputError  # noqa: E402
from gimdiff_cli.train.config import apply_override, load_config  # noqa: E402
from gimdiff_cli.train.data import SampleStream, resample_gim, sample_arrays  # noqa: E402

TINY = REPO / "configs" / "tiny.yaml"


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    """The sample data (GIMs at 64 px, trained at 32: the chart-aware pooling path) and a bundle."""
    from gimdiff_cli.models.init_model import init_model
    from gimdiff_cli.train.sample_data import make_sample_data

    root = tmp_path_factory.mktemp("train")
    paths = make_sample_data(root / "sample", resolution=64)
    bundle, _ = init_model(paths["tiny_sd"], root / "bundle")
    return {**paths, "bundle": bundle}


def sets(sample, *extra, base=None):
    return [f"data.path={sample['gims']}", f"base.path={base or sample['bundle']}", *extra]


def cli(*args, timeout=600):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("GIMDIFF_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "gimdiff_cli", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=timeout)


def rows(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def final_weights(run):
    from gimdiff_cli.train.checkpoint import latest_checkpoint, load_checkpoint

    return load_checkpoint(latest_checkpoint(run))[0]


def assert_same_weights(a, b, atol=0.0):
    assert sorted(a) == sorted(b)
    worst = max(float((a[k] - b[k]).abs().max()) for k in a)
    assert worst <= atol, f"weights differ by up to {worst}"


# -- config ------------------------------------------------------------------------------------


def test_tiny_config_has_every_stage_and_reads_back():
    cfg = load_config(TINY)
    assert [s.kind for s in cfg.stages] == ["vae", "albedo_vae", "base", "pair"]
    from gimdiff_cli.train.config import config_from_dict

    assert config_from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("name", ["default.yaml", "default_albedo_decoder.yaml"])
def test_the_default_model_configs_read_back(name):
    cfg = load_config(REPO / "configs" / name)
    last = cfg.stages[-1]  # both end in the albedo decoder's fine-tune toward bled targets
    assert (last.kind, last.decoder_only, last.bleed_target, last.steps) == ("albedo_vae", True, True, 4000)
    assert cfg.base.path.endswith("default_model/torch") == (name == "default_albedo_decoder.yaml")


def test_the_self_conditioning_ab_config_is_the_recipes_first_pair_stage_on_bled_atlases():
    ab, recipe = load_config(REPO / "configs" / "selfcond_ab.yaml"), load_config(REPO / "configs" / "default.yaml")
    assert ab.stages == recipe.stages[2:3] and ab.stages[0].kind == "pair"
    assert ab.base.geometry_self_condition and ab.data.albedo_background == "bleed"
    assert (ab.base.geometry_encoding, ab.base.geometry_scale) == (recipe.base.geometry_encoding, recipe.base.geometry_scale)


def test_unknown_keys_and_bad_values_are_named_with_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    good = "data: {path: d}\nbase: {path: b}\n"
    for text, words in [
        (good + "stages: [{kind: vae, stepz: 3}]\n", "unknown key 'stages.0.stepz'"),
        (good + "stages: [{kind: vae}]\nlearning_rate: 1\n", "unknown key 'learning_rate'"),
        (good + "stages: [{kind: vae, steps: many}]\n", "stages.0.steps: want an integer, got 'many'"),
        (good + "stages: [{kind: gan}]\n", "stages.0: kind: want one of vae, albedo_vae, pair, base, got 'gan'"),
        (good + "stages: [{kind: vae}]\nema: {decay: 2}\n", "ema: decay: want 0 <= decay < 1"),
        ("data: {path: d, albedo_background: grey}\nbase: {path: b}\nstages: [{kind: vae}]\n",
         "data: albedo_background: want one of black, bleed, got 'grey'"),
        ("data: {path: d}\nstages: [{kind: vae}]\n", "data.path and base.path are required"),
        (good + "stages: [\n", "not valid YAML (expected the node content, but found '<stream end>' at line 4, column 1)"),
    ]:
        bad.write_text(text)
        with pytest.raises(InputError) as e:
            load_config(bad)
        assert str(e.value).startswith(f"{bad}: ") and words in str(e.value), str(e.value)
        assert "\n" not in str(e.value), "one line"


def test_config_differences_name_the_changed_keys():
    from gimdiff_cli.train.config import differences

    a = load_config(TINY).to_dict()
    b = load_config(TINY, ["stages.2.steps=7", "log_every=3"]).to_dict()
    assert differences(a, b) == ["log_every", "stages.2.steps"] and differences(a, a) == []


def test_set_overrides_are_typed_by_the_field():
    cfg = load_config(TINY, ["stages.*.steps=5", "stages.1.lr=1e-4", "ema.enabled=false", "seed=3",
                             "data.path=123", "validation.prompts=[a cat, a dog]", "data.rotations=[90, 180]"])
    assert [s.steps for s in cfg.stages] == [5, 5, 5, 5]
    assert cfg.stages[1].lr == 1e-4 and isinstance(cfg.stages[1].lr, float)
    assert cfg.ema.enabled is False and cfg.seed == 3 and cfg.data.path == "123"
    assert cfg.validation.prompts == ("a cat", "a dog") and cfg.data.rotations == (90, 180)
    for item, words in [("stages.0.nope=1", "unknown key 'stages.0.nope'"), ("seed=abc", "seed: want an integer"),
                        ("stages.9.lr=1", "stages.9: want an index below 4"), ("precision=fp8", "precision: want one of"),
                        ("ema=1", "ema: want a mapping"), ("novalue", "want KEY=VALUE")]:
        with pytest.raises(InputError, match="--set") as e:
            apply_override(cfg, item)
        assert words in str(e.value), str(e.value)


# -- data --------------------------------------------------------------------------------------


def two_chart_gim(size=8):
    """Chart 0 in columns 0..2 at x ~ -0.4, chart 1 in columns 3.. at x ~ +0.4 (no gap, on purpose:
    the 2x2 blocks over columns 2..3 hold both charts), the last row empty."""
    i, j = np.mgrid[0:size, 0:size].astype(np.float32)
    chart = np.where(j < 3, 0, 1).astype(np.int32)
    chart[-1] = -1
    mask = chart >= 0
    xyz = np.stack([np.where(j < 3, -0.4, 0.4) + 0.01 * j, 0.05 * i, 0.01 * i * j], -1).astype(np.float32)
    xyz[~mask] = 0
    albedo = np.where(mask[..., None], np.where(j[..., None] < 3, [250, 0, 0], [0, 0, 250]), 0).astype(np.uint8)
    return xyz, mask, chart, albedo


def test_resampling_never_averages_positions_across_charts():
    xyz, mask, chart, albedo = two_chart_gim(8)
    p, m, a = resample_gim(xyz, mask, chart, albedo, 4)  # 2x2 pooling
    assert p.shape == (4, 4, 3) and m.shape == (4, 4) and a.shape == (4, 4, 3)
    x = p[..., 0][m]
    assert np.all((x < -0.3) | (x > 0.3)), "a pooled position mixes the two charts"
    # Column block 1 (pixels 2..3) holds one pixel of each chart: the first (chart 0) wins with half.
    assert np.allclose(p[0, 1], xyz[0:2, 2].mean(0)) and tuple(a[0, 1]) == (250, 0, 0)
    # Row 7 is empty: row 6's half block stays valid, except where it splits between two charts.
    assert m[:3].all() and m[3].tolist() == [True, False, True, True]
    # Any other ratio takes exact source pixels.
    p, m, a = resample_gim(xyz, mask, chart, albedo, 5)
    src = {tuple(v) for v in xyz[mask]}
    assert all(tuple(v) in src for v in p[m])
    # Upscaling too.
    p, m, _ = resample_gim(xyz, mask, chart, albedo, 12)
    assert all(tuple(v) in src for v in p[m]) and m.sum() > mask.sum()


def test_rotation_turns_albedo_and_geometry_together(sample):
    path = sorted(sample["gims"].glob("*.npz"))[1]
    g0, a0 = sample_arrays(path, 32, 0, "cossin")
    assert g0.shape == (5, 32, 32) and a0.shape == (3, 32, 32)
    assert set(np.unique(g0[-1])) == {-1.0, 1.0} and -1 <= a0.min() and a0.max() <= 1
    assert np.all(g0[:-1][:, g0[-1] < 0] == 0), "background positions sit at the middle value"
    for k in (1, 2, 3):
        gk, ak = sample_arrays(path, 32, k, "cossin")
        assert np.array_equal(gk, np.rot90(g0, k, axes=(1, 2))) and np.array_equal(ak, np.rot90(a0, k, axes=(1, 2)))


def test_a_bled_albedo_background_keeps_the_charts_and_the_geometry(sample):
    from gimdiff_cli.train.data import unrotated_arrays

    path = sorted(sample["gims"].glob("*.npz"))[1]
    g0, a0 = unrotated_arrays(path, 32, "cossin")
    g1, a1 = unrotated_arrays(path, 32, "cossin", "bleed")
    inside = g0[-1] > 0
    assert np.array_equal(g0, g1) and np.array_equal(a0[:, inside], a1[:, inside])
    assert (a0[:, ~inside] == -1.0).all(0).mean() > 0.5, "converted atlases are mostly black outside the charts"
    # Every background pixel now holds a colour some chart pixel has, that of a nearest one.
    chart_colours = {tuple(c) for c in a1[:, inside].T}
    assert {tuple(c) for c in a1[:, ~inside].T} <= chart_colours
    rows, cols = np.nonzero(inside)
    for r, c in [(0, 0), (31, 31), (0, 31)]:
        if not inside[r, c]:
            d = (rows - r) ** 2 + (cols - c) ** 2
            assert tuple(a1[:, r, c]) in {tuple(a1[:, rows[k], cols[k]]) for k in np.flatnonzero(d == d.min())}
    with pytest.raises(ValueError, match="albedo_background"):
        unrotated_arrays(path, 32, "cossin", "white")


def test_sample_order_is_sharded_deterministic_and_independent_of_world_size():
    from gimdiff_cli.train.data import Item

    items = tuple(Item(f"{k}.npz", (f"cap {k}", f"other {k}")) for k in range(5))
    stream = SampleStream(items, seed=7, stage=0, caption_dropout=0.3)
    assert stream.spec(12) == SampleStream(items, seed=7, stage=0, caption_dropout=0.3).spec(12)
    # Two ranks split every step; one rank with two accumulation steps sees the same samples.
    for step in range(4):
        ranks = [stream.micro_batch(step, 0, r, 2, 1, 4) for r in (0, 1)]
        accum = [stream.micro_batch(step, j, 0, 1, 2, 4) for j in (0, 1)]
        assert ranks == accum and len(ranks[0]) == 2
    # Each epoch visits every object once.
    epoch = [stream.spec(q).index for q in range(5, 10)]
    assert sorted(epoch) == list(range(5))
    specs = [stream.spec(q) for q in range(400)]
    assert {s.rotation for s in specs} == {0, 1, 2, 3}
    assert 0.2 < np.mean([s.caption == "" for s in specs]) < 0.4
    assert all(s.caption in ("", *items[s.index].captions) for s in specs)


def test_data_problems_are_named(tmp_path, sample):
    from gimdiff_cli.train.loop import train

    cfg = load_config(TINY, sets(sample, f"data.path={tmp_path}"))
    with pytest.raises(InputError, match="manifest.jsonl: missing"):
        train(cfg, tmp_path / "run")
    cfg = load_config(TINY, sets(sample, f"base.path={tmp_path}"))
    with pytest.raises(InputError, match="neither a gimdiff bundle"):
        train(cfg, tmp_path / "run")
    cfg = load_config(TINY, sets(sample, "stages.0.batch_size=6", "stages.0.grad_accum=4"))
    with pytest.raises(InputError, match="stages.0: batch_size 6 does not divide"):
        train(cfg, tmp_path / "run")


# -- caches ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def models(sample):
    from gimdiff_cli.train import stages

    return stages.open_models(sample["bundle"], torch.device("cpu"))


def test_cached_encodings_are_exactly_fresh_single_encodings(sample, models):
    from gimdiff_cli.train.cache import FrozenEncodings
    from gimdiff_cli.train.data import read_items

    vaes = {"albedo_vae": models.albedo_vae, "geometry_vae": models.geometry_vae}
    enc = FrozenEncodings(models.text, vaes, cache_contexts=True, cache_posteriors=tuple(vaes))
    captions = ["a red mug", "", "a red mug", "a tall green tree"]
    first = enc.context(captions)
    for k, c in enumerate(captions):
        assert torch.equal(first[k], models.text.encode([c])[0])
    assert torch.equal(enc.context(captions), first)
    assert torch.allclose(first, models.text.encode(captions), atol=1e-5)  # a batched encode agrees

    items = read_items(sample["gims"])
    keys = [(0, 0), (1, 3), (0, 1)]
    x = torch.from_numpy(np.stack([sample_arrays(items[i].path, 16, r, models.azimuth)[0] for i, r in keys]))
    mean, std = enc.posterior("geometry_vae", x, keys)
    with torch.no_grad():
        for k in range(len(keys)):
            p = models.geometry_vae.encode(x[k:k + 1]).latent_dist
            assert torch.equal(mean[k], p.mean[0]) and torch.equal(std[k], p.std[0])
        batched = models.geometry_vae.encode(x).latent_dist
    assert torch.allclose(mean, batched.mean, atol=1e-5) and torch.allclose(std, batched.std, atol=1e-5)
    again = enc.posterior("geometry_vae", torch.zeros_like(x), keys)  # read back by key, not recomputed
    assert torch.equal(again[0], mean) and torch.equal(again[1], std)
    assert enc.nbytes == sum(t.numel() * 4 for t in (*first[[0, 1, 3]], *mean, *std))
    uncached = FrozenEncodings(models.text, vaes)
    assert torch.allclose(uncached.posterior("geometry_vae", x, keys)[0], mean, atol=1e-5) and uncached.nbytes == 0


def test_cache_plan_takes_only_what_fits_whole_and_is_read_again(models):
    from gimdiff_cli.train.cache import plan
    from gimdiff_cli.models.geometry_vae import latent_shape

    vaes = {"albedo_vae": models.albedo_vae, "geometry_vae": models.geometry_vae}
    many = {f"caption {k}" for k in range(1000)}
    context_bytes = 1001 * models.text.encode([""])[0].numel() * 4
    a, g = (2 * 2 * 4 * int(np.prod(latent_shape(v, 16))) for v in vaes.values())  # 2 objects, mean and std, float32

    def cached(kind, samples=10**6, budget=2**30, captions=many, objects=2):
        enc, size = plan(kind, models.text, vaes, captions, objects, 1, 16, samples, budget)
        assert size <= budget
        return enc.cache_contexts, enc.cache_posteriors, size

    assert cached("pair") == (True, ("albedo_vae", "geometry_vae"), context_bytes + a + g)
    assert cached("base") == (True, ("albedo_vae",), context_bytes + a)
    assert cached("vae") == (False, (), 0) and cached("albedo_vae") == (False, (), 0)
    assert cached("pair", budget=0) == (False, (), 0)
    # The contexts do not fit whole: the latents still do, and nothing is cached in part.
    assert cached("pair", budget=a + g + context_bytes - 1) == (False, ("albedo_vae", "geometry_vae"), a + g)
    # Read fewer than twice per entry on average: not worth a one-at-a-time first encoding.
    assert cached("pair", samples=1999) == (False, ("albedo_vae", "geometry_vae"), a + g)
    assert cached("pair", samples=3, captions={"a"}) == (False, (), 0)


def test_dataset_cache_gives_the_fresh_arrays_and_keeps_its_budget(sample):
    from gimdiff_cli.train.data import GIMDataset, read_items

    items = read_items(sample["gims"])
    stream = SampleStream(tuple(items), 0, 0, (0, 90, 180, 270), 0.0)
    one = sum(a.nbytes for a in sample_arrays(items[0].path, 16, 0, "cossin"))
    full, small, none = (GIMDataset(stream, 16, "cossin", b) for b in (2**30, one, 0))
    for q in range(3 * len(items)):
        spec = stream.spec(q)
        want = sample_arrays(items[spec.index].path, 16, spec.rotation, "cossin")
        for data in (full, small, none):
            got = data[spec]
            assert np.array_equal(got["geometry"], want[0]) and np.array_equal(got["albedo"], want[1])
            assert (got["index"], got["rotation"]) == (spec.index, spec.rotation)
    assert len(full._cache) == len(items) and len(small._cache) == 1 and not none._cache
    assert full._used == len(items) * one and small._used <= one


def test_a_bleed_target_stage_reads_the_bled_albedo_turned_with_its_sample(sample):
    from gimdiff_cli.train.data import GIMDataset, read_items, unrotated_arrays

    items = read_items(sample["gims"])
    stream = SampleStream(tuple(items), 0, 0, (0, 90, 180, 270), 0.0)
    for background in ("black", "bleed"):
        cached, fresh = (GIMDataset(stream, 16, "cossin", b, albedo_background=background, bleed_target=True)
                         for b in (2**30, 0))
        for q in range(2 * len(items)):
            spec = stream.spec(q)
            geometry, albedo = unrotated_arrays(items[spec.index].path, 16, "cossin", background)
            _, target = unrotated_arrays(items[spec.index].path, 16, "cossin", "bleed")
            for data in (cached, fresh):
                got = data[spec]
                assert np.array_equal(got["albedo"], np.rot90(albedo, spec.rotation, axes=(1, 2)))
                assert np.array_equal(got["albedo_target"], np.rot90(target, spec.rotation, axes=(1, 2)))
    assert "albedo_target" not in GIMDataset(stream, 16, "cossin")[stream.spec(0)]


def test_training_with_caches_matches_training_without(tmp_path, sample):
    from gimdiff_cli.train.loop import train

    cfg = short(sample, "stages.2.steps=8", "stages.3.steps=12", "data.rotations=[0]")
    events = []
    train(cfg, tmp_path / "cached", callback=events.append)
    texts = [e["text"] for e in events if e["type"] == "message"]
    assert any("stage 3 (pair)" in t and "caching contexts, albedo_vae posteriors, geometry_vae posteriors" in t
               for t in texts), texts
    train(apply_override(cfg, "data.cache_mb=0"), tmp_path / "plain")
    for a, b in zip(rows(tmp_path / "cached"), rows(tmp_path / "plain"), strict=True):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-4)
    assert_same_weights(final_weights(tmp_path / "cached"), final_weights(tmp_path / "plain"), atol=1e-3)


# -- training ----------------------------------------------------------------------------------


def test_every_stage_trains_the_loss_falls_and_the_bundle_generates(tmp_path, sample):
    run = tmp_path / "run"
    out = cli("train", TINY, "-o", run, *(f"--set={s}" for s in sets(
        sample, "stages.*.steps=24", "stages.*.warmup=2", "log_every=4", "checkpoint_every=8",
        "validation.every=1000", "validation.steps=2", base=sample["tiny_sd"])))
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.splitlines() == [str(run / "model")]
    metrics = rows(run)
    assert [r["step"] for r in metrics] == list(range(4, 97, 4))
    for stage, kind, parts in [(0, "vae", ("positions", "mask", "kl")), (1, "albedo_vae", ("albedo", "kl")),
                               (2, "base", ("albedo",)), (3, "pair", ("albedo", "geometry"))]:
        mine = [r for r in metrics if r["stage"] == stage]
        assert all(r["kind"] == kind and all(p in r for p in parts) for r in mine)
        assert all(r["samples_per_s"] > 0 and r["lr"] > 0 for r in mine)
        first, last = np.mean([r["loss"] for r in mine[:2]]), np.mean([r["loss"] for r in mine[-2:]])
        assert last < first, f"stage {stage} ({kind}): loss {first:.4f} -> {last:.4f}"
    index = json.loads((run / "model" / "gimdiff_bundle.json").read_text())
    assert index["trained"] is True and index["defaults"]["resolution"] == 32
    vae = json.loads((run / "model" / "geometry_vae" / "config.json").read_text())
    assert vae["scaling_factor"] != 1.0 and vae["shift_factor"] is not None
    albedo_vae = json.loads((run / "model" / "albedo_vae" / "config.json").read_text())
    assert albedo_vae["scaling_factor"] != 0.18215 and albedo_vae["shift_factor"] is not None  # measured
    # Checkpoints: complete folders, state readable without pickle.
    ckpts = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert ckpts == ["step_00000088", "step_00000096"]
    state = torch.load(run / "checkpoints" / "step_00000088" / "state.pt", weights_only=True)
    assert state["stage"] == 3 and state["stage_step"] == 16 and state["optimizer"]["state"]
    assert state["config"]["stages"][3]["kind"] == "pair" and set(state["ema"]["shadow"]) == set(state["param_names"])
    assert (run / "validation.jsonl").is_file() and len(list((run / "validation").glob("*/*.npz"))) == 2
    gen = cli("generate", "a red box", "--model", run / "model", "-o", tmp_path / "m.glb", "--steps", "2",
              "--save-gim", tmp_path / "m.npz")
    assert gen.returncode in (0, 1) and "internal error" not in gen.stderr, gen.stderr  # 1: no surface yet
    assert (tmp_path / "m.npz").is_file()
    # A second run into the same folder must say --resume.
    from gimdiff_cli.train.loop import train

    with pytest.raises(InputError, match="pass --resume"):
        train(load_config(TINY, sets(sample)), run)


SHORT = ("stages.*.resolution=16", "stages.*.batch_size=4", "stages.*.warmup=1", "validation=null")


def short(sample, *extra):
    return load_config(TINY, sets(sample, *SHORT, "stages.0.steps=4", "stages.1.steps=2", "stages.2.steps=2",
                                  "stages.3.steps=6",
                                  "checkpoint_every=2", "log_every=1", *extra))


def test_resume_after_an_interruption_matches_an_uninterrupted_run(tmp_path, sample):
    from gimdiff_cli.train.loop import train

    cfg = short(sample)
    train(cfg, tmp_path / "a")

    class Stop(Exception):
        pass

    def stop_at(step):
        def callback(event):
            if event["type"] == "step" and event["step"] == step:
                raise Stop

        return callback

    with pytest.raises(Stop):  # mid pair stage: optimiser, EMA, VAE scale and the finished stages restored
        train(cfg, tmp_path / "b", callback=stop_at(10))
    assert not (tmp_path / "b" / "model").exists()
    events = []
    train(cfg, tmp_path / "b", resume=True, callback=events.append)
    assert events[0]["text"].startswith("resuming from") and events[1] == {"type": "start", "step": 10, "total_steps": 14}
    assert_same_weights(final_weights(tmp_path / "a"), final_weights(tmp_path / "b"))
    assert [r["loss"] for r in rows(tmp_path / "a")] == [r["loss"] for r in rows(tmp_path / "b")]
    for vae in ("geometry_vae", "albedo_vae"):
        a, b = (json.loads((tmp_path / r / "model" / vae / "config.json").read_text()) for r in "ab")
        assert a["scaling_factor"] == b["scaling_factor"] and a["shift_factor"] == b["shift_factor"]


def test_resume_at_a_stage_boundary_names_config_changes(tmp_path, sample):
    """A checkpoint that ends a stage (the next starts fresh) still compares the configs."""
    from gimdiff_cli.train.loop import train

    cfg = short(sample, "stages.3.steps=2")
    train(cfg, tmp_path / "run")
    events = []
    train(apply_override(cfg, "log_every=2"), tmp_path / "run", resume=True, callback=events.append)
    texts = [e.get("text", "") for e in events]
    assert any("config differs from the checkpoint's in log_every" in t for t in texts), texts
    assert events[-1]["type"] == "done"


def test_a_decoder_only_stage_added_after_the_pair_keeps_the_latents(tmp_path, sample):
    """The albedo VAE's decoder fine-tuned after the diffusion stages, by resuming with a stage
    added: its encoder (so every latent the base and pair learned), its latent scale and the pair
    stay bit for bit; only the decoder moves."""
    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.train.config import config_from_dict
    from gimdiff_cli.train.loop import train

    cfg = short(sample, "stages.3.steps=2")
    before = load_bundle(train(cfg, tmp_path / "run"))
    d = cfg.to_dict()
    d["stages"].append({**d["stages"][1], "steps": 4, "decoder_only": True, "lr": 1e-2})
    after = load_bundle(train(config_from_dict(d), tmp_path / "run", resume=True))
    a, b = before.albedo_vae.state_dict(), after.albedo_vae.state_dict()
    kept = [k for k in a if k.startswith(("encoder.", "quant_conv."))]
    moved = [k for k in a if k.startswith(("decoder.", "post_quant_conv."))]
    assert kept and moved and len(kept) + len(moved) == len(a)
    assert all(torch.equal(a[k], b[k]) for k in kept)
    assert sum(not torch.equal(a[k], b[k]) for k in moved) > len(moved) // 2
    assert after.albedo_vae.config.scaling_factor == before.albedo_vae.config.scaling_factor
    assert after.albedo_vae.config.shift_factor == before.albedo_vae.config.shift_factor
    pa, pb = before.pair.state_dict(), after.pair.state_dict()
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    assert after.index["training"]["stages"][-1]["decoder_only"] is True
    with pytest.raises(ValueError, match="decoder_only: for vae and albedo_vae stages only"):
        config_from_dict({**d, "stages": [{**d["stages"][3], "decoder_only": True}]})
    # Again toward bled targets: the encoder still stays, the stage's losses are its own.
    d["stages"].append({**d["stages"][-1], "bleed_target": True})
    bled = load_bundle(train(config_from_dict(d), tmp_path / "run", resume=True))
    c = bled.albedo_vae.state_dict()
    assert all(torch.equal(a[k], c[k]) for k in kept) and any(not torch.equal(b[k], c[k]) for k in moved)
    assert bled.index["training"]["stages"][-1] == {**after.index["training"]["stages"][-1], "bleed_target": True}
    # A run that starts from a trained bundle records that bundle's training under its own.
    cfg = config_from_dict({**d, "base": {**d["base"], "path": str(tmp_path / "run" / "model")},
                            "stages": [{**d["stages"][-1], "steps": 1}]})
    tuned = load_bundle(train(cfg, tmp_path / "tuned"))
    assert tuned.index["training"]["start_bundle_training"] == bled.index["training"]
    assert [s["steps"] for s in tuned.index["training"]["stages"]] == [1]
    with pytest.raises(ValueError, match="bleed_target: for albedo_vae stages only"):
        config_from_dict({**d, "stages": [{**d["stages"][3], "bleed_target": True}]})


def test_a_bled_background_reaches_the_albedo_vae_its_latent_scale_and_the_pair(tmp_path, sample):
    import dataclasses

    from gimdiff_cli.train.checkpoint import latest_checkpoint, load_checkpoint
    from gimdiff_cli.train.loop import train

    def run(name, *extra):  # the tiny config's albedo VAE and pair stages, two steps each
        cfg = load_config(TINY, sets(sample, *SHORT, "stages.1.steps=2", "stages.3.steps=2", "log_every=1", *extra))
        train(dataclasses.replace(cfg, stages=(cfg.stages[1], cfg.stages[3])), tmp_path / name)
        losses = [(r["kind"], r["loss"]) for r in rows(tmp_path / name) if "loss" in r]
        return losses, load_checkpoint(latest_checkpoint(tmp_path / name))[1]["albedo_vae"]

    (black, black_scale), (bled, bled_scale) = run("black"), run("bled", "data.albedo_background=bleed")
    assert [k for k, _ in black] == [k for k, _ in bled] == ["albedo_vae"] * 2 + ["pair"] * 2
    # The same weights, batches and noise at the first step: only the atlases' backgrounds differ.
    assert all(a != b for (_, a), (_, b) in zip(black, bled)), (black, bled)
    assert black_scale["scaling_factor"] != bled_scale["scaling_factor"]


def test_kill_9_then_resume_reaches_the_same_weights(tmp_path, sample):
    from gimdiff_cli.train.loop import train

    overrides = sets(sample, *SHORT, "stages.0.steps=4", "stages.1.steps=2", "stages.2.steps=2", "stages.3.steps=60",
                 "checkpoint_every=3")
    train(load_config(TINY, overrides), tmp_path / "ref")  # the uninterrupted run, in this process
    run = tmp_path / "run"
    args = [f"--set={s}" for s in overrides]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "gimdiff_cli", "train", str(TINY), "-o", str(run), *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        found = list((run / "checkpoints").glob("step_*")) if (run / "checkpoints").is_dir() else []
        if any(int(p.name[5:]) >= 12 for p in found):
            break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    assert not (run / "model").exists(), "the run finished before it was killed"
    out = cli("train", TINY, "-o", run, "--resume", *args)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "resuming from" in out.stderr
    assert_same_weights(final_weights(tmp_path / "ref"), final_weights(run))
    assert [r["loss"] for r in rows(run)] == [r["loss"] for r in rows(tmp_path / "ref")]


def test_two_processes_on_gloo_keep_identical_weights(tmp_path, sample):
    from gimdiff_cli.train.loop import train

    overrides = sets(sample, *SHORT, "stages.0.steps=4", "stages.1.steps=2", "stages.2.steps=2", "stages.3.steps=4",
                 "checkpoint_every=2")
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    ddp = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          "-m", "gimdiff_cli", "train", str(TINY), "-o", str(tmp_path / "ddp"),
                          *(f"--set={s}" for s in overrides)], capture_output=True, text=True, env=env, timeout=600)
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    assert ddp.stdout.splitlines() == [str(tmp_path / "ddp" / "model")], "only rank 0 reports"
    metas = [json.loads((p / "meta.json").read_text()) for p in sorted((tmp_path / "ddp" / "checkpoints").iterdir())]
    assert metas and all(len(m["fingerprints"]) == 2 and len(set(m["fingerprints"])) == 1 for m in metas)
    # The same samples per step: one process accumulating two micro-batches reaches the same weights.
    train(load_config(TINY, [*overrides, "stages.*.grad_accum=2"]), tmp_path / "one")
    assert_same_weights(final_weights(tmp_path / "ddp"), final_weights(tmp_path / "one"), atol=1e-5)


def test_checkpointing_and_loader_workers_change_nothing_and_bf16_runs(tmp_path, sample):
    from gimdiff_cli.train.loop import resolved_precision, train

    cfg = short(sample, "stages.2.steps=1", "stages.3.steps=2")
    train(cfg, tmp_path / "plain")
    train(apply_override(cfg, "gradient_checkpointing=true"), tmp_path / "gc")
    assert_same_weights(final_weights(tmp_path / "plain"), final_weights(tmp_path / "gc"), atol=1e-5)
    train(apply_override(cfg, "data.num_workers=2"), tmp_path / "workers")
    assert_same_weights(final_weights(tmp_path / "plain"), final_weights(tmp_path / "workers"))
    model = train(apply_override(cfg, "precision=bf16"), tmp_path / "bf16")
    assert all(np.isfinite(r["loss"]) for r in rows(tmp_path / "bf16"))
    # Under bf16 the frozen modules are stored in bf16 for the stage (stages.lower_frozen) and put
    # back exactly: the text encoder (frozen in every stage of this run) comes out bit for bit.
    from gimdiff_cli.models.bundle import load_bundle

    start, trained = load_bundle(sample["bundle"]), load_bundle(model)
    assert resolved_precision(cfg, torch.device("cpu")) == "fp32"  # auto is fp32 on a CPU
    for (name, a), b in zip(start.text.model.state_dict().items(), trained.text.model.state_dict().values()):
        assert b.dtype == torch.float32 and torch.equal(a, b), name


@pytest.mark.slow
def test_compile_gives_the_same_training(tmp_path, sample):
    """torch.compile (inductor on the CPU: about a minute to compile the VAE)."""
    from gimdiff_cli.train.loop import train

    cfg = load_config(TINY, sets(sample, "stages=[{kind: vae, resolution: 16, batch_size: 4, steps: 2, warmup: 0}]",
                                 "validation=null"))
    train(cfg, tmp_path / "eager")
    train(apply_override(cfg, "compile=true"), tmp_path / "compiled")
    assert_same_weights(final_weights(tmp_path / "eager"), final_weights(tmp_path / "compiled"), atol=1e-4)


# -- precomputed latents -----------------------------------------------------------------------


def pair_only(sample, *extra):
    """The tiny config's pair stage alone, from the sample bundle (its VAEs are final), 16 px."""
    import dataclasses

    cfg = load_config(TINY, sets(sample, *SHORT, "stages.3.steps=12", "data.rotations=[0, 90]", "log_every=1",
                                 *extra))
    return dataclasses.replace(cfg, stages=(cfg.stages[3],))


def chunk_bytes(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.glob("chunk_*.safetensors"))}


def test_precompute_is_sharded_resumable_and_deterministic(tmp_path, sample):
    from gimdiff_cli.train.latents import precompute

    args = dict(resolution=16, rotations=(0, 90), contexts=True, chunk_size=2)
    whole = precompute(sample["bundle"], sample["gims"], tmp_path / "whole", **args)
    assert whole.written >= 2 and whole.skipped == 0
    r = cli("precompute", sample["bundle"], sample["gims"], "-o", tmp_path / "sharded", "--resolution", 16,
            "--rotations", "0,90", "--contexts", "--chunk-size", 2, "--shard", "1/2")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(tmp_path / "sharded") and "left to other shards" in r.stderr
    first = precompute(sample["bundle"], sample["gims"], tmp_path / "sharded", shard=(0, 2), **args)
    assert first.others == whole.written - first.written
    assert chunk_bytes(tmp_path / "sharded") == chunk_bytes(tmp_path / "whole")  # shards change no byte
    assert precompute(sample["bundle"], sample["gims"], tmp_path / "whole", **args).written == 0  # resumes: all done
    (tmp_path / "whole" / "chunk_00001.safetensors").unlink()
    again = precompute(sample["bundle"], sample["gims"], tmp_path / "whole", **args)
    assert (again.written, again.skipped) == (1, whole.written - 1)
    assert chunk_bytes(tmp_path / "whole") == chunk_bytes(tmp_path / "sharded")
    with pytest.raises(InputError, match="made with other settings"):
        precompute(sample["bundle"], sample["gims"], tmp_path / "whole", **{**args, "resolution": 32})


def test_training_from_precomputed_latents_equals_encoding_on_the_fly(tmp_path, sample, monkeypatch):
    from gimdiff_cli.train import data, loop
    from gimdiff_cli.train.latents import precompute

    cfg = pair_only(sample)
    events = []
    loop.train(cfg, tmp_path / "fly", callback=events.append)  # single-object encodings (the caches)
    assert any("caching contexts, albedo_vae posteriors, geometry_vae posteriors" in e.get("text", "") for e in events)
    precompute(sample["bundle"], sample["gims"], tmp_path / "latents", resolution=16, rotations=(0, 90),
               contexts=True, batch_size=1)

    def forbidden(*args, **kwargs):
        raise AssertionError("a GIM was read or an encoder ran in a step")

    monkeypatch.setattr(data, "unrotated_arrays", forbidden)
    with torch.no_grad():
        from gimdiff_cli.train.stages import open_models

        check = open_models(sample["bundle"], torch.device("cpu"))
    monkeypatch.setattr(type(check.albedo_vae), "encode", forbidden)
    monkeypatch.setattr(type(check.geometry_vae), "encode", forbidden)
    events = []
    stored = apply_override(cfg, f"data.latents=[{tmp_path / 'latents'}]")
    loop.train(stored, tmp_path / "stored", callback=events.append)
    assert any("reading latents from" in e.get("text", "") and "caching" not in e.get("text", "") for e in events)
    monkeypatch.undo()
    assert [r["loss"] for r in rows(tmp_path / "stored")] == [r["loss"] for r in rows(tmp_path / "fly")]
    assert_same_weights(final_weights(tmp_path / "fly"), final_weights(tmp_path / "stored"))  # bit for bit


def test_a_store_that_does_not_fit_the_run_is_refused_by_name(tmp_path, sample):
    from gimdiff_cli.models.init_model import init_model
    from gimdiff_cli.train.latents import precompute
    from gimdiff_cli.train.loop import train

    other, _ = init_model(sample["tiny_sd"], tmp_path / "other", seed=1)  # another random geometry VAE
    precompute(other, sample["gims"], tmp_path / "other_vae", resolution=16, rotations=(0, 90))
    precompute(sample["bundle"], sample["gims"], tmp_path / "one_rotation", resolution=16, rotations=(0,),
               chunk_size=2)
    cfg = pair_only(sample, "stages.*.steps=1")
    with pytest.raises(InputError, match="other_vae.*made by another geometry_vae"):
        train(apply_override(cfg, f"data.latents=[{tmp_path / 'other_vae'}]"), tmp_path / "a")
    with pytest.raises(InputError, match=r"draws rotations \[0, 90\], the store holds \[0\]"):
        train(apply_override(cfg, f"data.latents=[{tmp_path / 'one_rotation'}]"), tmp_path / "b")
    with pytest.raises(InputError, match="one_rotation.*albedo encoded with a black background.*bleed"):
        bled = apply_override(apply_override(cfg, "data.rotations=[0]"), "data.albedo_background=bleed")
        train(apply_override(bled, f"data.latents=[{tmp_path / 'one_rotation'}]"), tmp_path / "d")
    (tmp_path / "one_rotation" / "chunk_00000.safetensors").unlink()
    with pytest.raises(InputError, match="chunk_00000.safetensors: missing"):
        train(apply_override(apply_override(cfg, "data.rotations=[0]"), f"data.latents=[{tmp_path / 'one_rotation'}]"),
              tmp_path / "c")


def test_zero_sharded_adamw_on_two_processes_and_validation_split_over_the_ranks(tmp_path, sample):
    from gimdiff_cli.train.loop import train

    overrides = sets(sample, *SHORT, "stages.0.steps=2", "stages.1.steps=1", "stages.2.steps=1", "stages.3.steps=4",
                     "checkpoint_every=2")
    prompts = "validation={prompts: [a red box, a blue ball, a green cone], every: 2, steps: 2, guidance: 3.0}"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    ddp = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          "-m", "gimdiff_cli", "train", str(TINY), "-o", str(tmp_path / "zero"),
                          *(f"--set={s}" for s in [*overrides, "zero=true", prompts])],
                         capture_output=True, text=True, env=env, timeout=600)
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    rows_v = [json.loads(line) for line in (tmp_path / "zero" / "validation.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows_v] == [6, 8]  # the pair stage's step 2 (global 6) and its last (global 8)
    assert all(len(r["files"]) == 6 for r in rows_v)  # 3 prompts (.npz + .png), shared between the ranks
    train(load_config(TINY, [*overrides, "stages.*.grad_accum=2"]), tmp_path / "one")
    assert_same_weights(final_weights(tmp_path / "zero"), final_weights(tmp_path / "one"), atol=1e-5)


def test_validation_samples_with_the_ema_weights(tmp_path, sample):
    """At a stage's last step the EMA becomes the weights: the validation sample then equals what
    the trained bundle generates."""
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.gim import load_gim
    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.runtime.torch_backend import TorchBackend
    from gimdiff_cli.train.loop import train

    cfg = pair_only(sample, "stages.*.steps=3", "validation={prompts: [a red box], every: 100, steps: 2, guidance: 3.0}",
                    "ema.decay=0.5")
    model = train(cfg, tmp_path / "run")
    (seen,) = sorted((tmp_path / "run" / "validation").glob("*/00.npz"))
    backend = TorchBackend(load_bundle(model), "cpu", torch.float32)
    fresh = generate(backend, GenerateRequest(prompt="a red box", seed=0, steps=2, guidance=3.0, resolution=16)).gims[0]
    np.testing.assert_allclose(load_gim(seen).xyz, fresh.xyz, atol=1e-4)
