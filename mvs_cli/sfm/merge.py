"""Merging a model into another that shares images or points with it (native engine).

A model that starts from the images an earlier model could not register may register some of
that model's images too. The two then share images (one pose in each) and tracks (one point in
each). The similarity ``x_a = s R x_b + t`` from B's frame to A's is fitted to those shared
3D positions, the centres of the shared images and the shared points, robustly: RANSAC over
minimal samples of three (Umeyama's closed form), an inlier lies within ``merge_max_rel_error``
of its distance to A's nearest camera, and a refit on the inliers. The merge is refused unless

- every shared image's orientation in B, carried into A's frame, is within
  ``merge_max_rotation_deg`` of its orientation in A (a wrong similarity, or one of the models
  wrong about an image, shows there first), and
- there are at least ``merge_min_common`` inlier correspondences, one of them a shared image
  (or three shared images).

Merging carries B's images that A lacks, their cameras, and B's points that A lacks into A;
the registration steps then run for the new images (track completion, triangulation) and a
global bundle adjustment with retriangulation and filtering adjusts everything together.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mvs_cli.config import SfmConfig
from mvs_cli.sfm import geometry
from mvs_cli.sfm.model import Model, Observations, copy_camera

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Similarity:
    """``x_a = scale * rotation @ x_b + translation``."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.scale * x @ self.rotation.T + self.translation

    def pose(self, cam_from_b: np.ndarray) -> np.ndarray:
        """A camera's 3x4 pose in B's frame as a pose in A's frame (A's scale)."""
        R_i, t_i = cam_from_b[:, :3], cam_from_b[:, 3]
        R = R_i @ self.rotation.T
        return np.c_[R, self.scale * t_i - R @ self.translation]


def umeyama(xa: np.ndarray, xb: np.ndarray) -> Similarity | None:
    """The least-squares similarity mapping ``xb`` (N, 3) onto ``xa``
    (:func:`mvs_cli.sfm.geometry.umeyama`); None when degenerate."""
    s, R, t = geometry.umeyama(xa[None], xb[None])
    if not (np.isfinite(s[0]) and s[0] > 0):
        return None
    return Similarity(float(s[0]), R[0], t[0])


def robust_similarity(
    xa: np.ndarray,
    xb: np.ndarray,
    tolerance: np.ndarray,
    rng: np.random.Generator,
    iterations: int = 300,
) -> tuple[Similarity, np.ndarray] | None:
    """RANSAC over triples, then a refit on the inliers: (similarity, inlier mask); an
    inlier's error is within its ``tolerance`` (N,). The triples are solved and scored in
    batches (a triple that repeats a point is degenerate and scores nothing)."""
    n = len(xa)
    if n < 3:
        return None
    best: np.ndarray | None = None
    batch = max(1, min(iterations, 2_000_000 // max(n, 1)))  # about 50 MB of residuals
    for start in range(0, iterations, batch):
        m = min(batch, iterations - start)
        sample = rng.integers(0, n, size=(m, 3))
        distinct = (
            (sample[:, 0] != sample[:, 1])
            & (sample[:, 0] != sample[:, 2])
            & (sample[:, 1] != sample[:, 2])
        )
        with np.errstate(invalid="ignore"):
            sc, R, t = geometry.umeyama(xa[sample], xb[sample])
        ok = distinct & np.isfinite(sc) & (sc > 0)
        if not ok.any():
            continue
        sc, R, t = sc[ok], R[ok], t[ok]
        moved = sc[:, None, None] * np.einsum("nj,mij->mni", xb, R) + t[:, None, :]
        inl = np.linalg.norm(moved - xa[None], axis=2) <= tolerance[None]
        counts = inl.sum(axis=1)
        k = int(np.argmax(counts))  # the first of the best, as a sequential loop keeps
        if best is None or counts[k] > best.sum():
            best = inl[k]
    if best is None or best.sum() < 3:
        return None
    for _ in range(3):  # refit on the inliers until they stop changing
        sim = umeyama(xa[best], xb[best])
        if sim is None:
            return None
        inl = np.linalg.norm(sim.apply(xb) - xa, axis=1) <= tolerance
        if inl.sum() < 3 or (inl == best).all():
            break
        best = inl
    return sim, best


def _centre(pose: np.ndarray) -> np.ndarray:
    return -pose[:, :3].T @ pose[:, 3]


def align(a: Model, b: Model, cfg: SfmConfig, rng: np.random.Generator) -> Similarity | None:
    """The similarity from ``b``'s frame to ``a``'s, or None when the models do not agree well
    enough to merge (see the module's doc)."""
    shared = sorted(set(a.poses) & set(b.poses))
    points = np.flatnonzero(a.triangulated & b.triangulated)
    if not shared and len(points) < cfg.merge_min_common:
        return None
    ca = np.array([_centre(a.poses[i]) for i in shared]).reshape(-1, 3)
    cb = np.array([_centre(b.poses[i]) for i in shared]).reshape(-1, 3)
    xa = np.concatenate([ca, a.X[points]])
    xb = np.concatenate([cb, b.X[points]])
    centres_a = np.array([_centre(p) for p in a.poses.values()])
    # each correspondence may be off by a fraction of its distance to A's nearest camera
    near = np.linalg.norm(xa[:, None, :] - centres_a[None], axis=2)
    near = np.where(near > 0, near, np.inf).min(axis=1)
    scale = np.median(np.linalg.norm(centres_a - centres_a.mean(0), axis=1))
    near = np.where(np.isfinite(near), near, scale)  # a shared centre: A's scene scale
    fit = robust_similarity(xa, xb, cfg.merge_max_rel_error * near, rng)
    if fit is None:
        return None
    sim, inl = fit
    n_images = int(inl[: len(shared)].sum())
    enough = (n_images >= 1 and inl.sum() >= cfg.merge_min_common) or n_images >= 3
    if not enough:
        log.debug(
            "merge: %d shared images, %d points, %d inliers (%d images): too few",
            len(shared),
            len(points),
            int(inl.sum()),
            n_images,
        )
        return None
    for i in shared:
        err = float(geometry.rotation_angle_deg(sim.pose(b.poses[i])[:, :3] @ a.poses[i][:, :3].T))
        if err > cfg.merge_max_rotation_deg:
            log.debug("merge: image %d turns by %.2f deg between the models: refused", i, err)
            return None
    return sim


def merge_into(a: Model, b: Model, sim: Similarity, obs: Observations) -> list[int]:
    """Carry ``b``'s images, cameras and points that ``a`` lacks into ``a`` (``b``'s frame
    mapped by ``sim``); returns the image ids added. The caller completes their tracks,
    triangulates and adjusts."""
    new = sorted(set(b.poses) - set(a.poses))
    for i in new:
        a.poses[i] = sim.pose(b.poses[i])
    for cid, cam in b.cameras.items():
        if cid not in a.cameras:
            a.cameras[cid] = copy_camera(cam)
    carried = b.triangulated & ~a.triangulated
    a.X[carried] = sim.apply(b.X[carried])
    a.triangulated |= carried
    if a.moved is not None:
        a.moved[carried] = True
    # observations: B's inliers of the points carried over (in any image now in A), and of
    # the new images for every point (the filter after adjustment drops those that disagree)
    in_new = np.isin(obs.image, new)
    take = (carried[obs.track] | in_new) & b.inlier[obs.order]
    take &= np.isin(obs.image, list(a.poses))
    a.inlier[obs.order[take]] = True
    return new
