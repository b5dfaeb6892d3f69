"""``mvs fuse WS``: the depth maps of ``WS/depth/`` fused into one TSDF volume.

Three streamed passes over the views (one depth map in memory at a time):

1. the pixel footprint at each view's median depth (the automatic voxel size is
   ``voxel_factor_px`` footprints) and, when the model has too few sparse points, a sample of
   depth points for the region;
2. the blocks each view's truncation band touches inside the region (``--bbox``, or the
   ``bbox_percentile`` box of the sparse points of ``WS/dense/sparse`` widened by
   ``bbox_margin``): their union is the volume, whose memory is checked against
   ``max_memory_mb`` before anything is allocated (refused with a voxel size that fits);
3. integration, weighted by each depth's confidence, with colours from ``WS/dense/images``.

Writes ``WS/fused/volume.npz`` + ``volume.json`` (reloaded by ``mvs mesh``) and the coloured
surface points ``WS/fused/fused.ply``. ``--engine colmap`` also fuses the same maps with
``pycolmap.stereo_fusion`` into ``WS/fused/colmap_fused.ply`` and measures how far the two
lie from each other.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mvs_cli.config import FuseConfig, FuseEngine, config_hash, to_plain
from mvs_cli.errors import MissingInputError
from mvs_cli.fusion.plan import (
    CHUNK_BYTES_PER_VOXEL,
    BlockGrid,
    DepthView,
    Region,
    RegionError,
    VolumeTooLargeError,
    depth_files,
    load_depth_view,
    memory_budget_bytes,
    peak_bytes,
    pixel_footprint,
    region_from_bbox,
    robust_region,
    view_block_codes,
)
from mvs_cli.stages.common import StageResult, colmap_log, hash_items, progress_enabled
from mvs_cli.workspace import StageRecord, Workspace, atomic_path

log = logging.getLogger(__name__)

STAGE = "fuse"
COLMAP_STAGE = "fuse-colmap"
MIN_SPARSE_POINTS = 50
POINTS_PER_VIEW = 4000  # depth points per view kept for a region without sparse points


@dataclass
class VolumePlan:
    """The region, the block grid over it, the blocks of every view and their union."""

    region: Region
    grid: BlockGrid
    voxel_source: str
    view_codes: dict[str, np.ndarray]
    codes: np.ndarray
    peak_bytes: int
    chunk_voxels: int


def sparse_points(ws: Workspace) -> np.ndarray | None:
    """(N, 3) points of the undistorted model, None when there is no model."""
    if not (ws.dense_sparse_dir / "points3D.bin").is_file():
        return None
    import pycolmap

    rec = pycolmap.Reconstruction(str(ws.dense_sparse_dir))
    # pycolmap exposes points one by one; this copies their coordinates out once.
    return np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)


def _views(files: list[Path], cfg: FuseConfig, desc: str | None = None):
    bar = tqdm(files, desc=desc, unit="view", disable=True if desc is None else progress_enabled())
    for path in bar:
        yield load_depth_view(path, cfg.min_confidence)


def _survey(files: list[Path], cfg: FuseConfig) -> tuple[float | None, np.ndarray]:
    """Pass 1: median pixel footprint over the views and a sample of depth points."""
    rng = np.random.default_rng(0)
    footprints, samples = [], []
    for view in _views(files, cfg):
        fp = pixel_footprint(view)
        if fp is not None:
            footprints.append(fp)
        pts = view.world_points(step=2)
        if len(pts) > POINTS_PER_VIEW:
            pts = pts[rng.choice(len(pts), POINTS_PER_VIEW, replace=False)]
        samples.append(pts)
    fp = float(np.median(footprints)) if footprints else None
    return fp, np.concatenate(samples) if samples else np.zeros((0, 3))


def fusion_region(ws: Workspace, cfg: FuseConfig, depth_points: np.ndarray) -> Region:
    if cfg.bbox:
        return region_from_bbox(cfg.bbox)
    pts = sparse_points(ws)
    if pts is not None and len(pts) >= MIN_SPARSE_POINTS:
        return robust_region(pts, cfg.bbox_percentile, cfg.bbox_margin, "sparse points")
    return robust_region(depth_points, cfg.bbox_percentile, cfg.bbox_margin, "depth points")


def _block_codes(
    files: list[Path], cfg: FuseConfig, grid: BlockGrid, limit_blocks: int
) -> tuple[dict[str, np.ndarray], np.ndarray, bool]:
    """Pass 2: each view's block codes and their union; stops early (returning True) once the
    union exceeds ``limit_blocks``."""
    trunc = cfg.trunc_voxels * grid.voxel_size
    per_view: dict[str, np.ndarray] = {}
    union = np.zeros(0, np.int64)
    for view in _views(files, cfg):
        codes = view_block_codes(view, grid, trunc)
        per_view[view.name] = codes
        union = np.union1d(union, codes)
        if len(union) > limit_blocks:
            return per_view, union, True
    return per_view, union, False


def plan_volume(
    ws: Workspace, files: list[Path], cfg: FuseConfig, budget_bytes: int | None = None
) -> VolumePlan:
    """Region, voxel size and blocks of the volume; raises VolumeTooLargeError (with a voxel
    size that would fit) when its estimated peak memory exceeds the budget."""
    footprint, depth_points = _survey(files, cfg)
    region = fusion_region(ws, cfg, depth_points)
    if cfg.voxel_size > 0:
        voxel, source = cfg.voxel_size, "--voxel-size"
    else:
        if footprint is None:
            raise MissingInputError(
                f"the depth maps in {ws.depth_dir} hold no depth: nothing to fuse "
                "(check `mvs depth-eval` or the depth settings)"
            )
        voxel, source = cfg.voxel_factor_px * footprint, f"{cfg.voxel_factor_px} px footprints"
    budget = memory_budget_bytes(cfg.max_memory_mb) if budget_bytes is None else budget_bytes
    # Integration chunks take at most a quarter of the budget.
    chunk = int(min(cfg.chunk_voxels, max(4096, budget // (4 * CHUNK_BYTES_PER_VOXEL))))

    def fits(v: float) -> tuple[bool, BlockGrid, Any, int]:
        grid = BlockGrid.over(region, v, cfg.block_resolution)
        fixed = peak_bytes(0, cfg.block_resolution, chunk)
        limit = max(0, (budget - fixed) // (peak_bytes(1, cfg.block_resolution, 0)))
        per_view, union, stopped = _block_codes(files, cfg, grid, limit)
        need = peak_bytes(len(union), cfg.block_resolution, chunk)
        return (not stopped and need <= budget), grid, (per_view, union), need

    try:
        ok, grid, (per_view, union), need = fits(voxel)
    except VolumeTooLargeError:
        ok, need, grid = False, None, None
    if ok:
        return VolumePlan(region, grid, source, per_view, union, need, chunk)
    # Find a voxel size that fits: blocks of a surface grow as 1 / voxel^2.
    suggestion, found = voxel, False
    for _ in range(12):
        suggestion *= 2.0 if need is None else max(1.2, 1.1 * np.sqrt(need / max(budget, 1)))
        try:
            ok2, _, _, need = fits(suggestion)
        except VolumeTooLargeError:
            ok2, need = False, None
        if ok2:
            found = True
            break
    hint = (
        f"--voxel-size {float(f'{suggestion:.3g}') * 1.01:.3g} would fit"
        if found
        else f"no voxel size up to {suggestion:.3g} fits"
    )
    raise VolumeTooLargeError(
        f"the volume at voxel size {voxel:.4g} ({source}) needs more than the "
        f"{budget / 1e6:.0f} MB allowed (fuse.max_memory_mb or available memory); "
        f"{hint} (or give a smaller --bbox)"
    )


def _input_hash(ws: Workspace, files: list[Path]) -> str:
    def sig(p: Path):
        st = p.stat()
        return (p.relative_to(ws.root).as_posix(), st.st_size, st.st_mtime_ns)

    images = [
        ws.dense_images_dir / f.relative_to(ws.depth_dir).as_posix()[: -len(".npz")] for f in files
    ]
    model = ws.dense_sparse_dir / "points3D.bin"
    return hash_items(
        [
            [sig(f) for f in files],
            [sig(p) for p in images if p.is_file()],
            sig(model) if model.is_file() else None,
        ]
    )


def _colour_image(ws: Workspace, view: DepthView) -> np.ndarray | None:
    from PIL import Image

    path = ws.dense_images_dir / view.name
    if not path.is_file():
        return None
    with Image.open(path) as im:
        rgb = im.convert("RGB")
        if rgb.size != (view.shape[1], view.shape[0]):
            rgb = rgb.resize((view.shape[1], view.shape[0]), Image.BILINEAR)
        return np.asarray(rgb)


def write_point_cloud(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """A binary PLY of coloured points (N, 3) and colours (N, 3) uint8, written atomically."""
    import trimesh

    cloud = trimesh.PointCloud(xyz, colors=rgb)
    with atomic_path(path, keep_suffix=True) as tmp:
        cloud.export(tmp, file_type="ply")


def run(
    ws: Workspace, cfg: FuseConfig, force: bool = False, names: list[str] | None = None
) -> StageResult:
    """Fuse the depth maps of ``WS/depth`` (all, or those of ``names``) into ``WS/fused``."""
    from mvs_cli.fusion.volume import TsdfVolume, VolumeSpec

    if cfg.engine is FuseEngine.COLMAP:
        return run_colmap(ws, cfg, force=force, names=names)
    t0 = time.perf_counter()
    files = depth_files(ws.depth_dir, names)
    ws.ensure_writable()
    h_in = hash_items([_input_hash(ws, files), sorted(names or [])])
    h_cfg = config_hash(dataclasses.replace(cfg, engine=FuseEngine.TSDF))
    if not force and ws.is_up_to_date(STAGE, h_in, h_cfg):
        rec = ws.stage_record(STAGE) or {}
        return StageResult(STAGE, True, 0.0, rec.get("counts", {}), (ws.fused_dir,))

    plan = plan_volume(ws, files, cfg)
    t_plan = time.perf_counter() - t0
    grid = plan.grid
    spec = VolumeSpec.of(grid, plan.region, cfg.trunc_voxels, len(plan.codes))
    log.info(
        "fuse: voxel %.4g (%s), region %s..%s (%s), %d blocks, about %.0f MB",
        grid.voxel_size,
        plan.voxel_source,
        np.round(plan.region.lo, 3).tolist(),
        np.round(plan.region.hi, 3).tolist(),
        plan.region.source,
        len(plan.codes),
        plan.peak_bytes / 1e6,
    )
    t1 = time.perf_counter()
    volume = TsdfVolume.create(spec, plan.codes)
    updates = 0
    for view in _views(files, cfg, desc="fuse"):
        colour = _colour_image(ws, view)
        updates += volume.integrate(view, plan.view_codes[view.name], colour, plan.chunk_voxels)
    t_integrate = time.perf_counter() - t1

    ws.fused_dir.mkdir(parents=True, exist_ok=True)
    volume.save(ws.fused_dir)
    xyz, rgb, _ = volume.extract_points(cfg.point_min_weight)
    write_point_cloud(ws.fused_cloud_path, xyz, rgb)
    wall = time.perf_counter() - t0
    counts: dict[str, Any] = {
        "views": len(files),
        "voxel_size": round(grid.voxel_size, 6),
        "blocks": len(plan.codes),
        "volume_mb": round(volume.nbytes / 1e6, 1),
        "points": len(xyz),
        "integrate_s": round(t_integrate, 2),
        "plan_s": round(t_plan, 2),
    }
    extra = {"region": plan.region.to_dict(), "voxel_source": plan.voxel_source}
    outputs = [
        str(p.relative_to(ws.root))
        for p in (ws.fused_dir / "volume.npz", ws.fused_dir / "volume.json", ws.fused_cloud_path)
    ]
    ws.record_stage(StageRecord(STAGE, to_plain(cfg), h_cfg, h_in, outputs, wall, counts, extra))
    return StageResult(STAGE, False, wall, counts, (ws.fused_dir,))


# ---- COLMAP's fusion, as a cross-check ---------------------------------------------------------
def _read_points(path: Path) -> np.ndarray:
    import trimesh

    cloud = trimesh.load(path, process=False)
    return np.asarray(getattr(cloud, "vertices", np.zeros((0, 3))), dtype=np.float64)


def cloud_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of every point of ``a`` (N, 3) to its nearest point of ``b`` (M, 3)."""
    from scipy.spatial import cKDTree

    if len(a) == 0 or len(b) == 0:
        return np.full(len(a), np.inf)
    return cKDTree(b).query(a, workers=-1)[0]


