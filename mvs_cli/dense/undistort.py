"""Undistortion into pinhole images: the PINHOLE camera pycolmap's ``undistort_camera`` chooses
for a camera, OpenCV ``remap`` maps through the camera's exact distortion model, and keypoints
moved with their images. Pixel coordinates are COLMAP's (pixel centres at +0.5)."""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap

from mvs_cli.config import UndistortConfig
from mvs_cli.images import ImageInfo, load_image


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
