"""COLMAP's dense-map files (``*.geometric.bin``), so ``pycolmap.stereo_fusion`` reads ours.

Layout: an ASCII header ``width&height&channels&``, then little-endian float32 values, each
channel a whole plane in row-major order (so an H x W x 3 normal map is written channels first).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvs_cli.atomic import atomic_path
from mvs_cli.errors import ColmapArrayError


def write_colmap_array(path: Path, array: np.ndarray) -> None:
    """Write an H x W or H x W x C float array in COLMAP's format (atomically)."""
    a = np.asarray(array, dtype="<f4")
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3:
        raise ValueError(f"expected H x W or H x W x C, got shape {array.shape}")
    H, W, C = a.shape
    with atomic_path(Path(path)) as tmp, open(tmp, "wb") as f:
        f.write(f"{W}&{H}&{C}&".encode())
        np.ascontiguousarray(a.transpose(2, 0, 1)).tofile(f)


def read_colmap_array(path: Path) -> np.ndarray:
    """Read a COLMAP dense array: H x W for one channel, else H x W x C."""
    data = Path(path).read_bytes()
    fields, pos = [], 0
    for _ in range(3):
        end = data.find(b"&", pos)
        if end < 0:
            raise ColmapArrayError(f"{path}: no COLMAP array header")
        fields.append(data[pos:end])
        pos = end + 1
    try:
        W, H, C = (int(x) for x in fields)
    except ValueError:
        raise ColmapArrayError(f"{path}: bad COLMAP array header {fields!r}") from None
    values = np.frombuffer(data, dtype="<f4", offset=pos)
    if values.size != W * H * C:
        raise ColmapArrayError(f"{path}: {values.size} values for {W}x{H}x{C}")
    a = values.reshape(C, H, W).transpose(1, 2, 0)
    return a[:, :, 0].copy() if C == 1 else a.copy()
