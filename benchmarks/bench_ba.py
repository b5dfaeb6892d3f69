"""Bundle adjustment solver: pycolmap's Ceres bundle adjuster against scipy's ``least_squares``.

The SfM engine (``mvs_cli.sfm.bundle.BundleAdjuster.adjust``) needs one solver; this
measures both on real problems and writes the measurement down.

Problems: the final model of our own pipeline (``features`` + ``match`` + ``sfm``, preset
``default``, engine ``native``) on the generated sample scene and on the Middlebury temple
(``../shared/datasets/middlebury_mview_templeSparseRing``; skipped, with the reason, when
absent). Each model is perturbed once, deterministically (``--seed``): every camera is turned by
``ROT_DEG`` about a random axis through its centre, its centre moved and every point moved by
Gaussian noise of RMS length ``CENTRE_FRAC`` / ``POINT_FRAC`` of the scene size. Both solvers
start from that same perturbed model.

Solvers (intrinsics constant; all images and points variable; soft-L1 loss of scale 1 px):

* ``pycolmap``: ``pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()`` with
  gauge ``TWO_CAMS_FROM_WORLD``, function tolerance 1e-6, at most 100 iterations; once with 1
  thread and once with the engine's setting (all cores);
* ``scipy``: ``scipy.optimize.least_squares(method="trf", tr_solver="lsmr", loss="soft_l1",
  f_scale=1, x_scale="jac", ftol=1e-6)`` on the parameters: per image a rotation vector (the
  correction applied to the starting rotation, ``R = exp(w) R0``) and the translation of
  cam_from_world, per point its xyz; residuals vectorised over all observations with a numpy
  projection of the model's camera (checked against ``Camera.img_from_cam``). The gauge is the
  one pycolmap's ``TWO_CAMS_FROM_WORLD`` picks (first image id: pose fixed; the next image with a
  baseline: the translation coordinate along the largest baseline component fixed), so the two
  results are in the same frame and are compared without alignment. Two Jacobians: finite
  differences with the sparsity pattern (``jac="2-point", jac_sparsity=...``) and an analytic,
  vectorised one returned as a ``scipy.sparse`` matrix.

Reported per problem and solver: RMS and mean reprojection error (px, over all observations,
computed the same way for every solver), the soft-L1 cost in Ceres' form, wall seconds
(median of ``--repeats`` / ``--scipy-repeats``), iterations and evaluations, the time ratio
to pycolmap with one thread, and the median rotation / centre difference to pycolmap's result
and the rotation difference to the optimum (pycolmap run to a function tolerance of 1e-12).

The results are printed and written to the section ``## Bundle adjustment solver`` of
``BENCHMARKS.md`` (the rest of the file is kept).

Usage::

    .venv/bin/python benchmarks/bench_ba.py [--problems sample,temple] [--repeats 3]
        [--scipy-repeats 1] [--seed 0] [--out BENCHMARKS.md] [--keep DIR]
"""

# ruff: noqa: E402  (the environment is set before numpy is imported)
from __future__ import annotations

import os

# numpy's OpenBLAS on one thread: the solvers are compared on one core (its idle threads only
# spin on this shared 2-core machine; the scipy wall time is the same or better without them)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import logging
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
import scipy
from scipy import sparse
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from mvs_cli.config import load_config
from mvs_cli.sample import DEFAULT_SCENE, write_scene
from mvs_cli.stages import features, match, sfm
from mvs_cli.workspace import Workspace

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)

log = logging.getLogger("bench_ba")

SECTION_TITLE = "## Bundle adjustment solver"

ROT_DEG = 0.3  # rotation of every camera about a random axis, degrees
CENTRE_FRAC = 0.005  # RMS displacement of the camera centres, fraction of the scene size
POINT_FRAC = 0.005  # RMS displacement of the points, fraction of the scene size
LOSS_SCALE_PX = 1.0
FUNCTION_TOLERANCE = 1e-6
MAX_ITERATIONS = 100  # Ceres iterations
SCIPY_MAX_NFEV = 200  # scipy's cap on function evaluations (trf: ~ one per iteration)
PROJECTION_CHECK_PX = 1e-9
OPTIMUM_TOLERANCE = 1e-12  # function tolerance of the reference optimum (pycolmap)
OPTIMUM_MAX_ITERATIONS = 500
GAUGE_TOLERANCE = 1e-12  # a fixed pose survives the quaternion round trip to this

# per model: parameter names -> (fx, fy, cx, cy, k1, k2) in terms of camera.params
CAMERA_MODELS: dict[str, Callable[[np.ndarray], tuple[float, ...]]] = {
    "SIMPLE_PINHOLE": lambda p: (p[0], p[0], p[1], p[2], 0.0, 0.0),
    "PINHOLE": lambda p: (p[0], p[1], p[2], p[3], 0.0, 0.0),
    "SIMPLE_RADIAL": lambda p: (p[0], p[0], p[1], p[2], p[3], 0.0),
    "RADIAL": lambda p: (p[0], p[0], p[1], p[2], p[3], p[4]),
}


