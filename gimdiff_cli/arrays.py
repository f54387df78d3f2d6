"""Small whole-array helpers that several modules need (numpy only)."""

from __future__ import annotations

import numpy as np


def group_offsets(count: np.ndarray) -> np.ndarray:
    """count: (N,) non-negative ints -> (sum(count),) int64: 0, 1, .., count[0] - 1, 0, 1, ..,
    count[1] - 1, ...: each element's place within its group when groups of these sizes are laid
    end to end."""
    count = np.asarray(count, dtype=np.int64)
    return np.arange(int(count.sum()), dtype=np.int64) - np.repeat(np.cumsum(count) - count, count)


def concatenated_ranges(first: np.ndarray, count: np.ndarray) -> np.ndarray:
    """first, count: (N,) ints -> (sum(count),) int64, the ranges first[i] .. first[i] + count[i] - 1
    laid end to end (np.arange for each, without the Python loop)."""
    return np.repeat(np.asarray(first, dtype=np.int64), np.asarray(count, dtype=np.int64)) + group_offsets(count)
