"""Planning a TSDF volume before any memory is spent on it: the depth views, the region, the
voxel size, the blocks each view touches and the memory they need.

Frames and units: world = the model's frame and units; ``cam_from_world`` is 3x4 with
``x_cam = R x_world + t``; ``K`` is COLMAP's pinhole matrix (the centre of the top-left pixel
is at (0.5, 0.5), so pixel (row, col) holds ``u in [col, col + 1)``); depths are z-depths.

Blocks are cubes of ``block_resolution`` voxels a side, addressed by integer keys
``floor(x / (block_resolution * voxel_size))``; a block's voxel ``(i, j, k)`` sits at
``(key * block_resolution + (i, j, k)) * voxel_size``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mvs_cli.errors import MissingInputError, UserInputError
from mvs_cli.workspace import depth_map_files

# Bytes of one voxel: tsdf (float32), weight (float32), colour (3 x float32).
VOXEL_BYTES = 20
# The hash map's own bytes per block (key, value index, buckets), generously.
BLOCK_OVERHEAD_BYTES = 128
# Bytes per voxel of the temporaries of one integration chunk (coordinates, projections,
# indices, masks).
CHUNK_BYTES_PER_VOXEL = 96


class DepthMapError(UserInputError):
    """A depth-map file cannot be read or lacks a key."""


class RegionError(UserInputError):
    """The fusion region (``--bbox`` or the automatic one) is empty or invalid."""


class VolumeTooLargeError(UserInputError):
    """The volume would need more memory than allowed; the message gives a voxel size that fits."""


@dataclass(frozen=True)
class DepthView:
    """One view's depth map and camera.

    ``depth``: (H, W) float32 z-depth, 0 = none; ``confidence``: (H, W) float32 in [0, 1];
    ``K``: (3, 3); ``cam_from_world``: (3, 4).
    """

    name: str
    depth: np.ndarray
    confidence: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape  # type: ignore[return-value]

    def world_points(self, step: int = 1) -> np.ndarray:
        """(N, 3) world points of the valid pixels (every ``step``-th row and column)."""
        return self.points_at(self.pixel_depths(step), step)

    def pixel_depths(self, step: int = 1) -> np.ndarray:
        return self.depth[::step, ::step]

    def points_at(self, depth: np.ndarray, step: int = 1, offset: float = 0.0) -> np.ndarray:
        """World points at ``depth + offset`` along the rays of the pixels of ``depth`` (a
        ``step``-subsampled map), where ``depth > 0``."""
        rows, cols = np.nonzero(depth > 0)
        z = depth[rows, cols].astype(np.float64) + offset
        u = cols * step + 0.5
        v = rows * step + 0.5
        K = self.K
        x = (u - K[0, 2]) / K[0, 0] * z
        y = (v - K[1, 2]) / K[1, 1] * z
        cam = np.stack([x, y, z], axis=1)
        R, t = self.cam_from_world[:, :3], self.cam_from_world[:, 3]
        return (cam - t) @ R  # R^T (x_cam - t)


def load_depth_view(path: Path, min_confidence: float = 0.0, name: str | None = None) -> DepthView:
    """A view from ``WS/depth/<name>.npz`` (``depth``, ``K``, ``cam_from_world``, optional
    ``confidence``: 1 where missing). Depths of lower confidence than ``min_confidence`` are
    dropped."""
    path = Path(path)
    try:
        with np.load(path) as f:
            depth = np.asarray(f["depth"], dtype=np.float32)
            K = np.asarray(f["K"], dtype=np.float64)
            pose = np.asarray(f["cam_from_world"], dtype=np.float64)
            stored_name = str(f["name"]) if "name" in f.files else None
            conf = (
                np.asarray(f["confidence"], dtype=np.float32)
                if "confidence" in f.files
                else (depth > 0).astype(np.float32)
            )
    except KeyError as e:
        raise DepthMapError(f"depth map {path} lacks the key {e.args[0]!r}") from None
    except (OSError, ValueError) as e:
        raise DepthMapError(f"cannot read depth map {path}: {e}") from None
    if depth.ndim != 2 or K.shape != (3, 3) or pose.shape != (3, 4) or conf.shape != depth.shape:
        raise DepthMapError(
            f"depth map {path}: {depth.shape=}, {K.shape=}, {pose.shape=}, {conf.shape=} but "
            "expected (H, W), (3, 3), (3, 4), (H, W)"
        )
    bad = ~np.isfinite(depth) | (depth < 0) | (conf <= min_confidence)
    depth = np.where(bad, 0, depth).astype(np.float32)
    conf = np.where(depth > 0, np.clip(conf, 0, 1), 0).astype(np.float32)
    name = name or stored_name
    if name is None:
        name = path.name[: -len(".npz")] if path.name.endswith(".npz") else path.stem
    return DepthView(name, depth, conf, K, pose)


def depth_files(depth_dir: Path, names: Iterable[str] | None = None) -> list[Path]:
    """The depth maps ``<name>.npz`` of a folder (sorted; those of ``names`` only when
    given). Raises MissingInputError when there are none."""
    depth_dir = Path(depth_dir)
    by_name = depth_map_files(depth_dir)
    if names is not None:
        wanted = set(names)
        by_name = {n: p for n, p in by_name.items() if n in wanted}
    files = list(by_name.values())
    if not files:
        raise MissingInputError(
            f"no depth maps in {depth_dir}: run `mvs depth {depth_dir.parent}` before `mvs fuse`"
        )
    return files


# ---- region -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Region:
    """An axis-aligned box in world units; ``source`` says where it came from."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    source: str

    @property
    def extent(self) -> np.ndarray:
        return np.asarray(self.hi) - np.asarray(self.lo)

    def to_dict(self) -> dict[str, Any]:
        return {"lo": list(self.lo), "hi": list(self.hi), "source": self.source}


