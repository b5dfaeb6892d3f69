"""The depth map: one schema for raw PatchMatch results, filtered maps and ground truth.

A depth map is a view's z-depth with its PINHOLE camera. Frames and units: ``cam_from_world``
is 3x4 with ``x_cam = R x_world + t`` in the model's units; ``K`` is COLMAP's pinhole matrix
(the centre of the top-left pixel is at (0.5, 0.5)); ``depth_m`` is in the model's units too
(metres when the model is metric), 0 where there is none.

Stored as ``.npz`` by :class:`mvs_cli.workspace.Workspace` (``WS/depth_raw/<name>.npz`` raw,
``WS/depth/<name>.npz`` filtered) with the keys of :data:`KEYS`; only this module reads or
writes them.
"""

from __future__ import annotations

import zipfile
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from mvs_cli.errors import DamagedFileError

FORMAT_VERSION = 1
REQUIRED_KEYS = ("depth", "K", "cam_from_world")
OPTIONAL_KEYS = ("normal", "confidence", "cost", "depth_range", "sources")
KEYS = REQUIRED_KEYS + OPTIONAL_KEYS + ("name", "size", "fingerprint", "format_version")


def backproject(
    K: np.ndarray, cam_from_world: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray
) -> np.ndarray:
    """World points (..., 3) of the pixel coordinates ``u``, ``v`` (COLMAP's, pixel centres at
    +0.5) at z-depths ``z`` (arrays of one shape)."""
    x_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    return (x_cam - t) @ R  # R^T (x - t), row vectors


