"""Resection: one pinhole camera (intrinsics K and pose ``cam_from_world``) from 6 or more known
3D-2D correspondences, without distortion.

Method:

1. **Normalisation** (Hartley): the 3D points are moved to their centroid and scaled so their
   mean distance from it is sqrt(3); the pixels likewise, with mean distance sqrt(2). This keeps
   the linear system well conditioned whatever the units.
2. **DLT**: each correspondence X <-> (u, v) gives two linear equations in the 12 entries of the
   3x4 camera matrix P (``x ~ P X``). The 2N x 12 system is solved in the least-squares sense
   by SVD (the right singular vector of the smallest singular value), then denormalised:
   ``P = T2^-1 P_n T3``.
3. **Decomposition**: ``P ~ K [R | t]`` by an RQ decomposition of P's left 3x3 block, with the
   signs fixed so that K has a positive diagonal and det(R) = +1 (P is only defined up to a
   scale, so its sign is chosen to make that possible), and K scaled so that ``K[2, 2] = 1``.
   The skew ``K[0, 1]`` is kept as estimated.
4. **Refinement**: the reprojection error is minimised (Levenberg-Marquardt) over fx, fy, cx,
   cy, optionally the skew, the rotation (as a rotation vector) and t, starting from the DLT.

Degenerate inputs raise :class:`~mvs_cli.errors.ResectionError`: fewer than 6 points, values
that are not finite, coplanar or collinear 3D points (a planar target does not determine a full
P: calibrate with ``mvs calibrate`` instead), or points behind the solved camera.

Conventions. Points are in the world frame, in any unit (t and the camera centre come out in the
same unit). Pixels ``(u, v)`` are in pixels with u to the right and v downwards, the origin at
the top-left corner of the top-left pixel, so the centre of the first pixel is (0.5, 0.5), as
in COLMAP; cx, cy are in the same convention. The formulas do not depend on the origin, but a
principal point is only meaningful with it. ``cam_from_world = [R | t]`` maps a world point to
the camera frame (x right, y down, z forward along the optical axis): ``X_cam = R X + t``, and
a pixel is ``K X_cam`` divided by its third coordinate.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.linalg import rq
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from mvs_cli.errors import CorrespondenceFileError, ResectionError

MIN_POINTS = 6
# Smallest / largest singular value of the centred 3D points below which they count as
# coplanar (or collinear): a full P cannot be found from them.
COPLANAR_RATIO = 1e-6
# Second smallest / largest singular value of the normalised DLT system below which its
# solution is not unique (e.g. the points and the camera centre on a twisted cubic).
DLT_NULLITY_RATIO = 1e-10


@dataclass(frozen=True, eq=False)
class Resection:
    """A resected camera. ``K`` (3x3, px, ``K[2, 2] = 1``), ``cam_from_world`` = [R | t] (3x4,
    world -> camera, t in world units), the RMS reprojection error in px after refinement
    (``rms_px``) and of the DLT before it (``dlt_rms_px``), each point's reprojection error in
    px (``residuals_px``, in input order) and the number of correspondences."""

    K: np.ndarray
    cam_from_world: np.ndarray
    rms_px: float
    dlt_rms_px: float
    residuals_px: np.ndarray
    num_points: int

    def __post_init__(self) -> None:
        for name in ("K", "cam_from_world", "residuals_px"):
            array = np.array(getattr(self, name), dtype=np.float64)
            array.setflags(write=False)
            object.__setattr__(self, name, array)

    @property
    def rotation(self) -> np.ndarray:
        """Rotation world -> camera (3x3)."""
        return self.cam_from_world[:, :3]

    @property
    def translation(self) -> np.ndarray:
        """Translation world -> camera (3,), in world units."""
        return self.cam_from_world[:, 3]

    @property
    def center_world(self) -> np.ndarray:
        """The camera centre in the world frame, ``-R^T t`` (3,)."""
        return -self.rotation.T @ self.translation

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready plain lists and floats."""
        K = self.K
        return {
            "K": K.tolist(),
            "R": self.rotation.tolist(),
            "t": self.translation.tolist(),
            "center": self.center_world.tolist(),
            "fx": float(K[0, 0]),
            "fy": float(K[1, 1]),
            "cx": float(K[0, 2]),
            "cy": float(K[1, 2]),
            "skew": float(K[0, 1]),
            "rms_px": float(self.rms_px),
            "dlt_rms_px": float(self.dlt_rms_px),
            "num_points": int(self.num_points),
            "residuals_px": self.residuals_px.tolist(),
        }


