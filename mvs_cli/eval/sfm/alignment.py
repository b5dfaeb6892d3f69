"""Robust similarity alignment of two SfM models by their common images (matched by name).

Conventions: see :mod:`mvs_cli.eval.sfm`.

Alignment (see :func:`compare_models`)
    Two robust estimates are computed on the common images and one is kept:

    ``"centres"``
        MSAC (RANSAC with truncated quadratic cost) over minimal 3-point samples of camera
        centres, each solved with Umeyama's method; inlier threshold
        ``ransac_threshold_rel * scene_size_a``; the best sample is refined by refitting
        Umeyama on all its inliers until the inlier set is stable (local optimisation).
    ``"orientations+centres"``
        The rotation ``R_s`` is a robust average of the per-image estimates ``R_a_i.T @ R_b_i``
        (each maps B's world axes onto A's): the medoid of the estimates, then the chordal L2
        mean of those within ``max(1 deg, 3 x median distance)`` of it, refined once around
        that mean. Scale and translation then come from the camera centres with ``R_s``
        fixed: MSAC over 2-point samples and a least-squares refit on the inliers.

    Camera centres alone leave the rotation about the line through nearly collinear centres
    ill-conditioned (Strecha's fountain: a constant false rotation error on every image), and
    undetermined with two images or exactly collinear centres. The orientation estimate is
    kept when: there are 2 common images; no non-degenerate 3-point sample exists; the inlier
    centres are degenerate (second singular value of the centred positions below
    ``1e-3`` of the first); it has more inliers; or the rotation of the centre estimate is less
    well determined: its angular standard deviation about the weakest axis (position residual
    per coordinate / sqrt(sigma_2^2 + sigma_3^2) of the centred inlier centres) exceeds twice
    that of the orientation average (rotation residual per axis / sqrt(number of inliers)).
    Otherwise the centre estimate is kept (noise-free models). With realistic noise (1% of the
    scene size in position, 0.1 deg in rotation) the orientation estimate wins on both the
    Middlebury ring and the fountain, and its rotation errors are the images' own, not a
    constant offset. ``alignment["method"]`` and ``alignment["reason"]`` say which was kept
    and why. Both are deterministic for a given ``seed``.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pycolmap

from mvs_cli.errors import ModelMismatchError
from mvs_cli.sfm.geometry import rotation_angle_deg
from mvs_cli.sfm.geometry import umeyama as _umeyama

log = logging.getLogger(__name__)

_MAX_RANSAC_ITERS = 1000  # hypotheses; all subsets are enumerated when there are fewer
_LO_ITERS = 10  # refits of the local optimisation
_DEGENERATE_RATIO = 1e-3  # sigma_2 / sigma_1 of centred centres below this: collinear
_MIN_ROTATION_INLIER_DEG = 1.0  # lower bound of the rotation-averaging inlier threshold
_MEDOID_CANDIDATES = 500  # rotation estimates tried as medoid (all when fewer)
_ZERO_BASELINE_REL = 1e-9  # baseline below this fraction of the model's extent: zero


# --------------------------------------------------------------------------------------------
# Geometry helpers


def angle_between_deg(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle in degrees (0..180) between vectors ``u`` and ``v`` (``(..., 3)``, any length),
    as ``atan2(|u x v|, u . v)``: no arccos domain issue, accurate for tiny angles."""
    u = np.asarray(u, dtype=float)
    v = np.asarray(v, dtype=float)
    cross = np.linalg.norm(np.cross(u, v), axis=-1)
    return np.degrees(np.arctan2(cross, np.sum(u * v, axis=-1)))


