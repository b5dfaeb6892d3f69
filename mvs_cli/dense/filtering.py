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

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numba as nb
import numpy as np

from mvs_cli.io.depthmap import DepthMap

# (rows, cols, depths, normals) -> matching costs of those planes at those pixels
CostFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def _intrinsics(K: np.ndarray) -> np.ndarray:
    """(fx, fy, cx, cy) of a COLMAP pinhole matrix (pixel centres at +0.5)."""
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.float64)


def _relative(ref: DepthMap, other: DepthMap) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) taking ``ref``'s camera frame to ``other``'s."""
    R_r, t_r = ref.cam_from_world[:, :3], ref.cam_from_world[:, 3]
    R_o, t_o = other.cam_from_world[:, :3], other.cam_from_world[:, 3]
    R = R_o @ R_r.T
    return R, t_o - R @ t_r


@nb.njit(parallel=True, cache=True, error_model="numpy")
def _count_agreeing(depth, cam, src_depth, src_hw, src_cam, R, t, max_error_px, max_rel_depth,
                    count):  # fmt: skip
    H, W = depth.shape
    step = 1e-3
    for i in nb.prange(H):
        for j in range(W):
            d0 = depth[i, j]
            if d0 <= 0:
                continue
            u0, v0 = j + 0.5, i + 0.5
            rx, ry = (u0 - cam[2]) / cam[0], (v0 - cam[3]) / cam[1]
            for s in range(src_depth.shape[0]):
                fx, fy, cx, cy = src_cam[s, 0], src_cam[s, 1], src_cam[s, 2], src_cam[s, 3]
                # the point in the source, and its depth there one step further along the ray
                px, py, pz = rx * d0, ry * d0, d0
                xs = R[s, 0, 0] * px + R[s, 0, 1] * py + R[s, 0, 2] * pz + t[s, 0]
                ys = R[s, 1, 0] * px + R[s, 1, 1] * py + R[s, 1, 2] * pz + t[s, 1]
                zs = R[s, 2, 0] * px + R[s, 2, 1] * py + R[s, 2, 2] * pz + t[s, 2]
                if zs <= 0:
                    continue
                us, vs = fx * xs / zs + cx, fy * ys / zs + cy
                js, is_ = math.floor(us), math.floor(vs)
                if js < 0 or js >= src_hw[s, 1] or is_ < 0 or is_ >= src_hw[s, 0]:
                    continue
                ds = src_depth[s, is_, js]
                if ds <= 0:
                    continue
                # the source's own point on its ray through (us, vs), back in the reference
                qx, qy, qz = (
                    (us - cx) / fx * ds - t[s, 0],
                    (vs - cy) / fy * ds - t[s, 1],
                    ds - t[s, 2],
                )
                bx = R[s, 0, 0] * qx + R[s, 1, 0] * qy + R[s, 2, 0] * qz
                by = R[s, 0, 1] * qx + R[s, 1, 1] * qy + R[s, 2, 1] * qz
                bz = R[s, 0, 2] * qx + R[s, 1, 2] * qy + R[s, 2, 2] * qz
                if bz <= 0:
                    continue
                ub, vb = cam[0] * bx / bz + cam[2], cam[1] * by / bz + cam[3]
                err = math.hypot(ub - u0, vb - v0)
                if err > max_error_px:
                    continue
                # what the source can resolve: the relative depth change that moves the point
                # max_error_px in it
                fxs = xs + step * (xs - t[s, 0])
                fys = ys + step * (ys - t[s, 1])
                fzs = zs + step * (zs - t[s, 2])
                moved = math.hypot(fx * fxs / fzs + cx - us, fy * fys / fzs + cy - vs) / step
                tol = max_rel_depth
                if moved > 0:
                    tol = max(tol, max_error_px / moved)
                if abs(bz - d0) <= tol * d0:
                    count[i, j] += 1


def _stack(maps: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Depth maps of any sizes in one zero-padded (S, H, W) float32 array, and their (H, W)."""
    hw = np.array([m.shape[:2] for m in maps], np.int64).reshape(-1, 2)
    out = np.zeros((len(maps), int(hw[:, 0].max()), int(hw[:, 1].max())), np.float32)
    for k, m in enumerate(maps):
        out[k, : m.shape[0], : m.shape[1]] = m
    return out, hw


