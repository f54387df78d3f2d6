"""benchmarks/proportions.py's arithmetic on cases whose answers are known by construction."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import BENCHMARKS


@pytest.fixture(scope="module")
def prop(benchmarks):
    return benchmarks("proportions")


def test_the_onnx_package_stays_itself_beside_the_benchmarks(prop):
    onnx = pytest.importorskip("onnx")
    assert str(BENCHMARKS) in sys.path  # the benchmark's own path entry, while it is in use
    assert Path(onnx.__file__).resolve().parent != BENCHMARKS


def test_proportions_are_extents_over_the_longest(prop):
    v = np.array([[0, 0, 0], [2.0, 4.0, 1.0], [1.0, 1.0, 0.5]])
    assert np.allclose(prop.proportions(v), [0.5, 1.0, 0.25])
    assert np.isnan(prop.proportions(np.zeros((0, 3)))).all()


def truth_set(n: int = 40) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.stack([rng.uniform(0.3, 0.7, n), np.ones(n), rng.uniform(0.2, 0.5, n)], axis=1)


def test_a_half_way_prediction_has_slope_one_half_and_keeps_the_correlation(prop):
    truth = truth_set()
    half = truth.mean(0) + 0.5 * (truth - truth.mean(0))
    row = prop.slope_row(half + 0.1, truth)  # an offset is not a slope
    assert row["slope"] == pytest.approx(0.5)
    assert row["corr"] == pytest.approx(1.0)
    assert prop.slope_row(truth, truth)["slope"] == pytest.approx(1.0)


def test_spread_leaves_out_the_longest_axis_and_reads_a_collapse(prop):
    truth = truth_set()
    collapsed = truth.mean(0) + 0.25 * (truth - truth.mean(0))
    row = prop.spread_row(collapsed, truth)
    assert row["axes"] == [0, 2]  # axis 1 is the longest for every object: no spread to keep
    assert np.allclose(row["std_ratio"], 0.25)
    assert np.allclose(row["mean_shift"], 0.0, atol=1e-12)


def test_a_descent_from_the_grids_last_step_is_one_call_and_more_steps_change_it(benchmarks):
    torch = pytest.importorskip("torch")
    pytest.importorskip("diffusers")
    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.sampling.schedule import Schedule

    dq = benchmarks("denoise_quality")
    bundle = load_bundle(BENCHMARKS.parent / "gimdiff_cli" / "assets" / "default_model" / "torch")
    schedule = Schedule.from_config(bundle.scheduler_config)
    grid = schedule.sampling_timesteps(20)
    g = torch.Generator().manual_seed(0)
    zg = 0.16 * torch.randn((2, bundle.pair.geometry_channels, 16, 16), generator=g)
    za = torch.randn((2, bundle.pair.base.config.in_channels, 16, 16), generator=g)
    ctx = bundle.text.encode(["a wooden chair", "a desk lamp"]).float()
    _, x0 = dq.one_call(bundle, schedule, zg, za, ctx, int(grid[-1]))
    assert torch.equal(dq.descent(bundle, schedule, zg, za, ctx, int(grid[-1]), grid), x0)
    three = dq.descent(bundle, schedule, zg, za, ctx, int(grid[-3]), grid)
    assert three.shape == x0.shape and torch.isfinite(three).all()
    assert (three - x0).abs().max() > 1e-3  # two more calls from another start: another x0
    with pytest.raises(ValueError, match="not a timestep of the grid"):
        dq.descent(bundle, schedule, zg, za, ctx, int(grid[-1]) + 1, grid)