# ---- problems ------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProblemSpec:
    key: str
    image_rel: str | None  # image folder relative to harness.DATASETS_ROOT; None = generated sample
    description: str


PROBLEMS: tuple[ProblemSpec, ...] = (
    ProblemSpec("sample", None, f"generated scene {DEFAULT_SCENE!r}"),
    ProblemSpec("temple", "middlebury_mview_templeSparseRing", "Middlebury templeSparseRing"),
)


@dataclass
class BAArrays:
    """A reconstruction as arrays: poses (cam_from_world), points, observations, intrinsics."""

    image_ids: list[int]
    point_ids: list[int]
    R: np.ndarray  # (n, 3, 3)
    t: np.ndarray  # (n, 3)
    X: np.ndarray  # (m, 3)
    obs_img: np.ndarray  # (k,) index into images
    obs_pt: np.ndarray  # (k,) index into points
    obs_xy: np.ndarray  # (k, 2) measured keypoints, px
    intr: np.ndarray  # (n, 6) fx, fy, cx, cy, k1, k2 per image

    @property
    def centres(self) -> np.ndarray:
        return -np.einsum("nji,nj->ni", self.R, self.t)


def to_arrays(rec: pycolmap.Reconstruction) -> BAArrays:
    image_ids = sorted(rec.reg_image_ids())
    index = {iid: i for i, iid in enumerate(image_ids)}
    R, t, intr, kps = [], [], [], {}
    for iid in image_ids:
        im = rec.images[iid]
        pose = im.cam_from_world()
        R.append(pose.rotation.matrix())
        t.append(np.asarray(pose.translation))
        cam = rec.cameras[im.camera_id]
        name = cam.model.name
        if name not in CAMERA_MODELS:
            raise ValueError(f"camera model {name} is not implemented by the scipy solver")
        intr.append(CAMERA_MODELS[name](np.asarray(cam.params)))
        kps[iid] = np.array([p.xy for p in im.points2D])
    point_ids = sorted(rec.points3D)
    X = np.empty((len(point_ids), 3))
    obs_img, obs_pt, obs_xy = [], [], []
    for j, pid in enumerate(point_ids):
        p = rec.points3D[pid]
        X[j] = p.xyz
        for el in p.track.elements:
            obs_img.append(index[el.image_id])
            obs_pt.append(j)
            obs_xy.append(kps[el.image_id][el.point2D_idx])
    return BAArrays(
        image_ids,
        point_ids,
        np.array(R),
        np.array(t),
        X,
        np.array(obs_img),
        np.array(obs_pt),
        np.array(obs_xy),
        np.array(intr, dtype=float),
    )


def write_arrays(rec: pycolmap.Reconstruction, a: BAArrays) -> None:
    """Poses and points of ``a`` into ``rec`` (same image and point ids)."""
    for i, iid in enumerate(a.image_ids):
        rec.images[iid].frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(a.R[i]), a.t[i])
    for j, pid in enumerate(a.point_ids):
        rec.points3D[pid].xyz = a.X[j]


def scene_size(a: BAArrays) -> float:
    """Diagonal of the 2nd-98th percentile box of the camera centres and points."""
    pts = np.vstack([a.centres, a.X])
    lo, hi = np.percentile(pts, [2, 98], axis=0)
    return float(np.linalg.norm(hi - lo))


def perturb(a: BAArrays, seed: int) -> BAArrays:
    rng = np.random.default_rng(seed)
    size = scene_size(a)
    n, m = len(a.image_ids), len(a.point_ids)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    dR = Rotation.from_rotvec(axis * np.deg2rad(ROT_DEG)).as_matrix()
    R = dR @ a.R
    c = a.centres + rng.normal(size=(n, 3)) * (CENTRE_FRAC * size / np.sqrt(3))
    t = -np.einsum("nij,nj->ni", R, c)
    X = a.X + rng.normal(size=(m, 3)) * (POINT_FRAC * size / np.sqrt(3))
    return BAArrays(a.image_ids, a.point_ids, R, t, X, a.obs_img, a.obs_pt, a.obs_xy, a.intr.copy())


# ---- projection and errors -----------------------------------------------------------------


def project(p: np.ndarray, intr: np.ndarray) -> np.ndarray:
    """Pixels of camera-frame points ``p`` (k, 3) with per-point intrinsics ``intr`` (k, 6)."""
    fx, fy, cx, cy, k1, k2 = intr.T
    u = p[:, 0] / p[:, 2]
    v = p[:, 1] / p[:, 2]
    r2 = u * u + v * v
    d = 1.0 + r2 * (k1 + k2 * r2)
    return np.column_stack([fx * u * d + cx, fy * v * d + cy])


