"""SIFT tie points of one image at a time: pycolmap's extractor (RootSIFT) or OpenCV's, run in
a process pool (pycolmap's SIFT holds the GIL, so threads do not help).

Keypoints are ``[x, y, scale, angle_rad]`` (N x 4) in pixels of the image as displayed (original
size), with COLMAP's convention that the centre of the top-left pixel is at (0.5, 0.5);
descriptors are COLMAP's uint8 (N x 128).
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import os
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor

import cv2
import numpy as np
import pycolmap

from mvs_cli.config import Extractor, FeaturesConfig
from mvs_cli.errors import UnreadableImageError
from mvs_cli.images import ImageInfo, load_image
from mvs_cli.procs import cores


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


def _init_worker(cfg: FeaturesConfig, parent_pid: int | None = None) -> None:
    if parent_pid is not None:  # a pool worker: it must not outlive the command
        from mvs_cli.procs import die_with_parent

        die_with_parent(parent_pid)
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
def extraction(
    cfg: FeaturesConfig, num_images: int
) -> Iterator[Callable[[list[ImageInfo]], Iterator[ExtractResult]]]:
    """A function mapping images to extraction results in order: in this process for one
    worker, else in a process pool (pycolmap's SIFT holds the GIL, so threads do not help)."""
    from mvs_cli.executors import LocalExecutor, current

    executor = current()
    if not isinstance(executor, LocalExecutor):  # Dask: the workers decode and extract

        def on_cluster(images: list[ImageInfo]) -> Iterator[ExtractResult]:
            tasks = [dataclasses.replace(i, path=i.path.absolute()) for i in images]
            return executor.map(
                _extract_one,
                tasks,
                init=_init_worker,
                init_args=(cfg,),
                name=lambda i: i.name,
                ordered=True,
            )

        yield on_cluster
        return
    workers = min(cores(cfg.num_threads), num_images)
    if workers <= 1:
        _init_worker(cfg)
        yield lambda images: map(_extract_one, images)
        return
    from mvs_cli.procs import abort_pool

    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    pool = ProcessPoolExecutor(
        workers, multiprocessing.get_context(method), _init_worker, (cfg, os.getpid())
    )
    try:
        yield lambda images: pool.map(_extract_one, images)
    except BaseException:  # Ctrl-C or an error: the workers stop now, not after their image
        abort_pool(pool)
        raise
    pool.shutdown(wait=True)
