import dataclasses
from pathlib import Path

import pytest

from mvs_cli.config import CameraMode, FeaturesConfig
from mvs_cli.errors import ConfigError
from mvs_cli.images import ExifCamera, ImageInfo
from mvs_cli.intrinsics import focal_prior, group_cameras

CFG = FeaturesConfig()


def _img(name: str, w: int, h: int, exif: ExifCamera | None = None) -> ImageInfo:
    return ImageInfo(name, Path(name), w, h, 1, exif or ExifCamera(), 1, 0)


def test_focal_from_35mm_equivalent():
    # Lund: FocalLengthIn35mmFilm = 35 on 1024 px images -> 35 / 36 * 1024
    p = focal_prior(1024, 768, ExifCamera(focal_length_35mm=35.0), CFG)
    assert p.source == "exif_35mm" and p.focal_px == pytest.approx(995.56, abs=0.01)
    assert p.is_prior


def test_focal_from_sensor_width():
    exif = ExifCamera(focal_length_mm=18.0, make="X", model="Y")
    assert focal_prior(4000, 3000, exif, CFG).source == "default"
    cfg = dataclasses.replace(CFG, sensor_width_mm=24.0)
    p = focal_prior(4000, 3000, exif, cfg)
    assert p.source == "exif_sensor" and p.focal_px == pytest.approx(3000.0)
    table = ExifCamera(focal_length_mm=18.0, make="Canon", model="Canon EOS 550D")
    assert focal_prior(5184, 3456, table, CFG).focal_px == pytest.approx(18 / 22.3 * 5184)


def test_default_focal():
    p = focal_prior(640, 480, ExifCamera(), CFG)
    assert p.source == "default" and p.focal_px == pytest.approx(768.0) and not p.is_prior


def test_auto_groups_by_size_and_exif():
    a = ExifCamera(make="A", model="1", focal_length_35mm=28)
    imgs = [
        _img("1", 640, 480, a),
        _img("2", 640, 480, a),
        _img("3", 640, 480),
        _img("4", 800, 600, a),
    ]
    groups = group_cameras(imgs, CFG)
    assert [g.image_names for g in groups] == [("1", "2"), ("3",), ("4",)]
    assert [g.camera.camera_id for g in groups] == [1, 2, 3]
    assert groups[0].camera.has_prior_focal_length and not groups[1].camera.has_prior_focal_length
    assert (groups[2].camera.width, groups[2].camera.height) == (800, 600)


def test_per_image_and_single():
    imgs = [_img("1", 640, 480), _img("2", 640, 480)]
    assert len(group_cameras(imgs, dataclasses.replace(CFG, camera_mode=CameraMode.PER_IMAGE))) == 2
    assert len(group_cameras(imgs, dataclasses.replace(CFG, camera_mode=CameraMode.SINGLE))) == 1
    mixed = [*imgs, _img("3", 320, 240)]
    with pytest.raises(ConfigError, match="--camera-mode single: .*640x480, 320x240|320x240, 640"):
        group_cameras(mixed, dataclasses.replace(CFG, camera_mode=CameraMode.SINGLE))


def test_given_params_are_fixed_and_checked():
    imgs = [_img("1", 640, 480), _img("2", 640, 480)]
    cfg = dataclasses.replace(CFG, camera_model="PINHOLE", camera_params=(500, 510, 320, 240))
    (g,) = group_cameras(imgs, cfg)
    assert list(g.camera.params) == [500, 510, 320, 240] and g.params_fixed
    assert g.focal_source == "given" and g.camera.has_prior_focal_length
    with pytest.raises(ConfigError, match=r"--camera-params: PINHOLE takes 4 values"):
        group_cameras(imgs, dataclasses.replace(cfg, camera_params=(500, 320, 240)))
    with pytest.raises(ConfigError, match="--camera-params: the images have different sizes"):
        group_cameras([*imgs, _img("3", 320, 240)], cfg)