# ---- validation ---------------------------------------------------------------------------------
def _as_points(values: Any, name: str, dim: int) -> np.ndarray:
    try:
        points = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ResectionError(f"{name} must be an (N, {dim}) array of numbers: {e}") from None
    if points.ndim != 2 or points.shape[1] != dim:
        raise ResectionError(f"{name} must have shape (N, {dim}), got {points.shape}")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ResectionError(
            f"{name}[{i}] = {points[i].tolist()} is not finite ({int(bad.sum())} such rows)"
        )
    return points


def _checked(points_world: Any, points_px: Any) -> tuple[np.ndarray, np.ndarray]:
    world = _as_points(points_world, "points_world", 3)
    px = _as_points(points_px, "points_px", 2)
    if len(world) != len(px):
        raise ResectionError(
            f"points_world has {len(world)} points but points_px has {len(px)}: they must pair up"
        )
    if len(world) < MIN_POINTS:
        raise ResectionError(
            f"resection needs at least {MIN_POINTS} correspondences, got {len(world)}"
        )
    centred = world - world.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    ratio = s[-1] / s[0] if s[0] > 0 else 0.0
    if ratio < COPLANAR_RATIO:
        raise ResectionError(
            f"the {len(world)} 3D points are coplanar or collinear (smallest / largest singular "
            f"value of the centred points = {ratio:.3g} < {COPLANAR_RATIO:g}): a planar target "
            "does not determine the camera matrix; use `mvs calibrate` for a planar target"
        )
    if not np.ptp(px, axis=0).any():
        raise ResectionError(f"all {len(px)} pixels are the same point {px[0].tolist()}")
    return world, px


# ---- DLT ----------------------------------------------------------------------------------------
def _normalising_transform(points: np.ndarray) -> np.ndarray:
    """The similarity ((d+1)x(d+1)) that moves ``points`` (N, d) to their centroid with mean
    distance sqrt(d)."""
    dim = points.shape[1]
    centroid = points.mean(axis=0)
    scale = np.sqrt(dim) / np.linalg.norm(points - centroid, axis=1).mean()
    T = np.eye(dim + 1)
    T[:dim, :dim] *= scale
    T[:dim, dim] = -scale * centroid
    return T


def _homogeneous(points: np.ndarray) -> np.ndarray:
    return np.hstack([points, np.ones((len(points), 1))])


def dlt_camera_matrix(points_world: Any, points_px: Any) -> np.ndarray:
    """The 3x4 camera matrix P with ``(u, v, 1) ~ P (X, Y, Z, 1)`` by the normalised DLT, from
    ``points_world`` (N, 3) and ``points_px`` (N, 2), N >= 6, the 3D points not coplanar.

    P is returned with unit Frobenius norm and the sign that makes det(P[:, :3]) > 0 (so
    :func:`decompose_camera_matrix` gives the depth of a point as the third coordinate of
    ``P X``, up to the positive scale).
    """
    world, px = _checked(points_world, points_px)
    T3 = _normalising_transform(world)
    T2 = _normalising_transform(px)
    X = _homogeneous(world) @ T3.T  # (N, 4)
    x = _homogeneous(px) @ T2.T  # (N, 3), last coordinate 1
    zeros = np.zeros_like(X)
    rows_u = np.hstack([X, zeros, -x[:, :1] * X])  # p1.X - u p3.X = 0
    rows_v = np.hstack([zeros, X, -x[:, 1:2] * X])  # p2.X - v p3.X = 0
    A = np.stack([rows_u, rows_v], axis=1).reshape(-1, 12)
    _, s, vt = np.linalg.svd(A, full_matrices=False)
    if s[-2] / s[0] < DLT_NULLITY_RATIO:
        raise ResectionError(
            f"the {len(world)} correspondences do not determine a unique camera matrix (second "
            f"smallest / largest singular value of the DLT system = {s[-2] / s[0]:.3g}): too "
            "many points on a line or a degenerate configuration; add points spread in 3D"
        )
    P = np.linalg.solve(T2, vt[-1].reshape(3, 4)) @ T3
    P /= np.linalg.norm(P)
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    return P