def false_colour(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """RGB uint8 image of ``values`` colour-mapped (turbo, low blue, high red) between their
    2nd and 98th percentiles over ``valid``; black elsewhere."""
    import cv2

    out = np.zeros(values.shape + (3,), np.uint8)
    if not valid.any():
        return out
    lo, hi = np.percentile(values[valid], [2, 98])
    scaled = np.clip((np.where(valid, values, lo) - lo) / max(hi - lo, 1e-12), 0, 1)
    colours = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[valid] = colours[valid][:, ::-1]
    return out


@dataclass(frozen=True)
class DepthMap:
    """One view's depth map and camera, with what the stage that made it adds.

    ``depth``: (H, W) float32, 0 = none; ``normal``: (H, W, 3) float32 camera-frame unit
    normals; ``confidence``: (H, W) float32 in [0, 1]; ``cost``: (H, W) float32 matching cost
    (raw maps); ``depth_range``: (near, far) searched (raw maps); ``sources``: the source views
    (raw maps); ``fingerprint``: what the stage that wrote it computed it from.
    """

    name: str
    depth: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    normal: np.ndarray | None = field(default=None, repr=False)
    confidence: np.ndarray | None = field(default=None, repr=False)
    cost: np.ndarray | None = field(default=None, repr=False)
    depth_range: tuple[float, float] | None = None
    sources: tuple[str, ...] = ()
    fingerprint: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape  # type: ignore[return-value]

    @property
    def size_px(self) -> tuple[int, int]:
        """(width, height)."""
        return int(self.depth.shape[1]), int(self.depth.shape[0])

    def confidence_or_valid(self) -> np.ndarray:
        """The confidence, or 1 wherever there is depth when the map has none."""
        if self.confidence is not None:
            return self.confidence
        return (self.depth > 0).astype(np.float32)

    def for_fusion(self, min_confidence: float = 0.0) -> DepthMap:
        """The map with non-finite, negative and low-confidence (``<= min_confidence``) depths
        removed, and a confidence in [0, 1] that is 0 wherever there is no depth."""
        conf = self.confidence_or_valid()
        bad = ~np.isfinite(self.depth) | (self.depth < 0) | (conf <= min_confidence)
        depth = np.where(bad, 0, self.depth).astype(np.float32)
        conf = np.where(depth > 0, np.clip(conf, 0, 1), 0).astype(np.float32)
        return replace(self, depth=depth, confidence=conf)

    def pixel_depths(self, step: int = 1) -> np.ndarray:
        return self.depth[::step, ::step]

    def world_points(self, step: int = 1) -> np.ndarray:
        """(N, 3) world points of the valid pixels (every ``step``-th row and column)."""
        return self.points_at(self.pixel_depths(step), step)

    def points_at(self, depth: np.ndarray, step: int = 1, offset: float = 0.0) -> np.ndarray:
        """World points at ``depth + offset`` along the rays of the pixels of ``depth`` (a
        ``step``-subsampled map), where ``depth > 0``; row-major order."""
        rows, cols = np.nonzero(depth > 0)
        z = depth[rows, cols].astype(np.float64) + offset
        return backproject(self.K, self.cam_from_world, cols * step + 0.5, rows * step + 0.5, z)


# ---- the file ----------------------------------------------------------------------------------
def save_npz(path: Path, dm: DepthMap, compress: bool = True) -> None:
    """Write ``dm`` to the open-for-writing ``path`` (the caller makes it atomic)."""
    arrays: dict[str, Any] = {
        "depth": np.asarray(dm.depth, dtype=np.float32),
        "K": np.asarray(dm.K, dtype=np.float64),
        "cam_from_world": np.asarray(dm.cam_from_world, dtype=np.float64),
        "name": np.array(dm.name),
        "size": np.array(dm.size_px),
        "fingerprint": np.array(dm.fingerprint),
        "format_version": np.array(FORMAT_VERSION),
    }
    for key in ("normal", "confidence", "cost"):
        value = getattr(dm, key)
        if value is not None:
            arrays[key] = np.asarray(value, dtype=np.float32)
    if dm.depth_range is not None:
        arrays["depth_range"] = np.array(dm.depth_range, dtype=np.float64)
    if dm.sources:
        arrays["sources"] = np.array(list(dm.sources))
    with open(path, "wb") as f:
        (np.savez_compressed if compress else np.savez)(f, **arrays)


_READ_ERRORS = (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)


MAPS = ("normal", "confidence", "cost")


def load_npz(
    path: Path, remade_by: str, name: str | None = None, maps: tuple[str, ...] = MAPS
) -> DepthMap:
    """Read and check a depth map file, with those of the optional ``maps`` it holds (the
    others are not decompressed); a missing key, a damaged file or arrays of the wrong shape
    raise :class:`DamagedFileError` naming the file and ``remade_by`` (the command that writes
    it again)."""
    path = Path(path)
    try:
        with np.load(path) as f:
            files = set(f.files)
            missing = [k for k in REQUIRED_KEYS if k not in files]
            if missing:
                raise DamagedFileError(path, f"lacks the key {missing[0]!r}", remade_by)
            depth = np.asarray(f["depth"], dtype=np.float32)
            K = np.asarray(f["K"], dtype=np.float64)
            pose = np.asarray(f["cam_from_world"], dtype=np.float64)
            opt = {k: np.asarray(f[k], dtype=np.float32) for k in maps if k in files}
            depth_range = (
                tuple(float(x) for x in f["depth_range"]) if "depth_range" in files else None
            )
            sources = tuple(str(s) for s in f["sources"]) if "sources" in files else ()
            stored_name = str(f["name"]) if "name" in files else None
            fingerprint = str(f["fingerprint"]) if "fingerprint" in files else ""
    except DamagedFileError:
        raise
    except FileNotFoundError:
        raise DamagedFileError(path, "is missing", remade_by) from None
    except _READ_ERRORS as e:
        raise DamagedFileError(
            path, f"cannot be read ({type(e).__name__}: {e})", remade_by
        ) from None
    shapes_ok = (
        depth.ndim == 2
        and K.shape == (3, 3)
        and pose.shape == (3, 4)
        and all(v.shape[:2] == depth.shape for v in opt.values())
        and ("normal" not in opt or opt["normal"].shape == depth.shape + (3,))
    )
    if not shapes_ok:
        got = ", ".join(f"{k} {v.shape}" for k, v in {"depth": depth, "K": K, **opt}.items())
        raise DamagedFileError(
            path,
            f"has arrays of the wrong shapes ({got}, cam_from_world {pose.shape}; expected depth "
            "(H, W), K (3, 3), cam_from_world (3, 4), maps (H, W[, 3]))",
            remade_by,
        )
    if name is None:
        name = stored_name or (
            path.name[: -len(".npz")] if path.name.endswith(".npz") else path.stem
        )
    return DepthMap(
        name,
        depth,
        K,
        pose,
        depth_range=depth_range,  # type: ignore[arg-type]
        sources=sources,
        fingerprint=fingerprint,
        **opt,
    )


def read_fingerprint(path: Path, verify: bool = False) -> str | None:
    """The fingerprint stored in a depth map file; None when it is missing or damaged (so it is
    computed again). ``verify``: read every array too (their checksums are checked), so that a
    file damaged after its fingerprint also gives None."""
    try:
        with np.load(path) as f:
            if verify:
                for key in f.files:
                    f[key]
            return str(f["fingerprint"])
    except _READ_ERRORS:
        return None