def consistent_views(
    ref: DepthMap, sources: list[DepthMap], max_error_px: float, max_rel_depth: float
) -> np.ndarray:
    """Per reference pixel, how many source depth maps agree with its depth (int array)."""
    count = np.zeros(ref.depth.shape, np.int32)
    if not sources or not (ref.depth > 0).any():
        return count
    stack, hw = _stack([s.depth for s in sources])
    poses = [_relative(ref, s) for s in sources]
    _count_agreeing(
        np.ascontiguousarray(ref.depth, dtype=np.float32),
        _intrinsics(ref.K),
        stack,
        hw,
        np.array([_intrinsics(s.K) for s in sources]),
        np.array([R for R, _ in poses]),
        np.array([t for _, t in poses]),
        float(max_error_px),
        float(max_rel_depth),
        count,
    )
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


# the window radius of the weighted median over filled pixels (two views: `mvs stereo` and the
# depth stage with fill_holes); chosen on Middlebury's fold A, see mvs_cli.rig.twoview
MEDIAN_RADIUS_PX = 10
# then the window radius of the weighted median over every pixel, measured ones too (the same
# two views, :func:`two_view_median`); chosen on Middlebury's fold A, see mvs_cli.rig.twoview
SMOOTH_RADIUS_PX = 7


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
    fill_from_views: bool = True
    fill_gap_px: int = 15
    fill_gap_max_rel_step: float = 0.025
    fill_gap_step_clearance_px: float = 8.0


def depth_steps(depth: np.ndarray, max_rel_step: float) -> np.ndarray:
    """The pixels (bool) on either side of a depth step: a pair of 4-neighbours, both with a
    depth, whose log depths differ by more than ``max_rel_step``."""
    valid = depth > 0
    logd = np.log(np.where(valid, depth, 1.0))
    steps = np.zeros(depth.shape, bool)
    for a, b, sa, sb in (
        (logd[:, :-1], logd[:, 1:], np.s_[:, :-1], np.s_[:, 1:]),
        (logd[:-1], logd[1:], np.s_[:-1], np.s_[1:]),
    ):
        step = valid[sa] & valid[sb] & (np.abs(b - a) > max_rel_step)
        steps[sa] |= step
        steps[sb] |= step
    return steps


