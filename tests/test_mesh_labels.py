"""Whole-array helpers of the generation path: component labels (mesh/labels.py), fixed-radius
neighbour pairs (mesh/neighbours.py) and ranges (arrays.py), against scipy and brute force."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from gimdiff_cli.arrays import concatenated_ranges, group_offsets
from gimdiff_cli.mesh.labels import label_components
from gimdiff_cli.mesh.neighbours import pairs_within


def test_ranges():
    assert group_offsets(np.array([2, 0, 3])).tolist() == [0, 1, 0, 1, 2]
    assert concatenated_ranges(np.array([5, 9, 0]), np.array([2, 0, 3])).tolist() == [5, 6, 0, 1, 2]
    assert concatenated_ranges(np.zeros(0, int), np.zeros(0, int)).tolist() == []


def test_labels_match_scipy_on_random_masks_ids_in_raster_order():
    rng = np.random.default_rng(0)
    for _ in range(200):
        h, w = rng.integers(1, 70, 2)
        mask = rng.random((h, w)) < rng.uniform(0.2, 0.8)
        assert (label_components(mask) == ndimage.label(mask)[0] - 1).all()


def test_labels_of_a_serpentine_diagonals_and_edge_cases():
    snake = np.zeros((41, 40), bool)
    snake[::2] = True
    snake[1::4, -1] = True
    snake[3::4, 0] = True  # one path folding back and forth through all 21 rows
    assert (label_components(snake) == 0)[snake].all()
    assert label_components(np.eye(4, dtype=bool)).tolist() == [[0, -1, -1, -1], [-1, 1, -1, -1],
                                                                [-1, -1, 2, -1], [-1, -1, -1, 3]]  # 4-connected only
    assert (label_components(np.zeros((3, 5), bool)) == -1).all()
    assert (label_components(np.ones((3, 5), bool)) == 0).all()


def test_pairs_within_are_all_pairs_within_the_radius_sorted():
    rng = np.random.default_rng(1)
    for _ in range(60):
        q, p = rng.random((rng.integers(0, 50), 3)), rng.random((rng.integers(0, 50), 3)) * rng.uniform(0.1, 3)
        r = rng.uniform(0, 0.5)
        a, b, d = pairs_within(q, p, r)
        dist = np.linalg.norm(q[:, None] - p[None], axis=-1).reshape(len(q), len(p))
        assert set(zip(a.tolist(), b.tolist())) == set(zip(*(x.tolist() for x in np.nonzero(dist <= r))))
        assert np.allclose(d, dist[a, b])
        assert (np.diff(a) >= 0).all() and all((np.diff(d[a == k]) >= 0).all() for k in np.unique(a))


def test_pairs_within_a_tiny_radius_far_from_the_origin():
    # Cells are at least a 2^-20 share of the extent: keys cannot overflow, pairs are still found.
    p = np.array([[1e6, 0.0, 0.0], [1e6 + 1e-9, 0.0, 0.0], [-1e6, 5.0, 0.0]])
    a, b, _ = pairs_within(p, p, 1e-8)
    assert sorted(zip(a.tolist(), b.tolist())) == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 2)]
