"""Camera intrinsics priors: from given parameters, from EXIF, or a documented default.

Focal length in pixels of the image as displayed (after EXIF orientation), largest side ``L``:

1. ``FocalLengthIn35mmFilm`` f35 (mm):  f_px = f35 / 36 * L  (the 36 mm side of the frame
   maps onto the largest image side, as COLMAP does);
2. ``FocalLength`` f (mm) with a sensor width w (mm) from ``features.sensor_width_mm`` or the
   small table below:  f_px = f / w * L;
3. otherwise ``features.default_focal_factor * L`` (1.2 by default, COLMAP's choice), and the
   focal length is marked as having no prior, so orientation refines it freely.

The principal point starts at the image centre and distortion at zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pycolmap

from mvs_cli.config import CameraMode, FeaturesConfig
from mvs_cli.errors import CameraFileError, ConfigError
from mvs_cli.images import ExifCamera, ImageInfo
from mvs_cli.rig.cameras import CalibratedCamera, read_camera_file

# Sensor widths (mm) of a few common cameras whose EXIF lacks the 35 mm equivalent.
# Keys are lower-case "make model" as EXIF writes them.
SENSOR_WIDTH_MM: dict[str, float] = {
    "canon canon eos 5d mark ii": 36.0,
    "canon canon eos 5d mark iii": 36.0,
    "canon canon eos 550d": 22.3,
    "canon canon eos 600d": 22.3,
    "canon canon powershot s95": 7.44,
    "nikon corporation nikon d800": 35.9,
    "nikon corporation nikon d7000": 23.6,
    "sony ilce-7": 35.8,
    "sony dsc-rx100": 13.2,
    "gopro hero4 black": 6.17,
}


@dataclass(frozen=True)
class FocalPrior:
    focal_px: float
    source: str  # "exif_35mm" | "exif_sensor" | "default" | "given"

    @property
    def is_prior(self) -> bool:
        return self.source != "default"


def focal_prior(width_px: int, height_px: int, exif: ExifCamera, cfg: FeaturesConfig) -> FocalPrior:
    """Focal length prior in px for an image (see the module doc for the rules)."""
    side = max(width_px, height_px)
    if exif.focal_length_35mm:
        return FocalPrior(exif.focal_length_35mm / 36.0 * side, "exif_35mm")
    if exif.focal_length_mm:
        sensor = cfg.sensor_width_mm
        if sensor is None and exif.make and exif.model:
            sensor = SENSOR_WIDTH_MM.get(f"{exif.make} {exif.model}".lower())
        if sensor:
            return FocalPrior(exif.focal_length_mm / sensor * side, "exif_sensor")
    return FocalPrior(cfg.default_focal_factor * side, "default")


@dataclass(frozen=True)
class CameraGroup:
    """One camera of the database and the images that share it."""

    camera: pycolmap.Camera
    image_names: tuple[str, ...]
    focal_source: str
    params_fixed: bool


def _check_params(model: str, params: tuple[float, ...]) -> None:
    probe = pycolmap.Camera.create_from_model_name(1, model, 1.0, 100, 100)
    if len(params) != len(probe.params):
        raise ConfigError(
            f"--camera-params: {model} takes {len(probe.params)} values "
            f"({probe.params_info}), got {len(params)}"
        )


def given_camera(cfg: FeaturesConfig) -> CalibratedCamera | None:
    """The camera of ``features.camera`` (a camera file), read; None without one."""
    if cfg.camera is None:
        return None
    if cfg.camera_params is not None:
        raise ConfigError("--camera and --camera-params: give one of them")
    return read_camera_file(Path(cfg.camera))


def _camera_for(given: CalibratedCamera, width_px: int, height_px: int, where: str) -> list[float]:
    if (width_px, height_px) == given.size_px:
        return list(given.params)
    try:
        return list(given.scaled_to(width_px, height_px).params)
    except ValueError:
        raise CameraFileError(
            f"{where}: calibrated for {given.width_px}x{given.height_px} images, not for "
            f"{width_px}x{height_px} ones (another aspect ratio)"
        ) from None


def group_cameras(
    images: list[ImageInfo], cfg: FeaturesConfig, given: CalibratedCamera | None = None
) -> list[CameraGroup]:
    """Assign cameras: ``auto`` shares one camera among images of one size and one EXIF
    camera and focal length; ``single`` uses one camera for all; ``per_image`` one each.

    Given ``camera_params`` apply to every camera; images of different sizes cannot share
    them. A ``given`` camera (a camera file, :func:`given_camera`) applies to every camera,
    scaled to images of another size with the same aspect ratio. Either is kept fixed by later
    stages with ``camera_fixed``, else it is a prior that orientation refines.
    """
    sizes = sorted({(im.width_px, im.height_px) for im in images})
    if cfg.camera_params is not None:
        _check_params(cfg.camera_model, cfg.camera_params)
        if len(sizes) > 1:
            listed = ", ".join(f"{w}x{h}" for w, h in sizes)
            raise ConfigError(
                f"--camera-params: the images have different sizes ({listed}); one set of "
                "parameters cannot describe them all"
            )
    if given is not None:
        for w, h in sizes:
            _camera_for(given, w, h, str(cfg.camera))
    if cfg.camera_mode is CameraMode.SINGLE and len(sizes) > 1:
        listed = ", ".join(f"{w}x{h}" for w, h in sizes)
        raise ConfigError(f"--camera-mode single: the images have different sizes ({listed})")

    def key(im: ImageInfo) -> tuple:
        if cfg.camera_mode is CameraMode.SINGLE:
            return ()
        if cfg.camera_mode is CameraMode.PER_IMAGE:
            return (im.name,)
        e = im.exif
        return (im.width_px, im.height_px, e.make, e.model, e.focal_length_mm, e.focal_length_35mm)

    groups: dict[tuple, list[ImageInfo]] = {}
    for im in images:
        groups.setdefault(key(im), []).append(im)

    known = cfg.camera_params is not None or given is not None
    model = given.model if given is not None else cfg.camera_model
    result = []
    for camera_id, members in enumerate(groups.values(), start=1):
        first = members[0]
        w, h = first.width_px, first.height_px
        prior = focal_prior(w, h, first.exif, cfg)
        cam = pycolmap.Camera.create_from_model_name(camera_id, model, prior.focal_px, w, h)
        source = prior.source
        if cfg.camera_params is not None:
            cam.params = list(cfg.camera_params)
            source = "given"
        elif given is not None:
            cam.params = _camera_for(given, w, h, str(cfg.camera))
            source = "calibrated"
        cam.has_prior_focal_length = source != "default"
        result.append(
            CameraGroup(cam, tuple(m.name for m in members), source, known and cfg.camera_fixed)
        )
    return result
