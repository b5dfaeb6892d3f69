"""``mvs fuse WS``: the depth maps of ``WS/depth/`` fused into one TSDF volume.

Three streamed passes over the views (one depth map in memory at a time), planned by
:mod:`mvs_cli.fusion.plan`: the pixel footprint (the automatic voxel size is
``voxel_factor_px`` footprints at the median depth) and a sample of depth points; the blocks
each view's truncation band touches inside the region (``--bbox``, or the robust box of the
sparse points of ``WS/dense/sparse``), whose memory is checked against ``max_memory_mb`` before
anything is allocated: a larger volume is fused in chunks that each fit it
(:func:`mvs_cli.fusion.plan.split_chunks`, one chunk in memory at a time, each saved beside the
first as ``volume_<k>.npz``; ``mvs mesh`` meshes them one at a time and joins the seams); then
integration (:mod:`mvs_cli.fusion.volume`), weighted by each
depth's confidence, with colours from the undistorted images.

Writes the volume (reloaded by ``mvs mesh``) and the coloured surface points with their
normals (the TSDF's gradient, towards the cameras) ``WS/fused/fused.ply``. ``--engine
colmap`` also fuses the same maps with ``pycolmap.stereo_fusion`` into
``WS/fused/colmap_fused.ply`` and measures how far the two lie from each other (the
``fuse-colmap`` stage).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
from tqdm import tqdm

from mvs_cli.config import FuseConfig, FuseEngine
from mvs_cli.errors import MissingInputError
from mvs_cli.fusion.compare import cloud_distances, distance_stats
from mvs_cli.fusion.plan import plan_volume
from mvs_cli.io.depthmap import DepthMap
from mvs_cli.pipeline.lifecycle import (
    Context,
    Needs,
    Outcome,
    RunInputs,
    Stage,
    StageResult,
    run_stage,
)
from mvs_cli.records import FuseRecord, NoDetails
from mvs_cli.stages.common import colmap_log, progress_options
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)


def _view_names(ctx: Context) -> list[str]:
    names = list(ctx.ws.depth_maps(ctx.inputs.names))
    if not names:
        raise MissingInputError(
            f"no depth maps in {ctx.ws.depth_dir}: run `mvs depth {ctx.ws.root}` before `mvs fuse`"
        )
    return names


def prepare(ctx: Context) -> list[Any]:
    names = _view_names(ctx)
    ctx.state = names
    return [ctx.ws.depth_signature(names), sorted(ctx.inputs.names or [])]


def _streamer(ws: Workspace, names: list[str], cfg: FuseConfig):
    def views(desc: str | None = None) -> Iterator[DepthMap]:
        options = {"disable": True} if desc is None else progress_options()
        for name in tqdm(names, desc=desc, unit="view", **options):
            yield ws.load_depth_map(name, maps=("confidence",)).for_fusion(cfg.min_confidence)

    return views


def action(ctx: Context) -> Outcome:
    from mvs_cli.fusion.volume import TsdfVolume, VolumeSpec

    ws, cfg, names = ctx.ws, ctx.cfg, ctx.state
    t0 = time.perf_counter()
    views = _streamer(ws, names, cfg)
    plan = plan_volume(views, ws.dense_sparse_points() if cfg.bbox is None else None, cfg)
    t_plan = time.perf_counter() - t0
    grid = plan.grid
    chunks = plan.chunks
    log.info(
        "fuse: voxel %.4g (%s), region %s..%s (%s), %d blocks%s, about %.0f MB",
        grid.voxel_size,
        plan.voxel_source,
        np.round(plan.region.lo, 3).tolist(),
        np.round(plan.region.hi, 3).tolist(),
        plan.region.source,
        len(plan.codes),
        f" in {len(chunks)} chunks" if len(chunks) > 1 else "",
        plan.peak_bytes / 1e6,
    )
    t1 = time.perf_counter()
    if len(chunks) > 1:  # every chunk goes to disk: fail now rather than after hours
        from mvs_cli.atomic import check_free_space
        from mvs_cli.fusion.plan import block_bytes

        ws.fused_dir.mkdir(parents=True, exist_ok=True)
        on_disk = sum(len(c.codes) for c in chunks) * block_bytes(grid.block_resolution)
        check_free_space(ws.fused_dir, int(on_disk * 1.05))
    ws.remove_volume_chunks()  # an earlier fusion's, where it had more chunks
    outputs: list = []
    points: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    volume_bytes = updates = 0
    for chunk in chunks:  # one chunk's volume in memory at a time
        spec = VolumeSpec.of(
            grid, plan.region, cfg.trunc_voxels, len(chunk.codes), chunk, len(chunks)
        )
        volume = TsdfVolume.create(spec, chunk.codes)
        for name in names:
            codes = plan.view_codes[name]
            if len(chunks) > 1:
                codes = codes[np.isin(codes, chunk.codes, assume_unique=True)]
                if len(codes) == 0:
                    continue
            view = ws.load_depth_map(name, maps=("confidence",)).for_fusion(cfg.min_confidence)
            colour = ws.load_undistorted_rgb(view.name, view.shape)
            updates += volume.integrate(view, codes, colour, plan.chunk_voxels)
        outputs += ws.save_volume(volume)
        points.append(volume.extract_points(cfg.point_min_weight))
        volume_bytes = max(volume_bytes, volume.nbytes)
        del volume
        if len(chunks) > 1:
            log.info(
                "fuse: chunk %d of %d: %d blocks", chunk.index + 1, len(chunks), len(chunk.codes)
            )
    t_integrate = time.perf_counter() - t1
    xyz = np.concatenate([p[0] for p in points])
    rgb = np.concatenate([p[1] for p in points])
    normals = np.concatenate([p[2] for p in points])
    order = np.lexsort((*rgb.T[::-1], *xyz.T[::-1]))
    xyz, rgb, normals = xyz[order], rgb[order], normals[order]
    outputs.append(ws.save_fused_cloud(xyz, rgb, normals))
    counts: dict[str, Any] = {
        "views": len(names),
        "voxel_size": round(grid.voxel_size, 6),
        "blocks": len(plan.codes),
        "voxels": len(plan.codes) * grid.block_resolution**3,
        "volume_mb": round(volume_bytes / 1e6, 1),  # the largest chunk's
        "chunks": len(chunks),
        "points": len(xyz),
        "integrate_s": round(t_integrate, 2),
        "plan_s": round(t_plan, 2),
    }
    details = FuseRecord(region=plan.region.to_dict(), voxel_source=plan.voxel_source)
    return Outcome(counts, outputs, details)


STAGE = Stage(
    "fuse",
    "fuse",
    action,
    requires=(Needs("depth", "depth maps", "mvs depth {ws}"),),
    prepare=prepare,
    files="the depth maps",
    details=FuseRecord,
    key_counts=(("views", "views"), ("voxels", "voxels"), ("points", "points")),
    takes=("names",),
    summary="Fuse the depth maps into a TSDF volume and a coloured point cloud.",
    help="TSDF fusion of WS/depth (with --image, those views' maps only) into WS/fused/ "
    "(volume.npz, fused.ply); with --engine colmap also pycolmap's fusion (colmap_fused.ply) "
    "and the distances between the two.",
)


# ---- COLMAP's fusion, as a cross-check ---------------------------------------------------------
def colmap_action(ctx: Context) -> Outcome:
    """``pycolmap.stereo_fusion`` of the same maps into ``WS/fused/colmap_fused.ply``; counts:
    the distances between its points and ours."""
    import pycolmap

    ws = ctx.ws
    if not ws.colmap_fusion_config_path.is_file():
        raise MissingInputError(
            f"no COLMAP depth-map layout in {ws.stereo_dir}: run `mvs depth {ws.root}` before "
            "`mvs fuse --engine colmap`"
        )
    with ws.new_colmap_fused() as tmp, colmap_log(ws, "fuse"):
        pycolmap.stereo_fusion(
            str(tmp),
            str(ws.dense_dir),
            workspace_format="COLMAP",
            input_type="geometric",
            output_type="PLY",
        )
    colmap_pts = ws.load_points(ws.colmap_fused_path)
    our_pts = ws.load_points(ws.fused_cloud_path)
    fused = ws.record("fuse")
    region = fused.details.region
    voxel = float(fused.counts.get("voxel_size", 0)) or 1.0
    lo, hi = np.asarray(region["lo"]), np.asarray(region["hi"])
    inside = colmap_pts[((colmap_pts >= lo) & (colmap_pts <= hi)).all(axis=1)]
    counts: dict[str, Any] = {
        "colmap_points": len(colmap_pts),
        "colmap_points_in_region": len(inside),
        "our_points": len(our_pts),
        **distance_stats(cloud_distances(our_pts, inside), "ours_to_colmap", voxel),
        **distance_stats(cloud_distances(inside, our_pts), "colmap_to_ours", voxel),
    }
    return Outcome(counts, [ws.colmap_fused_path], NoDetails())


COLMAP_STAGE = Stage(
    "fuse-colmap",
    "fuse",
    colmap_action,
    requires=(Needs("fuse", "fused volume", "mvs fuse {ws}"),),
    key_counts=(("points", "points"),),
    enabled=lambda cfg: cfg.fuse.engine is FuseEngine.COLMAP,
    part_of="fuse",
)


def run(
    ws: Workspace, cfg: FuseConfig, force: bool = False, names: list[str] | None = None
) -> StageResult:
    """Fuse the depth maps of ``WS/depth`` (all, or those of ``names``) into ``WS/fused``;
    with ``cfg.engine`` colmap, also COLMAP's fusion (:func:`run_colmap`)."""
    if cfg.engine is FuseEngine.COLMAP:
        return run_colmap(ws, cfg, force=force, names=names)
    return run_stage(STAGE, ws, cfg, force, _names(names))


def run_colmap(
    ws: Workspace, cfg: FuseConfig, force: bool = False, names: list[str] | None = None
) -> StageResult:
    """Our fusion (skipped when up to date), then COLMAP's of the same maps, compared."""
    run_stage(STAGE, ws, cfg, force, _names(names))
    return run_stage(COLMAP_STAGE, ws, cfg, force)


def _names(names: Iterable[str] | None) -> RunInputs:
    return RunInputs(names=None if names is None else tuple(names))
