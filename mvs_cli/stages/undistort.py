"""``mvs undistort WS``: pinhole images of the largest model's registered views, for stereo.

Reads the model of ``mvs sfm`` (``WS/sparse/<engine>/0``) and the original images (through
our loader, so EXIF orientation is applied as ``mvs features`` applied it). Each camera is
replaced by the PINHOLE camera pycolmap's ``undistort_camera`` chooses (no blank border by
default, largest side ``max_image_size_px``); each image is resampled with OpenCV's ``remap``
through the camera's exact distortion model. Writes ``WS/dense/images/<name>`` and the
undistorted model ``WS/dense/sparse/`` (2D points moved with their images).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap
from PIL import Image
from tqdm import tqdm

from mvs_cli.config import UndistortConfig, config_hash, to_plain
from mvs_cli.errors import MissingInputError
from mvs_cli.images import ImageInfo, UnreadableImageError, load_image
from mvs_cli.stages.common import StageResult, hash_items, image_infos, progress_enabled
from mvs_cli.workspace import StageRecord, Workspace, atomic_dir, atomic_path

log = logging.getLogger(__name__)

STAGE = "undistort"


class UndistortError(MissingInputError):
    """An image of the model cannot be read for undistortion."""


def sfm_model_dir(ws: Workspace, for_command: str) -> Path:
    """The largest model of the last ``mvs sfm`` run, or a MissingInputError naming the fix."""
    rec = ws.stage_record("sfm")
    model = None if rec is None else ws.sparse_dir(rec.get("engine", "native"), 0)
    if model is None or not (model / "images.bin").is_file():
        raise MissingInputError(
            f"no oriented model in {ws.root}: run `mvs sfm {ws.root}` before `mvs {for_command}`"
        )
    return model


def undistorted_camera(camera: pycolmap.Camera, cfg: UndistortConfig) -> pycolmap.Camera:
    """The PINHOLE camera of the undistorted image (pycolmap's choice of size and focal)."""
    opts = pycolmap.UndistortCameraOptions()
    opts.max_image_size = cfg.max_image_size_px
    opts.min_scale = cfg.min_scale
    opts.max_scale = cfg.max_scale
    opts.blank_pixels = cfg.blank_pixels
    out = pycolmap.undistort_camera(opts, camera)
    out.camera_id = camera.camera_id
    return out


def undistort_maps(
    camera: pycolmap.Camera, pinhole: pycolmap.Camera
) -> tuple[np.ndarray, np.ndarray]:
    """remap() maps: for every pixel of ``pinhole``, where to read in an image of ``camera``
    (array-index coordinates; COLMAP's pixel centres are at +0.5)."""
    W, H = pinhole.width, pinhole.height
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    K = pinhole.calibration_matrix()
    rays = np.stack(
        [(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1], np.ones(u.size)], 1
    )
    xy = camera.img_from_cam(rays, check_cheirality=False)
    map_x = (xy[:, 0] - 0.5).reshape(H, W).astype(np.float32)
    map_y = (xy[:, 1] - 0.5).reshape(H, W).astype(np.float32)
    return map_x, map_y


def undistort_points(
    xy: np.ndarray, camera: pycolmap.Camera, pinhole: pycolmap.Camera
) -> np.ndarray:
    """Pixel coordinates of ``camera`` moved to the ``pinhole`` image."""
    if len(xy) == 0:
        return xy
    normalised = camera.cam_from_img(np.asarray(xy, dtype=np.float64))
    K = pinhole.calibration_matrix()
    return normalised * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


def _write_image(path: Path, rgb: np.ndarray, jpeg_quality: int) -> None:
    """Write with Pillow (OpenCV's PNG writer crashes in a process that loaded pycolmap: the
    two bundle different zlib builds)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    ext = path.suffix.lower()
    kwargs = {"quality": jpeg_quality} if ext in (".jpg", ".jpeg") else {}
    fmt = Image.registered_extensions().get(ext)
    if fmt is None:
        raise UndistortError(f"cannot write undistorted image {path.name}: unknown format")
    with atomic_path(path) as tmp:
        Image.fromarray(rgb).save(tmp, format=fmt, **kwargs)


def undistort_image(
    info: ImageInfo, camera: pycolmap.Camera, pinhole: pycolmap.Camera
) -> np.ndarray:
    """The RGB image of ``info`` (taken with ``camera``) resampled into ``pinhole``.

    A strongly reduced output is decoded at reduced size first, so the resampling does not
    alias.
    """
    scale = max(pinhole.width / camera.width, pinhole.height / camera.height)
    src_camera = camera
    max_side = None
    if scale < 0.75:
        max_side = max(int(round(max(camera.width, camera.height) * scale * 1.25)), 32)
    rgb = load_image(info, max_size_px=max_side, gray=False)
    if (rgb.shape[1], rgb.shape[0]) != (camera.width, camera.height):
        src_camera = pycolmap.Camera.create_from_model_name(
            camera.camera_id, camera.model.name, 1.0, camera.width, camera.height
        )
        src_camera.params = camera.params
        src_camera.rescale(rgb.shape[1], rgb.shape[0])
    map_x, map_y = undistort_maps(src_camera, pinhole)
    return cv2.remap(rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _model_signature(model: Path) -> str:
    return hash_items(
        [(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(model.glob("*.bin"))]
    )


def run(ws: Workspace, cfg: UndistortConfig, force: bool = False) -> StageResult:
    """Undistort the registered images of the largest model into ``WS/dense/``."""
    t0 = time.perf_counter()
    model_dir = sfm_model_dir(ws, STAGE)
    ws.ensure_writable()
    h_in = hash_items([ws.fingerprint("sfm") or "", _model_signature(model_dir)])
    h_cfg = config_hash(cfg)
    if not force and ws.is_up_to_date(STAGE, h_in, h_cfg):
        rec = ws.stage_record(STAGE) or {}
        return StageResult(STAGE, True, 0.0, rec.get("counts", {}), (ws.dense_dir,))

    rec = pycolmap.Reconstruction(str(model_dir))
    infos = image_infos(ws)
    image_ids = sorted(rec.reg_image_ids(), key=lambda i: rec.images[i].name)
    missing = [rec.images[i].name for i in image_ids if rec.images[i].name not in infos]
    if missing:
        folder = (ws.stage_record("features") or {}).get("image_dir", "?")
        raise UndistortError(
            f"image {missing[0]} of the model is not in {folder} any more "
            f"({len(missing)} missing): `mvs undistort` reads the original images"
        )
    pinholes = {cid: undistorted_camera(cam, cfg) for cid, cam in rec.cameras.items()}

    # Built in a temporary folder that replaces WS/dense (and the stereo layout in it) at the
    # end: the depth maps of the old images do not belong to the new ones.
    with atomic_dir(ws.dense_dir) as tmp:
        images_out = tmp / ws.dense_images_dir.relative_to(ws.dense_dir)
        sizes: list[tuple[int, int]] = []
        bar = tqdm(image_ids, desc="undistort", unit="img", disable=progress_enabled())
        for image_id in bar:
            image = rec.images[image_id]
            camera, pinhole = rec.cameras[image.camera_id], pinholes[image.camera_id]
            try:
                rgb = undistort_image(infos[image.name], camera, pinhole)
            except UnreadableImageError as e:
                raise UndistortError(f"{image.name}: {e.reason}") from None
            _write_image(images_out / image.name, rgb, cfg.jpeg_quality)
            sizes.append((pinhole.width, pinhole.height))
            points = image.points2D
            if len(points):
                xy = undistort_points(np.array([p.xy for p in points]), camera, pinhole)
                for p, q in zip(points, xy, strict=True):
                    p.xy = q
        for cid, pinhole in pinholes.items():
            rec.cameras[cid] = pinhole
        sparse_out = tmp / ws.dense_sparse_dir.relative_to(ws.dense_dir)
        sparse_out.mkdir()
        rec.write_binary(str(sparse_out))
    ws.invalidate("depth", "fuse", "mesh")

    counts: dict[str, Any] = {
        "images": len(image_ids),
        "cameras": len(pinholes),
        "max_width_px": max(w for w, _ in sizes),
        "max_height_px": max(h for _, h in sizes),
    }
    wall = time.perf_counter() - t0
    outputs = [
        str(ws.dense_images_dir.relative_to(ws.root)),
        str(ws.dense_sparse_dir.relative_to(ws.root)),
    ]
    ws.record_stage(
        StageRecord(
            STAGE,
            to_plain(cfg),
            h_cfg,
            h_in,
            outputs,
            wall,
            counts,
            {"model": str(model_dir.relative_to(ws.root))},
        )
    )
    return StageResult(STAGE, False, wall, counts, (ws.dense_dir,))
