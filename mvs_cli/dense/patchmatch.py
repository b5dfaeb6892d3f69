"""Multi-view PatchMatch stereo with slanted planes, as numba kernels (the dense heart of mvs).

Every pixel of the reference view holds a plane hypothesis: a depth ``depth`` (z along the
optical axis, model units) and a unit normal ``normal`` in the reference camera frame, facing
the camera (``n . ray < 0``). The plane through the pixel's point ``X = depth * ray`` is
``n . X = n . (depth * ray)``; it induces the homography ``H = K_s (R + t n^T / (n . X)) K_r^-1``
into each source view (``R, t``: source from reference). A hypothesis is scored by the
bilaterally weighted normalised cross-correlation (NCC) of a sparse window (radius
``window_radius``, every ``window_step`` pixels) with each source view, 1 - NCC in [0, 2], the
mean of the ``top_k`` best sources making the cost (robust to occlusion).

Each iteration updates the pixels in a red-black checkerboard: first the "red" pixels
(x + y even) from their "black" neighbours, then the other way round, so every update reads
only hypotheses that are not being written. Propagation takes, in each of 8 areas around the
pixel (4 near V-shaped areas, 4 long strips, as in ACMH), the neighbour with the lowest cost and
tries its plane at this pixel; refinement then tries perturbed and random depths and normals,
the perturbations shrinking every iteration.

Coordinates: kernels work in array-index pixel coordinates (the centre of pixel ``[i, j]`` is at
``(j, i)``); :func:`index_intrinsics` converts COLMAP's (centre at ``+0.5``). Random numbers
come from a counter-based hash of (seed, pixel, iteration, draw), so a run is deterministic
whatever the number of threads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

MAX_SOURCES = 16
COST_MAX = 2.0  # 1 - NCC of anti-correlated patches; also the cost of an unusable source


def use_threading_layer() -> None:
    """Pick numba's threading layer without probing TBB (an old TBB in the environment makes
    numba warn on every run); OpenMP, else numba's own work queue."""
    if nb.config.THREADING_LAYER == "default":
        nb.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]


def index_intrinsics(K: np.ndarray) -> np.ndarray:
    """(fx, fy, cx, cy) for array-index pixel coordinates, from a COLMAP pinhole K."""
    K = np.asarray(K, dtype=np.float64)
    return np.array([K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5])