def residuals(a: BAArrays, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(k, 2) reprojection residuals, px."""
    p = np.einsum("kij,kj->ki", R[a.obs_img], X[a.obs_pt]) + t[a.obs_img]
    return project(p, a.intr[a.obs_img]) - a.obs_xy


def check_projection(rec: pycolmap.Reconstruction, a: BAArrays, n: int = 200) -> float:
    """Largest difference (px) between ``project`` and ``Camera.img_from_cam``."""
    worst = 0.0
    for i, iid in enumerate(a.image_ids):
        sel = np.flatnonzero(a.obs_img == i)[:n]
        p = np.einsum("ij,kj->ki", a.R[i], a.X[a.obs_pt[sel]]) + a.t[i]
        cam = rec.cameras[rec.images[iid].camera_id]
        ref = cam.img_from_cam(p, check_cheirality=False)
        ours = project(p, np.repeat(a.intr[i][None], len(sel), axis=0))
        worst = max(worst, float(np.abs(ours - ref).max(initial=0.0)))
    if worst > PROJECTION_CHECK_PX:
        raise AssertionError(f"numpy projection differs from pycolmap's by {worst:.2e} px")
    return worst


@dataclass
class Errors:
    rms_px: float
    mean_px: float
    cost: float  # 0.5 * sum rho(|r|^2), Ceres' soft-L1 on the 2-D residual, scale 1 px


def errors(a: BAArrays, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> Errors:
    s = (residuals(a, R, t, X) ** 2).sum(axis=1)
    b = LOSS_SCALE_PX**2
    cost = 0.5 * float((2.0 * b * (np.sqrt(1.0 + s / b) - 1.0)).sum())
    return Errors(float(np.sqrt(s.mean())), float(np.sqrt(s).mean()), cost)


def rotation_diff_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    cos = (np.einsum("nij,nij->n", Ra, Rb) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


# ---- gauge ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Gauge:
    first: int  # image index with its pose fixed
    second: int  # image index with one translation coordinate fixed
    dim: int  # that coordinate


def colmap_gauge(a: BAArrays) -> Gauge:
    """The gauge ``TWO_CAMS_FROM_WORLD`` picks: the first image (by id) fixed; of the next image
    with a baseline, the translation coordinate of the largest baseline component."""
    i = 0
    for j in range(1, len(a.image_ids)):
        # translation of cam1_from_world * inverse(cam2_from_world)
        baseline = a.t[i] - a.R[i] @ a.R[j].T @ a.t[j]
        if np.abs(baseline).max() > 1e-9:
            return Gauge(i, j, int(np.abs(baseline).argmax()))
    raise ValueError("no image pair with a baseline")


# ---- solver A: pycolmap --------------------------------------------------------------------


@dataclass
class SolveResult:
    label: str
    R: np.ndarray
    t: np.ndarray
    X: np.ndarray
    timing: bh.Timing  # the timed runs: wall and CPU seconds
    iterations: int
    fevals: int
    jevals: int
    message: str
    capped: bool = False
    note: str = ""
    err: Errors | None = None  # filled by bench_problem

    @property
    def wall_s(self) -> float:
        return self.timing.median

    @property
    def cpu_s(self) -> float:
        return self.timing.cpu_median


def solve_pycolmap(
    start: pycolmap.Reconstruction,
    a: BAArrays,
    gauge: Gauge,
    threads: int,
    repeats: int,
    function_tolerance: float = FUNCTION_TOLERANCE,
    max_iterations: int = MAX_ITERATIONS,
) -> SolveResult:
    def solve(rec: pycolmap.Reconstruction) -> tuple[pycolmap.Reconstruction, Any]:
        config = pycolmap.BundleAdjustmentConfig()
        for iid in a.image_ids:
            config.add_image(iid)
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        for cid in rec.cameras:
            config.set_constant_cam_intrinsics(cid)
        opts = pycolmap.BundleAdjustmentOptions()
        opts.print_summary = False
        opts.ceres.loss_function_type = pycolmap.LossFunctionType.SOFT_L1
        opts.ceres.loss_function_scale = LOSS_SCALE_PX
        opts.ceres.solver_options.function_tolerance = function_tolerance
        opts.ceres.solver_options.max_num_iterations = max_iterations
        opts.ceres.solver_options.num_threads = threads
        return rec, pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()

    # each run on a fresh copy of the start (the copy is not timed)
    timing = bh.timed(solve, repeats, setup=lambda: pycolmap.Reconstruction(start))
    rec, summary = timing.result
    out = to_arrays(rec)
    cs = summary.ceres_summary
    iterations = cs.num_successful_steps + cs.num_unsuccessful_steps
    # the gauge is the one we gave scipy: pose of `first` and one coordinate of `second` kept
    same = (
        np.abs(out.R[gauge.first] - a.R[gauge.first]).max() <= GAUGE_TOLERANCE
        and np.abs(out.t[gauge.first] - a.t[gauge.first]).max() <= GAUGE_TOLERANCE
        and abs(out.t[gauge.second, gauge.dim] - a.t[gauge.second, gauge.dim]) <= GAUGE_TOLERANCE
    )
    note = "" if same else "gauge differs from scipy's"
    if not same:
        log.warning("pycolmap did not fix the expected gauge %s", gauge)
    # cross-check our errors against COLMAP's: its mean is over points of each point's mean
    rec.update_point_3d_errors()
    err = np.sqrt((residuals(a, out.R, out.t, out.X) ** 2).sum(axis=1))
    ours = float((np.bincount(a.obs_pt, err) / np.bincount(a.obs_pt)).mean())
    theirs = rec.compute_mean_reprojection_error()
    if abs(ours - theirs) > 1e-6 * max(1.0, theirs):
        log.warning("mean point error: ours %.9f px, COLMAP's %.9f px", ours, theirs)
    label = f"pycolmap (Ceres), {'all cores' if threads < 0 else f'{threads} thread'}"
    if function_tolerance != FUNCTION_TOLERANCE:
        label += f", tolerance {function_tolerance:g} (optimum)"
    return SolveResult(
        label,
        out.R,
        out.t,
        out.X,
        timing,
        iterations,
        cs.num_residual_evaluations,
        cs.num_jacobian_evaluations,
        f"{cs.termination_type.name}: {cs.message}",
        capped=iterations >= max_iterations,
        note=note,
    )


# ---- solver B: scipy -----------------------------------------------------------------------


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def left_jacobian(w: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobians of rotation vectors ``w`` (n, 3): d(exp(w) y)/dw = -[exp(w) y]x J."""
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-5
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    b = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (ths - np.sin(ths)) / ths**3)
    W = skew(w)
    return np.eye(3) + a[:, None, None] * W + b[:, None, None] * (W @ W)


