"""Runs: consecutive blocks of a flat array, ``counts[k]`` elements each (K runs, one after the other).

The batched scorer and style pool keep many keyframes', paths' or lanes' values this way; these are the few
index computations they all share.
"""

from __future__ import annotations

import numpy as np


def first_of_runs(counts: np.ndarray) -> np.ndarray:
    """(K,) where each run starts in the concatenation."""
    return np.cumsum(counts) - counts


def index_in_runs(counts: np.ndarray) -> np.ndarray:
    """(sum of counts,) each element's place in its run: 0, 1, ..., counts[0] - 1, 0, 1, ..."""
    return np.arange(int(np.sum(counts))) - np.repeat(first_of_runs(counts), counts)


def rows_of_runs(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(sum of counts,) the ranges ``starts[k] .. starts[k] + counts[k] - 1``, one after the other (the rows
    of a larger array that the runs gather)."""
    return np.repeat(starts - first_of_runs(counts), counts) + np.arange(int(np.sum(counts)))


def padded_runs(values: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The runs of ``counts`` (K,) consecutive ``values`` (flat) as the rows of a (K, max count) table, each
    padded with its last value; and the (K, max count) mask of the values (``table[mask]`` gives them back)."""
    width = int(counts.max()) if len(counts) else 0
    mask = np.arange(width) < counts[:, None]
    last = values[np.maximum(np.cumsum(counts) - 1, 0)] if len(values) else np.zeros(len(counts))
    table = np.repeat(last[:, None], width, axis=1)
    table[mask] = values
    return table, mask


def cumsum_of_runs(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Each run's own ``np.cumsum`` of ``counts`` (K,) consecutive ``values`` (flat), bit for bit: summed along
    a padded row each (a cumsum over the concatenation would carry the runs before into each run's sums)."""
    table, mask = padded_runs(values, counts)
    out: np.ndarray = np.cumsum(table, axis=1)[mask]
    return out


__all__ = ["cumsum_of_runs", "first_of_runs", "index_in_runs", "padded_runs", "rows_of_runs"]