def _project_to_rotation(M: np.ndarray) -> np.ndarray:
    """Closest rotation (Frobenius norm) to each ``(..., 3, 3)`` matrix."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    S = np.ones(U.shape[:-1])
    S[..., 2] = np.where(d == 0, 1.0, d)
    return (U * S[..., None, :]) @ Vt


def _singular_ratio(X: np.ndarray) -> tuple[float, np.ndarray]:
    """``sigma_2 / sigma_1`` and the singular values of the centred points ``X`` (n, 3)."""
    sv = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    if len(sv) < 3:
        sv = np.r_[sv, np.zeros(3 - len(sv))]
    return (float(sv[1] / sv[0]) if sv[0] > 0 else 0.0), sv


def _subsets(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """Index samples of size ``k`` out of ``n``: all of them when there are at most
    ``_MAX_RANSAC_ITERS``, else that many random ones with distinct entries."""
    if math.comb(n, k) <= _MAX_RANSAC_ITERS:
        return np.array(list(itertools.combinations(range(n), k)), dtype=np.intp).reshape(-1, k)
    idx = rng.integers(0, n, size=(3 * _MAX_RANSAC_ITERS, k))
    srt = np.sort(idx, axis=1)
    distinct = np.all(srt[:, 1:] != srt[:, :-1], axis=1)
    return idx[distinct][:_MAX_RANSAC_ITERS]


# --------------------------------------------------------------------------------------------
# Poses


@dataclass(frozen=True)
class _Poses:
    """Registered images of one model in a fixed order: cam_from_world ``R`` (n, 3, 3) and
    ``t`` (n, 3), centres ``c`` (n, 3), all in the model's world frame and units."""

    names: tuple[str, ...]
    R: np.ndarray
    t: np.ndarray
    c: np.ndarray


