"""Filtering of raw PatchMatch depth maps: cost, geometric consistency, small regions.

Geometric consistency (forward-backward reprojection, as in COLMAP's and ACMM's filters): a
pixel's 3D point is projected into a source view, the source's depth there is back-projected
and projected again into the reference; the source agrees when the round trip lands within
``max_error_px`` of the pixel and the depths differ by less than ``max_rel_depth``. With a
single source (a stereo pair) this is the left-right check.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class DepthView:
    """A depth map with its camera: ``depth`` H x W (0 = none), K (COLMAP), 3x4 pose."""

    depth: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray


def _pixel_grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    H, W = shape
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    return u, v


def backproject(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """World points (H, W, 3) of every pixel's depth (COLMAP pixel centres)."""
    u, v = _pixel_grid(depth.shape)
    d = depth.astype(np.float64)
    x_cam = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], axis=-1)
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    return (x_cam - t) @ R  # R^T (x - t), row vectors


def _project(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray):
    x = points @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    z = x[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * x[..., 0] / z + K[0, 2]
        v = K[1, 1] * x[..., 1] / z + K[1, 2]
    return u, v, z


def consistent_views(
    ref: DepthView, sources: list[DepthView], max_error_px: float, max_rel_depth: float
) -> np.ndarray:
    """Per reference pixel, how many source depth maps agree with its depth (int array)."""
    H, W = ref.depth.shape
    valid = ref.depth > 0
    count = np.zeros((H, W), np.int32)
    if not valid.any():
        return count
    X = backproject(ref.depth, ref.K, ref.cam_from_world)[valid]
    u0, v0 = _pixel_grid((H, W))
    u0, v0, d0 = u0[valid], v0[valid], ref.depth[valid].astype(np.float64)
    for src in sources:
        Hs, Ws = src.depth.shape
        us, vs, zs = _project(X, src.K, src.cam_from_world)
        js = np.floor(us)
        is_ = np.floor(vs)
        inside = (zs > 0) & (js >= 0) & (js < Ws) & (is_ >= 0) & (is_ < Hs)
        js = np.where(inside, js, 0).astype(np.int64)
        is_ = np.where(inside, is_, 0).astype(np.int64)
        ds = src.depth[is_, js].astype(np.float64)
        inside &= ds > 0
        # The source's own point at that spot: its ray through (us, vs) at its depth.
        Ks, Ps = src.K, src.cam_from_world
        xs = np.stack([(us - Ks[0, 2]) / Ks[0, 0] * ds, (vs - Ks[1, 2]) / Ks[1, 1] * ds, ds], -1)
        Xs = (xs - Ps[:, 3]) @ Ps[:, :3]
        ub, vb, zb = _project(Xs, ref.K, ref.cam_from_world)
        with np.errstate(invalid="ignore"):
            err = np.hypot(ub - u0, vb - v0)
            rel = np.abs(zb - d0) / d0
            agree = inside & (err <= max_error_px) & (rel <= max_rel_depth)
        count[valid] += agree
    return count


def remove_small_regions(depth: np.ndarray, min_region_px: int, max_rel_step: float) -> np.ndarray:
    """Depth with the connected regions smaller than ``min_region_px`` removed; neighbours
    belong to one region when their depths differ by less than ``max_rel_step`` (relative)."""
    if min_region_px <= 1:
        return depth
    valid = depth > 0
    if not valid.any():
        return depth
    # Log depth on an int16 scale where one unit is a relative step of 1e-3.
    logd = np.log(np.where(valid, depth, 1.0).astype(np.float64))
    lo = logd[valid].min()
    scale = 1000.0
    q = np.clip(np.rint((logd - lo) * scale), 0, 32000).astype(np.int16)
    q[~valid] = -32768
    max_diff = max(1, int(round(np.log1p(max_rel_step) * scale)))
    cv2.filterSpeckles(q, -32768, int(min_region_px), max_diff)
    out = depth.copy()
    out[q == -32768] = 0
    return out


@dataclass(frozen=True)
class FilterSettings:
    max_cost: float
    min_consistent_views: int
    max_error_px: float
    max_rel_depth: float
    min_region_px: int
    region_max_rel_step: float
    fill_holes: bool = False


def fill_along_rows(depth: np.ndarray) -> np.ndarray:
    """Each pixel without depth takes the farther of the nearest depths to its left and right
    on its row. For a rectified stereo pair the rows are the epipolar lines and the pixels a
    left-right check rejects are mostly occluded, so they see the background: the farther
    neighbour (as in classic stereo post-processing)."""
    H, W = depth.shape
    valid = depth > 0
    cols = np.arange(W)[None, :]
    left = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)
    right = np.minimum.accumulate(np.where(valid, cols, W)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(H)[:, None]
    d_left = np.where(left >= 0, depth[rows, np.clip(left, 0, W - 1)], 0)
    d_right = np.where(right < W, depth[rows, np.clip(right, 0, W - 1)], 0)
    return np.where(valid, depth, np.maximum(d_left, d_right)).astype(depth.dtype)


def filter_depth(
    ref: DepthView,
    cost: np.ndarray,
    sources: list[DepthView],
    s: FilterSettings,
) -> tuple[np.ndarray, np.ndarray]:
    """The filtered depth (0 where rejected) and a confidence in [0, 1]: the fraction of
    sources that agree, times the mean NCC mapped to [0, 1] (``1 - cost / 2``). With
    ``fill_holes`` the rejected pixels are filled along rows (:func:`fill_along_rows`) and
    get confidence 0, so that fusion can leave them out."""
    depth = np.where(cost <= s.max_cost, ref.depth, 0).astype(np.float32)
    need = min(s.min_consistent_views, len(sources))
    if sources and need > 0:
        count = consistent_views(
            DepthView(depth, ref.K, ref.cam_from_world), sources, s.max_error_px, s.max_rel_depth
        )
        depth[count < need] = 0
        agree = count / len(sources)
    else:
        agree = np.ones(depth.shape)
    depth = remove_small_regions(depth, s.min_region_px, s.region_max_rel_step)
    confidence = np.where(depth > 0, agree * np.clip(1 - cost / 2, 0, 1), 0).astype(np.float32)
    if s.fill_holes:
        depth = fill_along_rows(depth)
    return depth, confidence
