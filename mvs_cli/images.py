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
from PIL import Image, UnidentifiedImageError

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
        if im.format == "PNG":
            # PIL's PNG getexif() decodes the whole image to look for an eXIf chunk after the
            # pixels; one before them (where the PNG spec puts it) is read at open
            exif = Image.Exif()
            if im.info.get("exif"):
                exif.load(im.info["exif"])
        else:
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


_TIFF_SUFFIXES = frozenset({".tif", ".tiff"})


def _tiff_header(path: Path) -> tuple[int, int, int] | None:
    """(stored width, stored height, orientation) of a TIFF's first page by tifffile; None when
    tifffile cannot read it (PIL is asked then)."""
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages.first
            tag = page.tags.get(_TAG_ORIENTATION)
            orientation = int(tag.value) if tag is not None else 1
            return int(page.imagewidth), int(page.imagelength), orientation
    except Exception:  # any malformed TIFF: PIL gives the reason
        return None


def _probe(path: Path, name: str, max_pixels: int) -> ImageInfo:
    """Read an image's header; raise UnreadableImageError with the reason when unusable."""
    st = path.stat()
    if st.st_size == 0:
        raise UnreadableImageError(name, "empty file (0 bytes)")
    try:
        with _pixel_limit(max_pixels), Image.open(path) as im:
            w, h = im.size
            orientation, exif = read_exif(im)
        tiff = _tiff_header(path) if path.suffix.lower() in _TIFF_SUFFIXES else None
        if tiff is not None:  # PIL's TIFF sizes are not always the stored ones
            w, h, orientation = tiff
            orientation = orientation if orientation in range(1, 9) else 1
    except UnidentifiedImageError:
        raise UnreadableImageError(name, "not an image, or corrupt") from None
    except (OSError, ValueError, SyntaxError) as e:
        raise UnreadableImageError(name, f"cannot be read ({e})") from None
    if w < 8 or h < 8:
        raise UnreadableImageError(name, f"too small ({w}x{h} px)")
    if w * h > max_pixels:
        raise UnreadableImageError(
            name,
            f"{w}x{h} px is over features.max_image_pixels = {max_pixels} (a guard against "
            "decompression bombs: raise it to take this image)",
        )
    if orientation in _TRANSPOSED_ORIENTATIONS:
        w, h = h, w
    return ImageInfo(name, path, w, h, orientation, exif, st.st_size, st.st_mtime_ns)


def scan_images(image_dir: Path, max_pixels: int = 178_956_970) -> ImageScan:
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


def orient(arr: np.ndarray, orientation: int) -> np.ndarray:
    """``arr`` (H x W [x C]) as displayed under its EXIF ``orientation`` (1..8), as PIL's
    ``ImageOps.exif_transpose`` does it."""
    if orientation == 2:
        return arr[:, ::-1]
    if orientation == 3:
        return arr[::-1, ::-1]
    if orientation == 4:
        return arr[::-1]
    if orientation == 5:
        return arr.swapaxes(0, 1)
    if orientation == 6:
        return arr.swapaxes(0, 1)[:, ::-1]
    if orientation == 7:
        return arr[::-1, ::-1].swapaxes(0, 1)
    if orientation == 8:
        return arr.swapaxes(0, 1)[::-1]
    return arr


def to_uint8(arr: np.ndarray) -> np.ndarray:
    """Samples of any bit depth as 8-bit: integers by their type's full range (v / 257 for
    16 bit, rounded; negative values are 0), floats by [0, 1] (clipped). No temporary larger
    than the input is made (images of hundreds of megapixels pass here)."""
    if arr.dtype == np.uint8:
        return arr
    if arr.dtype == np.bool_:
        return arr.astype(np.uint8) * 255
    if np.issubdtype(arr.dtype, np.floating):
        arr = np.clip(np.nan_to_num(arr, copy=False), 0.0, 1.0)
        return cv2.convertScaleAbs(arr.astype(np.float32, copy=False), alpha=255.0)
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"unsupported sample type {arr.dtype}")
    top = float(np.iinfo(arr.dtype).max)
    if np.iinfo(arr.dtype).min < 0:
        arr = np.clip(arr, 0, None)
    if arr.dtype in (np.uint16, np.int16, np.int32) and arr.ndim <= 3:
        return cv2.convertScaleAbs(arr, alpha=255.0 / top)  # rounds, saturates
    return (arr / top * 255.0 + 0.5).astype(np.uint8)


