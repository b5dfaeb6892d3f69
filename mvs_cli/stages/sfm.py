"""``mvs sfm WS``: camera poses, intrinsics and sparse points from the verified matches.

Engines: ``native`` (ours, :mod:`mvs_cli.sfm.mapper`), and two references: ``pycolmap``
(COLMAP's incremental mapper) and ``global`` (COLMAP's global mapper, GLOMAP's method: rotation
averaging, then global positioning of cameras and points, then bundle adjustment). Models go
to ``WS/sparse/<engine>/<k>/`` as COLMAP binary models, k = 0 the largest. ``known_poses``
keeps the cameras and poses of a given COLMAP model fixed and only triangulates (native
engine, ``WS/sparse/native/0``).
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pycolmap
from tqdm import tqdm

from mvs_cli.config import SfmConfig, SfmEngine
from mvs_cli.errors import KnownPosesError, ModelFileError, UserInputError
from mvs_cli.images import ImageInfo
from mvs_cli.io.colmap_model import load_model
from mvs_cli.pipeline.lifecycle import (
    Context,
    Needs,
    Outcome,
    RunInputs,
    Stage,
    StageResult,
    hash_items,
    run_stage,
)
from mvs_cli.procs import cores
from mvs_cli.records import SfmRecord
from mvs_cli.sfm.data import MatchGraph, load_match_graph
from mvs_cli.sfm.export import keypoint_colors, mapper_reconstruction, track_colors
from mvs_cli.sfm.geometry import from_rigid
from mvs_cli.sfm.mapper import NativeMapper
from mvs_cli.stages.common import colmap_log, image_infos, progress_options
from mvs_cli.workspace import SparseFolder, Workspace

log = logging.getLogger(__name__)


def model_stats(rec: pycolmap.Reconstruction) -> dict[str, Any]:
    """Registered images, points, mean track length and mean reprojection error (px)."""
    rec.update_point_3d_errors()
    n_points = rec.num_points3D()
    return {
        "registered_images": rec.num_reg_images(),
        "points3D": n_points,
        "mean_track_length": round(float(rec.compute_mean_track_length()), 3) if n_points else 0,
        "mean_reprojection_error_px": round(float(rec.compute_mean_reprojection_error()), 4)
        if n_points
        else 0.0,
    }


def _fixed_cameras(ws: Workspace, cfg: SfmConfig) -> set[int]:
    if cfg.refine_given_intrinsics:
        return set()
    rec = ws.details("features")
    return set() if rec is None else rec.fixed_camera_ids()


def _run_native(
    ws: Workspace,
    graph: MatchGraph,
    cfg: SfmConfig,
    out: SparseFolder,
    infos: dict[str, ImageInfo],
) -> list[dict[str, Any]]:
    bar = tqdm(total=len(graph.image_ids), desc="sfm", unit="img", **progress_options())

    def progress(n: int, total: int) -> None:
        bar.update(n - bar.n)  # not refresh(): off a terminal that would log every image

    mapper = NativeMapper(graph, cfg, _fixed_cameras(ws, cfg), progress)
    # point colours: the images are read while the mapper runs
    cancel = threading.Event()
    pool = ThreadPoolExecutor(1, thread_name_prefix="sfm-colors")
    kp_colors = pool.submit(keypoint_colors, graph, infos, cancel)
    try:
        models = mapper.run()
    except BaseException:
        cancel.set()
        raise
    finally:
        bar.close()
        pool.shutdown(wait=False)
    log.debug("native timings: %s", {k: round(v, 2) for k, v in mapper.timings.items()})
    colors = track_colors(graph, models, infos, kp_colors.result())
    stats = []
    for k, model in enumerate(models):
        rec = mapper_reconstruction(mapper, model, colors)
        stats.append(_finish(rec, cfg))
        out.save_model(k, rec)
    return stats


def _finish(rec: pycolmap.Reconstruction, cfg: SfmConfig) -> dict[str, Any]:
    """A self-calibrated model made upright (``cfg.upright``), and its statistics (which also
    set each point's error, kept in the files)."""
    upright: dict[str, Any] = {}
    if cfg.upright:
        from mvs_cli.sfm.upright import make_upright

        est = make_upright(rec)
        upright = {"up_from": est.source, "up_turned_deg": round(est.tilt_deg, 2)}
        log.info(
            "sfm: model of %d images turned %.1f deg to put z up (up from the %s)",
            rec.num_reg_images(), est.tilt_deg, est.source,
        )  # fmt: skip
    return {**model_stats(rec), **upright}


def _pycolmap_options(cfg: SfmConfig, fixed: set[int]) -> pycolmap.IncrementalPipelineOptions:
    o = pycolmap.IncrementalPipelineOptions()
    o.min_num_matches = cfg.min_num_matches
    o.multiple_models = cfg.multiple_models
    o.min_model_size = cfg.min_model_size
    o.random_seed = cfg.seed
    o.num_threads = cores(cfg.num_threads)
    o.extract_colors = True
    o.ba_refine_focal_length = cfg.refine_focal_length
    o.ba_refine_principal_point = cfg.refine_principal_point
    o.ba_refine_extra_params = cfg.refine_extra_params
    o.ba_global_frames_ratio = cfg.global_ba_ratio
    o.ba_global_points_ratio = cfg.global_ba_ratio
    o.constant_cameras = set(fixed)
    m = o.mapper
    m.init_min_num_inliers = cfg.init_min_num_inliers
    m.init_min_tri_angle = cfg.init_min_tri_angle_deg
    m.abs_pose_max_error = cfg.abs_pose_max_error_px
    m.abs_pose_min_num_inliers = cfg.abs_pose_min_num_inliers
    m.abs_pose_min_inlier_ratio = cfg.abs_pose_min_inlier_ratio
    m.filter_max_reproj_error = cfg.max_reproj_error_px
    m.filter_min_tri_angle = cfg.tri_min_angle_deg
    m.ba_local_num_images = cfg.local_ba_num_images
    m.max_reg_trials = max(cfg.max_reg_trials, 1)
    m.random_seed = cfg.seed
    return o


def _run_colmap_mapper(
    ws: Workspace, cfg: SfmConfig, out: SparseFolder, engine: SfmEngine
) -> list[dict[str, Any]]:
    """One of pycolmap's mappers (``engine`` pycolmap or global) on the database."""
    if engine is SfmEngine.GLOBAL:
        mapping, options, what = pycolmap.global_mapping, _global_options, "global"
    else:
        mapping, options, what = pycolmap.incremental_mapping, _pycolmap_options, "incremental"
    image_dir = ws.details("features").image_dir
    raw = out.scratch("raw")
    pycolmap.set_random_seed(cfg.seed)
    with colmap_log(ws, "sfm"):
        models = mapping(
            str(ws.database_path), image_dir, str(raw), options(cfg, _fixed_cameras(ws, cfg))
        )
    shutil.rmtree(raw)
    return _save_models(ws, models, f"pycolmap's {what} mapper", out, cfg)


def _save_models(
    ws: Workspace,
    models: dict[int, pycolmap.Reconstruction],
    what: str,
    out: SparseFolder,
    cfg: SfmConfig,
) -> list[dict[str, Any]]:
    ordered = sorted(models.values(), key=lambda r: (-r.num_reg_images(), -r.num_points3D()))
    ordered = [r for r in ordered if r.num_reg_images() > 0]
    if not ordered:
        raise UserInputError(
            f"{what} found no model in {ws.root}; try more overlapping photos, "
            "`mvs match --guided-matching` (slow), or `--engine native`"
        )
    stats = []
    for k, rec in enumerate(ordered):
        stats.append(_finish(rec, cfg))
        out.save_model(k, rec)
    return stats


def _global_options(cfg: SfmConfig, fixed: set[int]) -> pycolmap.GlobalPipelineOptions:
    """COLMAP's global mapper with the settings it shares with ours; the rest are its own
    defaults. With fixed cameras (given intrinsics) its bundle adjustment refines none."""
    o = pycolmap.GlobalPipelineOptions()
    o.min_num_matches = cfg.min_num_matches
    o.multiple_models = cfg.multiple_models
    o.min_model_size = cfg.min_model_size
    o.random_seed = cfg.seed
    o.num_threads = cores(cfg.num_threads)
    m = o.mapper
    m.random_seed = cfg.seed
    m.num_threads = o.num_threads
    ba = m.bundle_adjustment
    ba.refine_focal_length = cfg.refine_focal_length and not fixed
    ba.refine_principal_point = cfg.refine_principal_point and not fixed
    ba.refine_extra_params = cfg.refine_extra_params and not fixed
    return o


def load_known_model(path: Path) -> pycolmap.Reconstruction:
    """The --known-poses model (text or binary), or a KnownPosesError naming it."""
    try:
        return load_model(Path(path))
    except ModelFileError as e:
        raise KnownPosesError(f"--known-poses: {e}") from None


def _run_known(
    ws: Workspace,
    graph: MatchGraph,
    cfg: SfmConfig,
    known: Path,
    out: SparseFolder,
    infos: dict[str, ImageInfo],
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    rec = load_known_model(known)
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    poses, cameras = {}, {}
    for image_id in graph.image_ids:
        i = int(image_id)
        im = by_name.get(graph.names[i])
        if im is None:
            continue
        kcam = rec.camera(im.camera_id)
        dcam = graph.cameras[graph.camera_of[i]]
        if (kcam.width, kcam.height) != (dcam.width, dcam.height):
            raise KnownPosesError(
                f"--known-poses: {graph.names[i]} is {kcam.width}x{kcam.height} px in {known} "
                f"but {dcam.width}x{dcam.height} px in the database"
            )
        cid = graph.camera_of[i]
        if cid in cameras and list(cameras[cid].params) != list(kcam.params):
            raise KnownPosesError(
                f"--known-poses: images sharing database camera {cid} have different "
                f"intrinsics in {known}; rerun `mvs features` with --camera-mode per_image"
            )
        cam = pycolmap.Camera.create_from_model_name(
            cid, kcam.model.name, 1.0, kcam.width, kcam.height
        )
        cam.params = list(kcam.params)
        cameras[cid] = cam
        poses[i] = from_rigid(im.cam_from_world())
    if len(poses) < 2:
        raise KnownPosesError(
            f"--known-poses: only {len(poses)} of the database's images are posed in {known} "
            "(images are matched by name)"
        )
    missing = sorted(set(graph.names.values()) - set(by_name))
    if missing:
        log.warning(
            "--known-poses: %d image(s) not in %s are left out: %s",
            len(missing),
            known,
            ", ".join(missing[:5]),
        )
    mapper = NativeMapper(
        graph,
        dataclasses.replace(cfg, refine_focal_length=False, refine_extra_params=False),
        set(cameras),
    )
    model = mapper.triangulate_known(poses, cameras)
    rec_out = mapper_reconstruction(mapper, model, track_colors(graph, [model], infos))
    stats = [model_stats(rec_out)]
    out.save_model(0, rec_out)
    return stats, {
        "known_poses": str(known.resolve()),
        "known_poses_missing": missing,
    }


def _known_hash(known: Path | None) -> str:
    if known is None:
        return ""
    files = sorted(p for p in Path(known).glob("*") if p.is_file())
    return hash_items([(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in files])


def prepare(ctx: Context) -> list[Any]:
    known = ctx.inputs.known_poses
    if known is not None:
        load_known_model(known)  # validate before touching anything
        if ctx.cfg.engine is not SfmEngine.NATIVE:
            raise KnownPosesError("--known-poses works with --engine native only")
    return [_known_hash(known)]


def action(ctx: Context) -> Outcome:
    ws, cfg = ctx.ws, ctx.cfg
    known_poses = ctx.inputs.known_poses
    engine = cfg.engine.value
    graph = None
    if known_poses is not None or cfg.engine is SfmEngine.NATIVE:
        graph = load_match_graph(ws.database_path, cfg.min_num_matches)
        if graph.num_tracks == 0 or not graph.pairs:
            raise UserInputError(
                f"no image pair in {ws.database_path} has {cfg.min_num_matches} or more "
                "verified matches: nothing to orient"
            )
    more: dict[str, Any] = {}
    infos = image_infos(ws)
    source = {s: r.run_id for s in ("features", "match") if (r := ws.record(s)) is not None}
    with ws.replacing_sparse(engine) as out:
        out.save_source(source)
        if known_poses is not None:
            stats, more = _run_known(ws, graph, cfg, Path(known_poses), out, infos)
        elif cfg.engine is SfmEngine.NATIVE:
            stats = _run_native(ws, graph, cfg, out, infos)
        else:
            stats = _run_colmap_mapper(ws, cfg, out, cfg.engine)
    # the stage owns WS/sparse: other engines' models of an earlier database are gone
    for other in ws.sparse_engines():
        if other != engine and ws.sparse_source(other) != source:
            ws.remove_sparse(other)
            log.info("sfm: removed %s (made from an earlier database)", ws.sparse_dir(other).parent)
    features = ws.record("features")
    total = int(features.counts.get("images", 0)) if features is not None else 0
    counts = {"models": len(stats), "images": total, **stats[0]}
    details = SfmRecord(engine=engine, models=stats, **more)
    return Outcome(counts, [ws.sparse_dir(engine, k) for k in range(len(stats))], details)


STAGE = Stage(
    "sfm",
    "sfm",
    action,
    requires=(
        Needs("features", "feature database", "mvs features IMAGES {ws}"),
        Needs("match", "verified matches", "mvs match {ws}"),
    ),
    prepare=prepare,
    files="the known poses given",
    details=SfmRecord,
    key_counts=(
        ("registered_images", "registered"),
        ("images", "images"),
        ("points3D", "points"),
        ("mean_track_length", "track"),
        ("mean_reprojection_error_px", "reproj px"),
    ),
    takes=("known_poses",),
    summary="Orientation: camera poses, intrinsics and sparse points.",
    help="Orientation by incremental structure from motion into WS/sparse/<engine>/<k>/.",
)


def run(
    ws: Workspace, cfg: SfmConfig, force: bool = False, known_poses: Path | None = None
) -> StageResult:
    """Orient the images of ``ws`` with ``cfg.engine``; or, with ``known_poses``, triangulate
    points for the given cameras. Returns the counts of the largest model (the config hash holds
    the engine, so each engine's run is its own)."""
    return run_stage(
        STAGE,
        ws,
        cfg,
        force,
        RunInputs(known_poses=None if known_poses is None else Path(known_poses)),
    )
