"""4-connected component labels of a boolean image, in numpy alone.

Generation labels every decoded mask (charts are its components), so this runs on the path from
prompt to mesh; scipy.ndimage.label gives the same labels, but the path imports nothing of scipy
now (ndimage, spatial and sparse together took about 0.65 s of a 3.5 s `gimdiff generate` on the
development machine; docs/benchmarks.md). The image is cut into
row runs (maximal horizontal spans of True), runs of neighbouring rows that share a column are
joined, and the run graph's components are found by hooking roots onto smaller roots and pointer
jumping (Shiloach-Vishkin style), all as whole-array operations: the work grows with the number of
runs, not of pixels, and the loop with the logarithm of a component's length in runs.
"""

from __future__ import annotations

import numpy as np

from gimdiff_cli.arrays import concatenated_ranges


def row_runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """mask: (H, W) bool -> (row, start, stop) int64 (R,) of its row runs in raster order; a run
    covers columns start..stop-1."""
    m = np.asarray(mask, dtype=bool)
    padded = np.zeros((m.shape[0], m.shape[1] + 2), np.int8)
    padded[:, 1:-1] = m
    step = np.diff(padded, axis=1)  # +1 where a run starts, -1 one past where it ends
    row, start = np.nonzero(step == 1)
    _, stop = np.nonzero(step == -1)  # raster order pairs each stop with its start
    return row.astype(np.int64), start.astype(np.int64), stop.astype(np.int64)


def touching_runs(row: np.ndarray, start: np.ndarray, stop: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Runs (as `row_runs` gives them, image `width` columns) -> (a, b) int64 index pairs of runs
    in rows r and r + 1 that share at least one column (4-connected)."""
    stride = width + 2  # larger than any column: row * stride + column sorts in raster order
    start_key, stop_key = row * stride + start, row * stride + stop
    below = (row + 1) * stride
    # The runs of the next row are sorted and disjoint, so those overlapping run a are the index
    # range from the first that ends after a starts to the last that starts before a ends.
    lo = np.searchsorted(stop_key, below + start, side="right")
    hi = np.searchsorted(start_key, below + stop, side="left")
    count = np.maximum(hi - lo, 0)
    a = np.repeat(np.arange(len(row)), count)
    return a, concatenated_ranges(lo, count)


def component_roots(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Graph of n nodes and edges (a, b) -> (n,) int64, each node's component as its smallest node."""
    root = np.arange(n)
    while True:
        ra, rb = root[a], root[b]
        differ = ra != rb
        if not differ.any():
            return root
        # Roots hook onto the smaller root they touch (always downward, so no cycles) ...
        np.minimum.at(root, np.maximum(ra, rb)[differ], np.minimum(ra, rb)[differ])
        while True:  # ... then every node jumps to its root
            jumped = root[root]
            if np.array_equal(jumped, root):
                break
            root = jumped


def label_components(mask: np.ndarray) -> np.ndarray:
    """mask: (H, W) bool -> (H, W) int32 ids of its 4-connected components, numbered 0.. in the
    raster order of their first pixels (as scipy.ndimage.label, minus one); -1 outside."""
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"mask has shape {m.shape}, want (H, W)")
    out = np.full(m.shape, -1, np.int32)
    row, start, stop = row_runs(m)
    if not len(row):
        return out
    # A component's smallest run is its first in raster order, so ranking the roots numbers the
    # components by their first pixels.
    _, ids = np.unique(component_roots(len(row), *touching_runs(row, start, stop, m.shape[1])), return_inverse=True)
    length = stop - start
    out.reshape(-1)[concatenated_ranges(row * m.shape[1] + start, length)] = np.repeat(ids.astype(np.int32), length)
    return out
