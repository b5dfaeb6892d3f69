"""Errors of two SfM models (COLMAP reconstructions): camera poses of B against A.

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
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pycolmap

from mvs_cli.errors import ModelMismatchError, UserInputError
from mvs_cli.eval.sfm.alignment import (
    _align,
    _common,
    _Poses,
    _poses,
    _scene_size,
    _zero_baseline,
    angle_between_deg,
    rotation_angle_deg,
)

log = logging.getLogger(__name__)

AUC_THRESHOLDS_DEG: tuple[int, ...] = (1, 2, 5, 10)
"""Thresholds (degrees) of the relative pose AUC reported in :class:`PairStats`."""

_PAIR_CHUNK = 65536  # pairs per vectorised chunk of the pair errors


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