class ScipyProblem:
    """Residuals and Jacobians of the bundle adjustment over the free parameters.

    Full parameter vector: per image [w (3), t (3)], then per point xyz; ``R = exp(w) R0``.
    The gauge's parameters are held at their starting values and left out of ``x``.
    """

    def __init__(self, a: BAArrays, gauge: Gauge):
        self.a = a
        n, m, k = len(a.image_ids), len(a.point_ids), len(a.obs_img)
        self.n, self.m = n, m
        full = np.concatenate([np.column_stack([np.zeros((n, 3)), a.t]).ravel(), a.X.ravel()])
        self.base = full
        mask = np.ones(full.size, bool)
        mask[6 * gauge.first : 6 * gauge.first + 6] = False
        mask[6 * gauge.second + 3 + gauge.dim] = False
        self.free = np.flatnonzero(mask)
        self.x0 = full[self.free]
        col_of = np.full(full.size, -1)
        col_of[self.free] = np.arange(self.free.size)
        # per observation: 2 rows x 9 full columns (w, t of its image; xyz of its point)
        cols_full = np.concatenate(
            [6 * a.obs_img[:, None] + np.arange(6), 6 * n + 3 * a.obs_pt[:, None] + np.arange(3)],
            axis=1,
        )  # (k, 9)
        cols = np.broadcast_to(col_of[cols_full][:, None, :], (k, 2, 9)).ravel()
        rows = np.broadcast_to((2 * np.arange(k))[:, None, None] + np.arange(2)[:, None], (k, 2, 9))
        rows = rows.ravel()
        self.keep = cols >= 0
        rows, cols = rows[self.keep], cols[self.keep]
        self.shape = (2 * k, self.free.size)
        order = sparse.csr_matrix((np.arange(rows.size) + 1.0, (rows, cols)), shape=self.shape)
        self.perm = order.data.astype(np.int64) - 1  # csr entry -> kept COO entry
        self.indices, self.indptr = order.indices, order.indptr
        self.sparsity = sparse.csr_matrix(
            (np.ones(rows.size), self.indices, self.indptr), shape=self.shape
        )

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        full = self.base.copy()
        full[self.free] = x
        cam = full[: 6 * self.n].reshape(self.n, 6)
        w, t = cam[:, :3], cam[:, 3:]
        R = Rotation.from_rotvec(w).as_matrix() @ self.a.R
        return w, R, t, full[6 * self.n :].reshape(self.m, 3)

    def fun(self, x: np.ndarray) -> np.ndarray:
        _, R, t, X = self.unpack(x)
        return residuals(self.a, R, t, X).ravel()

    def jac(self, x: np.ndarray) -> sparse.csr_matrix:
        a = self.a
        w, R, t, X = self.unpack(x)
        Ri = R[a.obs_img]
        RX = np.einsum("kij,kj->ki", Ri, X[a.obs_pt])
        p = RX + t[a.obs_img]
        fx, fy, _, _, k1, k2 = a.intr[a.obs_img].T
        iz = 1.0 / p[:, 2]
        u, v = p[:, 0] * iz, p[:, 1] * iz
        r2 = u * u + v * v
        d = 1.0 + r2 * (k1 + k2 * r2)
        dd = k1 + 2.0 * k2 * r2  # d(d)/d(r2)
        # d(pixel)/d(u, v)
        A = np.empty((len(u), 2, 2))
        A[:, 0, 0] = fx * (d + 2.0 * u * u * dd)
        A[:, 0, 1] = fx * 2.0 * u * v * dd
        A[:, 1, 0] = fy * 2.0 * u * v * dd
        A[:, 1, 1] = fy * (d + 2.0 * v * v * dd)
        # d(u, v)/d(p)
        B = np.zeros((len(u), 2, 3))
        B[:, 0, 0] = iz
        B[:, 1, 1] = iz
        B[:, 0, 2] = -u * iz
        B[:, 1, 2] = -v * iz
        Jp = A @ B  # (k, 2, 3)
        dp_dw = -skew(RX) @ left_jacobian(w)[a.obs_img]
        block = np.concatenate([Jp @ dp_dw, Jp, Jp @ Ri], axis=2)  # (k, 2, 9)
        data = block.ravel()[self.keep][self.perm]
        return sparse.csr_matrix((data, self.indices, self.indptr), shape=self.shape)


