"""``mvs stereo-eval DATASET_DIR --work DIR``: two-view depth on Middlebury 2014 pairs, scored.

For each scene folder (``im0.png``, ``im1.png``, ``calib.txt``, ``disp0GT.pfm``,
``mask0nocc.png``, ``gt_colmap/``) the workspace ``DIR/<scene>/`` is built with the ordinary
stages: features and matching of the two images, ``sfm --known-poses gt_colmap`` (so the
cameras are the ground truth's), undistortion, and depth maps for both views (im1's map is what
the left-right check of im0 compares against). The depth of ``im0.png`` is then converted to
disparity and scored as bad-2.0.

Two views have their own settings (:func:`two_view_config`): the cost is the single source's,
and the consistency filter is the left-right check with that source.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mvs_cli.config import CameraMode, DepthConfig, PipelineConfig
from mvs_cli.dense_eval import (
    GroundTruthError,
    align_columns,
    bad_pixels,
    depth_to_disparity,
    read_calib,
    read_pfm,
)
from mvs_cli.stages import depth, features, match, sfm, undistort
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)

REQUIRED = ("im0.png", "im1.png", "calib.txt", "disp0GT.pfm", "gt_colmap")


def two_view_config(cfg: DepthConfig) -> DepthConfig:
    """The depth settings for a stereo pair.

    One source, so the cost is that source's and the geometric filter is the left-right check
    with it, at 2 px and without the multi-view depth tolerance (a stereo pair's depth error
    grows with depth squared). With a single view to match, wide textureless areas decide the
    score: one more pyramid level, a wider window (13 px, still 25 samples) and sharper
    bilateral weights (chosen on Adirondack, then fixed for all 15 pairs). The pixels the
    left-right check rejects are filled from their farther row neighbour (mostly occlusions,
    which see the background), with confidence 0.
    """
    return dataclasses.replace(
        cfg,
        num_sources=1,
        top_k=1,
        min_consistent_views=1,
        geom_max_error_px=2.0,
        geom_max_rel_depth=0.1,
        max_cost=2.0,
        num_levels=3,
        window_radius_px=6,
        window_step_px=3,
        sigma_color=0.1,
        fill_holes=True,
    )


@dataclass(frozen=True)
class StereoResult:
    scene: str
    bad2_all: float
    bad2_nonocc: float
    completeness: float
    seconds: float
    depth_seconds: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def find_scenes(dataset_dir: Path, names: list[str] | None = None) -> list[Path]:
    dataset_dir = Path(dataset_dir)
    if not dataset_dir.is_dir():
        raise GroundTruthError(f"{dataset_dir} is not a folder")
    scenes = sorted(
        p for p in dataset_dir.iterdir() if p.is_dir() and all((p / r).exists() for r in REQUIRED)
    )
    if names:
        by_name = {p.name: p for p in scenes}
        missing = [n for n in names if n not in by_name]
        if missing:
            raise GroundTruthError(f"--scene: no Middlebury scene {missing[0]} in {dataset_dir}")
        scenes = [by_name[n] for n in names]
    if not scenes:
        raise GroundTruthError(
            f"no Middlebury 2014 scene in {dataset_dir} (folders with {', '.join(REQUIRED)})"
        )
    return scenes


def _image_folder(scene: Path, ws_root: Path) -> Path:
    """A folder holding only the pair (the scene folder also holds masks and ground truth)."""
    folder = ws_root / "pair"
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("im0.png", "im1.png"):
        link = folder / name
        target = (scene / name).resolve()
        if link.is_symlink() and link.resolve() == target:
            continue
        if link.exists() or link.is_symlink():
            link.unlink()
        os.symlink(target, link)
    return folder


def evaluate_scene(
    scene: Path, work: Path, cfg: PipelineConfig, force: bool = False
) -> StereoResult:
    t0 = time.perf_counter()
    ws = Workspace(Path(work) / scene.name)
    ws.ensure_writable()
    images = _image_folder(scene, ws.root)
    fcfg = dataclasses.replace(cfg.features, camera_mode=CameraMode.PER_IMAGE)
    features.run(images, ws, fcfg, force=force)
    match.run(ws, cfg.match, force=force)
    sfm.run(ws, cfg.sfm, force=force, known_poses=scene / "gt_colmap")
    undistort.run(ws, cfg.undistort, force=force)
    t1 = time.perf_counter()
    depth.run(ws, two_view_config(cfg.depth), force=force)
    depth_s = time.perf_counter() - t1
    path = ws.depth_path("im0.png")
    with np.load(path) as f:
        z = f["depth"]
        K = f["K"]
    calib = read_calib(scene / "calib.txt")
    gt = read_pfm(scene / "disp0GT.pfm")
    if z.shape != gt.shape:
        raise GroundTruthError(
            f"{scene.name}: depth map {z.shape[::-1]} differs from the ground truth "
            f"{gt.shape[::-1]}; undistort with --max-image-size {max(gt.shape)} or more"
        )
    calib = dataclasses.replace(calib, f_px=float(K[0, 0]))
    disp = depth_to_disparity(z, calib)
    mask = None
    if (scene / "mask0nocc.png").is_file():
        from PIL import Image

        mask = np.asarray(Image.open(scene / "mask0nocc.png").convert("L")) == 255
    finite = np.isfinite(gt)
    return StereoResult(
        scene.name,
        bad_pixels(disp, gt, None),
        bad_pixels(disp, gt, mask),
        float((z[finite] > 0).mean()),
        time.perf_counter() - t0,
        depth_s,
    )


def run(
    dataset_dir: Path,
    work: Path,
    cfg: PipelineConfig,
    scenes: list[str] | None = None,
    force: bool = False,
) -> list[StereoResult]:
    results = []
    for scene in find_scenes(dataset_dir, scenes):
        r = evaluate_scene(scene, work, cfg, force=force)
        log.info("%s: bad-2.0 %.3f (non-occluded %.3f)", r.scene, r.bad2_all, r.bad2_nonocc)
        results.append(r)
    return results


def format_results(results: list[StereoResult]) -> str:
    rows = [["scene", "bad-2.0 all", "bad-2.0 nonocc", "complete", "depth s", "total s"]]
    for r in results:
        rows.append(
            [
                r.scene,
                f"{r.bad2_all:.3f}",
                f"{r.bad2_nonocc:.3f}",
                f"{r.completeness:.3f}",
                f"{r.depth_seconds:.1f}",
                f"{r.seconds:.1f}",
            ]
        )
    if len(results) > 1:
        rows.append(
            [
                "mean",
                f"{np.mean([r.bad2_all for r in results]):.3f}",
                f"{np.mean([r.bad2_nonocc for r in results]):.3f}",
                f"{np.mean([r.completeness for r in results]):.3f}",
                f"{np.mean([r.depth_seconds for r in results]):.1f}",
                f"{np.mean([r.seconds for r in results]):.1f}",
            ]
        )
    return align_columns(rows)
