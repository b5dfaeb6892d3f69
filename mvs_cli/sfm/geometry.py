"""Vectorised multi-view geometry for the SfM engine.

Poses are ``cam_from_world`` as 3 x 4 arrays ``[R | t]`` (x_cam = R x_world + t); camera
centres ``c = -R^T t``. Pixel coordinates follow COLMAP (top-left pixel centre at 0.5, 0.5).
Angles are in radians unless a name says ``_deg``.
"""

from __future__ import annotations

import numpy as np
import pycolmap


def to_rigid(pose: np.ndarray) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(np.ascontiguousarray(pose, dtype=np.float64))


def from_rigid(rigid: pycolmap.Rigid3d) -> np.ndarray:
    return np.asarray(rigid.matrix(), dtype=np.float64).copy()


def _sum_by(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(n, K) sums of the rows of ``values`` (M, K) grouped by ``index`` (faster than add.at)."""
    return np.stack(
        [np.bincount(index, values[:, k], minlength=n) for k in range(values.shape[1])], axis=1
    )


def triangulate_midpoint(
    track_index: np.ndarray, origins: np.ndarray, directions: np.ndarray, num_tracks: int
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares intersection of rays grouped by track.

    Minimises the sum of squared distances of X to each ray of its track: with P = I - d d^T,
    X = (sum P)^-1 (sum P c). Returns (X (T, 3), well_conditioned (T,)).
    """
    d = directions
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # (M, 3, 3)
    A = _sum_by(track_index, P.reshape(-1, 9), num_tracks).reshape(-1, 3, 3)
    b = _sum_by(track_index, np.einsum("mij,mj->mi", P, origins), num_tracks)
    det = np.linalg.det(A)
    ok = det > 1e-12
    X = np.full((num_tracks, 3), np.nan)
    if ok.any():
        X[ok] = np.linalg.solve(A[ok], b[ok][:, :, None])[:, :, 0]
    return X, ok


def max_pair_angle(
    track_index: np.ndarray, origins: np.ndarray, X: np.ndarray, num_tracks: int
) -> np.ndarray:
    """Largest angle (rad) at each track's point between the rays to two of its cameras.

    ``track_index`` (M,) groups observations; ``origins`` (M, 3) are their camera centres.
    """
    u = origins - X[track_index]
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    order = np.argsort(track_index, kind="stable")
    ti, u = track_index[order], u[order]
    counts = np.bincount(ti, minlength=num_tracks)
    starts = np.concatenate([[0], np.cumsum(counts)])
    out = np.zeros(num_tracks)
    for k in np.unique(counts[counts >= 2]):
        tracks = np.flatnonzero(counts == k)
        idx = starts[tracks][:, None] + np.arange(k)[None]
        U = u[idx]  # (n, k, 3)
        cos = np.einsum("nid,njd->nij", U, U)
        out[tracks] = np.arccos(np.clip(cos.min(axis=(1, 2)), -1.0, 1.0))
    return out


def pyramid_score(xy: np.ndarray, width: int, height: int, levels: int = 6) -> float:
    """COLMAP's visibility pyramid score: occupied cells of 2^l x 2^l grids, weighted by 2^l.

    Rewards many points that are also well spread over the image.
    """
    if len(xy) == 0:
        return 0.0
    score = 0.0
    u = np.clip(xy[:, 0] / width, 0.0, 1.0 - 1e-9)
    v = np.clip(xy[:, 1] / height, 0.0, 1.0 - 1e-9)
    for level in range(1, levels + 1):
        n = 2**level
        cells = (u * n).astype(np.int64) * n + (v * n).astype(np.int64)
        score += len(np.unique(cells)) * n
    return score


def grid_coverage(xy: np.ndarray, width: int, height: int, cells: int = 8) -> float:
    """Fraction of the cells of a ``cells x cells`` grid holding at least one point."""
    if len(xy) == 0:
        return 0.0
    u = np.clip((xy[:, 0] / width * cells).astype(np.int64), 0, cells - 1)
    v = np.clip((xy[:, 1] / height * cells).astype(np.int64), 0, cells - 1)
    return len(np.unique(u * cells + v)) / cells**2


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


def umeyama(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