def _drop_alpha(arr: np.ndarray) -> np.ndarray:
    if arr.ndim == 3 and arr.shape[2] in (1, 2):  # gray (+ alpha)
        return arr[..., 0]
    if arr.ndim == 3 and arr.shape[2] == 4:
        return arr[..., :3]
    return arr


def _channels(arr: np.ndarray, gray: bool, bgr: bool) -> np.ndarray:
    """8-bit H x W (gray) or H x W x 3 RGB from gray, RGB or BGR samples."""
    if arr.ndim == 2:
        return arr if gray else np.repeat(arr[..., None], 3, axis=2)
    arr = np.ascontiguousarray(arr)
    if gray:
        return cv2.cvtColor(arr, cv2.COLOR_BGR2GRAY if bgr else cv2.COLOR_RGB2GRAY)
    return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB) if bgr else arr


def _stored_size(info: ImageInfo) -> tuple[int, int]:
    """(width, height) of the pixels as stored in the file, before the orientation."""
    size = (info.width_px, info.height_px)
    return size[::-1] if info.orientation in _TRANSPOSED_ORIENTATIONS else size


def _decode_opencv(info: ImageInfo, gray: bool) -> tuple[np.ndarray, bool] | None:
    """PNG, BMP, WebP and PNM as stored (8-bit, BGR); None when OpenCV cannot (PIL is tried
    then, and reports why a file is unreadable)."""
    if gray:
        flags = cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH  # libpng converts while decoding
    else:
        flags = cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH
    arr = cv2.imread(str(info.path), flags | cv2.IMREAD_IGNORE_ORIENTATION)
    if arr is None or (arr.shape[1], arr.shape[0]) != _stored_size(info):
        return None
    return to_uint8(arr), True


def _decode_tifffile(info: ImageInfo) -> tuple[np.ndarray, bool] | None:
    """A TIFF's first page as stored (8-bit, RGB); None when tifffile cannot."""
    import tifffile

    try:
        with tifffile.TiffFile(info.path) as tif:
            page = tif.pages.first
            arr = page.asarray()
            photometric = int(page.photometric)
            separate = int(page.planarconfig) == 2
    except Exception:  # any TIFF tifffile cannot decode: PIL is tried, and gives the reason
        return None
    if photometric not in (0, 1, 2):  # not gray or RGB (palette, CMYK, YCbCr...): PIL
        return None
    if separate and arr.ndim == 3:
        arr = np.moveaxis(arr, 0, -1)
    arr = _drop_alpha(to_uint8(arr))
    if photometric == 0:  # MinIsWhite
        arr = 255 - arr
    if (arr.shape[1], arr.shape[0]) != _stored_size(info):
        return None
    return arr, False


def _decode_pil(info: ImageInfo, stored_target: tuple[int, int], gray: bool) -> np.ndarray:
    """Any format PIL reads, as stored (8-bit, RGB); JPEG at reduced size where
    ``stored_target`` allows."""
    try:
        with _pixel_limit(info.width_px * info.height_px), Image.open(info.path) as im:
            if im.format in ("JPEG", "MPO"):
                with contextlib.suppress(Exception):
                    im.draft("L" if gray else "RGB", stored_target)  # 1/2, 1/4, 1/8 size
            if im.mode in ("I;16", "I;16L", "I;16B", "I;16N", "I", "F", "1"):
                arr = np.asarray(im)  # their own depth: converting in PIL would clip them
                if im.mode == "I" and arr.size and 0 <= int(arr.min()) <= int(arr.max()) < 65536:
                    arr = arr.astype(np.uint16)  # 16-bit samples PIL widened
                return to_uint8(arr)
            if im.mode not in ("L", "RGB"):
                im = im.convert("RGBA" if "A" in im.mode or im.mode == "P" else "RGB")
            return np.asarray(im)
    except (OSError, ValueError, SyntaxError) as e:
        raise UnreadableImageError(info.name, f"cannot be decoded ({e})") from None