def solve_scipy(a: BAArrays, gauge: Gauge, analytic: bool, repeats: int) -> SolveResult:
    def solve() -> tuple[Any, np.ndarray, np.ndarray, np.ndarray]:
        prob = ScipyProblem(a, gauge)
        jac_args = (
            {"jac": prob.jac} if analytic else {"jac": "2-point", "jac_sparsity": prob.sparsity}
        )
        res = least_squares(
            prob.fun,
            prob.x0,
            **jac_args,
            loss="soft_l1",
            f_scale=LOSS_SCALE_PX,
            x_scale="jac",
            method="trf",
            tr_solver="lsmr",
            ftol=FUNCTION_TOLERANCE,
            max_nfev=SCIPY_MAX_NFEV,
        )
        _, R, t, X = prob.unpack(res.x)
        return res, R, t, X

    timing = bh.timed(solve, repeats)  # set-up (the sparsity pattern) timed with the solve
    res, R, t, X = timing.result
    label = f"scipy least_squares, {'analytic' if analytic else 'finite-difference'} Jacobian"
    return SolveResult(
        label,
        R,
        t,
        X,
        timing,
        int(res.njev or 0),
        int(res.nfev),
        int(res.njev or 0),
        f"status {res.status}: {res.message}",
        capped=res.status == 0,
    )


def check_jacobian(a: BAArrays, gauge: Gauge, x_offset: float = 1e-3) -> float:
    """Largest relative difference between the analytic and a central-difference Jacobian on a
    few columns, away from x0 (so the rotation corrections are not zero)."""
    prob = ScipyProblem(a, gauge)
    rng = np.random.default_rng(1)
    x = prob.x0 + rng.normal(size=prob.x0.size) * x_offset
    J = prob.jac(x).tocsc()
    cols = np.unique(np.r_[np.arange(min(12, J.shape[1])), rng.integers(0, J.shape[1], 20)])
    worst = 0.0
    for c in cols:
        h = 1e-6 * max(1.0, abs(x[c]))
        e = np.zeros_like(x)
        e[c] = h
        fd = (prob.fun(x + e) - prob.fun(x - e)) / (2 * h)
        an = J[:, c].toarray().ravel()
        worst = max(worst, float(np.abs(fd - an).max() / max(1.0, np.abs(an).max())))
    return worst


# ---- one problem ---------------------------------------------------------------------------


@dataclass
class ProblemResult:
    spec: ProblemSpec
    num_images: int
    num_points: int
    num_obs: int
    scene_size: float
    model: Errors  # the unperturbed model
    start: Errors  # the perturbed start
    projection_check_px: float
    jacobian_check: float
    gauge: Gauge
    build_s: float
    ceres_1: SolveResult  # pycolmap, 1 thread: the reference of ratios and differences
    ceres_all: SolveResult  # pycolmap, all cores (the engine's setting)
    scipy_analytic: SolveResult
    scipy_fd: SolveResult
    optimum: SolveResult  # pycolmap run to OPTIMUM_TOLERANCE

    @property
    def results(self) -> list[SolveResult]:
        return [self.ceres_1, self.ceres_all, self.scipy_analytic, self.scipy_fd, self.optimum]


def build_model(spec: ProblemSpec, work: Path) -> Path | str:
    """Run features + match + sfm; the folder of the largest model, or the reason to skip."""
    if spec.image_rel is None:
        scene = work / "scene"
        try:
            write_scene(DEFAULT_SCENE, scene)
        except Exception as e:  # SampleSceneError, or open3d missing
            return f"cannot generate the sample scene {DEFAULT_SCENE!r}: {e}"
        image_dir = scene / "images"
    else:
        image_dir = bh.dataset(spec.image_rel)
        if why := bh.not_found(image_dir):
            return why
    cfg = load_config("default", None, None)
    ws = Workspace(work / "ws")
    features.run(image_dir, ws, cfg.features, force=True)
    match.run(ws, cfg.match, force=True)
    sfm.run(ws, cfg.sfm, force=True)
    return ws.sparse_dir("native", 0)