def run_colmap(
    ws: Workspace, cfg: FuseConfig, force: bool = False, names: list[str] | None = None
) -> StageResult:
    """Our fusion (skipped when up to date), then ``pycolmap.stereo_fusion`` of the same maps
    into ``WS/fused/colmap_fused.ply``; counts: the distances between the two point sets."""
    import pycolmap

    ours = run(ws, dataclasses.replace(cfg, engine=FuseEngine.TSDF), force=force, names=names)
    t0 = time.perf_counter()
    if not (ws.stereo_dir / "fusion.cfg").is_file():
        raise MissingInputError(
            f"no COLMAP depth-map layout in {ws.stereo_dir}: run `mvs depth {ws.root}` before "
            "`mvs fuse --engine colmap`"
        )
    with atomic_path(ws.colmap_fused_path, keep_suffix=True) as tmp, colmap_log(ws, STAGE):
        pycolmap.stereo_fusion(
            str(tmp),
            str(ws.dense_dir),
            workspace_format="COLMAP",
            input_type="geometric",
            output_type="PLY",
        )
    colmap_pts = _read_points(ws.colmap_fused_path)
    our_pts = _read_points(ws.fused_cloud_path)
    rec = ws.stage_record(STAGE) or {}
    region = rec.get("region")
    voxel = float(rec.get("counts", {}).get("voxel_size", 0)) or 1.0
    inside = colmap_pts
    if region:
        lo, hi = np.asarray(region["lo"]), np.asarray(region["hi"])
        inside = colmap_pts[((colmap_pts >= lo) & (colmap_pts <= hi)).all(axis=1)]
    d_ours = cloud_distances(our_pts, inside)
    d_colmap = cloud_distances(inside, our_pts)

    def stats(d: np.ndarray, label: str) -> dict[str, float]:
        if len(d) == 0 or not np.isfinite(d).any():
            return {}
        return {
            f"{label}_median": round(float(np.median(d)), 6),
            f"{label}_mean": round(float(np.mean(d)), 6),
            f"{label}_p90": round(float(np.percentile(d, 90)), 6),
            f"{label}_median_voxels": round(float(np.median(d)) / voxel, 3),
        }

    counts: dict[str, Any] = {
        "colmap_points": len(colmap_pts),
        "colmap_points_in_region": len(inside),
        "our_points": len(our_pts),
        **stats(d_ours, "ours_to_colmap"),
        **stats(d_colmap, "colmap_to_ours"),
    }
    wall = time.perf_counter() - t0
    h_in = ws.fingerprint(STAGE) or ""
    ws.record_stage(
        StageRecord(
            COLMAP_STAGE,
            to_plain(cfg),
            config_hash(cfg),
            h_in,
            [str(ws.colmap_fused_path.relative_to(ws.root))],
            wall,
            counts,
        )
    )
    del ours
    return StageResult(COLMAP_STAGE, False, wall, counts, (ws.colmap_fused_path,))


__all__ = ["RegionError", "VolumeTooLargeError", "plan_volume", "run", "run_colmap"]
