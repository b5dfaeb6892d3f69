"""``mvs features IMAGES WS``: SIFT tie points and camera priors into ``WS/database.db``.

The image folder is scanned and the cameras grouped before anything in the workspace is
touched; the database is built under a temporary name and replaces the old one only when
complete. The result depends on the images (name, size, time) and the settings.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mvs_cli.config import FeaturesConfig
from mvs_cli.errors import ImageFolderError, MissingInputError, UnreadableImageError
from mvs_cli.images import scan_images
from mvs_cli.intrinsics import given_camera, group_cameras
from mvs_cli.io.database import open_database, write_camera, write_image
from mvs_cli.pipeline.lifecycle import (
    Context,
    Outcome,
    RunInputs,
    Stage,
    StageResult,
    run_stage,
)
from mvs_cli.records import CameraRecord, FeaturesRecord
from mvs_cli.sift import extraction
from mvs_cli.stages.common import colmap_log, progress_options
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)


def prepare(ctx: Context) -> list:
    image_dir = ctx.inputs.image_dir
    last = ctx.ws.details("features")
    if image_dir is None:  # a rerun: the folder the last run read
        if last is None:
            raise MissingInputError(f"no image folder given for the workspace {ctx.ws.root}")
        image_dir = last.image_dir
    image_dir = Path(image_dir)
    if last is not None and Path(last.image_dir) != image_dir.resolve() and not ctx.checking:
        log.warning(
            "features: %s was made from the images in %s; this run reads %s: every later "
            "stage runs again and replaces what it made from the old images",
            ctx.ws.root,
            last.image_dir,
            image_dir.resolve(),
        )
    scan = scan_images(image_dir, ctx.cfg.max_image_pixels)
    # said by action(), when the stage runs: an up-to-date stage does not repeat them
    warnings = [f"skipping {image_dir / name}: {reason}" for name, reason in scan.skipped]
    given = given_camera(ctx.cfg)
    groups = group_cameras(scan.images, ctx.cfg, given)
    ctx.state = (image_dir, scan, groups, warnings)
    camera = [] if given is None else [given.to_dict()]  # the camera file's content
    files = [(im.name, im.file_size, im.mtime_ns) for im in scan.images]
    return [str(image_dir.resolve())] + files + camera


def action(ctx: Context) -> Outcome:
    ws, cfg = ctx.ws, ctx.cfg
    image_dir, scan, groups, warnings = ctx.state
    for w in warnings:
        log.warning(w)
    camera_of = {name: g for g in groups for name in g.image_names}

    per_image: dict[str, int] = {}
    written_cameras: set[int] = set()
    with ws.new_database() as tmp_db, colmap_log(ws, ctx.stage):
        with open_database(tmp_db) as db, extraction(cfg, len(scan.images)) as extract:
            bar = tqdm(
                extract(scan.images),
                total=len(scan.images),
                desc="features",
                unit="img",
                **progress_options(),
            )
            image_id = 0
            for res in bar:
                if isinstance(res, UnreadableImageError):
                    msg = f"skipping {image_dir / res.name}: {res.reason}"
                    log.warning(msg)
                    warnings.append(msg)
                    continue
                info, kp, desc = res
                group = camera_of[info.name]
                cam_id = group.camera.camera_id
                if cam_id not in written_cameras:
                    write_camera(db, group.camera)
                    written_cameras.add(cam_id)
                image_id += 1
                write_image(db, image_id, info.name, cam_id, kp, desc)
                per_image[info.name] = len(kp)
        if len(per_image) < 2:
            raise ImageFolderError(
                f"image folder {image_dir} has {len(per_image)} decodable image(s), at least 2 "
                "are needed"
            )

    counts_kp = np.array(list(per_image.values()))
    used = [g for g in groups if g.camera.camera_id in written_cameras]
    counts = {
        "images": len(per_image),
        "skipped": len(scan.skipped) + (len(scan.images) - len(per_image)),
        "cameras": len(used),
        "keypoints_total": int(counts_kp.sum()),
        "keypoints_mean": round(float(counts_kp.mean()), 1),
        "keypoints_min": int(counts_kp.min()),
        "keypoints_max": int(counts_kp.max()),
    }
    cameras = [
        CameraRecord(
            camera_id=g.camera.camera_id,
            model=g.camera.model.name,
            width_px=g.camera.width,
            height_px=g.camera.height,
            params=[float(p) for p in g.camera.params],
            focal_source=g.focal_source,
            params_fixed=g.params_fixed,
            num_images=sum(1 for n in g.image_names if n in per_image),
        )
        for g in used
    ]
    details = FeaturesRecord(
        image_dir=str(image_dir.resolve()),
        intrinsics_fixed=any(g.params_fixed for g in groups),
        cameras=cameras,
        skipped_files=list(warnings),
        keypoints_per_image=per_image,
        image_geometry={
            im.name: [im.width_px, im.height_px, im.orientation]
            for im in scan.images
            if im.name in per_image
        },
    )
    log.debug(
        "features: %d images, %d cameras, %.0f keypoints per image",
        counts["images"],
        counts["cameras"],
        counts["keypoints_mean"],
    )
    return Outcome(counts, [ws.database_path], details, tuple(warnings))


STAGE = Stage(
    "features",
    "features",
    action,
    prepare=prepare,
    files="the images in its folder (added, removed, or their sizes or times) or the camera file",
    details=FeaturesRecord,
    key_counts=(("images", "images"), ("keypoints_mean", "keypoints/image")),
    takes=("image_dir",),
    summary="Tie points: SIFT keypoints and camera priors into WS/database.db.",
    help="Tie points: SIFT keypoints and camera priors of the images in IMAGES into "
    "WS/database.db.",
    per_view=True,
)


def run(image_dir: Path, ws: Workspace, cfg: FeaturesConfig, force: bool = False) -> StageResult:
    """Extract tie points from every readable image under ``image_dir`` into ``ws``'s database."""
    return run_stage(STAGE, ws, cfg, force, RunInputs(image_dir=Path(image_dir)))