def bench_problem(
    spec: ProblemSpec, work: Path, repeats: int, scipy_repeats: int, seed: int
) -> ProblemResult | str:
    with bh.quiet_colmap(work / "logs"):
        build = bh.timed(lambda: build_model(spec, work))
    model_dir, build_s = build.result, build.median
    if isinstance(model_dir, str):
        return model_dir
    rec = pycolmap.Reconstruction(model_dir)
    a0 = to_arrays(rec)
    a = perturb(a0, seed)
    start = pycolmap.Reconstruction(rec)
    write_arrays(start, a)
    a = to_arrays(start)  # read back: both solvers start from exactly these numbers
    gauge = colmap_gauge(a)
    proj_check = check_projection(start, a)
    jac_check = check_jacobian(a, gauge)
    log.info(
        "%s: model built in %.1f s; %d images, %d points, %d observations; projection check "
        "%.1e px, Jacobian check %.1e",
        spec.key,
        build_s,
        len(a.image_ids),
        len(a.point_ids),
        len(a.obs_img),
        proj_check,
        jac_check,
    )

    def timed(r: SolveResult) -> SolveResult:
        r.err = errors(a, r.R, r.t, r.X)
        log.info("  %s: %.3f s, RMS %.4f px; %s", r.label, r.wall_s, r.err.rms_px, r.message)
        return r

    with bh.quiet_colmap(work / "logs"):
        ceres_1 = timed(solve_pycolmap(start, a, gauge, 1, repeats))
        ceres_all = timed(solve_pycolmap(start, a, gauge, -1, repeats))
        optimum = timed(
            solve_pycolmap(start, a, gauge, 1, 1, OPTIMUM_TOLERANCE, OPTIMUM_MAX_ITERATIONS)
        )
    scipy_analytic = timed(solve_scipy(a, gauge, True, scipy_repeats))
    scipy_fd = timed(solve_scipy(a, gauge, False, scipy_repeats))
    return ProblemResult(
        spec,
        len(a.image_ids),
        len(a.point_ids),
        len(a.obs_img),
        scene_size(a0),
        errors(a0, a0.R, a0.t, a0.X),
        errors(a, a.R, a.t, a.X),
        proj_check,
        jac_check,
        gauge,
        build_s,
        ceres_1,
        ceres_all,
        scipy_analytic,
        scipy_fd,
        optimum,
    )


# ---- report --------------------------------------------------------------------------------

HEADER = (
    "problem",
    "solver",
    "RMS px",
    "mean px",
    "soft-L1 cost",
    "wall s",
    "CPU s",
    "wall / pycolmap 1 thread",
    "iterations",
    "f evals",
    "J evals",
    "rot. diff to pycolmap 1 thread, median deg",
    "centre diff to pycolmap 1 thread, median",
    "rot. diff to optimum, median deg",
    "note",
)


def centres(r: SolveResult) -> np.ndarray:
    return -np.einsum("nji,nj->ni", r.R, r.t)


def problem_name(p: ProblemResult) -> str:
    return f"{p.spec.key} ({p.num_images} img, {p.num_points} pts, {p.num_obs} obs)"


def table_rows(problems: Sequence[ProblemResult]) -> list[tuple[str, ...]]:
    rows = []
    for p in problems:
        name = problem_name(p)
        for label, e in (("model (unperturbed)", p.model), ("start (perturbed)", p.start)):
            rows.append(
                (name, label, f"{e.rms_px:.4f}", f"{e.mean_px:.4f}", f"{e.cost:.2f}")
                + ("",) * (len(HEADER) - 5)
            )
        ref = p.ceres_1
        for r in p.results:
            assert r.err is not None
            rot = np.median(rotation_diff_deg(r.R, ref.R))
            dc = np.median(np.linalg.norm(centres(r) - centres(ref), axis=1)) / p.scene_size
            rot_opt = np.median(rotation_diff_deg(r.R, p.optimum.R))
            notes = [r.note] if r.note else []
            if r.capped:
                notes.append(
                    f"stopped at the cap max_nfev={SCIPY_MAX_NFEV}"
                    if r.label.startswith("scipy")
                    else "stopped at the iteration cap"
                )
            rows.append(
                (
                    name,
                    r.label,
                    f"{r.err.rms_px:.4f}",
                    f"{r.err.mean_px:.4f}",
                    f"{r.err.cost:.2f}",
                    f"{r.wall_s:.3f}",
                    f"{r.cpu_s:.3f}",
                    f"{r.wall_s / ref.wall_s:.2f}",
                    str(r.iterations),
                    str(r.fevals),
                    str(r.jevals),
                    "-" if r is ref else f"{rot:.1e}",
                    "-" if r is ref else f"{dc:.1e}",
                    "-" if r is p.optimum else f"{rot_opt:.1e}",
                    "; ".join(notes),
                )
            )
    return rows


def span(values: Sequence[float], fmt: str) -> str:
    """'lo-hi' of ``values`` formatted with ``fmt`` (one number when they print the same)."""
    lo, hi = fmt.format(min(values)), fmt.format(max(values))
    return lo if lo == hi else f"{lo}-{hi}"


