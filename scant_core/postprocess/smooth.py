"""Mesh smoothing on arrays (the Blender add-on reads and writes the vertices with bmesh)."""

from __future__ import annotations

import numpy as np


def taubin_smooth(vertices: np.ndarray, edges: np.ndarray, movable: np.ndarray, iterations: int = 10,
                  factor: float = 0.5, pass_band: float = 0.1) -> np.ndarray:
    """Taubin (lambda/mu) smoothing: the smoothed copy of ``vertices`` (N, 3).

    Each iteration moves the ``movable`` vertices (indices) by ``lambda =
    factor`` towards the mean of their edge neighbours (a shrinking step),
    then by ``mu = -factor / (1 - pass_band * factor)`` (an inflating one,
    slightly larger in magnitude), which removes noise without the
    shrinkage of plain Laplacian smoothing. ``edges`` (M, 2) are vertex
    index pairs; the other vertices (a boundary, an unselected part) stay
    where they are but still pull on their neighbours. The result keeps the
    vertices' float type (integers become float64).
    """
    co = np.array(vertices)  # a copy, in the vertices' own precision (float32 from Blender)
    if co.dtype.kind != "f":
        co = co.astype(float)
    ends = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    idx = np.asarray(movable, dtype=np.int64)
    i, j = np.r_[ends[:, 0], ends[:, 1]], np.r_[ends[:, 1], ends[:, 0]]
    deg = np.maximum(np.bincount(i, minlength=len(co)), 1)[:, None]
    lam, mu = factor, -factor / (1.0 - pass_band * factor)  # pass band k_PB = 0.1
    for _ in range(iterations):
        for w in (lam, mu):
            total = np.stack([np.bincount(i, co[j, k], len(co)) for k in range(3)], axis=1)
            co[idx] += w * (total[idx] / deg[idx] - co[idx])
    return co