def region_from_bbox(bbox: tuple[float, ...]) -> Region:
    """The region of ``--bbox xmin,ymin,zmin,xmax,ymax,zmax``."""
    if len(bbox) != 6 or not all(math.isfinite(v) for v in bbox):
        raise RegionError(
            f"--bbox: expected 6 finite numbers xmin,ymin,zmin,xmax,ymax,zmax: {bbox}"
        )
    lo, hi = tuple(float(v) for v in bbox[:3]), tuple(float(v) for v in bbox[3:])
    if not all(a < b for a, b in zip(lo, hi, strict=True)):
        raise RegionError(f"--bbox: each minimum must be below its maximum: {bbox}")
    return Region(lo, hi, "bbox")  # type: ignore[arg-type]


def robust_region(points: np.ndarray, percentile: float, margin: float, source: str) -> Region:
    """The ``percentile``..``100 - percentile`` box of ``points`` (N, 3), widened on every side
    by ``margin`` times its extent."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < 4:
        raise RegionError(
            f"cannot bound the fusion region: only {len(points)} {source}; give --bbox"
        )
    lo, hi = np.percentile(points, [percentile, 100 - percentile], axis=0)
    pad = margin * (hi - lo) + 1e-9 * max(float(np.abs(points).max()), 1.0)
    lo, hi = lo - pad, hi + pad
    return Region(tuple(lo.tolist()), tuple(hi.tolist()), source)  # type: ignore[arg-type]


# ---- voxels and blocks ----------------------------------------------------------------------
def pixel_footprint(view: DepthView) -> float | None:
    """World size of one pixel at the view's median depth (None without depths)."""
    d = view.depth[view.depth > 0]
    if len(d) == 0:
        return None
    return float(np.median(d)) / float(0.5 * (view.K[0, 0] + view.K[1, 1]))