def conclusion(problems: Sequence[ProblemResult]) -> str:
    """One paragraph, from the numbers: the solver the engine uses and why."""
    parts = []
    scipy_wins = True
    for p in problems:
        ref, allc, an, fd = p.ceres_1, p.ceres_all, p.scipy_analytic, p.scipy_fd
        assert ref.err and allc.err and an.err and fd.err
        parts.append(
            f"{p.spec.key} ({p.num_obs} observations): pycolmap {ref.wall_s:.2f} s on 1 "
            f"thread ({allc.wall_s:.2f} s on all cores), {ref.iterations} iterations, to RMS "
            f"{ref.err.rms_px:.4f} px (soft-L1 cost {ref.err.cost:.1f}); scipy with the "
            f"analytic Jacobian {an.wall_s:.2f} s = {an.wall_s / ref.wall_s:.0f}x, "
            f"{an.iterations} iterations, to {an.err.rms_px:.4f} px (cost {an.err.cost:.1f}); "
            f"with finite differences {fd.wall_s:.2f} s = {fd.wall_s / ref.wall_s:.0f}x, to "
            f"{fd.err.rms_px:.4f} px"
        )
        if not (an.wall_s < ref.wall_s and an.err.cost <= ref.err.cost * (1 + 1e-3)):
            scipy_wins = False
    numbers = "; ".join(parts)
    if scipy_wins:
        return (
            "**Conclusion.** On these problems scipy's `least_squares` (analytic Jacobian) was "
            f"faster than pycolmap's bundle adjuster at no higher cost: {numbers}. The engine "
            "(`BundleAdjuster.adjust`) calls pycolmap; these numbers argue for switching."
        )
    closer = all(
        np.median(rotation_diff_deg(p.ceres_1.R, p.optimum.R))
        <= np.median(rotation_diff_deg(p.scipy_analytic.R, p.optimum.R))
        for p in problems
    )
    lower_cost = all(
        p.ceres_1.err.cost <= min(p.scipy_analytic.err.cost, p.scipy_fd.err.cost)
        for p in problems
        if p.ceres_1.err and p.scipy_analytic.err and p.scipy_fd.err
    )
    slow = span([p.scipy_analytic.wall_s / p.ceres_1.wall_s for p in problems], "{:.0f}")
    fd_gain = span([p.scipy_fd.wall_s / p.scipy_analytic.wall_s for p in problems], "{:.1f}")
    return (
        "**Conclusion.** The engine (`BundleAdjuster.adjust`) uses pycolmap's Ceres "
        "bundle adjuster (`pycolmap.create_default_bundle_adjuster(...).solve()`), and the "
        f"measurement supports it: {numbers}. Both solvers bring the perturbed start back to "
        "the model's error level, but pycolmap takes fewer iterations, reaches "
        + ("a lower" if lower_cost else "a comparable")
        + " soft-L1 cost"
        + (", lands closer to the converged optimum (last column)," if closer else "")
        + f" and is {slow}x faster on one thread than scipy with "
        "the analytic Jacobian (Schur-complement Levenberg-Marquardt with analytic "
        "derivatives in C++, against trust-region reflective with an LSMR inner solver in "
        "Python), before counting its multithreading. The analytic Jacobian makes scipy "
        f"{fd_gain}x faster than finite differences, far from "
        "closing the gap; scipy is therefore not used."
    )


