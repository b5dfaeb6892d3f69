"""Finding, validating and reading the user's images (EXIF orientation honoured).

Image names are paths relative to the image folder, with ``/`` separators, as COLMAP names them.
Pixel sizes are those of the image as displayed, i.e. after its EXIF orientation is applied:
keypoints and camera parameters are expressed in those pixels.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from mvs_cli.errors import ImageFolderError, UnreadableImageError

log = logging.getLogger(__name__)

SUPPORTED_SUFFIXES = frozenset(
    {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".pgm", ".ppm", ".pnm"}
)
# EXIF orientations 5..8 swap width and height.
_TRANSPOSED_ORIENTATIONS = frozenset({5, 6, 7, 8})

_TAG_ORIENTATION = 0x0112
_TAG_MAKE = 0x010F
_TAG_MODEL = 0x0110
_IFD_EXIF = 0x8769
_TAG_FOCAL_MM = 0x920A
_TAG_FOCAL_35MM = 0xA405


@dataclass(frozen=True)
class ExifCamera:
    """What EXIF says about the camera (None where absent)."""

    make: str | None = None
    model: str | None = None
    focal_length_mm: float | None = None
    focal_length_35mm: float | None = None


@dataclass(frozen=True)
class ImageInfo:
    """A readable image: name relative to the folder, displayed size in px, EXIF facts."""

    name: str
    path: Path
    width_px: int
    height_px: int
    orientation: int
    exif: ExifCamera
    file_size: int
    mtime_ns: int


@dataclass(frozen=True)
class ImageScan:
    images: list[ImageInfo]
    skipped: list[tuple[str, str]]  # (name, reason)


@contextlib.contextmanager
def _pixel_limit(max_pixels: int) -> Iterator[None]:
    """Let PIL open images up to ``max_pixels`` (we check the size ourselves)."""
    old = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None
    try:
        yield
    finally:
        Image.MAX_IMAGE_PIXELS = old


def _as_float(value: object) -> float | None:
    try:
        f = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return f if np.isfinite(f) and f > 0 else None


def _as_text(value: object) -> str | None:
    if isinstance(value, bytes):
        value = value.decode("ascii", "ignore")
    if not isinstance(value, str):
        return None
    value = value.strip("\x00 ").strip()
    return value or None


def read_exif(im: Image.Image) -> tuple[int, ExifCamera]:
    """(EXIF orientation 1..8, camera facts) of an opened image."""
    try:
        exif = im.getexif()
    except Exception:  # malformed EXIF is common; it must not make the image unreadable
        return 1, ExifCamera()
    orientation = exif.get(_TAG_ORIENTATION, 1)
    if orientation not in range(1, 9):
        orientation = 1
    try:
        sub = exif.get_ifd(_IFD_EXIF)
    except Exception:
        sub = {}
    return int(orientation), ExifCamera(
        make=_as_text(exif.get(_TAG_MAKE)),
        model=_as_text(exif.get(_TAG_MODEL)),
        focal_length_mm=_as_float(sub.get(_TAG_FOCAL_MM)),
        focal_length_35mm=_as_float(sub.get(_TAG_FOCAL_35MM)),
    )


def _probe(path: Path, name: str, max_pixels: int) -> ImageInfo:
    """Read an image's header; raise UnreadableImageError with the reason when unusable."""
    st = path.stat()
    if st.st_size == 0:
        raise UnreadableImageError(name, "empty file (0 bytes)")
    try:
        with _pixel_limit(max_pixels), Image.open(path) as im:
            w, h = im.size
            orientation, exif = read_exif(im)
    except UnidentifiedImageError:
        raise UnreadableImageError(name, "not an image, or corrupt") from None
    except (OSError, ValueError, SyntaxError) as e:
        raise UnreadableImageError(name, f"cannot be read ({e})") from None
    if w < 8 or h < 8:
        raise UnreadableImageError(name, f"too small ({w}x{h} px)")
    if w * h > max_pixels:
        raise UnreadableImageError(
            name, f"{w}x{h} px is over features.max_image_pixels = {max_pixels}"
        )
    if orientation in _TRANSPOSED_ORIENTATIONS:
        w, h = h, w
    return ImageInfo(name, path, w, h, orientation, exif, st.st_size, st.st_mtime_ns)


