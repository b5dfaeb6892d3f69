"""``mvs undistort WS``: pinhole images of the largest model's registered views, for stereo.

Reads the model of ``mvs sfm`` (``WS/sparse/<engine>/0``) and the original images (through
our loader, so EXIF orientation is applied as ``mvs features`` applied it). Each camera is
replaced by its undistorted PINHOLE camera (:mod:`mvs_cli.dense.undistort`; no blank border by
default, largest side ``max_image_size_px``). Writes ``WS/dense/images/<name>`` and the
undistorted model ``WS/dense/sparse/`` (2D points moved with their images), replacing the
whole of ``WS/dense`` only on success.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from tqdm import tqdm

from mvs_cli.config import UndistortConfig
from mvs_cli.dense.undistort import undistort_image, undistort_points, undistorted_camera
from mvs_cli.errors import UndistortError, UnreadableImageError
from mvs_cli.pipeline.lifecycle import Context, Needs, Outcome, Stage, StageResult, run_stage
from mvs_cli.records import UndistortRecord
from mvs_cli.stages.common import image_infos, progress_options
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)


def prepare(ctx: Context) -> list[Any]:
    return ctx.ws.model_signature(ctx.ws.sfm_model_dir(ctx.stage))


def action(ctx: Context) -> Outcome:
    ws, cfg = ctx.ws, ctx.cfg
    model_dir, rec = ws.load_sfm_model(ctx.stage)
    infos = image_infos(ws)
    image_ids = sorted(rec.reg_image_ids(), key=lambda i: rec.images[i].name)
    missing = [rec.images[i].name for i in image_ids if rec.images[i].name not in infos]
    if missing:
        features = ws.details("features")
        folder = features.image_dir if features is not None else "?"
        raise UndistortError(
            f"image {missing[0]} of the model is not in {folder} any more "
            f"({len(missing)} missing): `mvs undistort` reads the original images"
        )
    pinholes = {cid: undistorted_camera(cam, cfg) for cid, cam in rec.cameras.items()}

    sizes: list[tuple[int, int]] = []
    with ws.replacing_dense() as dense:
        bar = tqdm(image_ids, desc="undistort", unit="img", **progress_options())
        for image_id in bar:
            image = rec.images[image_id]
            camera, pinhole = rec.cameras[image.camera_id], pinholes[image.camera_id]
            try:
                rgb = undistort_image(infos[image.name], camera, pinhole)
            except UnreadableImageError as e:
                raise UndistortError(f"{image.name}: {e.reason}") from None
            dense.save_image(image.name, rgb, cfg.jpeg_quality)
            sizes.append((pinhole.width, pinhole.height))
            points = image.points2D
            if len(points):
                xy = undistort_points(np.array([p.xy for p in points]), camera, pinhole)
                for p, q in zip(points, xy, strict=True):
                    p.xy = q
        for cid, pinhole in pinholes.items():
            rec.cameras[cid] = pinhole
        dense.save_model(rec)

    counts: dict[str, Any] = {
        "images": len(image_ids),
        "cameras": len(pinholes),
        "max_width_px": max(w for w, _ in sizes),
        "max_height_px": max(h for _, h in sizes),
    }
    outputs = [ws.dense_images_dir, ws.dense_sparse_dir]
    return Outcome(counts, outputs, UndistortRecord(model=ws.relative(model_dir)))


STAGE = Stage(
    "undistort",
    "undistort",
    action,
    requires=(Needs("sfm", "oriented model", "mvs sfm {ws}"),),
    prepare=prepare,
    files="the sparse model's files",
    details=UndistortRecord,
    key_counts=(("images", "images"), ("max_width_px", "width px")),
    summary="Undistort the registered images into WS/dense/.",
    help="Pinhole images of the largest model's views into WS/dense/ (images and model).",
)


def run(ws: Workspace, cfg: UndistortConfig, force: bool = False) -> StageResult:
    """Undistort the registered images of the largest model into ``WS/dense/``."""
    return run_stage(STAGE, ws, cfg, force)
