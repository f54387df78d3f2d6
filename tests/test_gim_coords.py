import numpy as np
import pytest

from gimdiff_cli.gim.coords import (
    UNIT_BOX_MAX_RADIUS,
    cartesian_to_cylindrical,
    cylindrical_to_cartesian,
    from_model_space,
    model_channels,
    normalize_to_unit_box,
    to_model_space,
)


def unit_box_points(n=20000, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.5, 0.5, (n, 3)).astype(np.float32)
    # Points on the axis, on both sides of the +-pi seam, and at the box corners.
    special = np.array([
        [0, 0, 0], [0, 0.5, 0], [0, -0.5, 0], [-0.0, 0.1, -0.0],
        [-0.3, 0.2, 1e-9], [-0.3, 0.2, -1e-9], [-0.3, 0.2, 0.0], [-0.3, 0.2, -0.0],
        [-0.5, -0.5, 1e-7], [-0.5, -0.5, -1e-7], [0.5, 0.5, 0.5], [-0.5, 0.5, -0.5],
    ], np.float32)
    return np.concatenate([p, special])


def test_cylindrical_round_trip_is_exact_to_float32():
    p = unit_box_points()
    back = cylindrical_to_cartesian(cartesian_to_cylindrical(p))
    # Exact up to the rounding of the float32 results (a couple of ulps of 0.5).
    np.testing.assert_allclose(back, p, rtol=0, atol=2e-7)


def test_cylindrical_conventions():
    cyl = cartesian_to_cylindrical(np.array([[1, 2, 0], [0, 3, 1], [-1, 0, 1e-12], [-1, 0, -1e-12], [0, 5, 0]], np.float32))
    np.testing.assert_allclose(cyl[:, 0], [1, 1, 1, 1, 0], atol=1e-7)
    np.testing.assert_allclose(cyl[:, 1], [0, np.pi / 2, np.pi, -np.pi, 0], atol=1e-6)
    np.testing.assert_allclose(cyl[:, 2], [2, 3, 0, 0, 5])
    # Either side of the seam lands on the same point.
    a, b = cylindrical_to_cartesian(np.array([[1, np.pi, 0], [1, -np.pi, 0]]))
    np.testing.assert_allclose(a, b, atol=1e-7)
    # Points on the axis map back exactly, whatever the azimuth.
    axis = cylindrical_to_cartesian(np.array([[0, 2.5, 0.25], [0, -3.0, -0.25]]))
    assert np.array_equal(axis, np.array([[0, 0.25, 0], [0, -0.25, 0]], np.float32))


@pytest.mark.parametrize("azimuth", ["cossin", "angle"])
def test_model_space_round_trip_and_range(azimuth):
    p = unit_box_points().reshape(-1, 4, 3)
    mask = np.ones(p.shape[:2], bool)
    mask[::7, 1] = False
    m = to_model_space(p, mask, azimuth)
    assert m.shape == p.shape[:2] + (len(model_channels(azimuth)),) and m.dtype == np.float32
    assert m.min() >= -1 and m.max() <= 1
    assert np.all(m[~mask] == 0), "background sits at the middle value"
    back = from_model_space(m, azimuth)
    np.testing.assert_allclose(back[mask], p[mask], rtol=0, atol=3e-7)


def test_model_space_channels_mean_what_the_docs_say():
    p = np.array([[[0.0, 0.5, 0.0], [UNIT_BOX_MAX_RADIUS, -0.5, 0.0], [0.0, 0.0, -0.5]]], np.float32)
    m = to_model_space(p, np.ones((1, 3), bool), "cossin")
    np.testing.assert_allclose(m[0, 0], [-1, 1, 0, 1], atol=1e-6)   # axis: radius -1, height +1
    np.testing.assert_allclose(m[0, 1], [1, 1, 0, -1], atol=1e-6)   # rim at azimuth 0, bottom
    np.testing.assert_allclose(m[0, 2, 1:3], [0, -1], atol=1e-6)    # azimuth -pi/2
    a = to_model_space(np.array([[[-0.4, 0, 1e-6], [-0.4, 0, -1e-6]]], np.float32), np.ones((1, 2), bool), "angle")
    assert a[0, 0, 1] > 0.99 and a[0, 1, 1] < -0.99, "the raw angle jumps at the seam"
    c = to_model_space(np.array([[[-0.4, 0, 1e-6], [-0.4, 0, -1e-6]]], np.float32), np.ones((1, 2), bool), "cossin")
    assert np.abs(c[0, 0] - c[0, 1]).max() < 1e-5, "cos/sin has no jump at the seam"


def test_from_model_space_accepts_unnormalised_direction():
    m = np.array([[0.0, 3.0, 3.0, 0.0]])
    p = from_model_space(m, "cossin")
    r = (0 + 1) * UNIT_BOX_MAX_RADIUS / 2
    np.testing.assert_allclose(p[0], [r / np.sqrt(2), 0, r / np.sqrt(2)], atol=1e-6)


def test_bad_encoding_and_channel_count():
    with pytest.raises(ValueError, match="azimuth encoding"):
        to_model_space(np.zeros((1, 1, 3)), np.ones((1, 1), bool), "polar")
    with pytest.raises(ValueError, match="channels"):
        from_model_space(np.zeros((2, 3)), "cossin")


def test_normalize_to_unit_box():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(500, 3)) * [3, 1, 2] + [10, -4, 7]
    n, centre, scale = normalize_to_unit_box(p)
    ext = n.max(0) - n.min(0)
    assert abs(ext.max() - 1) < 1e-6
    np.testing.assert_allclose((n.max(0) + n.min(0)) / 2, 0, atol=1e-6)
    np.testing.assert_allclose(n, (p - centre) * scale, atol=1e-6)
    _, _, s = normalize_to_unit_box(np.ones((4, 3)))
    assert s == 1.0
