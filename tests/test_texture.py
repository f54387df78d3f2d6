"""mesh/texture.py: texture bleeding by jump flooding, against scipy's exact distance transform."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from gimdiff_cli.mesh.texture import bleed_texture, nearest_inside


def random_mask(rng: np.random.Generator) -> np.ndarray:
    h, w = rng.integers(1, 90, 2)
    if rng.random() < 0.3:  # scattered single pixels
        m = rng.random((h, w)) < 0.03
    else:  # a few rectangles, as charts are
        m = np.zeros((h, w), bool)
        for _ in range(rng.integers(1, 6)):
            y, x = rng.integers(0, h), rng.integers(0, w)
            m[y:y + rng.integers(1, 25), x:x + rng.integers(1, 25)] = True
    m[rng.integers(0, h), rng.integers(0, w)] = True
    return m


def test_nearest_inside_is_inside_and_as_near_as_the_exact_transform_within_a_fraction_of_a_pixel():
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(150):
        m = random_mask(rng)
        rows, cols = nearest_inside(m)
        assert m[rows, cols].all()
        yy, xx = np.mgrid[0:m.shape[0], 0:m.shape[1]]
        found = np.hypot(rows - yy, cols - xx)
        exact = ndimage.distance_transform_edt(~m)
        assert (found[m] == 0).all()
        worst = max(worst, float((found - exact).max()))
    assert worst < 0.5


def test_bleed_keeps_the_inside_and_gives_the_outside_the_colour_of_its_side():
    albedo = np.zeros((8, 12, 3), np.uint8)
    mask = np.zeros((8, 12), bool)
    mask[2:6, 1:3], albedo[2:6, 1:3] = True, (200, 10, 10)  # a red chart on the left
    mask[2:6, 9:11], albedo[2:6, 9:11] = True, (10, 10, 200)  # a blue one on the right
    albedo[~mask] = 77  # background noise that must not survive
    out = bleed_texture(albedo, mask)
    assert (out[mask] == albedo[mask]).all()
    assert (out[:, :5] == (200, 10, 10)).all() and (out[:, 8:] == (10, 10, 200)).all()
    assert not (out == 77).all(axis=-1).any()


@pytest.mark.parametrize("fill", [False, True])
def test_bleed_of_an_empty_or_full_mask_is_a_copy(fill):
    albedo = np.random.default_rng(1).integers(0, 255, (5, 7, 3), dtype=np.uint8)
    out = bleed_texture(albedo, np.full((5, 7), fill))
    assert (out == albedo).all() and out is not albedo


def test_large_images_take_the_exact_transform_small_ones_jump_flooding(monkeypatch):
    import gimdiff_cli.mesh.texture as texture

    m = np.zeros((40, 50), bool)
    m[5:9, 30:44] = True
    m[30, 3] = True
    exact = ndimage.distance_transform_edt(~m, return_distances=False, return_indices=True)
    monkeypatch.setattr(texture, "JUMP_FLOOD_MAX_PIXELS", m.size - 1)  # this image counts as large
    rows, cols = nearest_inside(m)
    assert (rows == exact[0]).all() and (cols == exact[1]).all() and rows.dtype == np.int64
    monkeypatch.setattr(texture, "JUMP_FLOOD_MAX_PIXELS", m.size)
    rows, cols = nearest_inside(m)
    yy, xx = np.mgrid[0:40, 0:50]
    assert np.allclose(np.hypot(rows - yy, cols - xx), np.hypot(exact[0] - yy, exact[1] - xx), atol=0.5)