def scan_images(image_dir: Path, max_pixels: int = 400_000_000) -> ImageScan:
    """List the readable images under ``image_dir`` (recursively, sorted by name).

    Unsupported, empty and corrupt files are returned in ``skipped`` with their reason.
    Raises ImageFolderError when the folder is missing, empty, or has fewer than two readable
    images.
    """
    image_dir = Path(image_dir)
    if not image_dir.exists():
        raise ImageFolderError(f"image folder {image_dir} does not exist")
    if not image_dir.is_dir():
        raise ImageFolderError(f"image folder {image_dir} is not a folder")
    files = sorted(
        p
        for p in image_dir.rglob("*")
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(image_dir).parts)
    )
    if not files:
        raise ImageFolderError(f"image folder {image_dir} is empty")
    images: list[ImageInfo] = []
    skipped: list[tuple[str, str]] = []
    for path in files:
        name = path.relative_to(image_dir).as_posix()
        if path.suffix.lower() not in SUPPORTED_SUFFIXES:
            skipped.append((name, f"unsupported format ({path.suffix or 'no suffix'})"))
            continue
        try:
            images.append(_probe(path, name, max_pixels))
        except UnreadableImageError as e:
            skipped.append((e.name, e.reason))
    if len(images) < 2:
        detail = f"; skipped: {', '.join(n for n, _ in skipped[:5])}" if skipped else ""
        more = " ..." if len(skipped) > 5 else ""
        raise ImageFolderError(
            f"image folder {image_dir} has {len(images)} readable image(s), at least 2 are "
            f"needed{detail}{more}"
        )
    return ImageScan(images, skipped)


def processing_size(width_px: int, height_px: int, max_size_px: int) -> tuple[int, int]:
    """Size at which an image is processed: its largest side at most ``max_size_px``."""
    scale = min(1.0, max_size_px / max(width_px, height_px))
    return max(1, round(width_px * scale)), max(1, round(height_px * scale))


_OPENCV_SUFFIXES = frozenset({".png", ".bmp"})


def _read_with_opencv(info: ImageInfo, gray: bool) -> np.ndarray | None:
    """PNG and BMP without EXIF rotation decode faster with OpenCV; None means: use PIL (which
    also reports why a file is unreadable)."""
    if info.orientation != 1 or info.path.suffix.lower() not in _OPENCV_SUFFIXES:
        return None
    flags = cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR
    arr = cv2.imread(str(info.path), flags | cv2.IMREAD_IGNORE_ORIENTATION)
    if arr is None or (arr.shape[1], arr.shape[0]) != (info.width_px, info.height_px):
        return None
    return arr if gray else cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)


def load_image(info: ImageInfo, max_size_px: int | None = None, gray: bool = True) -> np.ndarray:
    """Decode an image, apply its EXIF orientation and downscale it to ``max_size_px``.

    Returns uint8 HxW (gray) or HxWx3 (RGB). Raises UnreadableImageError for truncated or
    corrupt data. JPEGs are decoded at reduced resolution where possible (memory stays bounded).
    """
    target = (
        (info.width_px, info.height_px)
        if max_size_px is None
        else processing_size(info.width_px, info.height_px, max_size_px)
    )
    arr = _read_with_opencv(info, gray)
    if arr is not None:
        if (arr.shape[1], arr.shape[0]) != target:
            arr = cv2.resize(arr, target, interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(arr)
    try:
        with _pixel_limit(info.width_px * info.height_px), Image.open(info.path) as im:
            raw = target if info.orientation not in _TRANSPOSED_ORIENTATIONS else target[::-1]
            with contextlib.suppress(Exception):
                im.draft("L" if gray else "RGB", raw)  # JPEG: decode at 1/2, 1/4, 1/8 size
            im = ImageOps.exif_transpose(im)
            im = im.convert("L" if gray else "RGB")
            arr = np.asarray(im)
    except (OSError, ValueError, SyntaxError) as e:
        raise UnreadableImageError(info.name, f"cannot be decoded ({e})") from None
    if (arr.shape[1], arr.shape[0]) != target:
        arr = cv2.resize(arr, target, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(arr)
