"""Fixed-radius neighbour pairs of 3D points, in numpy alone.

Stitching (mesh/stitch.py) looks for border vertices and edge samples within a small radius of
each other on every generation; a k-d tree would do, but the generation path imports no scipy
(mesh/labels.py says why). A uniform grid of cells
at least `radius` wide does it in whole-array operations: a point's neighbours within `radius`
lie in its own cell or one of the 26 around it, found by binary search in the points sorted by
cell. The work grows with the number of candidate pairs, which stays small when `radius` is about
the spacing of the points (stitching's case).
"""

from __future__ import annotations

import numpy as np

from gimdiff_cli.arrays import concatenated_ranges

# Cells at least this share of the points' extent wide, so that the three cell indices of a
# point fit one int64 key (2^21 cells a side at most) whatever the radius.
_MIN_CELL_SHARE = 2.0 ** -20
_OFFSETS = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), -1).reshape(-1, 3)


def pairs_within(query: np.ndarray, points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """query (Q, 3), points (P, 3), radius (same units) -> (q, p, distance), (N,) int64, int64 and
    float64: every pair with |query[q] - points[p]| <= radius, sorted by q, then distance, then p."""
    qs = np.asarray(query, dtype=np.float64).reshape(-1, 3)
    ps = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    empty = np.zeros(0, np.int64)
    if not len(qs) or not len(ps) or not radius >= 0:
        return empty, empty, np.zeros(0)
    lo = np.minimum(qs.min(axis=0), ps.min(axis=0))
    extent = float((np.maximum(qs.max(axis=0), ps.max(axis=0)) - lo).max())
    cell = max(float(radius), extent * _MIN_CELL_SHARE, np.finfo(np.float64).tiny)
    cq = np.floor((qs - lo) / cell).astype(np.int64) + 1  # +1: a neighbour cell index is never negative
    cp = np.floor((ps - lo) / cell).astype(np.int64) + 1
    dims = np.maximum(cq.max(axis=0), cp.max(axis=0)) + 2

    def key(c: np.ndarray) -> np.ndarray:
        return (c[..., 0] * dims[1] + c[..., 1]) * dims[2] + c[..., 2]

    order = np.argsort(key(cp), kind="stable")
    sorted_keys = key(cp)[order]
    wanted = key(cq[:, None, :] + _OFFSETS[None]).reshape(-1)  # (Q * 27,) the cells around each query
    first = np.searchsorted(sorted_keys, wanted, side="left")
    count = np.searchsorted(sorted_keys, wanted, side="right") - first
    q = np.repeat(np.repeat(np.arange(len(qs)), len(_OFFSETS)), count)
    p = order[concatenated_ranges(first, count)]
    d = np.linalg.norm(qs[q] - ps[p], axis=1)
    near = d <= radius
    q, p, d = q[near], p[near], d[near]
    by = np.lexsort((p, d, q))
    return q[by], p[by], d[by]
