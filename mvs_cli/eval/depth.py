"""Scoring depth maps against ground truth: ``mvs depth-eval``.

Depth maps (``mvs depth-eval``): per view, over the pixels with a ground-truth depth, the
fraction whose estimate lies within 0.5 %, 1 % and 2 % of the truth (a missing estimate counts
as a miss), the completeness (the fraction with any estimate), the same tolerances over the
pixels that have an estimate (accuracy), and the median relative error.

Depths are compared in the ground truth's units. A workspace oriented on the true cameras
(``mvs sfm --known-poses``) is in them already; a self-calibrated one (plain ``mvs sfm``) has a
scale of its own: it is scored after the similarity that aligns its cameras to the ground
truth's (``gt_cameras``, a COLMAP model; a similarity scales every depth by its scale), and
refused without them.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mvs_cli.errors import GroundTruthError, MissingInputError
from mvs_cli.eval.tables import align_columns
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)

TOLERANCES = (0.005, 0.01, 0.02)


@dataclass(frozen=True)
class DepthScore:
    name: str
    gt_pixels: int
    completeness: float
    within: dict[str, float]  # of ground-truth pixels, per tolerance
    accuracy: dict[str, float]  # of pixels with an estimate and a truth, per tolerance
    median_rel_error: float


def _key(tol: float) -> str:
    return f"{tol * 100:g}%"


def score_depth(name: str, depth: np.ndarray, gt: np.ndarray) -> DepthScore:
    """Scores of one depth map against its ground truth (resampled to it if sizes differ)."""
    import cv2

    if depth.shape != gt.shape:
        depth = cv2.resize(depth, gt.shape[::-1], interpolation=cv2.INTER_NEAREST)
    has_gt = np.isfinite(gt) & (gt > 0)
    n_gt = int(has_gt.sum())
    both = has_gt & (depth > 0)
    rel = np.abs(depth[both] - gt[both]) / gt[both]
    n_both = int(both.sum())
    within = {_key(t): float((rel <= t).sum() / n_gt) if n_gt else 0.0 for t in TOLERANCES}
    accuracy = {_key(t): float((rel <= t).mean()) if n_both else 0.0 for t in TOLERANCES}
    return DepthScore(
        name,
        n_gt,
        n_both / n_gt if n_gt else 0.0,
        within,
        accuracy,
        float(np.median(rel)) if n_both else float("nan"),
    )


def load_gt_depth(path: Path) -> np.ndarray:
    """A ground-truth depth map: ``.npz`` (key ``depth``), ``.npy``, or a PFM file."""
    path = Path(path)
    try:
        if path.suffix == ".npz":
            with np.load(path) as f:
                return np.asarray(f["depth"], dtype=np.float64)
        if path.suffix == ".npy":
            return np.load(path).astype(np.float64)
        if path.suffix == ".pfm":
            from mvs_cli.io.pfm import read_pfm

            return read_pfm(path)
    except (OSError, KeyError, ValueError) as e:
        raise GroundTruthError(f"cannot read ground-truth depth {path}: {e}") from None
    raise GroundTruthError(f"ground-truth depth {path}: unknown format (npz, npy or pfm)")


def _gt_file(gt_dir: Path, name: str) -> Path | None:
    for candidate in (f"{name}.npz", f"{name}.npy", f"{Path(name).stem}.npz", f"{name}.pfm"):
        if (gt_dir / candidate).is_file():
            return gt_dir / candidate
    return None


def depth_scale(ws: Workspace, gt_cameras: Path | None) -> float:
    """The factor that takes the workspace's depths into the ground truth's units: 1 for a
    workspace oriented on known poses, else the scale of the similarity aligning its cameras
    to ``gt_cameras``; GroundTruthError when it cannot be known."""
    sfm_details = ws.details("sfm")
    self_calibrated = sfm_details is not None and not sfm_details.known_poses
    if gt_cameras is None:
        if self_calibrated:
            raise GroundTruthError(
                f"{ws.root} was oriented by SfM without known poses, so its depths have a "
                "scale of their own: give --gt-cameras (the ground truth's COLMAP model) to "
                "align its cameras first, or orient it with `mvs sfm --known-poses`"
            )
        return 1.0
    from mvs_cli.errors import ModelFileError
    from mvs_cli.eval.sfm import compare_models
    from mvs_cli.io.colmap_model import load_model

    try:
        gt_rec = load_model(Path(gt_cameras))
    except ModelFileError as e:
        raise GroundTruthError(f"--gt-cameras: {e}") from None
    comparison = compare_models(gt_rec, ws.load_dense_model("depth-eval"))
    scale = float(comparison.alignment["scale"])
    log.info("depth-eval: the cameras align to %s at scale %.6g", gt_cameras, scale)
    return scale


def evaluate_workspace(
    ws: Workspace, gt_dir: Path, gt_cameras: Path | None = None
) -> list[DepthScore]:
    """Scores of every depth map of ``ws`` with a ground truth in ``gt_dir``, in the ground
    truth's units (see :func:`depth_scale`)."""
    gt_dir = Path(gt_dir)
    if not gt_dir.is_dir():
        raise GroundTruthError(f"--gt-depth: {gt_dir} is not a folder")
    files = ws.depth_maps()
    if not files:
        raise MissingInputError(f"no depth maps in {ws.depth_dir}: run `mvs depth` first")
    scale = depth_scale(ws, gt_cameras)
    scores = []
    for name in files:
        gt_path = _gt_file(gt_dir, name)
        if gt_path is None:
            continue
        depth = ws.load_depth_map(name, maps=()).depth * scale
        scores.append(score_depth(name, depth, load_gt_depth(gt_path)))
    if not scores:
        raise GroundTruthError(
            f"--gt-depth: none of the {len(files)} depth maps has a ground truth in {gt_dir} "
            f"(looked for <image name>.npz, e.g. {next(iter(files))}.npz)"
        )
    return scores


def summarise(scores: list[DepthScore]) -> dict[str, Any]:
    """Means over the views (each view counts once)."""
    keys = list(scores[0].within)
    return {
        "views": len(scores),
        "completeness": float(np.mean([s.completeness for s in scores])),
        "within": {k: float(np.mean([s.within[k] for s in scores])) for k in keys},
        "accuracy": {k: float(np.mean([s.accuracy[k] for s in scores])) for k in keys},
        "median_rel_error": float(np.nanmedian([s.median_rel_error for s in scores])),
    }


def scores_to_dict(scores: list[DepthScore]) -> dict[str, Any]:
    return {"mean": summarise(scores), "views": [asdict(s) for s in scores]}


def format_scores(scores: list[DepthScore]) -> str:
    keys = list(scores[0].within)
    head = ["view", "complete"] + [f"within {k}" for k in keys] + [f"acc {k}" for k in keys]
    head.append("med rel err")
    rows = [head]
    for s in scores:
        rows.append(
            [s.name, f"{s.completeness:.3f}"]
            + [f"{s.within[k]:.3f}" for k in keys]
            + [f"{s.accuracy[k]:.3f}" for k in keys]
            + [f"{s.median_rel_error:.4f}"]
        )
    m = summarise(scores)
    rows.append(
        ["mean", f"{m['completeness']:.3f}"]
        + [f"{m['within'][k]:.3f}" for k in keys]
        + [f"{m['accuracy'][k]:.3f}" for k in keys]
        + [f"{m['median_rel_error']:.4f}"]
    )
    return align_columns(rows)
