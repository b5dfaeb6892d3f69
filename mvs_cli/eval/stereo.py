"""``mvs stereo-eval DATASET_DIR --work DIR``: two-view depth on Middlebury 2014 pairs, scored.

The depth of ``im0`` converted to disparity ``d = f * baseline / Z - doffs`` and scored as
bad-2.0, the fraction of pixels with a finite ground truth whose error exceeds 2 px, a missing
value counted as bad; over all pixels and over the non-occluded mask.

For each scene folder (``im0.png``, ``im1.png``, ``calib.txt``, ``disp0GT.pfm``,
``mask0nocc.png``, ``gt_colmap/``) the workspace ``DIR/<scene>/`` is built with the pipeline
(:func:`mvs_cli.pipeline.runner.run_pipeline`): features and matching of the two images,
``sfm --known-poses gt_colmap`` (so the cameras are the ground truth's), undistortion, and
depth maps for both views (im1's map is what the left-right check of im0 compares against).

Two views have their own settings (:func:`mvs_cli.rig.twoview.two_view_config`): the cost is
the single source's, and the consistency filter is the left-right check with that source.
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

from mvs_cli.config import CameraMode, PipelineConfig
from mvs_cli.errors import GroundTruthError
from mvs_cli.eval.tables import align_columns
from mvs_cli.io.middlebury import StereoCalib, read_calib
from mvs_cli.io.pfm import read_pfm
from mvs_cli.pipeline.lifecycle import RunInputs
from mvs_cli.pipeline.runner import run_pipeline
from mvs_cli.rig.twoview import two_view_config
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)

REQUIRED = ("im0.png", "im1.png", "calib.txt", "disp0GT.pfm", "gt_colmap")
# The pairs two_view_config was chosen on (fold A of benchmarks/cv_stereo.py): a figure on
# them is not evidence for it.
TUNED_ON = (
    "Adirondack",
    "Jadeplant",
    "MotorcycleE",
    "PianoL",
    "Playroom",
    "PlaytableP",
    "Shelves",
    "Vintage",
)


@dataclass(frozen=True)
class StereoResult:
    """One pair's scores; a pair that failed has ``error`` and counts as all pixels bad."""

    scene: str
    bad2_all: float
    bad2_nonocc: float
    completeness: float
    seconds: float
    depth_seconds: float
    error: str | None = None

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
    scene: Path,
    work: Path,
    cfg: PipelineConfig,
    force: bool = False,
    two_view: dict[str, Any] | None = None,
) -> StereoResult:
    """Score one pair; ``two_view`` changes settings of :func:`two_view_config` (the
    cross-validation of ``benchmarks/cv_stereo.py``)."""
    t0 = time.perf_counter()
    ws = Workspace(Path(work) / scene.name)
    ws.ensure_writable()
    images = _image_folder(scene, ws.root)
    cfg = dataclasses.replace(
        cfg,
        features=dataclasses.replace(cfg.features, camera_mode=CameraMode.PER_IMAGE),
        depth=dataclasses.replace(two_view_config(cfg.depth), **(two_view or {})),
    )
    known = RunInputs(known_poses=scene / "gt_colmap")
    run_pipeline(ws, cfg, images, until="undistort", force=force, inputs=known)
    t1 = time.perf_counter()
    run_pipeline(ws, cfg, start="depth", until="depth", force=force)
    depth_s = time.perf_counter() - t1
    im0 = ws.load_depth_map("im0.png")
    z, K = im0.depth, im0.K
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


def evaluate(
    dataset_dir: Path,
    work: Path,
    cfg: PipelineConfig,
    scenes: list[str] | None = None,
    force: bool = False,
) -> list[StereoResult]:
    """Every scene scored in turn (see :func:`score_scene`)."""
    return [score_scene(scene, work, cfg, force) for scene in find_scenes(dataset_dir, scenes)]


def score_scene(
    scene: Path,
    work: Path,
    cfg: PipelineConfig,
    force: bool = False,
    two_view: dict[str, Any] | None = None,
) -> StereoResult:
    """:func:`evaluate_scene`, or, when the pair fails, a result with its ``error`` and every
    pixel bad (logged), so that the pairs after it are still scored."""
    t0 = time.perf_counter()
    try:
        r = evaluate_scene(scene, work, cfg, force=force, two_view=two_view)
    except Exception as e:  # any failure of one pair: reported, and the run goes on
        why = " ".join(str(e).split()) or type(e).__name__
        log.error("%s: failed, counted as all pixels bad: %s", scene.name, why)
        log.debug("%s failed", scene.name, exc_info=True)
        return StereoResult(scene.name, 1.0, 1.0, 0.0, time.perf_counter() - t0, 0.0, why)
    log.info("%s: bad-2.0 %.3f (non-occluded %.3f)", r.scene, r.bad2_all, r.bad2_nonocc)
    return r