def fill_gaps(
    depth: np.ndarray,
    normal: np.ndarray,
    confidence: np.ndarray,
    max_gap_px: int,
    max_rel_step: float,
    step_clearance_px: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Short runs of missing depth closed where both ends lie on one surface: along each row,
    then along each column of the result, a run of at most ``max_gap_px`` pixels whose two
    neighbours' depths differ by at most ``max_rel_step`` (relative to the nearer) takes the
    inverse depth interpolated linearly between them (a plane's inverse depth is affine in
    the pixel coordinates), the normal interpolated likewise and renormalised, and the lower
    of the two confidences. A run that touches the border, or whose ends are a depth step (an
    occluding edge), stays empty.

    With ``step_clearance_px`` > 0, the closed pixels within that distance (OpenCV's 3 x 3
    chamfer approximation of the Euclidean distance) of a depth step of the input
    (:func:`depth_steps` with ``max_rel_step``) are emptied again: next to an occluding edge
    the measured depths are least reliable (the foreground spills over the background) and a
    gap there often spans the two surfaces at the ends of two different runs; on ``yard`` the
    closed pixels within 8 px of a step were 79 % within 1 % of the truth, the others 97 %.
    Returns new arrays."""
    depth = depth.astype(np.float32, copy=True)
    normal = normal.astype(np.float32, copy=True)
    confidence = confidence.astype(np.float32, copy=True)
    if max_gap_px <= 0:
        return depth, normal, confidence
    measured = depth > 0
    near_step = None
    if step_clearance_px > 0:
        steps = depth_steps(depth, max_rel_step)
        if steps.any():
            dist = cv2.distanceTransform((~steps).astype(np.uint8), cv2.DIST_L2, 3)
            near_step = dist <= step_clearance_px
    for axis in (1, 0):
        d = depth if axis == 1 else depth.T
        n = normal if axis == 1 else normal.transpose(1, 0, 2)
        c = confidence if axis == 1 else confidence.T
        rows, length = d.shape
        valid = d > 0
        idx = np.broadcast_to(np.arange(length), d.shape)
        left = np.maximum.accumulate(np.where(valid, idx, -1), axis=1)
        right = np.minimum.accumulate(np.where(valid, idx, length)[:, ::-1], axis=1)[:, ::-1]
        gap = right - left - 1
        ys, xs = np.nonzero(~valid & (left >= 0) & (right < length) & (gap <= max_gap_px))
        if len(ys) == 0:
            continue
        lo, hi = left[ys, xs], right[ys, xs]
        d0, d1 = d[ys, lo], d[ys, hi]
        ok = np.abs(d1 - d0) <= max_rel_step * np.minimum(d0, d1)
        ys, xs, lo, hi, d0, d1 = ys[ok], xs[ok], lo[ok], hi[ok], d0[ok], d1[ok]
        t = ((xs - lo) / (hi - lo)).astype(np.float32)
        inv = (1 - t) / d0 + t / d1
        d[ys, xs] = 1.0 / inv
        m = (1 - t)[:, None] * n[ys, lo] + t[:, None] * n[ys, hi]
        norm = np.linalg.norm(m, axis=1, keepdims=True)
        n[ys, xs] = np.where(norm > 1e-6, m / np.maximum(norm, 1e-6), 0)
        c[ys, xs] = np.minimum(c[ys, lo], c[ys, hi])
    if near_step is not None:
        undo = near_step & ~measured
        depth[undo] = 0
        normal[undo] = 0
        confidence[undo] = 0
    return depth, normal, confidence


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


@nb.njit(parallel=True, cache=True, error_model="numpy")
def _weighted_median_at(values, valid, img, ys, xs, radius, sigma_color, sigma_spatial,
                        out):  # fmt: skip
    H, W = values.shape
    side = 2 * radius + 1
    for k in nb.prange(len(ys)):
        y, x = ys[k], xs[k]
        vals = np.empty(side * side)
        wts = np.empty(side * side)
        n = 0
        total = 0.0
        for dy in range(-radius, radius + 1):
            qy = y + dy
            if qy < 0 or qy >= H:
                continue
            for dx in range(-radius, radius + 1):
                qx = x + dx
                if qx < 0 or qx >= W or not valid[qy, qx]:
                    continue
                c = 0.0
                for ch in range(img.shape[2]):
                    c += abs(img[qy, qx, ch] - img[y, x, ch])
                w = math.exp(-c / sigma_color - math.sqrt(dy * dy + dx * dx) / sigma_spatial)
                vals[n] = values[qy, qx]
                wts[n] = w
                total += w
                n += 1
        if n == 0:
            continue
        order = np.argsort(vals[:n])
        acc = 0.0
        for i in range(n):
            acc += wts[order[i]]
            if acc >= 0.5 * total:
                out[k] = vals[order[i]]
                break


def weighted_median_fill(
    values: np.ndarray,
    measured: np.ndarray,
    rgb: np.ndarray,
    radius_px: int,
    sigma_color: float,
    sigma_spatial_px: float,
) -> np.ndarray:
    """The filled pixels of ``values`` (finite, not ``measured``) replaced by the weighted
    median of the values in their ``(2 radius_px + 1)^2`` window, weighted by
    ``exp(-|colour difference|_1 / sigma_color - distance / sigma_spatial_px)`` (colours in
    [0, 1]; pixels without a value weigh nothing): the weighted median filter of PatchMatch
    Stereo's post-processing (Bleyer et al. 2011), which gives the streaks that filling along
    rows leaves the shape of the surface around them."""
    valid = np.isfinite(values)
    ys, xs = np.nonzero(valid & ~measured)
    out = values.copy()
    if len(ys) == 0:
        return out
    img = np.ascontiguousarray(rgb, dtype=np.float32) / 255.0
    med = out[ys, xs].astype(np.float64)
    _weighted_median_at(
        np.ascontiguousarray(values, dtype=np.float64),
        valid,
        img,
        ys.astype(np.int64),
        xs.astype(np.int64),
        int(radius_px),
        float(sigma_color),
        float(sigma_spatial_px),
        med,
    )
    out[ys, xs] = med
    return out


def two_view_median(
    values: np.ndarray,
    measured: np.ndarray,
    rgb: np.ndarray,
    sigma_color: float,
    sigma_spatial_px: float,
) -> np.ndarray:
    """The two-view post-processing of ``values`` (disparity or inverse depth, NaN where
    unknown): the filled pixels (finite, not ``measured``) given the weighted median of their
    ``MEDIAN_RADIUS_PX`` window (:func:`weighted_median_fill`), then every finite pixel, the
    measured ones too, the weighted median of its ``SMOOTH_RADIUS_PX`` window of that result,
    with the same weights: a measured pixel that disagrees with the like-coloured pixels
    around it (a mismatch the left-right check let through, the edge of a streak) takes
    theirs. Unknown pixels stay unknown."""
    out = weighted_median_fill(
        values, measured, rgb, MEDIAN_RADIUS_PX, sigma_color, sigma_spatial_px
    )
    return weighted_median_fill(
        out, np.zeros(values.shape, bool), rgb, SMOOTH_RADIUS_PX, sigma_color, sigma_spatial_px
    )


def filter_depth(
    ref: DepthMap,
    cost: np.ndarray,
    sources: list[DepthMap],
    s: FilterSettings,
    cost_at: CostFn | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The filtered depth (0 where rejected), a confidence in [0, 1] and the normals (0 where
    rejected).

    ``ref``: the raw map (depth, normal); ``sources``: the raw maps of the views to check it
    against (their cost-rejected pixels set to 0). The confidence is the fraction of those
    that agree, times the NCC mapped to [0, 1] (``1 - cost / 2``).

    With ``fill_from_views`` and ``cost_at`` (the matching cost of given planes at given
    pixels, :func:`mvs_cli.dense.patchmatch.plane_costs`), a rejected pixel takes the nearest
    surface that ``min_consistent_views`` of the other views' maps agree on there
    (:func:`warp_views`, :func:`consensus_depth`), when the reference image matches that
    plane (cost <= ``max_cost``) and it passes the same geometric check: where PatchMatch in
    this view settled on the wrong plane (an occluder's, next to its edge) or only one of its
    sources sees the surface, the views that see it well still give it.

    Then short gaps between two ends on one surface are closed (:func:`fill_gaps`,
    ``fill_gap_px``, ``fill_gap_max_rel_step``; OpenMVS's depth-map gap interpolation does the
    same, with 7 px and 2.5 %), except within ``fill_gap_step_clearance_px`` of a depth step.
    The closed pixels are not checked against the other views: on ``yard`` (the multi-view
    tuning scene) checking them kept 0.951 of the pixels within 1 % at 0.9926 accurate; the
    step clearance keeps 0.958 at 0.9929 (0.962 at 0.9919 without it, 0.9385 at 0.9934 with
    no gap filling).

    With ``fill_holes`` the rejected pixels are filled along rows (:func:`fill_along_rows`) and
    get confidence 0, so that fusion can leave them out.
    """
    depth = np.where(cost <= s.max_cost, ref.depth, 0).astype(np.float32)
    normal = (
        np.zeros(depth.shape + (3,), np.float32)
        if ref.normal is None
        else ref.normal.astype(np.float32, copy=True)
    )
    cost = cost.astype(np.float32, copy=True)
    need = min(s.min_consistent_views, len(sources))
    if sources and need > 0:
        count = consistent_views(
            replace(ref, depth=depth), sources, s.max_error_px, s.max_rel_depth
        )
        depth[count < need] = 0
        if s.fill_from_views and cost_at is not None and need >= 2:
            _fill_from_views(ref, depth, normal, cost, count, sources, need, s, cost_at)
        agree = count / len(sources)
    else:
        agree = np.ones(depth.shape)
    depth = remove_small_regions(depth, s.min_region_px, s.region_max_rel_step)
    confidence = np.where(depth > 0, agree * np.clip(1 - cost / 2, 0, 1), 0).astype(np.float32)
    normal[depth <= 0] = 0
    depth, normal, confidence = fill_gaps(
        depth,
        normal,
        confidence,
        s.fill_gap_px,
        s.fill_gap_max_rel_step,
        s.fill_gap_step_clearance_px,
    )
    if s.fill_holes:
        depth = fill_along_rows(depth)  # the filled pixels keep no normal
    return depth, confidence, normal


def _fill_from_views(
    ref: DepthMap,
    depth: np.ndarray,
    normal: np.ndarray,
    cost: np.ndarray,
    count: np.ndarray,
    sources: list[DepthMap],
    need: int,
    s: FilterSettings,
    cost_at: CostFn,
) -> None:
    """:func:`filter_depth`'s filling from the other views, in place."""
    warped, warped_normal = warp_views(ref, sources)
    cand, cand_normal, _ = consensus_depth(warped, warped_normal, need, s.max_rel_depth)
    rows, cols = np.nonzero((depth <= 0) & (cand > 0))
    if len(rows) == 0:
        return
    c = cost_at(rows, cols, cand[rows, cols], cand_normal[rows, cols])
    ok = c <= s.max_cost
    rows, cols = rows[ok], cols[ok]
    filled = np.zeros(depth.shape, np.float32)
    filled[rows, cols] = cand[rows, cols]
    n = consistent_views(replace(ref, depth=filled), sources, s.max_error_px, s.max_rel_depth)
    keep = n[rows, cols] >= need
    rows, cols = rows[keep], cols[keep]
    depth[rows, cols] = cand[rows, cols]
    normal[rows, cols] = cand_normal[rows, cols]
    cost[rows, cols] = c[ok][keep]
    count[rows, cols] = n[rows, cols]


@nb.njit(cache=True, error_model="numpy")
def _warp_into(depth, normal, cam_v, R, t, cam, max_run, out_depth, out_normal):
    """Splat one view's planes into the reference (see :func:`warp_views`); ``R, t`` take
    the view's camera frame to the reference's."""
    H, W = out_depth.shape
    for i in range(depth.shape[0]):
        for j in range(depth.shape[1]):
            d = depth[i, j]
            if d <= 0:
                continue
            vx, vy = (j + 0.5 - cam_v[2]) / cam_v[0] * d, (i + 0.5 - cam_v[3]) / cam_v[1] * d
            x0 = R[0, 0] * vx + R[0, 1] * vy + R[0, 2] * d + t[0]
            x1 = R[1, 0] * vx + R[1, 1] * vy + R[1, 2] * d + t[1]
            x2 = R[2, 0] * vx + R[2, 1] * vy + R[2, 2] * d + t[2]
            if x2 <= 0:
                continue
            m0, m1, m2 = normal[i, j, 0], normal[i, j, 1], normal[i, j, 2]
            n0 = R[0, 0] * m0 + R[0, 1] * m1 + R[0, 2] * m2
            n1 = R[1, 0] * m0 + R[1, 1] * m1 + R[1, 2] * m2
            n2 = R[2, 0] * m0 + R[2, 1] * m1 + R[2, 2] * m2
            offset = n0 * x0 + n1 * x1 + n2 * x2  # the plane n . p = offset
            if offset >= 0:  # faces away from the reference camera
                continue
            uc = cam[0] * x0 / x2 + cam[2] - 0.5  # array-index coordinates
            vc = cam[1] * x1 / x2 + cam[3] - 0.5
            j0, i0 = math.floor(uc), math.floor(vc)
            for di in range(2):
                for dj in range(2):
                    ii, jj = i0 + di, j0 + dj
                    if ii < 0 or ii >= H or jj < 0 or jj >= W:
                        continue
                    den = n0 * (jj + 0.5 - cam[2]) / cam[0] + n1 * (ii + 0.5 - cam[3]) / cam[1] + n2
                    if den >= 0:
                        continue
                    z = offset / den
                    if abs(z - x2) > max_run * x2:  # a grazing plane runs off
                        continue
                    if out_depth[ii, jj] == 0 or z < out_depth[ii, jj]:
                        out_depth[ii, jj] = z
                        out_normal[ii, jj, 0] = n0
                        out_normal[ii, jj, 1] = n1
                        out_normal[ii, jj, 2] = n2


def warp_views(ref: DepthMap, views: list[DepthMap]) -> tuple[np.ndarray, np.ndarray]:
    """Each view's surface as the reference camera would see it: (V, H, W) depths, 0 where
    the view has none, and (V, H, W, 3) unit normals in the reference frame.

    A view's valid pixel is a small plane (its depth and normal); its point is projected into
    the reference and the plane is intersected with the rays of the four reference pixels
    around the projection (a nearest-pixel splat leaves holes where the reference sees the
    surface larger), as long as that stays within 5 % of the point's depth. The nearest
    surface wins where several land on one pixel; planes that face away from the reference
    camera are dropped.
    """
    H, W = ref.depth.shape
    depth_out = np.zeros((len(views), H, W), np.float32)
    normal_out = np.zeros((len(views), H, W, 3), np.float32)
    cam = _intrinsics(ref.K)
    for k, view in enumerate(views):
        if view.normal is None:
            continue
        R, t = _relative(view, ref)
        _warp_into(
            np.ascontiguousarray(view.depth, dtype=np.float32),
            np.ascontiguousarray(view.normal, dtype=np.float32),
            _intrinsics(view.K),
            R,
            t,
            cam,
            0.05,
            depth_out[k],
            normal_out[k],
        )
    return depth_out, normal_out


def consensus_depth(
    warped: np.ndarray, normals: np.ndarray, need: int, max_rel_depth: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel, the nearest warped depth that at least ``need`` views agree on (within
    ``max_rel_depth``, itself included), its normal and the number of views agreeing; depth 0
    where none has that support. ``warped``: (V, ...) depths, 0 = none; ``normals``: (V, ..., 3)."""
    V = warped.shape[0]
    has = warped > 0
    support = np.zeros(warped.shape, np.int32)
    for a in range(V):
        close = np.abs(warped - warped[a]) <= max_rel_depth * warped[a]
        support[a] = np.sum(close & has, axis=0) * has[a]
    score = np.where(support >= need, warped, np.inf)
    pick = np.argmin(score, axis=0)
    depth = np.take_along_axis(warped, pick[None], 0)[0]
    count = np.take_along_axis(support, pick[None], 0)[0]
    found = np.isfinite(np.take_along_axis(score, pick[None], 0)[0])
    normal = np.take_along_axis(normals, pick[None, ..., None], 0)[0]
    return np.where(found, depth, 0), np.where(found[..., None], normal, 0), count * found
