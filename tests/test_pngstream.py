"""The band-by-band PNG reader against known pixels: every row filter, bit depth and colour type,
at full and at reduced size, and damaged or unhandled files."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvs_cli.errors import PngFormatError
from mvs_cli.io.pngstream import read_png_reduced

COLOUR_TYPE = {1: 0, 2: 4, 3: 2, 4: 6}  # channels -> PNG colour type


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _filtered(rows: np.ndarray, bpp: int) -> bytes:
    """PNG rows (H x stride uint8), row r filtered with filter r % 5 (all five appear)."""
    h, n = rows.shape
    x = rows.astype(np.int32)
    left = np.zeros_like(x)
    left[:, bpp:] = x[:, :-bpp]
    up = np.zeros_like(x)
    up[1:] = x[:-1]
    upleft = np.zeros_like(x)
    upleft[1:, bpp:] = x[:-1, :-bpp]
    p = left + up - upleft
    pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - upleft)
    paeth = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, upleft))
    predictors = [np.zeros_like(x), left, up, (left + up) >> 1, paeth]
    out = bytearray()
    for r in range(h):
        kind = r % 5
        out.append(kind)
        out += ((x[r] - predictors[kind][r]) & 255).astype(np.uint8).tobytes()
    return bytes(out)


def _write_png(path: Path, img: np.ndarray, chunk_size: int = 1000) -> None:
    """``img`` H x W [x C] uint8 or uint16 as a PNG with every filter, IDAT split in pieces."""
    h, w = img.shape[:2]
    channels = 1 if img.ndim == 2 else img.shape[2]
    depth = 16 if img.dtype == np.uint16 else 8
    samples = img.astype(">u2") if depth == 16 else img
    rows = np.frombuffer(samples.tobytes(), np.uint8).reshape(h, -1)
    data = zlib.compress(_filtered(rows, channels * depth // 8), 9)
    ihdr = struct.pack(">IIBBBBB", w, h, depth, COLOUR_TYPE[channels], 0, 0, 0)
    idats = b"".join(
        _chunk(b"IDAT", data[i : i + chunk_size]) for i in range(0, len(data), chunk_size)
    )
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + idats + _chunk(b"IEND", b""))


def _image(channels: int, depth: int, w: int = 97, h: int = 61) -> np.ndarray:
    rng = np.random.default_rng(channels * 10 + depth)
    small = rng.integers(0, 256, (h // 6 + 1, w // 6 + 1, max(channels, 1))).astype(np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).reshape(h, w, -1)
    img = img[..., 0] if channels == 1 else img[..., :channels]
    return img.astype(np.uint16) * 257 if depth == 16 else img


@pytest.mark.parametrize("depth", [8, 16])
@pytest.mark.parametrize("channels", [1, 2, 3, 4])
def test_full_size_decode_is_exact(tmp_path: Path, channels: int, depth: int):
    img = _image(channels, depth)
    _write_png(tmp_path / "a.png", img)
    assert np.array_equal(
        cv2.imread(str(tmp_path / "a.png"), cv2.IMREAD_UNCHANGED).shape[:2], img.shape[:2]
    )
    want8 = (img // 257).astype(np.uint8) if depth == 16 else img
    if channels in (1, 2):
        want_gray = want8 if channels == 1 else want8[..., 0]
        want_rgb = np.repeat(want_gray[..., None], 3, axis=2)
    else:
        want_rgb = want8[..., :3]
        want_gray = cv2.cvtColor(np.ascontiguousarray(want_rgb), cv2.COLOR_RGB2GRAY)
    size = (img.shape[1], img.shape[0])
    assert np.array_equal(read_png_reduced(tmp_path / "a.png", size, gray=False), want_rgb)
    assert np.array_equal(read_png_reduced(tmp_path / "a.png", size, gray=True), want_gray)


@pytest.mark.parametrize("channels", [1, 3])
def test_reduced_decode_equals_an_area_resize(tmp_path: Path, channels: int):
    img = _image(channels, 8, w=613, h=411)
    _write_png(tmp_path / "a.png", img, chunk_size=4096)
    for size in [(300, 201), (61, 41), (613, 100)]:
        got = read_png_reduced(tmp_path / "a.png", size, gray=channels == 1).astype(int)
        want = cv2.resize(img, size, interpolation=cv2.INTER_AREA).astype(int)
        assert got.shape == want.shape
        assert np.abs(got - want).max() <= 1  # separable area averaging, rounded in between


def test_damaged_and_unhandled_files(tmp_path: Path):
    img = _image(3, 8)
    _write_png(tmp_path / "a.png", img)
    data = (tmp_path / "a.png").read_bytes()
    size = (img.shape[1], img.shape[0])
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(PngFormatError, match="truncated|end early"):
        read_png_reduced(tmp_path / "cut.png", size, gray=True)
    body = bytearray(data)
    body[60:400] = bytes(340)  # zeros over the deflate stream
    (tmp_path / "bad.png").write_bytes(bytes(body))
    with pytest.raises(PngFormatError):
        read_png_reduced(tmp_path / "bad.png", size, gray=True)
    (tmp_path / "no.png").write_bytes(b"GIF89a" + bytes(40))
    with pytest.raises(PngFormatError, match="not a PNG"):
        read_png_reduced(tmp_path / "no.png", size, gray=True)
    from PIL import Image

    Image.fromarray(img).convert("P").save(tmp_path / "palette.png")
    assert read_png_reduced(tmp_path / "palette.png", size, gray=True) is None


def test_large_pngs_are_read_band_by_band_by_load_image(tmp_path: Path, monkeypatch):
    """load_image takes this reader for large PNGs (forced here for a small one): the same
    pixels as the ordinary decoder within one level."""
    from mvs_cli import images

    img = _image(3, 16, w=640, h=480)
    _write_png(tmp_path / "a.png", img)
    _write_png(tmp_path / "b.png", img)
    infos = images.scan_images(tmp_path).images
    plain = images.load_image(infos[0], 200, gray=False).astype(int)
    called = []
    real = images._decode_png_reduced

    def spy(*args):
        called.append(args[0].name)
        return real(*args)

    monkeypatch.setattr(images, "_STREAM_MIN_PIXELS", 0)
    monkeypatch.setattr(images, "_decode_png_reduced", spy)
    streamed = images.load_image(infos[0], 200, gray=False).astype(int)
    assert called == ["a.png"]
    assert streamed.shape == plain.shape == (150, 200, 3)
    assert np.abs(streamed - plain).max() <= 1