# ---- decomposition ------------------------------------------------------------------------------
def decompose_camera_matrix(P: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``P ~ K [R | t]``: K (3x3) upper triangular with a positive diagonal and ``K[2, 2] = 1``,
    R (3x3) a rotation (det +1), t (3,). P is taken up to a scale of either sign."""
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (3, 4):
        raise ResectionError(f"a camera matrix must have shape (3, 4), got {P.shape}")
    if not np.isfinite(P).all():
        raise ResectionError(f"the camera matrix is not finite: {P.tolist()}")
    M = P[:, :3]
    det = np.linalg.det(M)
    norm = np.linalg.norm(M)
    if norm == 0 or abs(det) < 1e-12 * norm**3:
        raise ResectionError(
            f"the camera matrix's left 3x3 block is singular (det = {det:.3g}): the camera centre "
            "is at infinity, which a pinhole camera cannot be"
        )
    if det < 0:  # K R with a positive-diagonal K and det(R) = +1 has a positive determinant
        P, M = -P, -M
    K, R = rq(M)
    signs = np.sign(np.diag(K))  # non-zero: M is not singular
    K = np.triu(K * signs)  # K D, exactly upper triangular
    R = signs[:, None] * R  # D R, with D D = I
    scale = K[2, 2]
    K = K / scale
    t = np.linalg.solve(K, P[:, 3] / scale)
    return K, R, t


# ---- refinement ---------------------------------------------------------------------------------
def _project(K: np.ndarray, R: np.ndarray, t: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of ``world`` (N, 3) in the camera K [R | t]."""
    cam = world @ R.T + t
    return (cam @ K.T)[:, :2] / cam[:, 2:3]


def _depths(R: np.ndarray, t: np.ndarray, world: np.ndarray) -> np.ndarray:
    return world @ R[2] + t[2]


def _residuals(K: np.ndarray, R: np.ndarray, t: np.ndarray, world, px) -> np.ndarray:
    return np.linalg.norm(_project(K, R, t, world) - px, axis=1)


def _rms(residuals: np.ndarray) -> float:
    return float(np.sqrt(np.mean(residuals**2)))


def _check_in_front(R: np.ndarray, t: np.ndarray, world: np.ndarray, stage: str) -> None:
    depth = _depths(R, t, world)
    behind = depth <= 0
    if behind.any():
        i = int(np.flatnonzero(behind)[0])
        raise ResectionError(
            f"{int(behind.sum())} of {len(world)} points are behind the camera found by the "
            f"{stage} (first: point {i} at {world[i].tolist()}, depth {depth[i]:.4g}): the "
            "correspondences are inconsistent with a pinhole camera; check that they pair up and "
            "that v grows downwards"
        )


def _unpack(params: np.ndarray, zero_skew: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    fx, fy, cx, cy = params[:4]
    skew, rest = (0.0, params[4:]) if zero_skew else (params[4], params[5:])
    K = np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, Rotation.from_rotvec(rest[:3]).as_matrix(), rest[3:6]


def _refine(K, R, t, world, px, zero_skew: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    intrinsics = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]] + ([] if zero_skew else [K[0, 1]])
    start = np.concatenate([intrinsics, Rotation.from_matrix(R).as_rotvec(), t])

    def residuals(params: np.ndarray) -> np.ndarray:
        K_, R_, t_ = _unpack(params, zero_skew)
        return (_project(K_, R_, t_, world) - px).ravel()

    fit = least_squares(
        residuals, start, method="lm", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12
    )
    K, R, t = _unpack(fit.x, zero_skew)
    if not (np.isfinite(fit.x).all() and K[0, 0] > 0 and K[1, 1] > 0):
        raise ResectionError(
            f"the refinement diverged (fx = {K[0, 0]:.4g}, fy = {K[1, 1]:.4g}); the "
            "correspondences do not fit a pinhole camera"
        )
    return K, R, t


def resect(
    points_world: Any, points_px: Any, refine: bool = True, zero_skew: bool = True
) -> Resection:
    """The camera that sees ``points_world`` (N, 3, world frame) at ``points_px`` (N, 2, px, see
    the module doc for the convention), N >= 6 and the 3D points not coplanar.

    The DLT gives a first camera (its skew as estimated); with ``refine`` the reprojection error
    is then minimised over K, R and t. ``zero_skew`` (refinement only) fixes the skew at 0 for
    the refinement, which then has one parameter fewer than the DLT, so its RMS can be a little
    above ``dlt_rms_px`` (by a few per cent, in about one noisy case in five); with
    ``zero_skew=False`` it never is. Without ``refine`` the DLT camera is returned as is.
    """
    world, px = _checked(points_world, points_px)
    K, R, t = decompose_camera_matrix(dlt_camera_matrix(world, px))
    _check_in_front(R, t, world, "DLT")
    dlt_rms = _rms(_residuals(K, R, t, world, px))
    if refine:
        K, R, t = _refine(K, R, t, world, px, zero_skew)
        _check_in_front(R, t, world, "refinement")
    residuals = _residuals(K, R, t, world, px)
    return Resection(
        K=K,
        cam_from_world=np.hstack([R, t[:, None]]),
        rms_px=_rms(residuals),
        dlt_rms_px=dlt_rms,
        residuals_px=residuals,
        num_points=len(world),
    )


# ---- correspondence files -----------------------------------------------------------------------
_SEPARATORS = re.compile(r"[\s,]+")


def _number(token: str) -> float | None:
    try:
        return float(token)
    except ValueError:
        return None


def read_correspondences(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """``(points_world (N, 3), points_px (N, 2))`` from a text file with one correspondence
    ``X Y Z u v`` a line, the values separated by whitespace and/or commas. ``#`` starts a
    comment (to the end of the line); blank lines are ignored, and so is a header line of
    non-numbers (e.g. ``X, Y, Z, u, v``) when it is the first line that is not a comment.
    Pixels follow the module's convention: origin at the top-left corner of the top-left
    pixel, whose centre is (0.5, 0.5). A bad line raises
    :class:`~mvs_cli.errors.CorrespondenceFileError` naming the file and the line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise CorrespondenceFileError(path, None, f"cannot be read ({e.strerror})") from None
    except UnicodeDecodeError:
        raise CorrespondenceFileError(path, None, "is not a UTF-8 text file") from None
    rows: list[list[float]] = []
    first = True
    for number, line in enumerate(text.splitlines(), start=1):
        content = line.split("#", 1)[0].strip().strip(",")
        if not content:
            continue
        tokens = _SEPARATORS.split(content)
        values = [_number(token) for token in tokens]
        if first and all(v is None for v in values):
            first = False
            continue  # a header line
        first = False
        if None in values:
            bad = tokens[values.index(None)]
            raise CorrespondenceFileError(path, number, f"{bad!r} is not a number: {content!r}")
        if len(values) != 5:
            raise CorrespondenceFileError(
                path, number, f"expected 5 values X Y Z u v, got {len(values)}: {content!r}"
            )
        if not np.isfinite(values).all():
            raise CorrespondenceFileError(path, number, f"a value is not finite: {content!r}")
        rows.append(values)
    if not rows:
        raise CorrespondenceFileError(path, None, "holds no correspondences (lines X Y Z u v)")
    data = np.array(rows, dtype=np.float64)
    return data[:, :3], data[:, 3:]