_PIL_FIRST = frozenset({".jpg", ".jpeg"})  # reduced-size decoding
# PNGs this large, shrunk at least this much, are decoded band by band (mvs_cli.io.pngstream)
_STREAM_MIN_PIXELS = 4_000_000
_STREAM_MIN_SHRINK = 4.0


def _decode_png_reduced(
    info: ImageInfo, stored_target: tuple[int, int], gray: bool
) -> tuple[np.ndarray, bool] | None:
    """A large PNG decoded straight to ``stored_target`` (memory: the target's width times the
    image's height, not the whole image); None when not worth it or not handled."""
    from mvs_cli.errors import PngFormatError
    from mvs_cli.io.pngstream import read_png_reduced

    stored = info.width_px * info.height_px
    if stored < _STREAM_MIN_PIXELS or stored < _STREAM_MIN_SHRINK * np.prod(stored_target):
        return None
    try:
        arr = read_png_reduced(info.path, stored_target, gray)
    except (OSError, PngFormatError) as e:
        raise UnreadableImageError(info.name, f"cannot be decoded ({e})") from None
    return None if arr is None else (arr, False)


def load_image(info: ImageInfo, max_size_px: int | None = None, gray: bool = True) -> np.ndarray:
    """Decode an image, convert it to 8 bit, downscale it to ``max_size_px`` and apply its EXIF
    orientation.

    Returns uint8 HxW (gray) or HxWx3 (RGB). 16-bit and float samples keep their full range
    (see :func:`to_uint8`). Raises UnreadableImageError for truncated or corrupt data. JPEGs
    are decoded at reduced resolution where possible and large PNGs band by band into the
    reduced size (memory stays bounded); other formats at full size, then downscaled.
    """
    target = (
        (info.width_px, info.height_px)
        if max_size_px is None
        else processing_size(info.width_px, info.height_px, max_size_px)
    )
    stored_target = target[::-1] if info.orientation in _TRANSPOSED_ORIENTATIONS else target
    suffix = info.path.suffix.lower()
    decoded = None
    if suffix in _TIFF_SUFFIXES:
        decoded = _decode_tifffile(info)
    elif suffix not in _PIL_FIRST:
        if suffix == ".png":
            decoded = _decode_png_reduced(info, stored_target, gray)
        if decoded is None:
            decoded = _decode_opencv(info, gray)
    arr, bgr = decoded if decoded is not None else (_decode_pil(info, stored_target, gray), False)
    arr = _drop_alpha(arr)
    if (arr.shape[1], arr.shape[0]) != stored_target:
        arr = cv2.resize(np.ascontiguousarray(arr), stored_target, interpolation=cv2.INTER_AREA)
    arr = _channels(orient(arr, info.orientation), gray, bgr)
    return np.ascontiguousarray(arr)


def capture_time_s(path: Path) -> float | None:
    """EXIF DateTimeOriginal (with its sub-seconds) of an image file, in seconds; None when the
    file has none."""
    import datetime

    from PIL import Image

    try:
        with Image.open(path) as im:
            exif = im.getexif().get_ifd(0x8769)  # the Exif sub-IFD
    except (OSError, ValueError, SyntaxError):
        return None
    stamp, sub = exif.get(36867), exif.get(37521)  # DateTimeOriginal, SubsecTimeOriginal
    try:
        t = datetime.datetime.strptime(str(stamp).strip(), "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    frac = float(f"0.{str(sub).strip()}") if sub and str(sub).strip().isdigit() else 0.0
    return t.replace(tzinfo=datetime.UTC).timestamp() + frac
