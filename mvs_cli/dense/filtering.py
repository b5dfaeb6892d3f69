"""Filtering of raw PatchMatch depth maps: cost, geometric consistency, small regions.

Geometric consistency (forward-backward reprojection, as in COLMAP's and ACMM's filters): a
pixel's 3D point is projected into a source view, the source's depth there is back-projected
and projected again into the reference; the source agrees when the round trip lands within
``max_error_px`` of the pixel and the depths differ by less than ``max_rel_depth``, or, where
the source cannot measure depth that finely, by less than the depth change that moves the
point ``max_error_px`` in the source (narrow baselines: a source 1 deg away at 700 px focal
cannot tell depths 1 % apart). With a single source (a stereo pair) this is the left-right
check.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from mvs_cli.depthmap import DepthMap, backproject


def _pixel_grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    H, W = shape
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    return u, v


def _project(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray):
    x = points @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    z = x[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * x[..., 0] / z + K[0, 2]
        v = K[1, 1] * x[..., 1] / z + K[1, 2]
    return u, v, z


def consistent_views(
    ref: DepthMap, sources: list[DepthMap], max_error_px: float, max_rel_depth: float
) -> np.ndarray:
    """Per reference pixel, how many source depth maps agree with its depth (int array)."""
    H, W = ref.depth.shape
    valid = ref.depth > 0
    count = np.zeros((H, W), np.int32)
    if not valid.any():
        return count
    u0, v0 = _pixel_grid((H, W))
    X = backproject(ref.K, ref.cam_from_world, u0, v0, ref.depth.astype(np.float64))[valid]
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
        Xs = backproject(src.K, src.cam_from_world, us, vs, ds)
        ub, vb, zb = _project(Xs, ref.K, ref.cam_from_world)
        # what the source can resolve: the relative depth change that moves the point
        # max_error_px in it
        step = 1e-3
        Xf = backproject(ref.K, ref.cam_from_world, u0, v0, d0 * (1 + step))
        uf, vf, _ = _project(Xf, src.K, src.cam_from_world)
        with np.errstate(invalid="ignore", divide="ignore"):
            px_per_rel = np.hypot(uf - us, vf - vs) / step
            resolvable = np.where(px_per_rel > 0, max_error_px / px_per_rel, np.inf)
            err = np.hypot(ub - u0, vb - v0)
            rel = np.abs(zb - d0) / d0
            agree = inside & (err <= max_error_px) & (rel <= np.maximum(max_rel_depth, resolvable))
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
    """How raw maps are filtered; :class:`mvs_cli.config.DepthConfig` documents each (the two
    geometric tolerances are its ``geom_max_error_px`` and ``geom_max_rel_depth``)."""

    max_cost: float = 0.8
    min_consistent_views: int = 2
    max_error_px: float = 1.0
    max_rel_depth: float = 0.01
    min_region_px: int = 50
    region_max_rel_step: float = 0.02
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
    ref: DepthMap,
    cost: np.ndarray,
    sources: list[DepthMap],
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
            replace(ref, depth=depth), sources, s.max_error_px, s.max_rel_depth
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
