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
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mvs_cli.config import FuseConfig
from mvs_cli.errors import MissingInputError, RegionError, VolumeTooLargeError
from mvs_cli.io.depthmap import DepthMap

# Bytes of one voxel: tsdf (float32), weight (float32), colour (3 x float32).
VOXEL_BYTES = 20
# The hash map's own bytes per block (key, value index, buckets), generously.
BLOCK_OVERHEAD_BYTES = 128
# Bytes per voxel of the temporaries of one integration chunk (coordinates, projections,
# indices, masks).
CHUNK_BYTES_PER_VOXEL = 96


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
def pixel_footprint(view: DepthMap) -> float | None:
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


def view_block_codes(view: DepthMap, grid: BlockGrid, trunc: float) -> np.ndarray:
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


# ---- the plan -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Chunk:
    """A part of the volume fused and meshed on its own: the blocks whose keys lie in the box
    ``[own_lo, own_hi)`` are its own (it gives their surface); ``codes`` are those and the
    planned blocks around them (one block all round: marching cubes and the normals read the
    neighbouring voxels), which it integrates too, so that its own voxels hold what the whole
    volume would."""

    index: int
    own_lo: tuple[int, int, int]
    own_hi: tuple[int, int, int]
    codes: np.ndarray


@dataclass
class VolumePlan:
    """The region, the block grid over it, the blocks of every view and their union, and the
    chunks it is fused in (one where it fits the memory budget)."""

    region: Region
    grid: BlockGrid
    voxel_source: str
    view_codes: dict[str, np.ndarray]
    codes: np.ndarray
    peak_bytes: int
    chunk_voxels: int
    chunks: list[Chunk] = field(default_factory=list)


