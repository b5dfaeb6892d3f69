"""PFM images (Middlebury's disparities, our disparity outputs): one float channel, or three."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvs_cli.atomic import atomic_path
from mvs_cli.errors import StereoInputError


def read_pfm(path: Path) -> np.ndarray:
    """A PFM image as float64, top row first (PFM stores the bottom row first)."""
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise ValueError(f"{path} is not a PFM file")
        w, h = (int(x) for x in f.readline().split())
        scale = float(f.readline())
        data = np.fromfile(f, dtype="<f4" if scale < 0 else ">f4")
    channels = 3 if kind == b"PF" else 1
    img = data.reshape(h, w, channels) if channels == 3 else data.reshape(h, w)
    return np.flipud(img).astype(np.float64)


def write_pfm(path: Path | str, image: np.ndarray) -> None:
    """Write a single-channel float32 PFM (``Pf``, little endian, bottom row first); NaN is
    written as +inf, Middlebury's mark of an unknown value. Atomic: a failed write leaves the
    previous file."""
    a = np.asarray(image)
    if a.ndim != 2 or a.size == 0 or a.dtype.kind not in "uif":
        raise StereoInputError(
            f"PFM image of shape {a.shape} and type {a.dtype}: must be one (H, W) channel"
        )
    data = np.flipud(a.astype("<f4"))
    data = np.where(np.isnan(data), np.float32(np.inf), data).astype("<f4")
    H, W = a.shape
    with atomic_path(Path(path)) as tmp, open(tmp, "wb") as f:
        f.write(f"Pf\n{W} {H}\n-1.0\n".encode("ascii"))
        f.write(np.ascontiguousarray(data).tobytes())
