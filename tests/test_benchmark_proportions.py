"""benchmarks/proportions.py's arithmetic on cases whose answers are known by construction."""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def prop():
    """The benchmark module, imported as its scripts import each other (benchmarks/ on sys.path),
    and everything it changed undone afterwards: benchmarks/ holds an onnx.py that would shadow
    the onnx package for every later test, and _common.py sets thread variables."""
    try:
        import onnx  # noqa: F401  (the package first: an import while benchmarks/ leads sys.path gets onnx.py)
    except ImportError:
        pass
    saved_env, saved_path = dict(os.environ), list(sys.path)
    sys.path.insert(0, str(BENCHMARKS))
    try:
        yield importlib.import_module("proportions")
    finally:
        sys.path[:] = saved_path
        os.environ.clear()
        os.environ.update(saved_env)
        for name, module in list(sys.modules.items()):
            if Path(getattr(module, "__file__", None) or "/").resolve().parent == BENCHMARKS:
                del sys.modules[name]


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
