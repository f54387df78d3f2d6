"""benchmarks/geometry_probe.py's linear algebra on cases whose answers are known by construction."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def probe(benchmarks):
    return benchmarks("geometry_probe")


def test_pixels_and_back_are_inverse(probe):
    z = np.random.default_rng(0).normal(size=(2, 5, 3, 4))
    rows = probe.pixels(z)
    assert rows.shape == (2 * 3 * 4, 5)
    assert np.array_equal(rows[1 * 4 + 2], z[0, :, 1, 2])  # row (b, i, j) holds pixel (i, j) of b
    assert np.array_equal(probe.unpixels(rows, z.shape), z)


def test_all_components_keep_everything_and_fewer_keep_the_dominant_directions(probe):
    rng = np.random.default_rng(1)
    basis = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    rows = (rng.normal(size=(500, 6)) * [10, 5, 1, 0.1, 0.01, 0.001]) @ basis.T + 3.0
    mean, comps, shares = probe.principal_components(rows)
    assert np.allclose(probe.project(rows, mean, comps, 6), rows)
    assert np.all(np.diff(shares) <= 0) and shares.sum() == pytest.approx(1.0)
    two = probe.project(rows, mean, comps, 2)
    assert np.mean((two - rows) ** 2) < 1.5  # only the variance 1 + 0.01 + ... of the dropped axes is lost
    assert np.allclose(np.abs(comps[0] @ basis[:, 0]), 1.0, atol=1e-3)


def test_a_probe_recovers_a_three_by_three_linear_map_exactly(probe):
    """y = a 3 x 3 convolution of h (zero-padded) plus a bias: the neighbourhood design and the
    ridge fit must find it, with a penalty too small to matter."""
    rng = np.random.default_rng(2)
    h = rng.normal(size=(4, 3, 6, 6))
    kernel, bias = rng.normal(size=(2, 3, 3, 3)), np.array([0.5, -1.0])
    padded = np.pad(h, ((0, 0), (0, 0), (1, 1), (1, 1)))
    y = np.zeros((4, 2, 6, 6)) + bias[None, :, None, None]
    for i in range(3):
        for j in range(3):
            y += np.einsum("oc,bchw->bohw", kernel[:, :, i, j], padded[:, :, i:i + 6, j:j + 6])
    x = probe.neighbourhoods(h)
    assert x.shape == (4 * 36, 9 * 3 + 1)
    w = probe.ridge_fit(x, probe.pixels(y), penalty=1e-12)
    assert np.allclose(probe.unpixels(x @ w, y.shape), y, atol=1e-6)
    # a real penalty shrinks the fit: the ridge is applied
    shrunk = probe.ridge_fit(x, probe.pixels(y), penalty=1.0)
    assert np.abs(shrunk).sum() < np.abs(w).sum()