def _registered(rec: pycolmap.Reconstruction) -> dict[str, pycolmap.Image]:
    out: dict[str, pycolmap.Image] = {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        if im.name in out:
            raise ModelMismatchError(f"the model has two registered images named {im.name!r}")
        out[im.name] = im
    return out


def _poses(images: dict[str, pycolmap.Image], names: list[str] | tuple[str, ...]) -> _Poses:
    R = np.empty((len(names), 3, 3))
    t = np.empty((len(names), 3))
    for i, n in enumerate(names):
        pose = images[n].cam_from_world()
        R[i] = pose.rotation.matrix()
        t[i] = pose.translation
    c = -np.einsum("nji,nj->ni", R, t)
    return _Poses(tuple(names), R, t, c)


def _zero_baseline(c: np.ndarray) -> float:
    """Distances between centres ``c`` (n, 3) up to this one count as zero: a tiny fraction
    of the spread of the centres or of their magnitude (rounding of ``-R^T t``)."""
    spread = float(np.max(np.linalg.norm(c - c.mean(axis=0), axis=1)))
    return _ZERO_BASELINE_REL * max(spread, float(np.max(np.linalg.norm(c, axis=1))))


def _scene_size(c: np.ndarray) -> float:
    """Median distance of the centres ``c`` (n, 3) to their centroid."""
    return float(np.median(np.linalg.norm(c - c.mean(axis=0), axis=1)))


def _common(
    a: pycolmap.Reconstruction, b: pycolmap.Reconstruction
) -> tuple[dict[str, pycolmap.Image], dict[str, pycolmap.Image], list[str]]:
    ia, ib = _registered(a), _registered(b)
    common = sorted(set(ia) & set(ib))
    if len(common) < 2:
        raise ModelMismatchError(
            f"the models share {len(common)} registered image(s) by name "
            f"(A has {len(ia)}, B has {len(ib)}); at least 2 are needed to compare them"
        )
    return ia, ib, common


# --------------------------------------------------------------------------------------------
# Alignment


@dataclass
class _Fit:
    scale: float
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray  # bool (n,)
    method: str
    angular_std: float  # rad, uncertainty of R about its weakest axis (inf: unknown)
    extra: dict = field(default_factory=dict)


def _residuals(p: np.ndarray, q: np.ndarray, s: np.ndarray, R: np.ndarray, t: np.ndarray):
    """``|p - (s R q + t)|`` for hypotheses ``s`` (m,), ``R`` (m,3,3), ``t`` (m,3) and points
    ``p``, ``q`` (n, 3): returns (m, n)."""
    pred = s[:, None, None] * np.einsum("mij,nj->mni", R, q) + t[:, None, :]
    return np.linalg.norm(p[None] - pred, axis=2)


def _msac(
    p: np.ndarray,
    q: np.ndarray,
    s: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    thr: float,
) -> int:
    """Index of the hypothesis with the lowest truncated quadratic cost."""
    best, best_cost = -1, np.inf
    chunk = max(1, 2**18 // max(len(p), 1))
    for lo in range(0, len(s), chunk):
        r = _residuals(p, q, s[lo : lo + chunk], R[lo : lo + chunk], t[lo : lo + chunk])
        cost = np.minimum(r, thr) ** 2
        cost = cost.sum(axis=1)
        i = int(np.argmin(cost))
        if cost[i] < best_cost:
            best, best_cost = lo + i, float(cost[i])
    return best


def _local_optimisation(
    fit: Callable[[np.ndarray], tuple[float, np.ndarray, np.ndarray]],
    p: np.ndarray,
    q: np.ndarray,
    model: tuple[float, np.ndarray, np.ndarray],
    thr: float,
    min_inliers: int,
) -> tuple[tuple[float, np.ndarray, np.ndarray], np.ndarray]:
    """Refit ``fit(inlier_mask)`` on the inliers of ``model`` until the set is stable."""
    s, R, t = model
    inl = _residuals(p, q, np.array([s]), R[None], t[None])[0] <= thr
    if inl.sum() < min_inliers:
        return model, inl
    for _ in range(_LO_ITERS):
        cand = fit(inl)
        if not np.isfinite(cand[0]) or cand[0] <= 0:
            break
        new = _residuals(p, q, np.array([cand[0]]), cand[1][None], cand[2][None])[0] <= thr
        if new.sum() < min_inliers:
            break
        model = cand
        if np.array_equal(new, inl):
            break
        inl = new
    return model, inl


def _align_centres(
    p: np.ndarray, q: np.ndarray, thr: float, rng: np.random.Generator
) -> _Fit | None:
    """MSAC + Umeyama on centres ``p`` (A) and ``q`` (B). ``None`` when no sample of three
    non-collinear centres exists or the inliers are collinear."""
    n = len(p)
    if n < 3:
        return None
    idx = _subsets(n, 3, rng)
    P, Q = p[idx], q[idx]
    ok = np.ones(len(idx), dtype=bool)
    for X in (P, Q):
        sv = np.linalg.svd(X - X.mean(axis=1, keepdims=True), compute_uv=False)
        ok &= sv[:, 1] > _DEGENERATE_RATIO * sv[:, 0]
    if not ok.any():
        return None
    s, R, t = _umeyama(P[ok], Q[ok])
    good = np.isfinite(s) & (s > 0)
    if not good.any():
        return None
    s, R, t = s[good], R[good], t[good]
    b = _msac(p, q, s, R, t, thr)

    def fit(mask: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        s1, R1, t1 = _umeyama(p[mask][None], q[mask][None])
        return float(s1[0]), R1[0], t1[0]

    (sc, Rs, ts), inl = _local_optimisation(fit, p, q, (float(s[b]), R[b], t[b]), thr, 3)
    ratio, sv = _singular_ratio(p[inl])
    if inl.sum() < 3 or ratio < _DEGENERATE_RATIO:
        return None
    r = _residuals(p, q, np.array([sc]), Rs[None], ts[None])[0][inl]
    dof = 3 * int(inl.sum()) - 7
    spread = math.hypot(sv[1], sv[2])
    sigma = math.sqrt(float(np.sum(r**2)) / dof) if dof > 0 else math.inf
    std = sigma / spread if spread > 0 else math.inf
    return _Fit(sc, Rs, ts, inl, "centres", std)


def _average_rotations(D: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Robust average of rotations ``D`` (n, 3, 3): medoid, chordal L2 mean of the estimates
    within ``max(1 deg, 3 x median distance)``, refined once around that mean. Returns the
    mean and the inlier mask."""
    n = len(D)
    flat = D.reshape(n, 9)
    cand = np.arange(n) if n <= _MEDOID_CANDIDATES else rng.choice(n, _MEDOID_CANDIDATES, False)
    # trace(D_j^T D_i) = <D_i, D_j> (Frobenius); arccos clipped: only used to rank candidates
    cos = np.clip((flat[cand] @ flat.T - 1.0) / 2.0, -1.0, 1.0)
    dist = np.degrees(np.arccos(cos))
    mean = D[cand[int(np.argmin(np.median(dist, axis=1)))]]
    for _ in range(2):
        d = rotation_angle_deg(np.swapaxes(D, 1, 2) @ mean)
        thr = max(_MIN_ROTATION_INLIER_DEG, 3.0 * float(np.median(d)))
        inl = d <= thr
        mean = _project_to_rotation(D[inl].sum(axis=0))
    return mean, inl


def _align_orientations(
    p: np.ndarray, q: np.ndarray, D: np.ndarray, thr: float, rng: np.random.Generator
) -> _Fit:
    """Rotation from the orientations (robust average of ``D_i = R_a_i^T R_b_i``), then scale
    and translation from the centres ``p`` (A), ``q`` (B) with that rotation fixed (MSAC over
    2-point samples, least-squares refit on the inliers)."""
    n = len(p)
    Rs, rot_inl = _average_rotations(D, rng)
    qr = q @ Rs.T

    def fit(mask: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Least squares ``p ~ s qr + t`` on ``mask`` (scale 1 when B's centres coincide)."""
        pm, qm = p[mask].mean(axis=0), qr[mask].mean(axis=0)
        den = float(np.sum((qr[mask] - qm) ** 2))
        s = float(np.sum((p[mask] - pm) * (qr[mask] - qm)) / den) if den > 0 else 1.0
        return s, np.eye(3), pm - s * qm

    idx = _subsets(n, 2, rng)
    dq = qr[idx[:, 0]] - qr[idx[:, 1]]
    dp = p[idx[:, 0]] - p[idx[:, 1]]
    den = np.sum(dq**2, axis=1)
    scale_tol = _zero_baseline(q) ** 2
    ok = den > scale_tol
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.sum(dp * dq, axis=1) / den
    ok &= np.isfinite(s) & (s > 0)
    if ok.any():
        s, i = s[ok], idx[ok]
        t = (p[i[:, 0]] + p[i[:, 1]]) / 2 - s[:, None] * (qr[i[:, 0]] + qr[i[:, 1]]) / 2
        m = len(s)
        eye = np.broadcast_to(np.eye(3), (m, 3, 3))
        b = _msac(p, qr, s, eye, t, thr)
        model0 = (float(s[b]), np.eye(3), t[b])
    else:  # B's centres coincide: the scale is arbitrary, residuals do not depend on it
        model0 = (1.0, np.eye(3), p.mean(axis=0) - qr.mean(axis=0))

    (sc, _, ts), inl = _local_optimisation(fit, p, qr, model0, thr, min(2, n))
    k = int(rot_inl.sum())
    if k >= 2:
        phi = np.radians(rotation_angle_deg(np.swapaxes(D[rot_inl], 1, 2) @ Rs))
        std = math.sqrt(float(np.sum(phi**2)) / (3 * (k - 1))) / math.sqrt(k)
    else:
        std = math.inf
    return _Fit(sc, Rs, ts, inl, "orientations+centres", std, {"num_rotation_inliers": k})


def _align(pa: _Poses, pb: _Poses, thr: float, seed: int) -> tuple[_Fit, float]:
    """Similarity B -> A on common images (same order in ``pa`` and ``pb``); see the module
    docstring for the choice between the two estimates. Returns the fit and the collinearity
    ``sigma_2 / sigma_1`` of A's centred centres."""
    rng = np.random.default_rng(seed)
    collinearity, _ = _singular_ratio(pa.c)
    D = np.swapaxes(pa.R, 1, 2) @ pb.R  # R_a_i^T R_b_i: B's world axes -> A's
    centre = _align_centres(pa.c, pb.c, thr, rng)
    orient = _align_orientations(pa.c, pb.c, D, thr, rng)
    if centre is None:
        why = "centres degenerate (2 images or collinear)"
        chosen = orient
    elif orient.inliers.sum() > centre.inliers.sum():
        why = (
            f"more inliers with the orientation rotation ({int(orient.inliers.sum())} vs "
            f"{int(centre.inliers.sum())})"
        )
        chosen = orient
    elif centre.angular_std > 2.0 * orient.angular_std + 1e-9:
        why = (
            f"orientations fix the rotation better: std {math.degrees(orient.angular_std):.2g} "
            f"deg vs {math.degrees(centre.angular_std):.2g} deg from centres"
        )
        chosen = orient
    else:
        why = "centres well conditioned"
        chosen = centre
    log.debug(
        "aligned B to A with %s (%s): %d/%d inliers, scale %.6g",
        chosen.method,
        why,
        int(chosen.inliers.sum()),
        len(pa.c),
        chosen.scale,
    )
    chosen.extra["reason"] = why
    return chosen, collinearity