def _with_neighbours(keys: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The keys among ``keys`` (N, 3) inside the box ``[lo - 1, hi + 1)``."""
    return ((keys >= lo - 1) & (keys < hi + 1)).all(axis=1)


def split_chunks(grid: BlockGrid, codes: np.ndarray, max_blocks: int) -> list[Chunk]:
    """The blocks ``codes`` in chunks of at most ``max_blocks`` blocks with their neighbours:
    boxes of keys halved at the median of their blocks along their longest side, until each
    fits. VolumeTooLargeError where a box of one block with its neighbours does not fit."""
    keys = grid.keys_of(np.asarray(codes, np.int64)).astype(np.int64)
    if len(keys) == 0:
        return [Chunk(0, grid.key_lo, tuple(np.asarray(grid.key_hi) + 1), codes)]  # type: ignore[arg-type]
    todo = [(keys.min(axis=0), keys.max(axis=0) + 1)]
    boxes = []
    while todo:
        lo, hi = todo.pop()
        near = _with_neighbours(keys, lo, hi)
        if near.sum() <= max_blocks:
            boxes.append((lo, hi, near))
            continue
        own = keys[((keys >= lo) & (keys < hi)).all(axis=1)]
        extent = own.max(axis=0) - own.min(axis=0)
        axis = int(np.argmax(extent))
        if extent[axis] == 0:
            raise VolumeTooLargeError(
                f"one block of the volume with its neighbours needs more memory than allowed "
                f"({int(near.sum())} blocks of {grid.block_resolution}^3 voxels, room for "
                f"{max_blocks}): give a larger --voxel-size or fuse.max_memory_mb"
            )
        cut = int(np.median(own[:, axis]))
        cut = max(cut, int(own[:, axis].min()) + 1)  # both halves hold blocks
        left_hi, right_lo = hi.copy(), lo.copy()
        left_hi[axis], right_lo[axis] = cut, cut
        todo += [(right_lo, hi), (lo, left_hi)]
    boxes.sort(key=lambda b: tuple(b[0][::-1]))  # z, then y, then x: a deterministic order
    return [
        Chunk(i, tuple(int(x) for x in lo), tuple(int(x) for x in hi), np.asarray(codes)[near])  # type: ignore[arg-type]
        for i, (lo, hi, near) in enumerate(boxes)
    ]


ViewStream = Callable[[], Iterator[DepthMap]]  # each call streams the views once more
MIN_SPARSE_POINTS = 50  # fewer sparse points: the region comes from the depth maps
POINTS_PER_VIEW = 4000  # depth points per view kept for a region without sparse points


def _survey(views: ViewStream) -> tuple[float | None, np.ndarray]:
    """Pass 1: median pixel footprint over the views and a sample of depth points."""
    rng = np.random.default_rng(0)
    footprints, samples = [], []
    for view in views():
        fp = pixel_footprint(view)
        if fp is not None:
            footprints.append(fp)
        pts = view.world_points(step=2)
        if len(pts) > POINTS_PER_VIEW:
            pts = pts[rng.choice(len(pts), POINTS_PER_VIEW, replace=False)]
        samples.append(pts)
    fp = float(np.median(footprints)) if footprints else None
    return fp, np.concatenate(samples) if samples else np.zeros((0, 3))


def fusion_region(
    cfg: FuseConfig, sparse_points: np.ndarray | None, depth_points: np.ndarray
) -> Region:
    """``--bbox``, else the robust box of the sparse points, else of a sample of depths."""
    if cfg.bbox is not None:
        return region_from_bbox(cfg.bbox)
    pts = sparse_points
    if pts is not None and len(pts) >= MIN_SPARSE_POINTS:
        return robust_region(pts, cfg.bbox_percentile, cfg.bbox_margin, "sparse points")
    return robust_region(depth_points, cfg.bbox_percentile, cfg.bbox_margin, "depth points")


def _block_codes(
    views: ViewStream, cfg: FuseConfig, grid: BlockGrid, limit_blocks: int
) -> tuple[dict[str, np.ndarray], np.ndarray, bool]:
    """Pass 2: each view's block codes and their union; stops early (returning True) once the
    union exceeds ``limit_blocks``."""
    trunc = cfg.trunc_voxels * grid.voxel_size
    per_view: dict[str, np.ndarray] = {}
    union = np.zeros(0, np.int64)
    for view in views():
        codes = view_block_codes(view, grid, trunc)
        per_view[view.name] = codes
        union = np.union1d(union, codes)
        if len(union) > limit_blocks:
            return per_view, union, True
    return per_view, union, False


def plan_volume(
    views: ViewStream,
    sparse_points: np.ndarray | None,
    cfg: FuseConfig,
    budget_bytes: int | None = None,
) -> VolumePlan:
    """Region, voxel size, blocks and chunks of the volume of the depth maps ``views``
    streams: a volume whose estimated peak memory exceeds the budget is fused in chunks that
    each fit it (:func:`split_chunks`), so that memory follows the densest part, not the
    scene."""
    footprint, depth_points = _survey(views)
    region = fusion_region(cfg, sparse_points, depth_points)
    if cfg.voxel_size is not None:
        voxel, source = cfg.voxel_size, "--voxel-size"
    else:
        if footprint is None:
            raise MissingInputError(
                "the depth maps hold no depth: nothing to fuse "
                "(check `mvs depth-eval` or the depth settings)"
            )
        voxel, source = cfg.voxel_factor_px * footprint, f"{cfg.voxel_factor_px} px footprints"
    budget = memory_budget_bytes(cfg.max_memory_mb) if budget_bytes is None else budget_bytes
    # Integration chunks take at most a quarter of the budget.
    chunk = int(min(cfg.chunk_voxels, max(4096, budget // (4 * CHUNK_BYTES_PER_VOXEL))))
    total = int(cfg.max_volume_mb * 1e6)
    limit = max(1, total // block_bytes(cfg.block_resolution))

    def blocks_at(v: float) -> tuple[BlockGrid, dict[str, np.ndarray], np.ndarray, bool]:
        grid = BlockGrid.over(region, v, cfg.block_resolution)
        per_view, union, stopped = _block_codes(views, cfg, grid, limit)
        return grid, per_view, union, stopped

    grid, per_view, union, stopped = blocks_at(voxel)
    if stopped:
        raise VolumeTooLargeError(
            f"the volume at voxel size {voxel:.4g} ({source}) is more than the "
            f"{cfg.max_volume_mb:.0f} MB allowed (fuse.max_volume_mb); "
            f"{_fitting_voxel(blocks_at, voxel)} (or give a smaller --bbox)"
        )
    fixed = peak_bytes(0, cfg.block_resolution, chunk)
    room = max(0, (budget - fixed) // peak_bytes(1, cfg.block_resolution, 0))
    chunks = split_chunks(grid, union, int(room))
    need = max(peak_bytes(len(c.codes), cfg.block_resolution, chunk) for c in chunks)
    return VolumePlan(region, grid, source, per_view, union, need, chunk, chunks)


def _fitting_voxel(blocks_at: Callable[[float], tuple], voxel: float) -> str:
    """ "--voxel-size X would fit" for the first voxel size, growing from ``voxel`` (blocks
    of a surface go as 1 / voxel^2), whose blocks stay within the limit."""
    suggestion = voxel
    for _ in range(12):
        suggestion *= 2.0
        try:
            if not blocks_at(suggestion)[3]:
                return f"--voxel-size {float(f'{suggestion:.3g}') * 1.01:.3g} would fit"
        except VolumeTooLargeError:
            continue
    return f"no voxel size up to {suggestion:.3g} fits"
