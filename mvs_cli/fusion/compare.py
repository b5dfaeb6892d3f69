"""Distances between two point clouds (our fused surface against COLMAP's fused points)."""

from __future__ import annotations

import numpy as np


def cloud_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of every point of ``a`` (N, 3) to its nearest point of ``b`` (M, 3)."""
    from scipy.spatial import cKDTree

    if len(a) == 0 or len(b) == 0:
        return np.full(len(a), np.inf)
    return cKDTree(b).query(a, workers=-1)[0]


def distance_stats(d: np.ndarray, label: str, voxel: float) -> dict[str, float]:
    """Median, mean, 90th percentile, and the median in voxels, keyed ``<label>_...``; empty
    when there is no finite distance."""
    if len(d) == 0 or not np.isfinite(d).any():
        return {}
    return {
        f"{label}_median": round(float(np.median(d)), 6),
        f"{label}_mean": round(float(np.mean(d)), 6),
        f"{label}_p90": round(float(np.percentile(d, 90)), 6),
        f"{label}_median_voxels": round(float(np.median(d)) / voxel, 3),
    }
