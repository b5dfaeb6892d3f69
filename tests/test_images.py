from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mvs_cli.errors import ImageFolderError
from mvs_cli.images import (
    UnreadableImageError,
    load_image,
    processing_size,
    scan_images,
)

from conftest import planar_views, write_views


def _jpeg_with_exif(
    path: Path,
    rgb: np.ndarray,
    orientation: int = 1,
    focal35: float | None = None,
    focal_mm: float | None = None,
    make: str | None = None,
    model: str | None = None,
) -> None:
    exif = Image.Exif()
    exif[0x0112] = orientation
    if make:
        exif[0x010F] = make
    if model:
        exif[0x0110] = model
    sub = exif.get_ifd(0x8769)
    if focal35:
        sub[0xA405] = int(focal35)
    if focal_mm:
        sub[0x920A] = focal_mm
    Image.fromarray(rgb).save(path, exif=exif, quality=95)


def test_processing_size_keeps_aspect():
    assert processing_size(3072, 2048, 1536) == (1536, 1024)
    assert processing_size(640, 480, 2000) == (640, 480)
    assert processing_size(480, 640, 320) == (240, 320)


def test_scan_skips_bad_files_with_reasons(tmp_path: Path):
    write_views(tmp_path, planar_views(2, (160, 120)))
    (tmp_path / "zero.jpg").write_bytes(b"")
    (tmp_path / "corrupt.png").write_bytes(np.random.default_rng(0).bytes(500))
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "photo.heic").write_bytes(b"\0" * 100)
    (tmp_path / ".hidden.png").write_bytes(b"")
    scan = scan_images(tmp_path)
    assert [im.name for im in scan.images] == ["view_00.png", "view_01.png"]
    reasons = dict(scan.skipped)
    assert reasons["zero.jpg"] == "empty file (0 bytes)"
    assert "corrupt" in reasons["corrupt.png"]
    assert reasons["notes.txt"] == "unsupported format (.txt)"
    assert reasons["photo.heic"] == "unsupported format (.heic)"
    assert ".hidden.png" not in reasons


@pytest.mark.parametrize("case", ["missing", "file", "empty", "one"])
def test_scan_folder_errors(tmp_path: Path, case: str):
    folder = tmp_path / "imgs"
    if case == "file":
        folder.write_text("x")
    elif case == "empty":
        folder.mkdir()
    elif case == "one":
        write_views(folder, planar_views(1, (160, 120)))
        (folder / "bad.jpg").write_bytes(b"")
    patterns = {
        "missing": "does not exist",
        "file": "is not a folder",
        "empty": "is empty",
        "one": r"has 1 readable image\(s\), at least 2 are needed; skipped: bad.jpg",
    }
    with pytest.raises(ImageFolderError, match=patterns[case]):
        scan_images(folder)


def test_exif_orientation_is_honoured(tmp_path: Path):
    rgb = np.zeros((60, 100, 3), np.uint8)
    rgb[:10, :, 0] = 255  # red band at the top of the stored image
    _jpeg_with_exif(tmp_path / "rot.jpg", rgb, orientation=6, focal35=35)
    _jpeg_with_exif(tmp_path / "plain.jpg", rgb)
    scan = scan_images(tmp_path)
    rot = next(im for im in scan.images if im.name == "rot.jpg")
    assert (rot.width_px, rot.height_px, rot.orientation) == (60, 100, 6)
    assert rot.exif.focal_length_35mm == 35
    img = load_image(rot, gray=False)
    assert img.shape == (100, 60, 3)
    # orientation 6 = rotate 90 deg clockwise for display: the top band becomes the right band
    assert img[:, -5:, 0].mean() > 200 and img[:, :5, 0].mean() < 50


def test_large_image_is_downscaled_on_load(tmp_path: Path):
    big = np.asarray(Image.fromarray(planar_views(1, (600, 400))[0]).resize((6000, 4000)))
    _jpeg_with_exif(tmp_path / "big.jpg", big)
    write_views(tmp_path, planar_views(1, (200, 150)))
    info = next(im for im in scan_images(tmp_path).images if im.name == "big.jpg")
    assert (info.width_px, info.height_px) == (6000, 4000)
    gray = load_image(info, 1000)
    assert gray.shape == (667, 1000) and gray.dtype == np.uint8


def test_over_pixel_limit_is_skipped(tmp_path: Path):
    write_views(tmp_path, planar_views(2, (100, 80)))
    write_views(tmp_path / "big", planar_views(1, (400, 300)))
    scan = scan_images(tmp_path, max_pixels=100 * 80)
    assert len(scan.images) == 2
    assert dict(scan.skipped) == {
        "big/view_00.png": "400x300 px is over features.max_image_pixels = 8000"
    }


def test_truncated_image_fails_on_decode(tmp_path: Path):
    _jpeg_with_exif(tmp_path / "a.jpg", planar_views(1, (400, 300))[0])
    data = (tmp_path / "a.jpg").read_bytes()
    (tmp_path / "t.jpg").write_bytes(data[: len(data) // 3])
    (tmp_path / "b.jpg").write_bytes(data)
    info = next(im for im in scan_images(tmp_path).images if im.name == "t.jpg")
    with pytest.raises(UnreadableImageError, match="t.jpg: cannot be decoded"):
        load_image(info)
