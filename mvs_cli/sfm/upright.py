"""Upright models: the rotation that puts a self-calibrated model's z axis up.

An orientation from photos alone fixes the model only up to a similarity: the native mapper puts
its world frame at the first camera, so a street sequence can come out with the cameras' up 90
deg from +z, and every later artifact (dense points, mesh, exports, previews) inherits it. Here
gravity is estimated as photogrammetry tools do (COLMAP's ``model_orientation_aligner``,
OpenSfM's ``align_reconstruction`` with its horizontal prior): most photos are taken upright, so
the mean of the cameras' up vectors (``-y`` of each camera, in the world frame) is the up
direction. Where the cameras do not agree on an up (``|mean| < min_agreement``: photos turned
every way, or a nadir survey flown in alternating headings), the dominant plane of the sparse
points is the ground, its normal turned towards the cameras. The model is then rotated about
the origin by the smallest rotation taking that direction to +z (no scale, no shift).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

MIN_AGREEMENT = 0.5  # |mean of the unit up vectors| at which the cameras' up is trusted
PLANE_MIN_INLIER_FRACTION = 0.2  # of the points, for the dominant plane to be the ground
PLANE_TOLERANCE_REL = 0.01  # inlier distance, of the points' extent (1st-99th percentile)


@dataclass(frozen=True)
class UpEstimate:
    """The up direction found (unit, world frame), where it came from ("cameras", "plane" or
    "none": left as it was), and how far the model turns to put it at +z."""

    up: np.ndarray
    source: str
    agreement: float  # |mean| of the cameras' unit up vectors, 0-1
    tilt_deg: float  # angle between the found up and the model's +z before the rotation

    def rotation(self) -> np.ndarray:
        """The 3x3 rotation (new_from_old world) that takes ``up`` to +z."""
        return rotation_to_z(self.up)


def rotation_to_z(up: np.ndarray) -> np.ndarray:
    """The smallest rotation R with R @ up = +z (Rodrigues; a half turn about x when ``up`` is
    -z)."""
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(u, z)
    s, c = np.linalg.norm(axis), float(u @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def dominant_plane(
    xyz: np.ndarray, tolerance: float, iterations: int = 300, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(unit normal, a point on it, inlier fraction) of the plane through most of ``xyz``
    (within ``tolerance``), by RANSAC on three-point samples refined by least squares on the
    inliers; None for fewer than 3 points."""
    xyz = np.asarray(xyz, np.float64)
    if len(xyz) < 3:
        return None
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(xyz), (iterations, 3))
    a, b, c = xyz[idx[:, 0]], xyz[idx[:, 1]], xyz[idx[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-12
    if not ok.any():
        return None
    normals, a = normals[ok] / norms[ok, None], a[ok]
    # each candidate scored on at most 5000 of the points, in blocks of 50 candidates
    sample = xyz if len(xyz) <= 5000 else xyz[rng.choice(len(xyz), 5000, replace=False)]
    best, best_count = 0, -1
    for start in range(0, len(normals), 50):
        n_blk, a_blk = normals[start : start + 50], a[start : start + 50]
        d = np.abs(sample @ n_blk.T - np.einsum("kd,kd->k", a_blk, n_blk))  # (points, block)
        counts = (d < tolerance).sum(axis=0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best, best_count = start + k, int(counts[k])
    inliers = np.abs((xyz - a[best]) @ normals[best]) < tolerance
    centre = xyz[inliers].mean(axis=0)
    _, _, vt = np.linalg.svd(xyz[inliers] - centre, full_matrices=False)
    normal = vt[2]
    return normal, centre, float(inliers.mean())


def estimate_up(
    cam_from_world: list[np.ndarray], xyz: np.ndarray, min_agreement: float = MIN_AGREEMENT
) -> UpEstimate:
    """The up direction of a model from its cameras' poses (3x4 ``cam_from_world``) and its
    sparse points ``xyz`` (N, 3); see the module docstring."""
    R = np.array([np.asarray(T)[:, :3] for T in cam_from_world]).reshape(-1, 3, 3)
    if len(R) == 0:
        return UpEstimate(np.array([0.0, 0.0, 1.0]), "none", 0.0, 0.0)
    ups = -R[:, 1, :]  # each camera's -y axis in world coordinates
    mean_up = ups.mean(axis=0)
    agreement = float(np.linalg.norm(mean_up))
    centres = np.einsum("nji,nj->ni", R, -np.array([np.asarray(T)[:, 3] for T in cam_from_world]))
    up, source = None, "none"
    if agreement >= min_agreement:
        up, source = mean_up / agreement, "cameras"
    elif len(xyz) >= 3:
        lo, hi = np.percentile(xyz, [1, 99], axis=0)
        extent = float(np.max(hi - lo)) or 1.0
        plane = dominant_plane(xyz, PLANE_TOLERANCE_REL * extent)
        if plane is not None and plane[2] >= PLANE_MIN_INLIER_FRACTION:
            normal, on_plane, _ = plane
            above = float(np.mean((centres - on_plane) @ normal))
            up, source = (normal if above >= 0 else -normal), "plane"
    if up is None:
        log.info("sfm: the cameras agree on no up direction and no ground plane stands out")
        return UpEstimate(np.array([0.0, 0.0, 1.0]), "none", agreement, 0.0)
    tilt = float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0))))
    return UpEstimate(up, source, agreement, tilt)


def make_upright(rec: object) -> UpEstimate:
    """Rotate the pycolmap Reconstruction ``rec`` in place so that its up is +z (cameras and
    points; see :func:`estimate_up`); returns the estimate."""
    import pycolmap

    from mvs_cli.sfm.geometry import from_rigid

    images = [rec.images[i] for i in rec.reg_image_ids()]  # type: ignore[attr-defined]
    poses = [from_rigid(im.cam_from_world()) for im in images]
    xyz = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)  # type: ignore[attr-defined]
    est = estimate_up(poses, xyz)
    if est.source != "none":
        sim = pycolmap.Sim3d(1.0, pycolmap.Rotation3d(est.rotation()), np.zeros(3))
        rec.transform(sim)  # type: ignore[attr-defined]
    return est
