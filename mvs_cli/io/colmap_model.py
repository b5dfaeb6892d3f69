"""Reading COLMAP models (binary or text folders) with checks and one-line errors."""

from __future__ import annotations

import logging
from pathlib import Path

import pycolmap

from mvs_cli.errors import ModelFileError

log = logging.getLogger(__name__)


_MODEL_FILES = ("cameras", "images", "points3D")


def _has_model_files(folder: Path) -> bool:
    return all(
        (folder / f"{n}.bin").is_file() or (folder / f"{n}.txt").is_file() for n in _MODEL_FILES
    )


def load_model(path: Path) -> pycolmap.Reconstruction:
    """Read a COLMAP model folder (binary ``*.bin`` or text ``*.txt``; binary is preferred when
    both exist). Raises :class:`ModelFileError` with a one-line message naming ``path`` when
    the folder is missing, holds no model, cannot be parsed, or has no registered image."""
    path = Path(path)
    if not path.exists():
        raise ModelFileError(f"model folder {path} does not exist")
    if not path.is_dir():
        raise ModelFileError(f"model path {path} is not a folder (expected a COLMAP model folder)")
    if not _has_model_files(path):
        subs = sorted(p.name for p in path.iterdir() if p.is_dir() and _has_model_files(p))
        hint = f"; it has models in subfolders {', '.join(subs)}: pass one of them" if subs else ""
        raise ModelFileError(
            f"{path} holds no COLMAP model (cameras, images, points3D .bin or .txt){hint}"
        )
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as exc:  # pycolmap raises ValueError / RuntimeError on bad files
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ModelFileError(f"cannot read the COLMAP model in {path}: {first}") from exc
    if not any(im.has_pose for im in rec.images.values()):
        raise ModelFileError(f"the COLMAP model in {path} has no registered image")
    log.debug("loaded %s: %d images, %d points", path, rec.num_images(), rec.num_points3D())
    return rec
