"""PNG decoded band by band and downscaled as it comes, so that a large PNG never exists at full
size in memory (libpng through OpenCV or PIL decodes the whole image first, OpenCV twice over).

Handled: non-interlaced PNGs of 8 or 16 bits per sample, gray, gray + alpha, RGB and RGBA
(what cameras, scanners and renderers write). Other PNGs (palette, 1-4 bit, interlaced) return
None and are decoded whole by the caller.

Each band of rows is inflated (zlib, with a bound on the bytes out per step, so a deflate bomb
inflates no faster than it is consumed), unfiltered (PNG's five row filters; a numba kernel,
since Sub, Average and Paeth run along the row), converted to 8 bit, and shrunk to the target
width by area averaging; the narrow rows are then shrunk to the target height. Area averaging
is separable, so this equals a one-pass area resize up to rounding (within one level).
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from mvs_cli.errors import PngFormatError

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}  # colour type -> samples per pixel
_BAND_BYTES = 4 << 20  # unfiltered bytes per band


def _unfilter_kernel():
    import numba as nb

    @nb.njit(cache=True, nogil=True)
    def unfilter(raw: np.ndarray, prev: np.ndarray, bpp: int) -> tuple[np.ndarray, bool]:
        rows, n = raw.shape[0], raw.shape[1] - 1
        out = np.empty((rows, n), np.uint8)
        for r in range(rows):
            kind = raw[r, 0]
            if kind > 4:
                return out, False
            for i in range(n):
                x = np.int32(raw[r, 1 + i])
                a = np.int32(out[r, i - bpp]) if i >= bpp else np.int32(0)
                if r > 0:
                    b = np.int32(out[r - 1, i])
                    c = np.int32(out[r - 1, i - bpp]) if i >= bpp else np.int32(0)
                else:
                    b = np.int32(prev[i])
                    c = np.int32(prev[i - bpp]) if i >= bpp else np.int32(0)
                if kind == 1:
                    x += a
                elif kind == 2:
                    x += b
                elif kind == 3:
                    x += (a + b) >> 1
                elif kind == 4:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    if pa <= pb and pa <= pc:
                        x += a
                    elif pb <= pc:
                        x += b
                    else:
                        x += c
                out[r, i] = x & 255
        return out, True

    return unfilter


_KERNEL = None


def _unfilter(raw: np.ndarray, prev: np.ndarray, bpp: int) -> np.ndarray:
    global _KERNEL
    if _KERNEL is None:
        _KERNEL = _unfilter_kernel()
    out, ok = _KERNEL(raw, prev, bpp)
    if not ok:
        raise PngFormatError("unknown row filter")
    return out


def _header(f) -> tuple[int, int, int, int, int]:
    """(width, height, bit depth, colour type, interlace) from IHDR."""
    if f.read(8) != _SIGNATURE:
        raise PngFormatError("not a PNG")
    length, kind = struct.unpack(">I4s", f.read(8))
    if kind != b"IHDR" or length != 13:
        raise PngFormatError("no IHDR chunk first")
    w, h, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", f.read(13))
    f.read(4)  # CRC
    return w, h, depth, colour, interlace


def _idat_chunks(f):
    """The IDAT payloads, in order, read from ``f`` as they are needed."""
    while True:
        head = f.read(8)
        if len(head) < 8:
            raise PngFormatError("truncated (no IEND)")
        length, kind = struct.unpack(">I4s", head)
        if kind == b"IEND":
            return
        if kind == b"IDAT":
            data = f.read(length)
            if len(data) < length:
                raise PngFormatError("truncated IDAT")
            yield data
        else:
            f.seek(length, 1)
        f.read(4)  # CRC


def read_png_reduced(path: Path, size: tuple[int, int], gray: bool) -> np.ndarray | None:
    """The PNG at ``path`` as 8-bit pixels of ``size`` = (width, height) (as stored; at most the
    stored size), gray (H x W) or RGB (H x W x 3), alpha dropped; None when this reader does
    not handle the file's kind of PNG. Raises PngFormatError for damaged data."""
    import cv2

    tw, th = size
    with open(path, "rb") as f:
        w, h, depth, colour, interlace = _header(f)
        if interlace or depth not in (8, 16) or colour not in _CHANNELS:
            return None
        if not (0 < tw <= w and 0 < th <= h):
            raise ValueError(f"target {tw}x{th} is not within the image's {w}x{h}")
        channels = _CHANNELS[colour]
        bpp = channels * depth // 8
        stride = w * bpp
        band_rows = max(1, _BAND_BYTES // (stride + 1))
        out_channels = 1 if gray or channels < 3 else 3
        narrow = np.empty((h, tw, out_channels), np.uint8)  # full height, target width
        prev = np.zeros(stride, np.uint8)
        inflate = zlib.decompressobj()
        pending = bytearray()
        row = 0
        chunks = _idat_chunks(f)
        want = band_rows * (stride + 1)
        while row < h:
            rows = min(band_rows, h - row)
            need = rows * (stride + 1)
            while len(pending) < need:
                tail = inflate.unconsumed_tail
                if not tail:
                    try:
                        tail = next(chunks)
                    except StopIteration:
                        raise PngFormatError("image data end early") from None
                try:
                    pending += inflate.decompress(tail, want)
                except zlib.error as e:
                    raise PngFormatError(f"damaged image data ({e})") from None
                if inflate.eof and len(pending) < need:
                    raise PngFormatError("image data end early")
            raw = np.frombuffer(bytes(pending[:need]), np.uint8).reshape(rows, stride + 1)
            del pending[:need]
            pixels = _unfilter(raw, prev, bpp)
            prev = pixels[-1].copy()
            samples = pixels.reshape(rows, w, channels * depth // 8)
            if depth == 16:
                wide = samples.view(">u2").astype(np.float32)
                samples = np.rint(wide * (255.0 / 65535.0)).astype(np.uint8)
            samples = samples.reshape(rows, w, channels)
            if channels in (1, 2):
                band = samples[..., 0]
            elif gray:
                band = cv2.cvtColor(np.ascontiguousarray(samples[..., :3]), cv2.COLOR_RGB2GRAY)
            else:
                band = np.ascontiguousarray(samples[..., :3])
            if tw != w:
                band = cv2.resize(band, (tw, rows), interpolation=cv2.INTER_AREA)
            narrow[row : row + rows] = band.reshape(rows, tw, out_channels)
            row += rows
    out = cv2.resize(narrow, (tw, th), interpolation=cv2.INTER_AREA) if th != h else narrow
    out = out.reshape(th, tw, out_channels)
    if out_channels == 1:
        out = out[..., 0]
        if not gray:
            out = np.repeat(out[..., None], 3, axis=2)
    return np.ascontiguousarray(out)