def window_offsets(radius_px: int, step_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column offsets of the sparse matching window (the centre included)."""
    r = np.arange(-radius_px, radius_px + 1, step_px)
    if 0 not in r:
        r = np.arange(-(radius_px // step_px) * step_px, radius_px + 1, step_px)
    oy, ox = np.meshgrid(r, r, indexing="ij")
    return oy.ravel().astype(np.int32), ox.ravel().astype(np.int32)


def propagation_areas() -> tuple[np.ndarray, np.ndarray]:
    """Offsets (dy, dx) of the 8 propagation areas, each padded to the longest, and lengths.

    Areas 0-3 are V-shaped near areas (up, down, left, right) of 7 pixels; areas 4-7 long
    strips of 11 pixels at distances 5, 7, ..., 25. Every offset has an odd dx + dy, so it
    points at a pixel of the other colour of the checkerboard.
    """
    near = []
    for dy in range(-4, 0):
        for dx in range(-4, 5):
            if (dy + dx) % 2 and abs(dx) < -dy:
                near.append((dy, dx))
    near.sort(key=lambda o: (o[0] ** 2 + o[1] ** 2, o))
    near = near[:7]
    strip = [(-d, 0) for d in range(5, 27, 2)]

    def rotations(offsets):
        up = offsets
        down = [(-dy, dx) for dy, dx in offsets]
        left = [(dx, dy) for dy, dx in offsets]
        right = [(dx, -dy) for dy, dx in offsets]
        return [up, down, left, right]

    areas = rotations(near) + rotations(strip)
    n = max(len(a) for a in areas)
    table = np.zeros((len(areas), n, 2), np.int32)
    lengths = np.zeros(len(areas), np.int32)
    for k, a in enumerate(areas):
        table[k, : len(a)] = a
        lengths[k] = len(a)
    return table, lengths


@dataclass(frozen=True)
class PatchMatchParams:
    """Kernel settings; :class:`mvs_cli.config.DepthConfig` documents each."""

    window_radius_px: int = 5
    window_step_px: int = 2
    sigma_spatial_px: float = 5.0
    sigma_color: float = 0.2
    top_k: int = 2
    num_levels: int | None = None
    coarse_max_size_px: int = 500
    coarse_iterations: int = 3
    fine_iterations: int = 1
    coarse_refinements: int = 3
    fine_refinements: int = 2
    view_selection: bool = True
    depth_perturbation: float = 0.05
    normal_perturbation: float = 0.3
    init_wide_fraction: float = 0.25
    widen_piled_bounds: bool = False  # the frusta bound the search (see DepthConfig)
    seed: int = 0


# ---- random numbers ----------------------------------------------------------------------
@nb.njit(cache=True, inline="always", error_model="numpy")
def _uniform(seed: int, pixel: int, it: int, k: int) -> float:
    """A uniform number in [0, 1) from a splitmix64 hash of the counters."""
    z = (
        np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15)
        + np.uint64(pixel) * np.uint64(0xD1B54A32D192ED03)
        + np.uint64(it) * np.uint64(0x8CB92BA72F3D8DD7)
        + np.uint64(k) * np.uint64(0xABC98388FB8FAC03)
    )
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@nb.njit(cache=True, inline="always", error_model="numpy")
def _ray(x: float, y: float, cam: np.ndarray) -> tuple[float, float, float]:
    return (x - cam[2]) / cam[0], (y - cam[3]) / cam[1], 1.0


@nb.njit(cache=True, inline="always", error_model="numpy")
def _random_normal(rx, ry, rz, seed, pixel, it, k):
    """A random unit normal facing the camera along the ray (rx, ry, rz)."""
    z = 2.0 * _uniform(seed, pixel, it, k) - 1.0
    phi = 2.0 * math.pi * _uniform(seed, pixel, it, k + 1)
    s = math.sqrt(max(0.0, 1.0 - z * z))
    n0, n1, n2 = s * math.cos(phi), s * math.sin(phi), z
    if n0 * rx + n1 * ry + n2 * rz > 0.0:
        n0, n1, n2 = -n0, -n1, -n2
    return n0, n1, n2


@nb.njit(cache=True, inline="always", error_model="numpy")
def _perturb_normal(n0, n1, n2, amount, rx, ry, rz, seed, pixel, it, k):
    a0 = n0 + amount * (2.0 * _uniform(seed, pixel, it, k) - 1.0)
    a1 = n1 + amount * (2.0 * _uniform(seed, pixel, it, k + 1) - 1.0)
    a2 = n2 + amount * (2.0 * _uniform(seed, pixel, it, k + 2) - 1.0)
    norm = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if norm < 1e-9:
        return n0, n1, n2
    a0, a1, a2 = a0 / norm, a1 / norm, a2 / norm
    if a0 * rx + a1 * ry + a2 * rz >= 0.0:  # would face away: keep the current one
        return n0, n1, n2
    return a0, a1, a2


@nb.njit(cache=True, inline="always", error_model="numpy")
def _random_depth(dmin, dmax, u):
    """Uniform in inverse depth between dmin and dmax."""
    inv = 1.0 / dmax + u * (1.0 / dmin - 1.0 / dmax)
    return 1.0 / inv


# ---- the reference window ----------------------------------------------------------------
@nb.njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def bilateral_weights(ref, oy, ox, sigma_spatial_px, sigma_color):
    """Per pixel: the window's bilateral weights w and w * intensity (H, W, N, 2), the sum of
    weights,
    mean and variance of the reference intensities (window clamped at the border)."""
    H, W = ref.shape
    n = oy.shape[0]
    weights = np.empty((H, W, n, 2), np.float32)
    sum_w = np.empty((H, W), np.float32)
    mean = np.empty((H, W), np.float32)
    var = np.empty((H, W), np.float32)
    inv_s = 1.0 / (2.0 * sigma_spatial_px * sigma_spatial_px)
    inv_c = 1.0 / (2.0 * sigma_color * sigma_color)
    for y in nb.prange(H):
        for x in range(W):
            c = ref[y, x]
            sw = 0.0
            sa = 0.0
            saa = 0.0
            for k in range(n):
                qy = min(max(y + oy[k], 0), H - 1)
                qx = min(max(x + ox[k], 0), W - 1)
                a = ref[qy, qx]
                d = a - c
                w = math.exp(-(oy[k] * oy[k] + ox[k] * ox[k]) * inv_s - d * d * inv_c)
                weights[y, x, k, 0] = w
                weights[y, x, k, 1] = w * a
                sw += w
                sa += w * a
                saa += w * a * a
            m = sa / sw
            sum_w[y, x] = sw
            mean[y, x] = m
            var[y, x] = max(saa / sw - m * m, 0.0)
    return weights, sum_w, mean, var


# ---- the matching cost -------------------------------------------------------------------
@nb.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _bilinear(img, h, w, u, v):
    if u < 0.0:
        u = 0.0
    elif u > w - 1.0:
        u = w - 1.0
    if v < 0.0:
        v = 0.0
    elif v > h - 1.0:
        v = h - 1.0
    x0 = min(int(u), w - 2)
    y0 = min(int(v), h - 2)
    fx = u - x0
    fy = v - y0
    a = img[y0, x0] + fx * (img[y0, x0 + 1] - img[y0, x0])
    b = img[y0 + 1, x0] + fx * (img[y0 + 1, x0 + 1] - img[y0 + 1, x0])
    return a + fy * (b - a)


@nb.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _plane_terms(y, x, d, n0, n1, n2, cam):
    """m with ``n^T K_r^-1 q / dp = m . (qx, qy, 1)`` for the plane (d, n) at pixel (x, y);
    ok False when the plane is seen edge-on or from behind."""
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    ndr = n0 * (x - cx) / fx + n1 * (y - cy) / fy + n2
    if ndr > -1e-6 or d <= 0.0:
        return False, 0.0, 0.0, 0.0
    dp = d * ndr  # the plane n . X = dp (negative: the plane faces the camera)
    return True, n0 / fx / dp, n1 / fy / dp, (n2 - n0 * cx / fx - n1 * cy / fy) / dp


@nb.njit(cache=True, fastmath=True, error_model="numpy", inline="always")
def _window_inside(x, y, lo, hi, h00, h01, h02, h10, h11, h12, h20, h21, h22, ws, hs):
    """Whether the square window [x+lo, x+hi] x [y+lo, y+hi] maps strictly inside the source
    image (so bilinear reads need no clamping). Checking the corners suffices: a homography
    with a positive denominator at the four corners maps the square onto the convex
    quadrilateral they span."""
    for cy in (y + lo, y + hi):
        for cx in (x + lo, x + hi):
            hz = h20 * cx + h21 * cy + h22
            if hz <= 1e-9:
                return False
            u = (h00 * cx + h01 * cy + h02) / hz
            v = (h10 * cx + h11 * cy + h12) / hz
            if not (u >= 0.0 and v >= 0.0 and u < ws - 1.0 and v < hs - 1.0):
                return False
    return True


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _source_cost(s, y, x, m0, m1, m2, ref, weights, sum_w, mean, var, oy, ox, srcs, src_hw,
                 A, b):  # fmt: skip
    """1 - NCC, in [0, 2], of the window at (x, y) with source ``s`` warped by the plane m."""
    H, W = ref.shape
    hs = src_hw[s, 0]
    ws = src_hw[s, 1]
    h00 = A[s, 0, 0] + b[s, 0] * m0
    h01 = A[s, 0, 1] + b[s, 0] * m1
    h02 = A[s, 0, 2] + b[s, 0] * m2
    h10 = A[s, 1, 0] + b[s, 1] * m0
    h11 = A[s, 1, 1] + b[s, 1] * m1
    h12 = A[s, 1, 2] + b[s, 1] * m2
    h20 = A[s, 2, 0] + b[s, 2] * m0
    h21 = A[s, 2, 1] + b[s, 2] * m1
    h22 = A[s, 2, 2] + b[s, 2] * m2
    cz = h20 * x + h21 * y + h22
    if cz <= 1e-9:
        return COST_MAX
    cu = (h00 * x + h01 * y + h02) / cz
    cv = (h10 * x + h11 * y + h12) / cz
    if cu < 0.0 or cv < 0.0 or cu > ws - 1.0 or cv > hs - 1.0:
        return COST_MAX
    sb = 0.0
    sbb = 0.0
    sab = 0.0
    img = srcs[s]
    n = oy.shape[0]
    interior = y + oy[0] >= 0 and y + oy[n - 1] < H and x + ox[0] >= 0 and x + ox[n - 1] < W
    if interior and _window_inside(x, y, ox[0], ox[n - 1], h00, h01, h02, h10, h11, h12,
                                   h20, h21, h22, ws, hs):  # fmt: skip
        # Fast path: the warped window lies inside the source image, so no sample needs
        # clamping, and the homogeneous coordinates step along each window row.
        side = int(math.sqrt(n) + 0.5)
        step = ox[1] - ox[0] if side > 1 else 1
        x0 = x + ox[0]
        k = 0
        for _row in range(side):
            qy = y + oy[k]
            hx = h00 * x0 + h01 * qy + h02
            hy = h10 * x0 + h11 * qy + h12
            hz = h20 * x0 + h21 * qy + h22
            for _ in range(side):
                inv = 1.0 / hz
                u = hx * inv
                v = hy * inv
                iu = int(u)
                iv = int(v)
                fu = u - iu
                fv = v - iv
                a0 = img[iv, iu] + fu * (img[iv, iu + 1] - img[iv, iu])
                a1 = img[iv + 1, iu] + fu * (img[iv + 1, iu + 1] - img[iv + 1, iu])
                bval = a0 + fv * (a1 - a0)
                wb = weights[y, x, k, 0] * bval
                sb += wb
                sbb += wb * bval
                sab += weights[y, x, k, 1] * bval
                hx += h00 * step
                hy += h10 * step
                hz += h20 * step
                k += 1
    else:
        for k in range(n):
            qy = y + oy[k]
            qx = x + ox[k]
            if not interior:
                qy = min(max(qy, 0), H - 1)
                qx = min(max(qx, 0), W - 1)
            hz = h20 * qx + h21 * qy + h22
            if hz <= 1e-9:
                return COST_MAX
            inv = 1.0 / hz
            bval = _bilinear(img, hs, ws, (h00 * qx + h01 * qy + h02) * inv,
                             (h10 * qx + h11 * qy + h12) * inv)  # fmt: skip
            w = weights[y, x, k, 0]
            wb = w * bval
            sb += wb
            sbb += wb * bval
            sab += weights[y, x, k, 1] * bval
    sw = sum_w[y, x]
    mu_b = sb / sw
    denom = var[y, x] * (sbb / sw - mu_b * mu_b)
    if denom < 1e-10:
        return COST_MAX
    c = 1.0 - (sab / sw - mean[y, x] * mu_b) / math.sqrt(denom)
    return min(max(c, 0.0), COST_MAX)


@nb.njit(cache=True, inline="always", error_model="numpy")
def _aggregate(costs, S, top_k):
    """Mean of the ``top_k`` smallest of ``costs[:S]`` (partial selection sort in place).

    Sources that cannot see the plane (``COST_MAX``: outside the image, behind the camera or
    textureless) do not count against it: with fewer than ``top_k`` sources seeing it, the
    mean is over those that do, so parts of the view that only one or two sources see (near
    the image borders) can still be matched.
    """
    seeing = 0
    for i in range(S):
        if costs[i] < COST_MAX:
            seeing += 1
    k = max(1, min(top_k, seeing))
    for i in range(k):
        best = i
        for j in range(i + 1, S):
            if costs[j] < costs[best]:
                best = j
        if best != i:
            t = costs[i]
            costs[i] = costs[best]
            costs[best] = t
    total = 0.0
    for i in range(k):
        total += costs[i]
    return total / k


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _cost(y, x, d, n0, n1, n2, ref, weights, sum_w, mean, var, oy, ox, srcs, src_hw, A, b,
          cam, top_k, views, bound, buf):  # fmt: skip
    """The aggregated cost of the plane (d, n) at (x, y).

    ``views == 0``: the mean of the ``top_k`` best of all sources. Otherwise the mean over the
    sources whose bits are set in ``views``, given up (returning more than ``bound``) as soon
    as the partial sum shows it cannot beat ``bound``.
    """
    ok, m0, m1, m2 = _plane_terms(y, x, d, n0, n1, n2, cam)
    if not ok:
        return COST_MAX
    S = srcs.shape[0]
    if views == 0:
        for s in range(S):
            buf[s] = _source_cost(s, y, x, m0, m1, m2, ref, weights, sum_w, mean, var, oy, ox,
                                  srcs, src_hw, A, b)  # fmt: skip
        return _aggregate(buf, S, top_k)
    count = 0
    for s in range(S):
        if views & (1 << s):
            count += 1
    limit = bound * count
    total = 0.0
    for s in range(S):
        if views & (1 << s):
            total += _source_cost(s, y, x, m0, m1, m2, ref, weights, sum_w, mean, var, oy, ox,
                                  srcs, src_hw, A, b)  # fmt: skip
            if total > limit:
                return COST_MAX + 1.0
    return total / count


# ---- initialisation and sweeps -------------------------------------------------------------
@nb.njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def initialise(depth, normal, cost, seeded, ref, weights, sum_w, mean, var, oy, ox, srcs,
               src_hw, A, b, cam, dmin, dmax, imin, imax, wide_fraction, top_k,
               seed):  # fmt: skip
    """Random planes (uniform inverse depth, normals facing the camera) where ``seeded`` is
    False: a ``wide_fraction`` of the pixels draw their depth from the whole range [dmin,
    dmax], the others from [imin, imax] (where the sparse points are); the given depth with a
    fronto-parallel normal where ``seeded`` is True. Costs filled in."""
    H, W = depth.shape
    for y in nb.prange(H):
        buf = np.empty(MAX_SOURCES, np.float64)
        for x in range(W):
            p = y * W + x
            rx, ry, rz = _ray(x, y, cam)
            if seeded[y, x]:
                d = depth[y, x]
                norm = math.sqrt(rx * rx + ry * ry + rz * rz)
                n0, n1, n2 = -rx / norm, -ry / norm, -rz / norm
            else:
                u = _uniform(seed, p, 0, 0)
                if _uniform(seed, p, 0, 3) < wide_fraction:
                    d = _random_depth(dmin, dmax, u)
                else:
                    d = _random_depth(imin, imax, u)
                n0, n1, n2 = _random_normal(rx, ry, rz, seed, p, 0, 1)
            depth[y, x] = d
            normal[y, x, 0] = n0
            normal[y, x, 1] = n1
            normal[y, x, 2] = n2
            cost[y, x] = _cost(y, x, d, n0, n1, n2, ref, weights, sum_w, mean, var, oy, ox,
                               srcs, src_hw, A, b, cam, top_k, 0, 0.0, buf)  # fmt: skip


@nb.njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def select_views(depth, normal, cost, views, ref, weights, sum_w, mean, var, oy, ox, srcs,
                 src_hw, A, b, cam, top_k):  # fmt: skip
    """Per pixel, the ``top_k`` sources that match its current plane best (of those that see
    it, at least one), as a bit mask in ``views``, and the plane's cost over them in
    ``cost``."""
    H, W = depth.shape
    S = srcs.shape[0]
    for y in nb.prange(H):
        buf = np.empty(MAX_SOURCES, np.float64)
        order = np.empty(MAX_SOURCES, np.int64)
        for x in range(W):
            ok, m0, m1, m2 = _plane_terms(
                y, x, depth[y, x], normal[y, x, 0], normal[y, x, 1], normal[y, x, 2], cam
            )
            for s in range(S):
                order[s] = s
                buf[s] = (
                    _source_cost(s, y, x, m0, m1, m2, ref, weights, sum_w, mean, var, oy, ox,
                                 srcs, src_hw, A, b) if ok else COST_MAX
                )  # fmt: skip
            seeing = 0
            for s in range(S):
                if buf[s] < COST_MAX:
                    seeing += 1
            k = max(1, min(top_k, seeing))
            for i in range(k):  # selection sort of the k best, carrying the view index
                best = i
                for j in range(i + 1, S):
                    if buf[j] < buf[best]:
                        best = j
                buf[i], buf[best] = buf[best], buf[i]
                order[i], order[best] = order[best], order[i]
            mask = 0
            total = 0.0
            for i in range(k):
                mask |= 1 << order[i]
                total += buf[i]
            views[y, x] = mask
            cost[y, x] = total / k


@nb.njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def sweep(color, it, depth, normal, cost, views, ref, weights, sum_w, mean, var, oy, ox, srcs,
          src_hw, A, b, cam, dmin, dmax, top_k, areas, area_len, n_refine, depth_perturbation,
          normal_perturbation, seed):  # fmt: skip
    """One half-iteration: propagation then refinement of the pixels with (x + y) % 2 == color.

    ``views``: per-pixel source masks from :func:`select_views`, or all zero to score every
    candidate on the ``top_k`` best of all sources.
    """
    H, W = depth.shape
    n_areas = areas.shape[0]
    for y in nb.prange(H):
        buf = np.empty(MAX_SOURCES, np.float64)
        for x in range((y + color) % 2, W, 2):
            p = y * W + x
            vmask = views[y, x]
            rx, ry, rz = _ray(x, y, cam)
            best = cost[y, x]
            bd = depth[y, x]
            b0 = normal[y, x, 0]
            b1 = normal[y, x, 1]
            b2 = normal[y, x, 2]
            # propagation: the best neighbour of each area proposes its plane
            for a in range(n_areas):
                qbest = -1
                cbest = 1e30
                for k in range(area_len[a]):
                    qy = y + areas[a, k, 0]
                    qx = x + areas[a, k, 1]
                    if qy < 0 or qy >= H or qx < 0 or qx >= W:
                        continue
                    if cost[qy, qx] < cbest:
                        cbest = cost[qy, qx]
                        qbest = qy * W + qx
                if qbest < 0:
                    continue
                qy = qbest // W
                qx = qbest - qy * W
                m0 = normal[qy, qx, 0]
                m1 = normal[qy, qx, 1]
                m2 = normal[qy, qx, 2]
                sx, sy, sz = _ray(qx, qy, cam)
                dp = depth[qy, qx] * (m0 * sx + m1 * sy + m2 * sz)
                ndr = m0 * rx + m1 * ry + m2 * rz
                if ndr > -1e-6:
                    continue
                d = dp / ndr
                if d < dmin or d > dmax:
                    continue
                if m0 == b0 and m1 == b1 and m2 == b2 and abs(d - bd) <= 1e-5 * bd:
                    continue  # the plane this pixel already has
                c = _cost(y, x, d, m0, m1, m2, ref, weights, sum_w, mean, var, oy, ox, srcs,
                          src_hw, A, b, cam, top_k, vmask, best, buf)  # fmt: skip
                if c < best:
                    best, bd, b0, b1, b2 = c, d, m0, m1, m2
            # refinement: perturbed and random depths and normals around the best so far
            for j in range(n_refine):
                kk = 8 * j + 16
                if j == 0:  # both perturbed
                    u = 2.0 * _uniform(seed, p, it + 1, kk) - 1.0
                    d = bd * (1.0 + depth_perturbation * u)
                    n0, n1, n2 = _perturb_normal(b0, b1, b2, normal_perturbation, rx, ry, rz,
                                                 seed, p, it + 1, kk + 1)  # fmt: skip
                elif j == 1:  # depth perturbed, finer
                    u = 2.0 * _uniform(seed, p, it + 1, kk) - 1.0
                    d = bd * (1.0 + 0.25 * depth_perturbation * u)
                    n0, n1, n2 = b0, b1, b2
                elif j == 2:  # normal perturbed
                    d = bd
                    n0, n1, n2 = _perturb_normal(b0, b1, b2, normal_perturbation, rx, ry, rz,
                                                 seed, p, it + 1, kk + 1)  # fmt: skip
                else:  # random depth, random normal
                    d = _random_depth(dmin, dmax, _uniform(seed, p, it + 1, kk))
                    n0, n1, n2 = _random_normal(rx, ry, rz, seed, p, it + 1, kk + 1)
                if d < dmin or d > dmax:
                    continue
                c = _cost(y, x, d, n0, n1, n2, ref, weights, sum_w, mean, var, oy, ox, srcs,
                          src_hw, A, b, cam, top_k, vmask, best, buf)  # fmt: skip
                if c < best:
                    best, bd, b0, b1, b2 = c, d, n0, n1, n2
            cost[y, x] = best
            depth[y, x] = bd
            normal[y, x, 0] = b0
            normal[y, x, 1] = b1
            normal[y, x, 2] = b2


@nb.njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def _costs_at(ys, xs, depth, normal, out, ref, weights, sum_w, mean, var, oy, ox, srcs, src_hw,
              A, b, cam, top_k):  # fmt: skip
    for i in nb.prange(len(ys)):
        buf = np.empty(MAX_SOURCES, np.float64)
        out[i] = _cost(ys[i], xs[i], depth[i], normal[i, 0], normal[i, 1], normal[i, 2], ref,
                       weights, sum_w, mean, var, oy, ox, srcs, src_hw, A, b, cam, top_k, 0,
                       0.0, buf)  # fmt: skip


# ---- driver --------------------------------------------------------------------------------
@dataclass
class PatchMatchResult:
    depth: np.ndarray  # (H, W) float32, model units
    normal: np.ndarray  # (H, W, 3) float32, reference camera frame, facing the camera
    cost: np.ndarray  # (H, W) float32, aggregated 1 - NCC in [0, 2]
    depth_range: tuple[float, float] | None = None  # searched in the end (widened, or given)
    widened: tuple[str, ...] = ()  # the bounds widened because depths piled up there


# Depths piling up against a bound of the search: after the coarsest level, more than
# PILE_FRACTION of the pixels matched well (cost under PILE_COST) with an inverse depth within
# PILE_BAND of the span from a bound. The far bound is then moved out to PILE_FAR_FACTOR times
# its depth (a quarter of the parallax), the near one in to PILE_NEAR_FACTOR, those pixels
# start again in the new band, and the coarsest level's iterations run once more.
PILE_COST = 0.5
PILE_BAND = 0.01
PILE_FRACTION = 0.02
PILE_FAR_FACTOR = 4.0
PILE_NEAR_FACTOR = 0.5
PILE_MIN_STD = 0.005  # intensity in [0, 1]: 1.3 grey levels; a sky's gradient has about 0.003


def piled_up(
    depth: np.ndarray, cost: np.ndarray, var: np.ndarray, dmin: float, dmax: float
) -> tuple[np.ndarray, np.ndarray]:
    """Masks of the well-matched, textured pixels (the reference window's intensity standard
    deviation ``sqrt(var)`` at least PILE_MIN_STD) whose depth lies against the far and the
    near bound (see ``PILE_*``). Without the texture a smooth gradient (a clear sky) counts:
    it matches itself at every depth, and would pile up at the far bound of every view."""
    inv = 1.0 / np.maximum(depth, 1e-12)
    span = 1.0 / dmin - 1.0 / dmax
    good = (cost < PILE_COST) & (var >= PILE_MIN_STD**2)
    far = good & (inv - 1.0 / dmax <= PILE_BAND * span)
    near = good & (1.0 / dmin - inv <= PILE_BAND * span)
    return far, near


def relative_poses(
    ref_from_world: np.ndarray, src_from_world: list[np.ndarray]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(R, t) of each source camera from the reference camera, from 3x4 cam_from_world."""
    Rr, tr = ref_from_world[:, :3], ref_from_world[:, 3]
    out = []
    for P in src_from_world:
        R = P[:, :3] @ Rr.T
        out.append((R, P[:, 3] - R @ tr))
    return out


def plane_homography(
    K_ref: np.ndarray, K_src: np.ndarray, R: np.ndarray, t: np.ndarray, n: np.ndarray, dp: float
) -> np.ndarray:
    """H mapping reference pixels to source pixels for the plane ``n . X = dp`` (reference
    camera frame; R, t: source from reference): ``K_s (R + t n^T / dp) K_r^-1``."""
    return K_src @ (R + np.outer(t, n) / dp) @ np.linalg.inv(K_ref)


def _scaled_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by (sx, sy) (COLMAP convention: scale the continuous coordinates)."""
    K = np.array(K, dtype=np.float64)
    K[0] *= sx
    K[1] *= sy
    return K


def _pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    import cv2

    out = [np.ascontiguousarray(img, dtype=np.float32)]
    for _ in range(1, levels):
        h, w = out[-1].shape
        out.append(
            cv2.resize(out[-1], (max(w // 2, 8), max(h // 2, 8)), interpolation=cv2.INTER_AREA)
        )
    return out


def _rasterise_seeds(points_cam: np.ndarray, K: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Depth image (0 = none) of points in the camera frame: the nearest where several fall."""
    H, W = shape
    depth = np.zeros((H, W), np.float32)
    if points_cam is None or len(points_cam) == 0:
        return depth
    z = points_cam[:, 2]
    front = z > 0
    uvw = points_cam[front] @ K.T
    u = np.floor(uvw[:, 0] / uvw[:, 2]).astype(np.int64)  # COLMAP: pixel j spans [j, j+1)
    v = np.floor(uvw[:, 1] / uvw[:, 2]).astype(np.int64)
    z = z[front]
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v, z = u[inside], v[inside], z[inside]
    order = np.argsort(-z)  # far first, so the nearest is written last
    depth[v[order], u[order]] = z[order]
    return depth


def upsample_planes(
    depth: np.ndarray,
    normal: np.ndarray,
    K_coarse: np.ndarray,
    K_fine: np.ndarray,
    shape: tuple[int, int],
    depth_range: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """Each fine pixel takes the plane of its nearest coarse pixel, its depth recomputed where
    that plane meets the fine pixel's ray (the plane is the same 3D plane at every scale)."""
    H, W = shape
    Hc, Wc = depth.shape
    cc = index_intrinsics(K_coarse)
    cf = index_intrinsics(K_fine)
    jf = np.arange(W, dtype=np.float64)
    i_f = np.arange(H, dtype=np.float64)
    jc = np.clip(np.rint((jf + 0.5) * (Wc / W) - 0.5), 0, Wc - 1).astype(np.int64)
    ic = np.clip(np.rint((i_f + 0.5) * (Hc / H) - 0.5), 0, Hc - 1).astype(np.int64)
    n = normal[ic[:, None], jc[None, :]].astype(np.float64)
    dc = depth[ic[:, None], jc[None, :]].astype(np.float64)
    rcx = ((jc - cc[2]) / cc[0])[None, :]
    rcy = ((ic - cc[3]) / cc[1])[:, None]
    dp = dc * (n[..., 0] * rcx + n[..., 1] * rcy + n[..., 2])
    rfx = ((jf - cf[2]) / cf[0])[None, :]
    rfy = ((i_f - cf[3]) / cf[1])[:, None]
    ndr = n[..., 0] * rfx + n[..., 1] * rfy + n[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        d = dp / ndr
    bad = (ndr > -1e-6) | ~(d >= depth_range[0]) | ~(d <= depth_range[1])
    d = np.where(bad, dc, d)
    return d.astype(np.float32), n.astype(np.float32)


def _index_matrix(K: np.ndarray) -> np.ndarray:
    """The pinhole matrix in array-index pixel coordinates (see :func:`index_intrinsics`)."""
    fx, fy, cx, cy = index_intrinsics(K)
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def pyramid_levels(shape: tuple[int, ...], params: PatchMatchParams) -> int:
    """How many levels the pyramid of an image of ``shape`` (H, W) has: ``num_levels``, or by
    default as many as it takes to halve the largest side to ``coarse_max_size_px`` or less
    (2 for 640 px with 500, 3 for 2000 px): the coarse level, where most iterations run, is
    then about the same size at any resolution, so a larger image costs no more per pixel."""
    if params.num_levels is not None:
        return max(1, int(params.num_levels))
    side, levels = max(shape[:2]), 1
    while side > params.coarse_max_size_px and levels < 5:
        side //= 2
        levels += 1
    return levels


class _Level:
    """One pyramid level of a reference view and its sources, ready for the kernels."""

    def __init__(self, ref, K_ref, srcs, K_srcs, poses, params: PatchMatchParams):
        S = len(srcs)
        hmax = max(s.shape[0] for s in srcs)
        wmax = max(s.shape[1] for s in srcs)
        stack = np.zeros((S, hmax, wmax), np.float32)
        src_hw = np.zeros((S, 2), np.int64)
        A = np.zeros((S, 3, 3))
        bvec = np.zeros((S, 3))
        cam = index_intrinsics(K_ref)
        Kr_inv = np.linalg.inv(_index_matrix(K_ref))
        for s, (img, K, (R, t)) in enumerate(zip(srcs, K_srcs, poses, strict=True)):
            stack[s, : img.shape[0], : img.shape[1]] = img
            src_hw[s] = img.shape[:2]
            Ks = _index_matrix(K)
            A[s] = Ks @ R @ Kr_inv
            bvec[s] = Ks @ t
        oy, ox = window_offsets(params.window_radius_px, params.window_step_px)
        weights, sum_w, mean, var = bilateral_weights(
            ref, oy, ox, float(params.sigma_spatial_px), float(params.sigma_color)
        )
        self.common = (ref, weights, sum_w, mean, var, oy, ox, stack, src_hw, A, bvec, cam)


def patchmatch(
    ref: np.ndarray,
    K_ref: np.ndarray,
    srcs: list[np.ndarray],
    K_srcs: list[np.ndarray],
    poses: list[tuple[np.ndarray, np.ndarray]],
    depth_range: tuple[float, float],
    params: PatchMatchParams,
    seeds_cam: np.ndarray | None = None,
    timings: dict[str, float] | None = None,
    init_range: tuple[float, float] | None = None,
) -> PatchMatchResult:
    """Run PatchMatch for one reference view, coarse to fine.

    ``ref`` and ``srcs``: grey images (float, [0, 1]); ``K_*``: COLMAP pinhole matrices (pixel
    centres at +0.5); ``poses``: (R, t) source from reference; ``depth_range``: (min, max) in
    model units; ``seeds_cam``: optional (N, 3) sparse points in the reference camera frame,
    whose pixels start from the points' depths instead of random planes; ``init_range``: where
    the other pixels' random depths are drawn from, but for ``params.init_wide_fraction`` of
    them, which draw from the whole ``depth_range`` (default: all from ``depth_range``). The
    search itself always spans ``depth_range``.

    The coarsest level starts from random planes and scores every candidate on the ``top_k``
    best of all sources; each finer level starts from the planes of the level above and, with
    ``view_selection``, scores candidates on the ``top_k`` sources that fit each pixel best.

    ``timings``, when given, gets the wall seconds of each phase added to it (``pyramid``,
    ``weights`` (bilateral weights and level set-up), ``initialise``, ``upsample``,
    ``select_views``, ``sweep``), for ``make bench-depth``.
    """
    clock = _PhaseClock(timings)
    use_threading_layer()
    if not srcs:
        raise ValueError("patchmatch needs at least one source view")
    if len(srcs) > MAX_SOURCES:
        raise ValueError(f"at most {MAX_SOURCES} source views, got {len(srcs)}")
    dmin, dmax = float(depth_range[0]), float(depth_range[1])
    if not (0 < dmin < dmax):
        raise ValueError(f"bad depth range {depth_range}")
    imin, imax = (dmin, dmax) if init_range is None else (float(v) for v in init_range)
    imin, imax = max(imin, dmin), min(imax, dmax)
    if not imin < imax:
        imin, imax = dmin, dmax
    levels = pyramid_levels(ref.shape, params)
    ref_pyr = _pyramid(ref, levels)
    src_pyr = [_pyramid(s, levels) for s in srcs]
    clock.lap("pyramid")
    top_k = int(min(params.top_k, len(srcs)))
    seed = int(params.seed)
    areas, area_len = propagation_areas()
    widened: tuple[str, ...] = ()
    depth = normal = None
    K_prev = None
    step = 0  # iteration counter across levels: perturbations shrink with it
    for lev in range(levels - 1, -1, -1):
        r = ref_pyr[lev]
        H, W = r.shape
        sy, sx = H / ref.shape[0], W / ref.shape[1]
        K_l = _scaled_intrinsics(K_ref, sx, sy)
        srcs_l = [p[lev] for p in src_pyr]
        Ks_l = [
            _scaled_intrinsics(K, img.shape[1] / s.shape[1], img.shape[0] / s.shape[0])
            for s, img, K in zip(srcs, srcs_l, K_srcs, strict=True)
        ]
        level = _Level(r, K_l, srcs_l, Ks_l, poses, params)
        cost = np.zeros((H, W), np.float32)
        views = np.zeros((H, W), np.uint32)
        clock.lap("weights")
        if depth is None:
            depth = _rasterise_seeds(seeds_cam, K_l, (H, W))
            seeded = depth > 0
            normal = np.zeros((H, W, 3), np.float32)
            initialise(depth, normal, cost, seeded, *level.common, dmin, dmax, imin, imax,
                       float(params.init_wide_fraction), top_k, seed)  # fmt: skip
            clock.lap("initialise")
            iterations, n_refine = params.coarse_iterations, params.coarse_refinements
        else:
            depth, normal = upsample_planes(depth, normal, K_prev, K_l, (H, W), (dmin, dmax))
            clock.lap("upsample")
            select_views(depth, normal, cost, views, *level.common, top_k)
            clock.lap("select_views")
            if not params.view_selection:
                views[:] = 0
            iterations, n_refine = params.fine_iterations, params.fine_refinements
        sweeps = (depth, normal, cost, views, level, top_k, areas, area_len, n_refine, params)
        step = _sweeps(*sweeps, iterations, step, dmin, dmax)
        if lev == levels - 1 and params.widen_piled_bounds:
            far, near = piled_up(depth, cost, level.common[4], dmin, dmax)
            new_min = dmin * PILE_NEAR_FACTOR if near.mean() > PILE_FRACTION else dmin
            new_max = dmax * PILE_FAR_FACTOR if far.mean() > PILE_FRACTION else dmax
            if (new_min, new_max) != (dmin, dmax):
                widened = tuple(
                    n for n, w in (("near", new_min < dmin), ("far", new_max > dmax)) if w
                )
                _restart_in_band(depth, normal, cost, level, top_k, seed,
                                 far if new_max > dmax else None, (dmax, new_max),
                                 near if new_min < dmin else None, (new_min, dmin))  # fmt: skip
                dmin, dmax = new_min, new_max
                step = _sweeps(*sweeps, iterations, step, dmin, dmax)
        clock.lap("sweep")
        K_prev = K_l
    return PatchMatchResult(depth, normal, cost, (dmin, dmax), widened)


def _sweeps(depth, normal, cost, views, level, top_k, areas, area_len, n_refine, params,
            iterations, step, dmin, dmax) -> int:  # fmt: skip
    """``iterations`` red-black sweeps over [dmin, dmax]; returns the iteration counter after
    them (the perturbations shrink with it)."""
    for _ in range(iterations):
        scale = 0.5**step
        for color in (0, 1):
            sweep(
                color,
                2 * step + color,
                depth,
                normal,
                cost,
                views,
                *level.common,
                dmin,
                dmax,
                top_k,
                areas,
                area_len,
                n_refine,
                params.depth_perturbation * scale,
                params.normal_perturbation * scale,
                int(params.seed),
            )
        step += 1
    return step


def _restart_in_band(depth, normal, cost, level, top_k, seed, far, far_band, near,
                     near_band) -> None:  # fmt: skip
    """The pixels of the masks ``far`` and ``near`` (None: none) start again from random
    depths (uniform in inverse depth) within their band, facing the camera; costs refreshed."""
    rng = np.random.default_rng(int(seed) + 7919)
    cam = level.common[-1]
    for mask, (lo, hi) in ((far, far_band), (near, near_band)):
        if mask is None or not mask.any():
            continue
        ys, xs = np.nonzero(mask)
        inv = 1 / hi + rng.random(len(ys)) * (1 / lo - 1 / hi)
        d = (1.0 / inv).astype(np.float64)
        rays = np.stack([(xs - cam[2]) / cam[0], (ys - cam[3]) / cam[1], np.ones(len(ys))], 1)
        n = -rays / np.linalg.norm(rays, axis=1, keepdims=True)
        out = np.empty(len(ys), np.float64)
        _costs_at(ys.astype(np.int64), xs.astype(np.int64), d, n, out, *level.common, top_k)
        depth[ys, xs] = d
        normal[ys, xs] = n
        cost[ys, xs] = out


class _PhaseClock:
    """Adds the seconds since the last lap to ``timings[name]`` (nothing when it is None)."""

    def __init__(self, timings: dict[str, float] | None):
        import time

        self._timings, self._now = timings, time.perf_counter
        self._last = self._now()

    def lap(self, name: str) -> None:
        if self._timings is None:
            return
        now = self._now()
        self._timings[name] = self._timings.get(name, 0.0) + now - self._last
        self._last = now


def plane_costs(
    ref: np.ndarray,
    K_ref: np.ndarray,
    srcs: list[np.ndarray],
    K_srcs: list[np.ndarray],
    poses: list[tuple[np.ndarray, np.ndarray]],
    params: PatchMatchParams,
    pixels: tuple[np.ndarray, np.ndarray],
    depth: np.ndarray,
    normal: np.ndarray,
) -> np.ndarray:
    """The matching cost (PatchMatch's: the mean of the ``top_k`` best sources' 1 - NCC) of
    the planes ``depth`` (N,), ``normal`` (N, 3) (reference frame, facing the camera) at the
    pixels ``(rows, cols)`` of the full-size reference view."""
    use_threading_layer()
    rows, cols = (np.ascontiguousarray(a, dtype=np.int64) for a in pixels)
    out = np.empty(len(rows), np.float64)
    if len(rows) == 0:
        return out
    level = _Level(ref, K_ref, srcs, K_srcs, poses, params)
    top_k = int(min(params.top_k, len(srcs)))
    _costs_at(
        rows,
        cols,
        np.ascontiguousarray(depth, dtype=np.float64),
        np.ascontiguousarray(normal, dtype=np.float64),
        out,
        *level.common,
        top_k,
    )
    return out
