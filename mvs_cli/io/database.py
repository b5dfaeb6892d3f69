"""Reading and writing the COLMAP database (``WS/database.db``) with pycolmap.

Each camera gets a trivial rig, and each image a frame of that rig, as COLMAP's own feature
extractor writes them, so that pycolmap's matchers and mappers and the COLMAP GUI read it.
Keypoints are ``[x, y, scale, orientation]`` in pixels of the image as displayed, with COLMAP's
convention that the centre of the top-left pixel is at (0.5, 0.5).
"""

from __future__ import annotations

import contextlib
import hashlib
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from mvs_cli.errors import DamagedFileError

_SQLITE_MAGIC = b"SQLite format 3\x00"


def _is_sqlite(path: Path) -> bool:
    """Whether the file starts with SQLite's header (False when it cannot be read)."""
    try:
        with open(path, "rb") as f:
            return f.read(16) == _SQLITE_MAGIC
    except OSError:
        return False


def _remade_by(path: Path) -> str:
    return f"mvs features {Path(path).parent} --force"


def database_digest(path: Path) -> str | None:
    """A hash of the rows of every table of a database: what it holds, not its bytes (SQLite
    rewrites pages and times whenever pycolmap opens it, even to read). None when the file is
    missing, is no SQLite database, or SQLite cannot read all of it (truncated, damaged)."""
    path = Path(path)
    if not _is_sqlite(path):
        return None
    h = hashlib.sha256()
    try:
        # read-write, though only read: a read-only connection to a database in WAL mode
        # leaves its -wal and -shm files behind
        con = sqlite3.connect(path)
    except sqlite3.Error:
        return None
    try:
        tables = [
            r[0]
            for r in con.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table' "
                "AND name NOT LIKE 'sqlite_%' ORDER BY name"
            )
        ]
        for table in tables:
            h.update(table.encode() + b"\0")
            for row in con.execute(f'SELECT * FROM "{table}" ORDER BY rowid'):
                for value in row:
                    h.update(value if isinstance(value, bytes) else repr(value).encode())
                    h.update(b"\0")
    except sqlite3.Error:
        return None
    finally:
        con.close()
    return h.hexdigest()[:16]


@contextlib.contextmanager
def open_database(path: Path) -> Iterator[pycolmap.Database]:
    """pycolmap's database at ``path``; DamagedFileError naming it when it is no database."""
    path = Path(path)
    if path.is_file() and path.stat().st_size and not _is_sqlite(path):
        raise DamagedFileError(path, "is not an SQLite database", _remade_by(path))
    try:
        db = pycolmap.Database.open(str(path))
    except RuntimeError as e:
        raise DamagedFileError(path, f"cannot be opened ({e})", _remade_by(path)) from None
    try:
        yield db
    except RuntimeError as e:
        if "database disk image is malformed" in str(e) or "not a database" in str(e):
            raise DamagedFileError(
                path, "is damaged (SQLite: malformed)", _remade_by(path)
            ) from None
        raise
    finally:
        db.close()


def write_camera(db: pycolmap.Database, camera: pycolmap.Camera) -> None:
    db.write_camera(camera, use_camera_id=True)
    rig = pycolmap.Rig()
    rig.rig_id = camera.camera_id
    rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera.camera_id))
    db.write_rig(rig, use_rig_id=True)


def write_image(
    db: pycolmap.Database,
    image_id: int,
    name: str,
    camera_id: int,
    keypoints: np.ndarray,
    descriptors_u8: np.ndarray,
) -> None:
    """Write an image, its frame, its keypoints (N x 4 float32) and descriptors (N x 128 uint8)."""
    if keypoints.ndim != 2 or keypoints.shape[1] not in (2, 4, 6):
        raise ValueError(f"{keypoints.shape=} but expected (N, 4).")
    if descriptors_u8.shape[0] != keypoints.shape[0] or descriptors_u8.dtype != np.uint8:
        raise ValueError(
            f"{descriptors_u8.shape=} {descriptors_u8.dtype=} for {len(keypoints)} "
            "keypoints; expected (N, 128) uint8."
        )
    image = pycolmap.Image(name=name, camera_id=camera_id, image_id=image_id)
    db.write_image(image, use_image_id=True)
    frame = pycolmap.Frame()
    frame.frame_id = image_id
    frame.rig_id = camera_id
    frame.add_data_id(image.data_id)
    db.write_frame(frame, use_frame_id=True)
    db.write_keypoints(image_id, np.ascontiguousarray(keypoints, dtype=np.float32))
    db.write_descriptors(
        image_id,
        pycolmap.FeatureDescriptors(
            pycolmap.FeatureExtractorType.SIFT, np.ascontiguousarray(descriptors_u8)
        ),
    )


@dataclass(frozen=True)
class MatchSummary:
    num_images: int
    num_matched_pairs: int  # pairs with raw matches
    num_verified_pairs: int  # pairs with at least ``min_inliers`` verified inliers
    num_inliers_total: int
    images_without_verified_pair: tuple[str, ...]


def verified_pairs(db_path: Path, min_inliers: int = 15) -> dict[tuple[str, str], int]:
    """{(name1, name2): inlier count} of the verified pairs with at least ``min_inliers``."""
    with open_database(db_path) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
    out = {}
    for pid, g in zip(pair_ids, geoms, strict=True):
        n = len(g.inlier_matches)
        if n >= min_inliers:
            i, j = pycolmap.pair_id_to_image_pair(pid)
            out[(names[i], names[j])] = n
    return out


def match_summary(db_path: Path, min_inliers: int = 15) -> MatchSummary:
    pairs = verified_pairs(db_path, min_inliers)
    with open_database(db_path) as db:
        names = [im.name for im in db.read_all_images()]
        matched = db.num_matched_image_pairs()
    seen = {n for p in pairs for n in p}
    return MatchSummary(
        num_images=len(names),
        num_matched_pairs=int(matched),
        num_verified_pairs=len(pairs),
        num_inliers_total=int(sum(pairs.values())),
        images_without_verified_pair=tuple(n for n in names if n not in seen),
    )
