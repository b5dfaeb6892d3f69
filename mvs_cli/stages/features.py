"""``mvs features IMAGES WS``: SIFT tie points and camera priors into ``WS/database.db``."""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from tqdm import tqdm

from mvs_cli.config import Extractor, FeaturesConfig, config_hash, to_plain
from mvs_cli.database import open_database, write_camera, write_image
from mvs_cli.errors import ImageFolderError
from mvs_cli.images import ImageInfo, UnreadableImageError, load_image, scan_images
from mvs_cli.intrinsics import group_cameras
from mvs_cli.stages.common import StageResult, colmap_log, hash_items, progress_enabled
from mvs_cli.workspace import StageRecord, Workspace, atomic_path

log = logging.getLogger(__name__)

STAGE = "features"


def _threads(n: int) -> int:
    return max(1, os.cpu_count() or 1) if n <= 0 else n


def descriptors_to_u8(desc: np.ndarray) -> np.ndarray:
    """Unit-norm float descriptors to COLMAP's uint8 storage (x 512, clamped to 255)."""
    return np.clip(np.round(desc * 512.0), 0, 255).astype(np.uint8)


def root_sift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, then square root (unit L2)."""
    desc = np.asarray(desc, dtype=np.float32)
    l1 = np.abs(desc).sum(axis=1, keepdims=True)
    return np.sqrt(desc / np.maximum(l1, 1e-12))


class _Extractor:
    """The SIFT extractor of one worker process, made on first use. Returns keypoints
    [x, y, scale, angle_rad] (N x 4, in pixels of the processed image, pixel centres at +0.5)
    and uint8 descriptors (N x 128)."""

    def __init__(self, cfg: FeaturesConfig):
        self.cfg = cfg
        self._ex: pycolmap.FeatureExtractor | None = None
        self._cv: cv2.SIFT | None = None

    def _pycolmap(self) -> pycolmap.FeatureExtractor:
        if self._ex is None:
            opts = pycolmap.FeatureExtractionOptions()
            opts.max_image_size = -1  # images arrive already downscaled
            opts.num_threads = 1
            opts.sift.max_num_features = self.cfg.max_num_features
            opts.sift.peak_threshold = self.cfg.peak_threshold
            opts.sift.normalization = (
                pycolmap.Normalization.L1_ROOT if self.cfg.root_sift else pycolmap.Normalization.L2
            )
            self._ex = pycolmap.FeatureExtractor.create(opts, pycolmap.Device.cpu)
        return self._ex

    def _opencv(self) -> cv2.SIFT:
        if self._cv is None:
            self._cv = cv2.SIFT_create(
                nfeatures=self.cfg.max_num_features,
                contrastThreshold=self.cfg.peak_threshold * 3.0,
            )
        return self._cv

    def __call__(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.cfg.extractor is Extractor.PYCOLMAP:
            kps, desc = self._pycolmap().extract(pycolmap.Bitmap.from_array(gray))
            kp = pycolmap.keypoints_to_matrix(kps).astype(np.float32)
            return kp.reshape(-1, 4), np.asarray(desc.data, dtype=np.uint8).reshape(-1, 128)
        cv_kps, desc = self._opencv().detectAndCompute(gray, None)
        if desc is None or not cv_kps:
            return np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8)
        kp = np.array(
            [(k.pt[0] + 0.5, k.pt[1] + 0.5, k.size / 2.0, -np.deg2rad(k.angle)) for k in cv_kps],
            dtype=np.float32,
        )
        if self.cfg.root_sift:
            desc = root_sift(desc)
        else:
            desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        return kp, descriptors_to_u8(desc)


ExtractResult = tuple[ImageInfo, np.ndarray, np.ndarray] | UnreadableImageError
_worker: dict[str, _Extractor] = {}  # this process's extractor


def _init_worker(cfg: FeaturesConfig) -> None:
    _worker["extractor"] = _Extractor(cfg)


def _extract_one(info: ImageInfo) -> ExtractResult:
    """Decode one image at the processing size and extract its features; keypoints are
    returned in pixels of the image as displayed (original size)."""
    extractor = _worker["extractor"]
    try:
        gray = load_image(info, extractor.cfg.max_image_size_px, gray=True)
    except UnreadableImageError as e:
        return e
    kp, desc = extractor(gray)
    sx, sy = info.width_px / gray.shape[1], info.height_px / gray.shape[0]
    kp = kp.copy()
    kp[:, 0] *= sx
    kp[:, 1] *= sy
    kp[:, 2] *= 0.5 * (sx + sy)
    return info, kp, desc


@contextlib.contextmanager
def _extraction(
    cfg: FeaturesConfig, num_images: int
) -> Iterator[Callable[[list[ImageInfo]], Iterator[ExtractResult]]]:
    """A function mapping images to extraction results in order: in this process for one
    worker, else in a process pool (pycolmap's SIFT holds the GIL, so threads do not help)."""
    workers = min(_threads(cfg.num_threads), num_images)
    if workers <= 1:
        _init_worker(cfg)
        yield lambda images: map(_extract_one, images)
        return
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    with ProcessPoolExecutor(
        workers, multiprocessing.get_context(method), _init_worker, (cfg,)
    ) as pool:
        yield lambda images: pool.map(_extract_one, images)


def input_hash(image_dir: Path, images: list[ImageInfo]) -> str:
    return hash_items(
        [str(Path(image_dir).resolve())] + [(im.name, im.file_size, im.mtime_ns) for im in images]
    )


def run(image_dir: Path, ws: Workspace, cfg: FeaturesConfig, force: bool = False) -> StageResult:
    """Extract tie points from every readable image under ``image_dir`` into ``ws``'s database.

    Inputs are validated before anything in ``ws`` is touched; the database is built under a
    temporary name and replaces the old one only when complete.
    """
    t0 = time.perf_counter()
    image_dir = Path(image_dir)
    scan = scan_images(image_dir, cfg.max_image_pixels)
    warnings = [f"skipping {image_dir / name}: {reason}" for name, reason in scan.skipped]
    for w in warnings:
        log.warning(w)
    groups = group_cameras(scan.images, cfg)
    ws.ensure_writable()

    h_in, h_cfg = input_hash(image_dir, scan.images), config_hash(cfg)
    if not force and ws.is_up_to_date(STAGE, h_in, h_cfg):
        log.debug("features: up to date in %s (use --force to redo)", ws.root)
        rec = ws.stage_record(STAGE) or {}
        return StageResult(STAGE, True, 0.0, rec.get("counts", {}), (ws.database_path,))

    camera_of = {name: g for g in groups for name in g.image_names}

    per_image: dict[str, int] = {}
    written_cameras: set[int] = set()
    with atomic_path(ws.database_path) as tmp_db, colmap_log(ws, STAGE):
        tmp_db.unlink()  # pycolmap creates the file itself
        with open_database(tmp_db) as db, _extraction(cfg, len(scan.images)) as extract:
            results = extract(scan.images)
            bar = tqdm(
                results,
                total=len(scan.images),
                desc="features",
                unit="img",
                disable=progress_enabled(),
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

    ws.invalidate("match")  # the new database holds no matches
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
        {
            "camera_id": g.camera.camera_id,
            "model": g.camera.model.name,
            "width_px": g.camera.width,
            "height_px": g.camera.height,
            "params": [float(p) for p in g.camera.params],
            "focal_source": g.focal_source,
            "params_fixed": g.params_fixed,
            "num_images": sum(1 for n in g.image_names if n in per_image),
        }
        for g in used
    ]
    wall = time.perf_counter() - t0
    ws.record_stage(
        StageRecord(
            stage=STAGE,
            config=to_plain(cfg),
            config_hash=h_cfg,
            input_hash=h_in,
            outputs=[ws.database_path.name],
            wall_time_s=wall,
            counts=counts,
            extra={
                "image_dir": str(image_dir.resolve()),
                "intrinsics_fixed": cfg.camera_params is not None,
                "cameras": cameras,
                "skipped_files": [w for w in warnings],
                "keypoints_per_image": per_image,
                "image_geometry": {
                    im.name: [im.width_px, im.height_px, im.orientation]
                    for im in scan.images
                    if im.name in per_image
                },
            },
        )
    )
    log.debug(
        "features: %d images, %d cameras, %.0f keypoints per image (%.1f s)",
        counts["images"],
        counts["cameras"],
        counts["keypoints_mean"],
        wall,
    )
    return StageResult(STAGE, False, wall, counts, (ws.database_path,), tuple(warnings))
