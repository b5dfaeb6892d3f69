"""Comparison of two SfM models (COLMAP reconstructions): camera poses of B against A.

Conventions are COLMAP's:

* ``image.cam_from_world()`` is ``(R, t)`` with ``x_cam = R @ x_world + t``; the camera centre
  in world coordinates is ``c = -R.T @ t``.
* Images are matched **by name**, never by id; only registered images (``image.has_pose``)
  count.
* The alignment is a similarity ``b_to_a``: ``x_a = s * R_s @ x_b + t_s``. Under it, B's camera
  gets the rotation ``R_b @ R_s.T`` (cam_from_world, A's world) and the centre
  ``s * R_s @ c_b + t_s`` (A's units).

Two families of errors are reported:

* **after alignment** (per image): rotation error = angle of ``R_a @ (R_b @ R_s.T).T`` in degrees,
  position error = ``|c_a - (s R_s c_b + t_s)|`` in A's units, and the same divided by
  :attr:`ModelComparison.scene_size_a`.
* **alignment-free** (per pair of images, as in COLMAP's / ETH3D's benchmarks and the relative
  pose AUC of image matching benchmarks): relative rotation error and relative translation
  direction error, see :func:`relative_pose_errors`.

Scene size
    ``scene_size_a`` is the median distance of A's registered camera centres (all of them, not
    only the common ones) to their centroid, in A's units. It is a property of A alone, so the
    relative errors of several models B compared with the same A share one denominator, and a
    median is not moved by a few far cameras.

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
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from mvs_cli.errors import UserInputError

logger = logging.getLogger(__name__)

AUC_THRESHOLDS_DEG: tuple[int, ...] = (1, 2, 5, 10)
"""Thresholds (degrees) of the relative pose AUC reported in :class:`PairStats`."""

_MAX_RANSAC_ITERS = 1000  # hypotheses; all subsets are enumerated when there are fewer
_LO_ITERS = 10  # refits of the local optimisation
_DEGENERATE_RATIO = 1e-3  # sigma_2 / sigma_1 of centred centres below this: collinear
_MIN_ROTATION_INLIER_DEG = 1.0  # lower bound of the rotation-averaging inlier threshold
_MEDOID_CANDIDATES = 500  # rotation estimates tried as medoid (all when fewer)
_PAIR_CHUNK = 65536  # pairs per vectorised chunk of the pair errors
_ZERO_BASELINE_REL = 1e-9  # baseline below this fraction of the model's extent: zero


class ModelMismatchError(UserInputError):
    """The two models cannot be compared (fewer than two common registered images, or
    degenerate camera positions)."""


# --------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True)
class ImageError:
    """Errors of one common image after aligning B to A.

    ``rotation_error_deg``: angle of ``R_a (R_b R_s^T)^T`` (cam_from_world rotations), degrees.
    ``position_error``: distance between A's camera centre and B's aligned centre, A's units.
    ``position_error_rel``: ``position_error / scene_size_a``.
    """

    name: str
    rotation_error_deg: float
    position_error: float
    position_error_rel: float


@dataclass(frozen=True)
class PairStats:
    """Alignment-free errors over all pairs of common images (see :func:`relative_pose_errors`).

    ``num_pairs`` counts every pair; the direction statistics only use pairs with a non-zero
    baseline in both models (``nan`` when there is none). ``auc`` maps a threshold in degrees
    (1, 2, 5, 10) to the area under the recall curve of the pair error
    ``max(rotation, direction)``, in [0, 1].
    """

    num_pairs: int
    rotation_median_deg: float
    rotation_max_deg: float
    direction_median_deg: float
    direction_max_deg: float
    auc: dict[int, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ModelComparison:
    """Result of :func:`compare_models`: model B's cameras against model A's.

    ``scene_size_a``: median distance of A's registered camera centres to their centroid, A's
    units. ``alignment``: the similarity B -> A (``x_a = scale * rotation @ x_b + translation``)
    with ``method``, ``num_inliers``, ``inlier_threshold`` (A's units), ``outliers`` (names)
    and ``collinearity`` (sigma_2 / sigma_1 of A's centred common centres; 0 = on a line).
    Position errors are in A's units, ``*_rel`` ones divided by ``scene_size_a``.
    """

    num_images_a: int
    num_images_b: int
    num_common: int
    only_in_a: tuple[str, ...]
    only_in_b: tuple[str, ...]
    scene_size_a: float
    alignment: dict
    per_image: tuple[ImageError, ...]
    rotation_median_deg: float
    rotation_max_deg: float
    position_median: float
    position_max: float
    position_median_rel: float
    position_max_rel: float
    pairs: PairStats

    def to_dict(self) -> dict:
        """A JSON-able dict (tuples become lists, ``nan`` / ``inf`` become ``None``)."""
        pairs = {
            "num_pairs": self.pairs.num_pairs,
            "rotation_median_deg": self.pairs.rotation_median_deg,
            "rotation_max_deg": self.pairs.rotation_max_deg,
            "direction_median_deg": self.pairs.direction_median_deg,
            "direction_max_deg": self.pairs.direction_max_deg,
            "auc": {int(k): v for k, v in self.pairs.auc.items()},
        }
        out = {
            "num_images_a": self.num_images_a,
            "num_images_b": self.num_images_b,
            "num_common": self.num_common,
            "only_in_a": list(self.only_in_a),
            "only_in_b": list(self.only_in_b),
            "scene_size_a": self.scene_size_a,
            "alignment": self.alignment,
            "per_image": [
                {
                    "name": e.name,
                    "rotation_error_deg": e.rotation_error_deg,
                    "position_error": e.position_error,
                    "position_error_rel": e.position_error_rel,
                }
                for e in self.per_image
            ],
            "rotation_median_deg": self.rotation_median_deg,
            "rotation_max_deg": self.rotation_max_deg,
            "position_median": self.position_median,
            "position_max": self.position_max,
            "position_median_rel": self.position_median_rel,
            "position_max_rel": self.position_max_rel,
            "pairs": pairs,
        }
        return _jsonable(out)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


# --------------------------------------------------------------------------------------------
# Loading


_MODEL_FILES = ("cameras", "images", "points3D")


def _has_model_files(folder: Path) -> bool:
    return all(
        (folder / f"{n}.bin").is_file() or (folder / f"{n}.txt").is_file() for n in _MODEL_FILES
    )


def load_model(path: Path) -> pycolmap.Reconstruction:
    """Read a COLMAP model folder (binary ``*.bin`` or text ``*.txt``; binary is preferred when
    both exist). Raises :class:`UserInputError` with a one-line message naming ``path`` when
    the folder is missing, holds no model, cannot be parsed, or has no registered image."""
    path = Path(path)
    if not path.exists():
        raise UserInputError(f"model folder {path} does not exist")
    if not path.is_dir():
        raise UserInputError(f"model path {path} is not a folder (expected a COLMAP model folder)")
    if not _has_model_files(path):
        subs = sorted(p.name for p in path.iterdir() if p.is_dir() and _has_model_files(p))
        hint = f"; it has models in subfolders {', '.join(subs)}: pass one of them" if subs else ""
        raise UserInputError(
            f"{path} holds no COLMAP model (cameras, images, points3D .bin or .txt){hint}"
        )
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as exc:  # pycolmap raises ValueError / RuntimeError on bad files
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise UserInputError(f"cannot read the COLMAP model in {path}: {first}") from exc
    if not any(im.has_pose for im in rec.images.values()):
        raise UserInputError(f"the COLMAP model in {path} has no registered image")
    logger.debug("loaded %s: %d images, %d points", path, rec.num_images(), rec.num_points3D())
    return rec


# --------------------------------------------------------------------------------------------
# Geometry helpers


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle in degrees (0..180) of rotation matrices ``R`` of shape ``(..., 3, 3)``.

    Uses ``atan2(|axis part|, trace - 1)`` (``|R - R^T|`` gives ``2 sin``, ``trace - 1`` gives
    ``2 cos``): accurate near 0 and 180 degrees, and, unlike ``arccos((trace - 1) / 2)``, it
    never leaves its domain when rounding pushes the trace above 3 or below -1.
    """
    R = np.asarray(R, dtype=float)
    v = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.degrees(np.arctan2(np.linalg.norm(v, axis=-1), tr - 1.0))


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


def _umeyama(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched Umeyama: for point sets ``P``, ``Q`` of shape ``(m, k, 3)``, the similarity
    minimising ``sum |P - (s R Q + t)|^2``. Returns ``s`` (m,), ``R`` (m, 3, 3), ``t`` (m, 3);
    ``s`` is ``nan`` where ``Q``'s points coincide."""
    k = P.shape[1]
    mp, mq = P.mean(axis=1), Q.mean(axis=1)
    Pc, Qc = P - mp[:, None], Q - mq[:, None]
    cov = np.einsum("mki,mkj->mij", Pc, Qc) / k
    U, D, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    d[d == 0] = 1.0
    S = np.ones((len(P), 3))
    S[:, 2] = d
    R = (U * S[:, None, :]) @ Vt
    var_q = np.einsum("mki,mki->m", Qc, Qc) / k
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(var_q > 0, np.sum(D * S, axis=1) / var_q, np.nan)
    t = mp - s[:, None] * np.einsum("mij,mj->mi", R, mq)
    return s, R, t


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
    logger.debug(
        "aligned B to A with %s (%s): %d/%d inliers, scale %.6g",
        chosen.method,
        why,
        int(chosen.inliers.sum()),
        len(pa.c),
        chosen.scale,
    )
    chosen.extra["reason"] = why
    return chosen, collinearity


# --------------------------------------------------------------------------------------------
# Pair errors


def pose_auc(errors_deg: np.ndarray, thresholds_deg=AUC_THRESHOLDS_DEG) -> dict[int, float]:
    """Area under the recall-vs-error curve up to each threshold, divided by it (in [0, 1]).

    The standard formula (SuperGlue, image matching benchmarks): sort the errors, recall of
    the k-th smallest is k / N, prepend the origin (0, 0), integrate with the trapezoid rule up
    to the last error below the threshold, continue flat at that recall to the threshold, and
    divide by the threshold. ``nan`` errors count as failures (infinite error).
    """
    e = np.asarray(errors_deg, dtype=float).ravel()
    e = np.where(np.isnan(e), np.inf, e)
    if e.size == 0:
        return {int(t): 0.0 for t in thresholds_deg}
    e = np.sort(e)
    recall = np.arange(1, e.size + 1) / e.size
    e = np.r_[0.0, e]
    recall = np.r_[0.0, recall]
    out: dict[int, float] = {}
    for thr in thresholds_deg:
        last = int(np.searchsorted(e, thr))
        r = np.r_[recall[:last], recall[last - 1]]
        x = np.r_[e[:last], thr]
        area = float(np.sum((x[1:] - x[:-1]) * (r[1:] + r[:-1]) / 2.0))
        out[int(thr)] = area / float(thr)
    return out


def _pair_errors(pa: _Poses, pb: _Poses) -> tuple[np.ndarray, np.ndarray]:
    """Relative rotation and translation direction errors (degrees) of every pair ``i < j``
    of common images; direction ``nan`` where either model's baseline is zero."""
    n = len(pa.names)
    first, second = np.triu_indices(n, 1)
    D = np.swapaxes(pa.R, 1, 2) @ pb.R  # D_i = R_a_i^T R_b_i
    tol_a, tol_b = _zero_baseline(pa.c), _zero_baseline(pb.c)
    rot = np.empty(len(first))
    dirn = np.empty(len(first))
    for lo in range(0, len(first), _PAIR_CHUNK):
        i, j = first[lo : lo + _PAIR_CHUNK], second[lo : lo + _PAIR_CHUNK]
        # R_ij^a (R_ij^b)^T = R_j^a D_i R_j^bT, conjugate to D_j^T D_i: same angle
        rot[lo : lo + len(i)] = rotation_angle_deg(np.swapaxes(D[j], 1, 2) @ D[i])
        # t_ij = t_j - R_ij t_i = R_j (c_i - c_j): direction from j to i in camera j's frame
        ba = pa.c[i] - pa.c[j]
        bb = pb.c[i] - pb.c[j]
        ua = np.einsum("nij,nj->ni", pa.R[j], ba)
        ub = np.einsum("nij,nj->ni", pb.R[j], bb)
        d = angle_between_deg(ua, ub)
        zero = (np.linalg.norm(ba, axis=1) <= tol_a) | (np.linalg.norm(bb, axis=1) <= tol_b)
        d[zero] = np.nan
        dirn[lo : lo + len(i)] = d
    return rot, dirn


def _nanstat(x: np.ndarray, fn: Callable[[np.ndarray], Any]) -> float:
    x = x[~np.isnan(x)]
    return float(fn(x)) if x.size else math.nan


def _pair_stats(pa: _Poses, pb: _Poses) -> PairStats:
    rot, dirn = _pair_errors(pa, pb)
    err = np.fmax(rot, dirn)  # zero-baseline pairs: the rotation error alone
    return PairStats(
        num_pairs=len(rot),
        rotation_median_deg=float(np.median(rot)),
        rotation_max_deg=float(np.max(rot)),
        direction_median_deg=_nanstat(dirn, np.median),
        direction_max_deg=_nanstat(dirn, np.max),
        auc=pose_auc(err),
    )


def relative_pose_errors(a: pycolmap.Reconstruction, b: pycolmap.Reconstruction) -> PairStats:
    """Alignment-free errors over every pair ``(i, j)`` of images registered in both models
    (matched by name).

    With cam_from_world ``(R, t)``: relative rotation ``R_ij = R_j R_i^T`` and error
    ``angle(R_ij^a (R_ij^b)^T)``; relative translation ``t_ij = t_j - R_ij t_i`` and error the
    angle (0..180 deg) between A's and B's directions, skipped for pairs with a zero baseline
    in either model. The pair error ``max(rotation, direction)`` (the rotation alone for
    zero-baseline pairs) feeds the AUC at 1, 2, 5 and 10 degrees. Vectorised over pairs.
    Raises :class:`ModelMismatchError` with fewer than 2 common images.
    """
    ia, ib, common = _common(a, b)
    return _pair_stats(_poses(ia, common), _poses(ib, common))


# --------------------------------------------------------------------------------------------
# Comparison


def compare_models(
    a: pycolmap.Reconstruction,
    b: pycolmap.Reconstruction,
    *,
    ransac_threshold_rel: float = 0.05,
    seed: int = 0,
) -> ModelComparison:
    """Compare model B's cameras with model A's (A is the reference, e.g. ground truth).

    Images are matched by name among registered images. B is aligned to A by a robust
    similarity (see the module docstring; inlier threshold ``ransac_threshold_rel *
    scene_size_a`` in A's units, deterministic for ``seed``), then per-image rotation errors
    (degrees) and position errors (A's units and relative to ``scene_size_a``) are measured;
    alignment-free pair errors come from :func:`relative_pose_errors`.

    Raises :class:`ModelMismatchError` with fewer than 2 common registered images or when A's
    camera centres all coincide; :class:`UserInputError` for a non-positive threshold.
    """
    if not (ransac_threshold_rel > 0 and math.isfinite(ransac_threshold_rel)):
        raise UserInputError(f"the RANSAC threshold must be positive, got {ransac_threshold_rel}")
    ia, ib, common = _common(a, b)
    all_a = _poses(ia, sorted(ia))
    scene_size = _scene_size(all_a.c)
    extent = float(np.max(np.linalg.norm(all_a.c, axis=1)))
    if not scene_size > 1e-12 * max(extent, 1e-300):
        raise ModelMismatchError(
            "the camera centres of model A (nearly) coincide: positions cannot be compared"
        )
    pa, pb = _poses(ia, common), _poses(ib, common)
    thr = ransac_threshold_rel * scene_size
    fit, collinearity = _align(pa, pb, thr, seed)

    Rb_al = pb.R @ fit.R.T  # B's cam_from_world rotations in A's world
    rot_err = rotation_angle_deg(pa.R @ np.swapaxes(Rb_al, 1, 2))
    cb_al = fit.scale * pb.c @ fit.R.T + fit.t
    pos_err = np.linalg.norm(pa.c - cb_al, axis=1)
    rel = pos_err / scene_size
    per_image = tuple(
        ImageError(n, float(r), float(p), float(q))
        for n, r, p, q in zip(common, rot_err, pos_err, rel, strict=True)
    )
    alignment = {
        "method": fit.method,
        "reason": fit.extra.get("reason", ""),
        "scale": float(fit.scale),
        "rotation": fit.R.tolist(),
        "translation": fit.t.tolist(),
        "num_inliers": int(fit.inliers.sum()),
        "inlier_threshold": float(thr),
        "outliers": [n for n, ok in zip(common, fit.inliers, strict=True) if not ok],
        "collinearity": float(collinearity),
    }
    if "num_rotation_inliers" in fit.extra:
        alignment["num_rotation_inliers"] = int(fit.extra["num_rotation_inliers"])
    return ModelComparison(
        num_images_a=len(ia),
        num_images_b=len(ib),
        num_common=len(common),
        only_in_a=tuple(sorted(set(ia) - set(ib))),
        only_in_b=tuple(sorted(set(ib) - set(ia))),
        scene_size_a=scene_size,
        alignment=alignment,
        per_image=per_image,
        rotation_median_deg=float(np.median(rot_err)),
        rotation_max_deg=float(np.max(rot_err)),
        position_median=float(np.median(pos_err)),
        position_max=float(np.max(pos_err)),
        position_median_rel=float(np.median(rel)),
        position_max_rel=float(np.max(rel)),
        pairs=_pair_stats(pa, pb),
    )


# --------------------------------------------------------------------------------------------
# Reporting


def _fmt(x: float, spec: str = ".4g") -> str:
    return "n/a" if not math.isfinite(x) else format(x, spec)


def _names(names: tuple[str, ...], limit: int = 8) -> str:
    if not names:
        return "-"
    shown = ", ".join(names[:limit])
    return shown + (f", ... (+{len(names) - limit} more)" if len(names) > limit else "")


def format_comparison(
    c: ModelComparison, label_a: str = "A", label_b: str = "B", per_image: bool = True
) -> str:
    """A plain-text report for the terminal: registration sets, alignment, error summaries,
    pair AUCs and (``per_image``) one row per common image."""
    al = c.alignment
    lines = [
        f"{label_b} vs {label_a}: {c.num_images_b} vs {c.num_images_a} registered images, "
        f"{c.num_common} in common",
        f"  only in {label_a} ({len(c.only_in_a)}): {_names(c.only_in_a)}",
        f"  only in {label_b} ({len(c.only_in_b)}): {_names(c.only_in_b)}",
        f"  scene size of {label_a} (median camera distance to centroid): {_fmt(c.scene_size_a)}",
        f"Alignment {label_b} -> {label_a}: {al['method']} ({al.get('reason', '')}), "
        f"scale {_fmt(al['scale'], '.6g')}, {al['num_inliers']}/{c.num_common} inliers "
        f"(threshold {_fmt(al['inlier_threshold'])})",
    ]
    if al.get("outliers"):
        lines.append(f"  outliers: {_names(tuple(al['outliers']))}")
    w = 30
    lines += [
        "",
        f"{'after alignment':<{w}}{'median':>12}{'max':>12}",
        f"{'  rotation [deg]':<{w}}{_fmt(c.rotation_median_deg):>12}{_fmt(c.rotation_max_deg):>12}",
        f"{'  position [' + label_a + ' units]':<{w}}"
        f"{_fmt(c.position_median):>12}{_fmt(c.position_max):>12}",
        f"{'  position [/ scene size]':<{w}}"
        f"{_fmt(c.position_median_rel):>12}{_fmt(c.position_max_rel):>12}",
        "",
        f"{f'pairs ({c.pairs.num_pairs}, alignment-free)':<{w}}{'median':>12}{'max':>12}",
        f"{'  relative rotation [deg]':<{w}}"
        f"{_fmt(c.pairs.rotation_median_deg):>12}{_fmt(c.pairs.rotation_max_deg):>12}",
        f"{'  translation direction [deg]':<{w}}"
        f"{_fmt(c.pairs.direction_median_deg):>12}{_fmt(c.pairs.direction_max_deg):>12}",
        "  AUC of max(rotation, direction): "
        + ", ".join(f"@{k} deg {_fmt(v, '.3f')}" for k, v in sorted(c.pairs.auc.items())),
    ]
    if per_image:
        nw = max([len("image")] + [len(e.name) for e in c.per_image])
        lines += ["", f"{'image':<{nw}}  {'rot [deg]':>10}  {'pos':>10}  {'pos [rel]':>10}"]
        for e in c.per_image:
            lines.append(
                f"{e.name:<{nw}}  {_fmt(e.rotation_error_deg):>10}  "
                f"{_fmt(e.position_error):>10}  {_fmt(e.position_error_rel):>10}"
            )
    return "\n".join(lines)


def exceeds(
    c: ModelComparison, max_rotation_deg: float | None, max_position: float | None
) -> list[str]:
    """Reasons (one line each) why ``c`` fails the thresholds; empty when it passes.

    ``max_rotation_deg``: largest allowed per-image rotation error after alignment, degrees.
    ``max_position``: largest allowed per-image position error after alignment, in A's units.
    ``None`` skips that check. Every image counts, outliers of the alignment included.
    """
    reasons: list[str] = []
    checks = (
        (max_rotation_deg, "rotation", lambda e: e.rotation_error_deg, " deg"),
        (max_position, "position", lambda e: e.position_error, ""),
    )
    for limit, what, get, unit in checks:
        if limit is None:
            continue
        bad = [e for e in c.per_image if not get(e) <= limit]  # nan counts as bad
        if bad:
            worst = max(bad, key=lambda e: (math.isnan(get(e)), get(e)))
            reasons.append(
                f"{len(bad)} of {c.num_common} images exceed the {what} error limit "
                f"{limit:g}{unit} (worst: {worst.name}, {_fmt(get(worst))}{unit})"
            )
    return reasons
