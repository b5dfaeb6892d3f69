"""Textures for the sample scenes: photos shipped with scikit-image, mip-mapped, sampled bilinearly.

A texture is an RGB float32 image with values in [0, 1] (albedo), stored as a mip pyramid so
that distant or grazing surfaces are filtered instead of aliased. Texture coordinates ``(u, v)``
map ``u`` to columns and ``v`` to rows, ``(0, 0)`` is the top-left corner of the top-left texel
and ``(1, 1)`` the bottom-right corner of the bottom-right one; outside [0, 1) the texture
repeats.

An optional *detail* layer (seeded non-repeating noise, see :func:`detail_layer`) is multiplied
in so that every surface has texture at pixel scale, also where the photo is flat.

Only images bundled in scikit-image's wheel are used (no download).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
Float32Array = NDArray[np.float32]

# Photos bundled with scikit-image (skimage/data/*.png|jpg), by the name of their loader.
PHOTO_SOURCES: tuple[str, ...] = (
    "astronaut",
    "brick",
    "camera",
    "chelsea",
    "coffee",
    "grass",
    "gravel",
    "hubble_deep_field",
    "immunohistochemistry",
    "rocket",
)
GROUND_MOSAIC = "ground_mosaic"
_MAP_COLS = 4096  # cv2.remap wants maps under 32767 per side: fold long sample lists into rows


@dataclass(frozen=True)
class TextureSpec:
    """How to make one texture.

    Attributes:
        source: A name of :data:`PHOTO_SOURCES`, or ``"ground_mosaic"`` (paving of grey photo
            crops, each tinted, see :func:`ground_mosaic`).
        tint: RGB multiplier in [0, 1] (grey photos become this colour).
        detail_repeat: Repeats of the detail layer per unit of ``uv``; 0 means no detail layer.
        detail_strength: Contrast of the detail layer (its standard deviation, relative).
        mosaic_tiles: For ``ground_mosaic``: tiles per side.
        mosaic_tile_px: For ``ground_mosaic``: pixels per tile side.
    """

    source: str
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    detail_repeat: float = 0.0
    detail_strength: float = 0.3
    mosaic_tiles: int = 8
    mosaic_tile_px: int = 256
    mosaic_crop_px: int = 256
    mosaic_contrast: float = 0.18


@dataclass(frozen=True)
class SoftTextureSpec(TextureSpec):
    """A photo texture with its contrast lowered: weak, fine texture (a lawn seen up close).

    A class of its own rather than a field of :class:`TextureSpec`, so that the scene.json of
    the scenes made before it stays byte-identical.

    Attributes:
        contrast: Multiplier of the photo's deviations from its mean (1: unchanged; 0: flat,
            leaving only the detail layer).
    """

    contrast: float = 1.0


class MipTexture:
    """An RGB or grey float32 texture with its mip pyramid (level 0 = full resolution)."""

    def __init__(self, image: Float32Array) -> None:
        if image.ndim == 2:
            image = image[..., None]
        levels = [np.ascontiguousarray(image, dtype=np.float32)]
        while min(levels[-1].shape[:2]) >= 16:
            h, w = levels[-1].shape[:2]
            nxt = cv2.resize(levels[-1], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
            levels.append(nxt.reshape(h // 2, w // 2, image.shape[2]))
        self.levels: list[Float32Array] = levels
        self.channels: int = image.shape[2]

    @property
    def size_px(self) -> tuple[int, int]:
        """``(width, height)`` of level 0 in texels."""
        h, w = self.levels[0].shape[:2]
        return w, h

    def sample(self, u: FloatArray, v: FloatArray, lod: FloatArray) -> Float32Array:
        """Trilinear sample at texture coordinates ``(u, v)`` and mip level ``lod`` (float).

        Args:
            u, v: ``(n,)`` texture coordinates (repeating).
            lod: ``(n,)`` level of detail: log2 of the texels per sample footprint at level 0.

        Returns:
            ``(n, channels)`` float32 values.
        """
        n = u.shape[0]
        out = np.zeros((n, self.channels), dtype=np.float32)
        if n == 0:
            return out
        lod = np.clip(lod.astype(np.float32), 0.0, len(self.levels) - 1.0)
        base_f = np.floor(lod)
        frac = (lod - base_f)[:, None]
        base = base_f.astype(np.int32)
        uf = np.mod(u, 1.0)
        vf = np.mod(v, 1.0)
        counts = np.bincount(base, minlength=len(self.levels))
        for level in np.nonzero(counts)[0]:
            sel = np.nonzero(base == level)[0] if counts[level] < n else slice(None)
            lo = self._sample_level(int(level), uf[sel], vf[sel])
            if level + 1 < len(self.levels):
                hi = self._sample_level(int(level) + 1, uf[sel], vf[sel])
                out[sel] = lo + (hi - lo) * frac[sel]
            else:
                out[sel] = lo
        return out

    def _sample_level(self, level: int, uf: FloatArray, vf: FloatArray) -> Float32Array:
        img = self.levels[level]
        h, w = img.shape[:2]
        n = uf.shape[0]
        rows = -(-n // _MAP_COLS)
        map_x = np.zeros(rows * _MAP_COLS, dtype=np.float32)
        map_y = np.zeros(rows * _MAP_COLS, dtype=np.float32)
        map_x[:n] = uf * w - 0.5  # texel centres sit at half-integer texture coordinates
        map_y[:n] = vf * h - 0.5
        res = cv2.remap(
            img,
            map_x.reshape(rows, _MAP_COLS),
            map_y.reshape(rows, _MAP_COLS),
            interpolation=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_WRAP,
        )
        return res.reshape(rows * _MAP_COLS, self.channels)[:n]


def load_photo(source: str) -> Float32Array:
    """One of :data:`PHOTO_SOURCES` as float32 in [0, 1], ``(H, W)`` grey or ``(H, W, 3)`` RGB."""
    if source not in PHOTO_SOURCES:
        raise ValueError(f"unknown texture source {source!r}")
    from skimage import data

    img = np.asarray(getattr(data, source)())
    if img.ndim == 3:
        img = img[..., :3]
    return img.astype(np.float32) / 255.0


def ground_mosaic(
    tiles: int, tile_px: int, crop_px: int, contrast: float, seed: int
) -> Float32Array:
    """A paving of ``tiles x tiles`` square crops of grey photos, each tinted and rotated.

    Deterministic for a given ``seed``; ``(tiles * tile_px, tiles * tile_px, 3)`` float32 RGB.
    A smooth brightness field is multiplied in so that no two tiles look alike.
    """
    rng = np.random.default_rng(seed)
    sources = [load_photo(s) for s in ("gravel", "grass", "brick", "gravel")]
    palette = np.array(
        [
            [0.80, 0.72, 0.60],
            [0.62, 0.68, 0.50],
            [0.78, 0.60, 0.50],
            [0.70, 0.70, 0.72],
            [0.85, 0.80, 0.66],
            [0.60, 0.55, 0.48],
        ]
    )
    size = tiles * tile_px
    out = np.zeros((size, size, 3), dtype=np.float32)
    for i in range(tiles):
        for j in range(tiles):
            src = sources[int(rng.integers(len(sources)))]
            c = crop_px
            y0 = int(rng.integers(0, src.shape[0] - c + 1))
            x0 = int(rng.integers(0, src.shape[1] - c + 1))
            crop = np.rot90(src[y0 : y0 + c, x0 : x0 + c], int(rng.integers(4)))
            if c != tile_px:
                crop = cv2.resize(crop, (tile_px, tile_px), interpolation=cv2.INTER_CUBIC)
            if rng.integers(2):
                crop = crop[:, ::-1]
            crop = (crop - crop.mean()) / max(float(crop.std()), 1e-3) * contrast + 0.55
            tint = palette[int(rng.integers(len(palette)))] * rng.uniform(0.85, 1.15, size=3)
            out[i * tile_px : (i + 1) * tile_px, j * tile_px : (j + 1) * tile_px] = (
                np.clip(crop, 0.0, 1.0)[..., None] * tint
            )
    field = rng.normal(0.0, 1.0, size=(tiles * 2, tiles * 2)).astype(np.float32)
    field = cv2.resize(field, (size, size), interpolation=cv2.INTER_CUBIC)
    out *= (1.0 + 0.12 * field)[..., None]
    return np.clip(out, 0.0, 1.0)


def detail_layer(size_px: int = 4096, seed: int = 7) -> Float32Array:
    """The grey detail layer: seeded multi-octave noise, zero mean, unit standard deviation.

    It never repeats within the texture, so surfaces sampling it once (``detail_repeat`` 1)
    carry no repeated patterns that would make tie points match in the wrong place (a tiled
    photo did: 13 % of the verified pairs of ``still_life`` were wrong).
    """
    rng = np.random.default_rng(seed)
    out = np.zeros((size_px, size_px), np.float32)
    cells = 8
    while cells <= size_px // 2:
        octave = rng.normal(0.0, 1.0, (cells, cells)).astype(np.float32)
        out += (
            cv2.resize(octave, (size_px, size_px), interpolation=cv2.INTER_CUBIC)
            * (cells / size_px) ** 0.35
        )
        cells *= 2
    return ((out - out.mean()) / out.std()).astype(np.float32)


def make_texture(spec: TextureSpec, seed: int) -> MipTexture:
    """Build the base texture of ``spec`` (tinted; detail layer not included)."""
    if spec.source == GROUND_MOSAIC:
        img = ground_mosaic(
            spec.mosaic_tiles, spec.mosaic_tile_px, spec.mosaic_crop_px, spec.mosaic_contrast, seed
        )
    else:
        img = load_photo(spec.source)
        if isinstance(spec, SoftTextureSpec):
            mean = img.mean(axis=(0, 1), dtype=np.float64).astype(np.float32)
            img = mean + (img - mean) * np.float32(spec.contrast)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
    img = img * np.asarray(spec.tint, dtype=np.float32)
    return MipTexture(img.astype(np.float32))
