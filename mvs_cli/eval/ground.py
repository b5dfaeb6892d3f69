"""Scoring depth maps on the near ground: does the depth stage reach the ground at one's feet?

A scene whose ground plane runs under the cameras (``mvs sample lawn``) shows it in the bottom
rows of every view, closer than any sparse point; a depth range taken from the sparse points
alone cuts it off. This scorer measures exactly that part of each view.

Definitions, per view:

* **ground pixel**: a pixel whose ground-truth depth, back-projected with the ground truth's
  camera, lands on the sample scenes' ground plane ``z_world = 0``: ``|z_world| <
  ground_eps`` (world units; the ground truth's depth is float32, exact to about 1e-6 of
  the depth).
* **near ground**: the nearest ``near_quantile`` (default the nearest half) of the view's
  ground pixels: ground pixels whose true depth is at most the ``near_quantile`` quantile of
  the true depths of that view's ground pixels. A view without ground pixels has no near
  ground and is left out of the overall figures.
* **within**: the fraction of the near-ground pixels whose estimated depth lies within
  ``tolerance`` (default 1 %) of the truth, relative (``|d - d_gt| <= tolerance * d_gt``); a
  pixel without an estimate counts as not within. **completeness**: the fraction of them
  with any estimate.

Overall figures pool the near-ground pixels of every view (each pixel counts once), and give
the mean over the views beside them. Depths are compared in the ground truth's units, after
the workspace's scale as :func:`mvs_cli.eval.depth.depth_scale` finds it (1 for a workspace
oriented on the true cameras).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvs_cli.errors import GroundTruthError, MissingInputError, ModelFileError, ToleranceError
from mvs_cli.io.depthmap import backproject
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)

DEFAULT_TOLERANCE = 0.01  # relative depth error counted as correct
DEFAULT_NEAR_QUANTILE = 0.5  # the nearest half of each view's ground pixels
DEFAULT_GROUND_EPS = 1e-3  # world units: |z_world| below this is on the ground plane


@dataclass(frozen=True)
class GroundViewScore:
    """One view's near-ground score.

    Attributes:
        name: Image name.
        ground_pixels: Pixels whose true surface is the ground plane.
        near_pixels: Of those, the near ground (see the module docstring).
        near_max_depth: The largest true depth counted as near, world units (NaN: no ground).
        within: Fraction of the near-ground pixels within the tolerance (NaN: no near ground).
        completeness: Fraction of the near-ground pixels with an estimate (NaN: none).
    """

    name: str
    ground_pixels: int
    near_pixels: int
    near_max_depth: float
    within: float
    completeness: float


@dataclass(frozen=True)
class GroundScore:
    """Near-ground scores of a workspace's depth maps.

    Attributes:
        views: Per view, in image-name order (views with no ground included, with NaNs).
        tolerance: Relative depth error counted as within.
        near_quantile: Share of each view's ground pixels (the nearest) that is near ground.
        near_pixels: Near-ground pixels over all views.
        within: Fraction of all near-ground pixels within the tolerance (pooled).
        completeness: Fraction of all near-ground pixels with an estimate (pooled).
        within_view_mean: Mean of the views' ``within`` over the views with near ground.
    """

    views: tuple[GroundViewScore, ...]
    tolerance: float
    near_quantile: float
    near_pixels: int
    within: float
    completeness: float
    within_view_mean: float


def _check_parameters(tolerance: float, near_quantile: float, ground_eps: float) -> None:
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ToleranceError(f"tolerance = {tolerance!r} must be a positive relative error")
    if not (0.0 < near_quantile <= 1.0):
        raise ValueError(f"near_quantile = {near_quantile!r} must be in (0, 1]")
    if not (math.isfinite(ground_eps) and ground_eps > 0):
        raise ValueError(f"ground_eps = {ground_eps!r} must be a positive length")


def ground_plane_mask(
    gt_depth: np.ndarray,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    ground_eps: float = DEFAULT_GROUND_EPS,
) -> np.ndarray:
    """(H, W) bool: the pixels whose true surface lies on the plane ``z_world = 0``.

    Args:
        gt_depth: (H, W) true z-depths, world units; 0 or non-finite where there is none.
        K: (3, 3) PINHOLE camera matrix of the ground truth (COLMAP's pixels: the top-left
            pixel's centre at (0.5, 0.5)).
        cam_from_world: (3, 4) ``[R | t]``, ``x_cam = R x_world + t``.
        ground_eps: World units; ``|z_world|`` below it is on the plane.

    Raises:
        GroundTruthError: arrays of the wrong shapes.
    """
    gt_depth = np.asarray(gt_depth)
    K = np.asarray(K, dtype=np.float64)
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    if gt_depth.ndim != 2 or K.shape != (3, 3) or cam_from_world.shape != (3, 4):
        raise GroundTruthError(
            f"gt_depth {gt_depth.shape}, K {K.shape}, cam_from_world {cam_from_world.shape}: "
            "expected (H, W), (3, 3) and (3, 4)"
        )
    has = np.isfinite(gt_depth) & (gt_depth > 0)
    z = np.where(has, gt_depth, 0.0).astype(np.float64)
    rows, cols = np.indices(gt_depth.shape, dtype=np.float64)
    world = backproject(K, cam_from_world, cols + 0.5, rows + 0.5, z)
    return has & (np.abs(world[..., 2]) < ground_eps)


def near_ground_mask(
    gt_depth: np.ndarray,
    ground: np.ndarray,
    near_quantile: float = DEFAULT_NEAR_QUANTILE,
) -> tuple[np.ndarray, float]:
    """The near ground of one view: ``(mask, max_depth)``.

    ``mask`` (H, W) bool: the ``ground`` pixels whose true depth is at most ``max_depth``, the
    ``near_quantile`` quantile of the true depths of the ground pixels (NaN, and an empty
    mask, when there are none).

    Raises:
        GroundTruthError: ``ground`` and ``gt_depth`` of different shapes.
        ValueError: ``near_quantile`` outside (0, 1].
    """
    gt_depth = np.asarray(gt_depth)
    ground = np.asarray(ground, dtype=bool)
    if ground.shape != gt_depth.shape:
        raise GroundTruthError(f"ground mask {ground.shape} and gt_depth {gt_depth.shape} differ")
    if not (0.0 < near_quantile <= 1.0):
        raise ValueError(f"near_quantile = {near_quantile!r} must be in (0, 1]")
    if not ground.any():
        return np.zeros_like(ground), float("nan")
    max_depth = float(np.quantile(gt_depth[ground].astype(np.float64), near_quantile))
    return ground & (gt_depth <= max_depth), max_depth


def score_view(
    name: str,
    depth: np.ndarray,
    gt_depth: np.ndarray,
    ground: np.ndarray,
    tolerance: float = DEFAULT_TOLERANCE,
    near_quantile: float = DEFAULT_NEAR_QUANTILE,
) -> GroundViewScore:
    """One view's near-ground score (see the module docstring).

    Args:
        name: Image name, for the result.
        depth: (h, w) estimated z-depths in the ground truth's units, 0 or non-finite where
            there is none; resampled (nearest) to the ground truth's size when it differs.
        gt_depth: (H, W) true z-depths.
        ground: (H, W) bool, :func:`ground_plane_mask` of the view.
        tolerance, near_quantile: See the module docstring.

    Raises:
        GroundTruthError: arrays that are not 2-D, or ``ground`` not of ``gt_depth``'s shape.
        ToleranceError: a tolerance that is not a positive number.
    """
    _check_parameters(tolerance, near_quantile, DEFAULT_GROUND_EPS)
    depth = np.asarray(depth, dtype=np.float32)
    gt_depth = np.asarray(gt_depth)
    if depth.ndim != 2 or gt_depth.ndim != 2:
        raise GroundTruthError(
            f"{name}: depth {depth.shape} and gt_depth {gt_depth.shape} must both be (H, W)"
        )
    if depth.shape != gt_depth.shape:
        import cv2

        depth = cv2.resize(depth, gt_depth.shape[::-1], interpolation=cv2.INTER_NEAREST)
    near, max_depth = near_ground_mask(gt_depth, ground, near_quantile)
    n_near = int(near.sum())
    if n_near == 0:
        nan = float("nan")
        return GroundViewScore(name, int(np.count_nonzero(ground)), 0, max_depth, nan, nan)
    d = depth[near]
    g = gt_depth[near].astype(np.float64)
    has = np.isfinite(d) & (d > 0)
    ok = has & (np.abs(np.where(has, d, 0.0) - g) <= tolerance * g)
    return GroundViewScore(
        name,
        int(np.count_nonzero(ground)),
        n_near,
        max_depth,
        float(np.count_nonzero(ok)) / n_near,
        float(np.count_nonzero(has)) / n_near,
    )


def summarise(views: list[GroundViewScore], tolerance: float, near_quantile: float) -> GroundScore:
    """The overall figures of per-view scores (pooled over pixels, and the views' mean)."""
    scored = [v for v in views if v.near_pixels > 0]
    n = sum(v.near_pixels for v in scored)
    if n == 0:
        nan = float("nan")
        return GroundScore(tuple(views), tolerance, near_quantile, 0, nan, nan, nan)
    within = sum(v.within * v.near_pixels for v in scored) / n
    complete = sum(v.completeness * v.near_pixels for v in scored) / n
    return GroundScore(
        tuple(views),
        tolerance,
        near_quantile,
        n,
        float(within),
        float(complete),
        float(np.mean([v.within for v in scored])),
    )


def _pinhole_cameras(gt_cameras: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Image name -> (K, cam_from_world) of the ground truth's posed PINHOLE images."""
    from mvs_cli.io.colmap_model import load_model

    try:
        rec = load_model(Path(gt_cameras))
    except ModelFileError as e:
        raise GroundTruthError(f"gt cameras: {e}") from None
    cams: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        camera = rec.cameras[image.camera_id]
        if camera.model.name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise GroundTruthError(
                f"gt cameras {gt_cameras}: {image.name} has a {camera.model.name} camera; the "
                "near-ground scorer needs PINHOLE ground truth (as the sample scenes write)"
            )
        K = np.asarray(camera.calibration_matrix(), dtype=np.float64)
        cams[image.name] = (K, np.asarray(image.cam_from_world().matrix(), dtype=np.float64))
    return cams


def score_near_ground(
    ws: Workspace,
    gt_depth_dir: Path,
    gt_cameras: Path,
    tolerance: float = DEFAULT_TOLERANCE,
    near_quantile: float = DEFAULT_NEAR_QUANTILE,
    ground_eps: float = DEFAULT_GROUND_EPS,
) -> GroundScore:
    """Near-ground scores of the filtered depth maps of ``ws``.

    Args:
        ws: A workspace with depth maps (``mvs depth``).
        gt_depth_dir: Ground-truth depth maps (``scene/gt/depth``, ``<image>.npz``).
        gt_cameras: The ground truth's COLMAP model (``scene/gt/sparse``): its cameras find
            the ground pixels, and align a self-calibrated workspace's scale.
        tolerance, near_quantile, ground_eps: See the module docstring.

    Raises:
        MissingInputError: no depth maps in ``ws``.
        GroundTruthError: ``gt_depth_dir`` not a folder, the ground truth's cameras unreadable
            or not PINHOLE, no depth map with both a ground truth and a camera, or no ground
            pixel in any of them.
        DamagedFileError: a depth map that cannot be read.
        ToleranceError: a tolerance that is not a positive number.
    """
    from mvs_cli.eval.depth import _gt_file, depth_scale, load_gt_depth

    _check_parameters(tolerance, near_quantile, ground_eps)
    gt_depth_dir = Path(gt_depth_dir)
    if not gt_depth_dir.is_dir():
        raise GroundTruthError(f"ground-truth depth: {gt_depth_dir} is not a folder")
    files = ws.depth_maps()
    if not files:
        raise MissingInputError(f"no depth maps in {ws.depth_dir}: run `mvs depth` first")
    cams = _pinhole_cameras(gt_cameras)
    # Known poses: the ground truth's units already. Self-calibrated: align to gt_cameras.
    sfm = ws.details("sfm")
    self_calibrated = sfm is not None and not sfm.known_poses
    scale = depth_scale(ws, Path(gt_cameras) if self_calibrated else None)
    views = []
    for name in sorted(files):
        gt_path = _gt_file(gt_depth_dir, name)
        if gt_path is None or name not in cams:
            log.debug("near ground: %s has no ground truth or no gt camera; left out", name)
            continue
        gt = load_gt_depth(gt_path)
        K, cam_from_world = cams[name]
        ground = ground_plane_mask(gt, K, cam_from_world, ground_eps)
        depth = ws.load_depth_map(name, maps=()).depth * np.float32(scale)
        views.append(score_view(name, depth, gt, ground, tolerance, near_quantile))
    if not views:
        raise GroundTruthError(
            f"none of the {len(files)} depth maps has both a ground truth in {gt_depth_dir} "
            f"and a camera in {gt_cameras}"
        )
    if not any(v.near_pixels for v in views):
        raise GroundTruthError(
            f"no view of {gt_depth_dir} sees the ground plane z = 0: the near-ground score "
            "needs a scene on it (the sample scenes)"
        )
    return summarise(views, tolerance, near_quantile)


def format_score(score: GroundScore) -> str:
    """A plain-text table: one line per view, then the pooled figures."""
    from mvs_cli.eval.tables import align_columns

    key = f"within {score.tolerance * 100:g}%"
    rows = [["view", "ground px", "near px", "near <= depth", key, "complete"]]
    for v in score.views:
        rows.append(
            [
                v.name,
                str(v.ground_pixels),
                str(v.near_pixels),
                f"{v.near_max_depth:.3f}",
                f"{v.within:.3f}",
                f"{v.completeness:.3f}",
            ]
        )
    rows.append(
        ["all", "", str(score.near_pixels), "", f"{score.within:.3f}", f"{score.completeness:.3f}"]
    )
    return align_columns(rows)