def markdown_section(
    problems: Sequence[ProblemResult], args: argparse.Namespace, cmd: str, total_s: float
) -> str:
    proj = max(p.projection_check_px for p in problems)
    jac = max(p.jacobian_check for p in problems)
    parts = [
        SECTION_TITLE,
        "",
        f"`{cmd}` — the same bundle adjustment solved by pycolmap's Ceres bundle adjuster "
        "(what `mvs_cli.sfm.bundle.BundleAdjuster.adjust` calls) and by scipy's sparse "
        "`least_squares`, to choose the engine's solver by measurement.",
        "",
        "Problems: the final model of our pipeline (`features` + `match` + `sfm`, preset "
        "`default`, engine `native`) on the generated sample scene and on temple (its largest "
        f"model), perturbed once with seed {args.seed}: every camera turned by {ROT_DEG} deg "
        "about a random axis through its centre, centres and points moved by Gaussian noise of "
        f"RMS length {CENTRE_FRAC:.1%} and {POINT_FRAC:.1%} of the scene size (diagonal of the "
        "2-98 % box of centres and points). Both solvers start from that same model.",
        "",
        "Common settings: intrinsics constant, all images and points variable, soft-L1 loss of "
        f"scale {LOSS_SCALE_PX:g} px, function tolerance {FUNCTION_TOLERANCE:g}, the same "
        "gauge (the one pycolmap's `TWO_CAMS_FROM_WORLD` picks: the first image's pose fixed, "
        "and of the second image the translation coordinate along the largest baseline "
        "component; checked on pycolmap's result), so poses are compared without alignment.",
        "",
        f"- pycolmap: gauge `TWO_CAMS_FROM_WORLD`, at most {MAX_ITERATIONS} iterations, on 1 "
        "thread and on all cores (the engine's `num_threads: -1`; pycolmap uses one thread "
        "below `min_num_residuals_for_cpu_multi_threading` = "
        f"{pycolmap.BundleAdjustmentOptions().ceres.min_num_residuals_for_cpu_multi_threading}"
        " residuals); the row *optimum* is the "
        f"same solve run to function tolerance {OPTIMUM_TOLERANCE:g} (at most "
        f"{OPTIMUM_MAX_ITERATIONS} iterations), the reference of the last column.",
        f'- scipy: `least_squares(method="trf", tr_solver="lsmr", loss="soft_l1", '
        f'f_scale={LOSS_SCALE_PX:g}, x_scale="jac", ftol={FUNCTION_TOLERANCE:g}, '
        f"max_nfev={SCIPY_MAX_NFEV})`. Parameters: per image a rotation vector (the correction "
        "of the starting rotation, `R = exp(w) R0`) and the translation of cam_from_world, per "
        "point xyz; residuals vectorised over all observations with a numpy SIMPLE_RADIAL / "
        f"PINHOLE projection (agrees with `Camera.img_from_cam` to {proj:.0e} px). Jacobians: "
        'finite differences with the sparsity pattern (`jac="2-point", '
        "jac_sparsity=...`) and an analytic vectorised one as a `scipy.sparse.csr_matrix` "
        f"(agrees with central differences to {jac:.0e}, relative). scipy's soft-L1 acts on "
        "each residual component (x, y), Ceres' on the squared 2-D residual: the objectives "
        "differ slightly.",
        "",
        "Columns: RMS and mean of the 2-D reprojection error over all observations and the "
        "soft-L1 cost in Ceres' form, 0.5 sum 2(sqrt(1 + |r|^2) - 1), computed the same way "
        f"for every row. Wall and CPU s: median of {args.repeats} run(s) for pycolmap, "
        f"{args.scipy_repeats} for scipy (the optimum: 1), set-up included (pycolmap: config "
        "+ adjuster + solve; scipy: sparsity pattern + solve), the conversion from the model "
        "excluded. Iterations: Ceres' successful + unsuccessful steps, scipy's Jacobian "
        "evaluations (`njev`); f evals: Ceres' residual evaluations, scipy's `nfev` (its "
        "finite-difference evaluations not counted). Differences: median over images between "
        "the row's poses and pycolmap 1 thread's / the optimum's; centres as a fraction of "
        "the scene size.",
        "",
        f"Machine: {bh.machine_info()}, scipy {scipy.__version__}, numpy {np.__version__} "
        f"(OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}); 2 cores shared "
        "with other work, so compare rows of one run (ratios). Total benchmark "
        f"time {total_s / 60:.1f} min.",
        "",
        bh.md_table(HEADER, table_rows(problems)),
        "",
        conclusion(problems),
        "",
    ]
    return "\n".join(parts)


# ---- command line --------------------------------------------------------------------------


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bh.add_common_arguments(ap, [p.key for p in PROBLEMS], "problems")
    ap.add_argument(
        "--repeats", type=int, default=3, help="timed runs of each pycolmap solve (default 3)"
    )
    ap.add_argument(
        "--scipy-repeats",
        type=int,
        default=1,
        help="timed runs of each scipy solve (default 1: they take seconds)",
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the perturbation (default 0)")
    args = ap.parse_args(argv)
    args.problems = bh.chosen(ap, args.problems, PROBLEMS, "problem(s)")
    if args.repeats < 1 or args.scipy_repeats < 1:
        ap.error("--repeats and --scipy-repeats must be >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S"
    )
    args = parse_args(argv)
    cmd = "python benchmarks/bench_ba.py " + " ".join(sys.argv[1:] if argv is None else argv)
    log.info("machine: %s", bh.machine_info())
    t0 = time.perf_counter()
    problems: list[ProblemResult] = []
    with bh.work_folder(args.keep, "bench_ba.") as work_root:
        for spec in args.problems:
            out = bench_problem(
                spec, work_root / spec.key, args.repeats, args.scipy_repeats, args.seed
            )
            if isinstance(out, str):
                log.warning("%s skipped: %s", spec.key, out)
            else:
                problems.append(out)
    if not problems:
        print("no problem could be built: nothing to report", file=sys.stderr)
        return 1
    log.info("total %.1f min", (time.perf_counter() - t0) / 60)
    print()
    print(bh.text_table(HEADER, table_rows(problems)))
    print()
    text = conclusion(problems)
    print(text)
    section = markdown_section(problems, args, cmd.strip(), time.perf_counter() - t0)
    bh.write_section(args.out, section, SECTION_TITLE)
    return 0


if __name__ == "__main__":
    sys.exit(main())
