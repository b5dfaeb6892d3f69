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
        "big/view_00.png": "400x300 px is over features.max_image_pixels = 8000 (a guard "
        "against decompression bombs: raise it to take this image)"
    }


def test_truncated_image_fails_on_decode(tmp_path: Path):
    _jpeg_with_exif(tmp_path / "a.jpg", planar_views(1, (400, 300))[0])
    data = (tmp_path / "a.jpg").read_bytes()
    (tmp_path / "t.jpg").write_bytes(data[: len(data) // 3])
    (tmp_path / "b.jpg").write_bytes(data)
    info = next(im for im in scan_images(tmp_path).images if im.name == "t.jpg")
    with pytest.raises(UnreadableImageError, match="t.jpg: cannot be decoded"):
        load_image(info)


# ---- bit depths, modes and orientations, against a known image --------------------------------
def _known_rgb() -> np.ndarray:
    """A smooth 64 x 48 RGB test card (uint8), the image every encoding below must decode to."""
    import cv2

    rng = np.random.default_rng(0)
    small = rng.integers(0, 256, (12, 16, 3)).astype(np.uint8)
    return cv2.resize(small, (64, 48), interpolation=cv2.INTER_LINEAR)


def _png_with_exif(path: Path, stored: np.ndarray, orientation: int) -> None:
    """A PNG (any depth, written by OpenCV) with an eXIf chunk holding ``orientation``."""
    import struct
    import zlib

    import cv2

    bgr = stored[..., [2, 1, 0, 3][: stored.shape[2]]] if stored.ndim == 3 else stored
    cv2.imwrite(str(path), bgr)
    if orientation == 1:
        return
    exif = Image.Exif()
    exif[0x0112] = orientation
    data = exif.tobytes()
    data = data[6:] if data.startswith(b"Exif\0\0") else data  # eXIf holds the TIFF part only
    chunk = b"eXIf" + data
    chunk = struct.pack(">I", len(data)) + chunk + struct.pack(">I", zlib.crc32(chunk))
    raw = path.read_bytes()
    at = raw.index(b"IDAT") - 4
    path.write_bytes(raw[:at] + chunk + raw[at:])


def _stored_for(displayed: np.ndarray, orientation: int) -> np.ndarray:
    """The pixels to store so that ``orientation`` displays ``displayed``."""
    return {1: displayed, 3: displayed[::-1, ::-1], 6: np.rot90(displayed, 1)}[orientation]


_KINDS = ["gray8", "gray16", "rgb8", "rgb16", "rgba16", "grayf32"]
_ENCODINGS = [
    (k, f) for k in _KINDS for f in ("png", "tif", "tif-lzw") if (k, f) != ("grayf32", "png")
]


@pytest.mark.parametrize("orientation", [1, 3, 6])
@pytest.mark.parametrize(("kind", "fmt"), _ENCODINGS)  # PNG has no float samples
def test_every_depth_and_mode_decodes_to_the_known_image(tmp_path, kind, fmt, orientation):
    import cv2
    import tifffile

    want_rgb = _known_rgb()
    want_gray = cv2.cvtColor(want_rgb, cv2.COLOR_RGB2GRAY)
    shown = want_gray if kind.startswith("gray") else want_rgb
    if kind == "rgba16":
        shown = np.dstack([want_rgb, np.full(want_rgb.shape[:2], 255, np.uint8)])
    stored = np.ascontiguousarray(_stored_for(shown, orientation))
    if kind.endswith("16"):
        stored = stored.astype(np.uint16) * 257  # the same values at 16 bit
    elif kind == "grayf32":
        stored = stored.astype(np.float32) / 255.0
    path = tmp_path / f"img.{fmt[:3]}"
    if fmt == "png":
        _png_with_exif(path, stored, orientation)
    else:
        photometric = "minisblack" if stored.ndim == 2 else "rgb"
        tifffile.imwrite(
            path,
            stored,
            photometric=photometric,
            extrasamples=[2] if kind == "rgba16" else None,
            compression="lzw" if fmt == "tif-lzw" else None,
            extratags=[(0x0112, 3, 1, orientation, False)],
        )
    (tmp_path / "other.png").write_bytes((tmp_path / path.name).read_bytes())
    info = next(i for i in scan_images(tmp_path).images if i.name == path.name)
    assert (info.width_px, info.height_px, info.orientation) == (64, 48, orientation)
    rgb = load_image(info, gray=False)
    gray = load_image(info)
    assert rgb.shape == (48, 64, 3) and gray.shape == (48, 64)
    if kind.startswith("gray"):
        assert np.array_equal(rgb, np.repeat(want_gray[..., None], 3, axis=2))
        assert np.array_equal(gray, want_gray)
    else:
        assert np.array_equal(rgb, want_rgb)
        # libpng converts to gray while decoding, with its own rounding: within 1 level
        assert np.abs(gray.astype(int) - want_gray).max() <= 1
        assert abs(gray.mean() - want_gray.mean()) < 0.6


def test_samples_of_every_depth_map_to_8_bit():
    from mvs_cli.images import to_uint8

    u16 = np.array([0, 128, 129, 257, 32896, 65535], np.uint16)
    assert to_uint8(u16).tolist() == [0, 0, 1, 1, 128, 255]
    f = np.array([0.0, 0.5, 1.0, 2.0, -1.0, np.nan], np.float32)
    assert to_uint8(f).tolist() == [0, 128, 255, 255, 0, 0]
    i32 = np.array([-5, 0, 2**31 - 1], np.int32)
    assert to_uint8(i32).tolist() == [0, 0, 255]
    assert to_uint8(np.array([True, False])).tolist() == [255, 0]


def test_orientations_match_pil():
    from PIL import ImageOps

    from mvs_cli.images import orient

    a = np.random.default_rng(1).integers(0, 255, (5, 7, 3)).astype(np.uint8)
    for o in range(1, 9):
        im = Image.fromarray(a)
        im.getexif()[0x0112] = o
        assert np.array_equal(np.asarray(ImageOps.exif_transpose(im)), orient(a, o)), o


def test_decompression_bomb_is_refused_with_the_setting(tmp_path: Path):
    """A PNG whose header declares 19000 x 19000 px is refused by the default limit before
    any pixel is decoded."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    ihdr = struct.pack(">IIBBBBB", 19000, 19000, 8, 0, 0, 0, 0)
    bomb = (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 19001))
    )
    (tmp_path / "bomb.png").write_bytes(bomb + chunk(b"IEND", b""))
    write_views(tmp_path, planar_views(2, (100, 80)))
    scan = scan_images(tmp_path)
    assert [i.name for i in scan.images] == ["view_00.png", "view_01.png"]
    reason = dict(scan.skipped)["bomb.png"]
    assert reason.startswith("19000x19000 px is over features.max_image_pixels = 178956970")