def format_results(results: list[StereoResult]) -> str:
    rows = [["scene", "bad-2.0 all", "bad-2.0 nonocc", "complete", "depth s", "total s"]]
    for r in results:
        if r.error is not None:
            rows.append([r.scene, "1.000", "1.000", "0.000", "-", f"{r.seconds:.1f}"])
            continue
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
    failed = [f"{r.scene} FAILED: {r.error}" for r in results if r.error is not None]
    return "\n".join([align_columns(rows), *failed])


# ---- Middlebury 2014 scores ------------------------------------------------------------------
def depth_to_disparity(depth: np.ndarray, calib: StereoCalib) -> np.ndarray:
    """d = f * baseline / Z - doffs; NaN where there is no depth."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(depth > 0, calib.f_px * calib.baseline / depth - calib.doffs, np.nan)


def bad_pixels(
    disparity: np.ndarray, gt: np.ndarray, mask: np.ndarray | None, threshold_px: float = 2.0
) -> float:
    """Fraction of pixels with a finite ground truth (within ``mask``) whose disparity error
    exceeds ``threshold_px``; a missing (NaN) disparity counts as bad."""
    valid = np.isfinite(gt)
    if mask is not None:
        valid &= mask
    err = np.abs(disparity - gt)
    bad = ~np.isfinite(err) | (err > threshold_px)
    return float(bad[valid].mean()) if valid.any() else float("nan")


def scale_scene(scene: Path, out: Path, factor: float) -> Path:
    """A copy of the Middlebury scene folder ``scene`` resized by ``factor`` (0 < factor <= 1)
    into ``out`` (the folder is written, then returned): the images area-averaged, the
    ground-truth disparity sampled at the nearest pixel and scaled, ``calib.txt``'s focal
    lengths, principal points, ``doffs``, ``ndisp`` and size scaled, and ``gt_colmap``'s
    cameras with them (the baseline stays). Small pairs of small disparities, from real ones."""
    import cv2

    from mvs_cli.io.colmap_model import load_model
    from mvs_cli.io.pfm import write_pfm

    if not 0 < factor <= 1:
        raise GroundTruthError(f"--scale {factor}: must be in (0, 1]")
    calib = read_calib(scene / "calib.txt")
    w = max(8, int(round(calib.width_px * factor)))
    h = max(8, int(round(calib.height_px * factor)))
    sx, sy = w / calib.width_px, h / calib.height_px
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name in ("im0.png", "im1.png"):
        img = cv2.imread(str(scene / name), cv2.IMREAD_COLOR)
        if img is None:
            raise GroundTruthError(f"{scene / name} is not a readable image")
        cv2.imwrite(str(out / name), cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA))
    gt = read_pfm(scene / "disp0GT.pfm")
    write_pfm(out / "disp0GT.pfm", cv2.resize(gt, (w, h), interpolation=cv2.INTER_NEAREST) * sx)
    if (scene / "mask0nocc.png").is_file():
        mask = cv2.imread(str(scene / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(
            str(out / "mask0nocc.png"), cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST)
        )

    def k_text(K: np.ndarray) -> str:
        return f"[{K[0, 0] * sx} 0 {K[0, 2] * sx} ; 0 {K[1, 1] * sy} {K[1, 2] * sy} ; 0 0 1]"

    (out / "calib.txt").write_text(
        f"cam0={k_text(calib.K0)}\ncam1={k_text(calib.K1)}\ndoffs={calib.doffs * sx}\n"
        f"baseline={calib.baseline}\nwidth={w}\nheight={h}\n"
        f"ndisp={max(1, int(np.ceil(calib.ndisp * sx)))}\nisint=0\n"
    )
    rec = load_model(scene / "gt_colmap")
    for cam in rec.cameras.values():
        fx, fy, cx, cy = cam.params
        cam.params = [fx * sx, fy * sy, cx * sx, cy * sy]
        cam.width, cam.height = w, h
    (out / "gt_colmap").mkdir(exist_ok=True)
    rec.write_text(str(out / "gt_colmap"))
    return out
