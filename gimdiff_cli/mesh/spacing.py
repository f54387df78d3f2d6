"""Per-chart facts of a GIM's pixel grid that triangulation, its jump guard and smoothing share:
compact chart labels and the 3D spacing of 4-neighbour pixels. numpy only."""

from __future__ import annotations

import numpy as np


def compact_labels(labels: np.ndarray) -> tuple[np.ndarray, int]:
    """Map the ids >= 0 in `labels` onto int32 0..K-1 in increasing order (-1 stays -1)."""
    labels = labels.astype(np.int64, copy=False)
    valid = labels >= 0
    if not valid.any():
        return labels, 0
    top = int(labels.max())
    if top < 4 * labels.size:  # a lookup table is O(n); np.unique would sort
        present = np.zeros(top + 2, bool)
        present[labels[valid]] = True
        table = (np.cumsum(present) - 1).astype(np.int32)
        table[-1] = -1  # index -1 (invalid pixels) reads the last entry
        return table[labels], int(present.sum())
    ids, inv = np.unique(labels[valid], return_inverse=True)
    out = np.full(labels.shape, -1, np.int32)
    out[valid] = inv
    return out, len(ids)


def neighbour_distances(xyz: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 3D distance between every pair of 4-neighbour pixels of one chart: xyz (H, W, 3),
    labels (H, W) int (>= 0 inside a chart, -1 outside) -> (distances (N,) float32, label (N,))."""
    dist, lab = [], []
    for a, b, pa, pb in ((labels[:, 1:], labels[:, :-1], xyz[:, 1:], xyz[:, :-1]),
                         (labels[1:], labels[:-1], xyz[1:], xyz[:-1])):
        same = (a == b) & (a >= 0)
        dist.append(np.linalg.norm(pa[same] - pb[same], axis=-1))
        lab.append(a[same])
    return np.concatenate(dist).astype(np.float32), np.concatenate(lab)


def reference_spacing(xyz: np.ndarray, labels: np.ndarray, num_labels: int) -> np.ndarray:
    """(K,) float32 per compact label 0..K-1: the median 3D distance between 4-neighbour pixels of
    that chart, or of the whole object where that is larger (0 for a chart without neighbours)."""
    return _reference_spacing(*neighbour_distances(xyz, labels), num_labels)


def _reference_spacing(dist: np.ndarray, lab: np.ndarray, num_labels: int) -> np.ndarray:
    """reference_spacing from neighbour_distances' (distances (N,), label (N,))."""
    out = np.zeros(num_labels, np.float32)
    if not len(dist):
        return out
    order = np.lexsort((dist, lab))
    count = np.bincount(lab, minlength=num_labels)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    has = count > 0
    lo, hi = start + (count - 1) // 2, start + count // 2  # the two middle ranks (equal when odd)
    out[has] = 0.5 * (dist[order[lo[has]]] + dist[order[hi[has]]])
    return np.maximum(out, np.float32(np.median(dist)))