@dataclass(frozen=True)
class BlockGrid:
    """The block lattice over a region: keys from ``key_lo`` to ``key_hi`` inclusive."""

    voxel_size: float
    block_resolution: int
    key_lo: tuple[int, int, int]
    key_hi: tuple[int, int, int]

    @classmethod
    def over(cls, region: Region, voxel_size: float, block_resolution: int) -> BlockGrid:
        side = voxel_size * block_resolution
        lo = np.floor(np.asarray(region.lo) / side).astype(np.int64)
        hi = np.floor(np.asarray(region.hi) / side).astype(np.int64)
        dims = hi - lo + 1
        if (
            float(np.prod(dims.astype(np.float64))) > 2.0**62
            or (np.abs(np.r_[lo, hi]) > 2**30).any()
        ):
            raise VolumeTooLargeError(
                f"the region {region.lo}..{region.hi} is {dims.tolist()} blocks of "
                f"{side:.3g} units: far too many for voxel size {voxel_size:.3g}; "
                "give a larger --voxel-size or a smaller --bbox"
            )
        return cls(voxel_size, block_resolution, tuple(lo.tolist()), tuple(hi.tolist()))  # type: ignore[arg-type]

    @property
    def dims(self) -> np.ndarray:
        return np.asarray(self.key_hi) - np.asarray(self.key_lo) + 1

    def codes_of(self, points: np.ndarray) -> np.ndarray:
        """Sorted unique int64 codes of the blocks holding ``points`` (N, 3) inside the grid."""
        side = self.voxel_size * self.block_resolution
        keys = np.floor(points / side).astype(np.int64) - np.asarray(self.key_lo)
        dims = self.dims
        inside = ((keys >= 0) & (keys < dims)).all(axis=1)
        k = keys[inside]
        return np.unique(k[:, 0] + dims[0] * (k[:, 1] + dims[1] * k[:, 2]))

    def keys_of(self, codes: np.ndarray) -> np.ndarray:
        """(N, 3) int32 block keys of ``codes``."""
        dims = self.dims
        x = codes % dims[0]
        y = (codes // dims[0]) % dims[1]
        z = codes // (dims[0] * dims[1])
        return (np.stack([x, y, z], axis=1) + np.asarray(self.key_lo)).astype(np.int32)


def view_block_codes(view: DepthView, grid: BlockGrid, trunc: float) -> np.ndarray:
    """Codes of the blocks that the truncation band ``depth +- trunc`` of a view passes
    through inside the grid (samples along each ray at most half a block apart)."""
    side = grid.voxel_size * grid.block_resolution
    n = max(1, int(math.ceil(2 * trunc / (0.5 * side))))
    offsets = np.linspace(-trunc, trunc, n + 1)
    # Subsample pixels so that neighbouring samples stay well within a block.
    footprint = pixel_footprint(view) or side
    step = max(1, int(side / (2 * footprint)))
    depth = view.pixel_depths(step)
    codes = [grid.codes_of(view.points_at(depth, step, off)) for off in offsets]
    return np.unique(np.concatenate(codes)) if codes else np.zeros(0, np.int64)


# ---- memory ---------------------------------------------------------------------------------
def block_bytes(block_resolution: int) -> int:
    return VOXEL_BYTES * block_resolution**3 + BLOCK_OVERHEAD_BYTES


def peak_bytes(num_blocks: int, block_resolution: int, chunk_voxels: int) -> int:
    """Estimated peak memory of fusing and meshing ``num_blocks`` blocks: the volume, as much
    again for the extraction of the surface, and one integration chunk."""
    return 2 * num_blocks * block_bytes(block_resolution) + chunk_voxels * CHUNK_BYTES_PER_VOXEL


def available_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (None where unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def memory_budget_bytes(max_memory_mb: float) -> int:
    """The configured limit, or 80 % of the memory available now when that is less."""
    budget = int(max_memory_mb * 1e6)
    avail = available_bytes()
    if avail is not None:
        budget = min(budget, int(0.8 * avail))
    return budget
