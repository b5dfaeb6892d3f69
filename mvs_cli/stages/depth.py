"""``mvs depth WS``: a depth, normal and confidence map for every undistorted view.

Two passes, each over the views in a process pool (``num_workers``; the numba kernels of a
worker use the remaining cores):

1. PatchMatch (:mod:`mvs_cli.dense.patchmatch`) per view with its source views
   (:mod:`mvs_cli.dense.views`) into ``WS/depth_raw/<name>.npz``;
2. filtering (:mod:`mvs_cli.dense.filtering`) against the raw maps of the sources into the
   view's depth map (:mod:`mvs_cli.io.depthmap`: depth, normal, confidence and camera), a preview
   and COLMAP's layout of it, all through the workspace.

Each file records a fingerprint of its inputs and settings: a rerun recomputes only the views
whose fingerprint changed, and views finished before an interruption are kept.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from mvs_cli.config import DepthConfig, pick
from mvs_cli.dense.filtering import FilterSettings
from mvs_cli.dense.patchmatch import PatchMatchParams, patchmatch, relative_poses
from mvs_cli.dense.views import ViewCamera, ViewPlan, ViewSettings, plan_views
from mvs_cli.errors import NoDepthViewsError, UserInputError
from mvs_cli.io.depthmap import DepthMap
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
from mvs_cli.records import DepthRecord, StageRecord
from mvs_cli.stages.common import progress_options
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)

FORMAT_VERSION = 2  # of the fingerprints: a change recomputes every view


def patchmatch_params(cfg: DepthConfig) -> PatchMatchParams:
    return pick(PatchMatchParams, cfg)


def filter_settings(cfg: DepthConfig) -> FilterSettings:
    return pick(
        FilterSettings, cfg, max_error_px="geom_max_error_px", max_rel_depth="geom_max_rel_depth"
    )


def view_settings(cfg: DepthConfig) -> ViewSettings:
    return pick(ViewSettings, cfg)


# ---- tasks (picklable; run in worker processes) ---------------------------------------------
@dataclass(frozen=True)
class RawTask:
    ws: Workspace
    plan: ViewPlan
    params: PatchMatchParams
    fingerprint: str


@dataclass(frozen=True)
class FilterTask:
    ws: Workspace
    plan: ViewPlan  # the view, and its sources for the costs of the planes filled from others
    sources: tuple[str, ...]  # the views it is checked against
    settings: FilterSettings
    fingerprint: str
    params: PatchMatchParams


def _images_and_poses(ws: Workspace, plan: ViewPlan):
    """The grey undistorted images of a plan's view and sources, and the sources' poses
    relative to the view: what the PatchMatch kernels take."""
    ref = ws.load_undistorted_gray(plan.ref.name)
    srcs = [ws.load_undistorted_gray(s.name) for s in plan.sources]
    poses = relative_poses(plan.ref.cam_from_world, [s.cam_from_world for s in plan.sources])
    return ref, srcs, poses


def compute_raw(task: RawTask) -> tuple[str, float, tuple[str, ...], tuple[float, float]]:
    """PatchMatch of one view into its raw map; returns (name, seconds, the bounds widened
    where depths piled up against them, the range searched in the end)."""
    t0 = time.perf_counter()
    plan, ws = task.plan, task.ws
    ref, srcs, poses = _images_and_poses(ws, plan)
    result = patchmatch(
        ref,
        plan.ref.K,
        srcs,
        [s.K for s in plan.sources],
        poses,
        plan.depth_range,
        task.params,
        seeds_cam=plan.seeds_cam,
        init_range=plan.init_range,
    )
    ws.save_depth_map(
        DepthMap(
            plan.ref.name,
            result.depth,
            plan.ref.K,
            plan.ref.cam_from_world,
            normal=result.normal,
            cost=result.cost,
            depth_range=result.depth_range,
            sources=tuple(s.name for s in plan.sources),
            fingerprint=task.fingerprint,
        ),
        raw=True,
    )
    return plan.ref.name, time.perf_counter() - t0, result.widened, result.depth_range


def preview_image(depth: np.ndarray) -> np.ndarray:
    """RGB preview: inverse depth colour-mapped (near = warm), black where there is none."""
    from mvs_cli.io.depthmap import false_colour

    valid = depth > 0
    return false_colour(np.where(valid, 1.0 / np.where(valid, depth, 1), 0), valid)


def compute_filtered(task: FilterTask) -> tuple[str, float]:
    """Filter one raw map against its sources' raw maps; returns (name, valid fraction)."""
    from mvs_cli.dense.filtering import filter_depth

    settings, ws, view = task.settings, task.ws, task.plan.ref
    raw = ws.load_depth_map(view.name, raw=True)
    sources = []
    for name in task.sources:
        src = ws.load_depth_map(name, raw=True, maps=("cost", "normal"))
        d = np.where(src.cost <= settings.max_cost, src.depth, 0)
        sources.append(dataclasses.replace(src, depth=d))
    ref = DepthMap(raw.name, raw.depth, view.K, view.cam_from_world, normal=raw.normal)
    filtered, confidence, normal = filter_depth(
        ref, raw.cost, sources, settings, _cost_function(task)
    )
    if settings.fill_holes:
        filtered = _median_of_filled(ws, view.name, filtered, confidence > 0, task.params)
    ws.save_depth_map(
        DepthMap(
            view.name,
            filtered,
            view.K,
            view.cam_from_world,
            normal=normal,
            confidence=confidence,
            fingerprint=task.fingerprint,
        )
    )
    ws.save_depth_preview(view.name, preview_image(filtered))
    ws.save_colmap_depth(view.name, filtered, normal)
    return view.name, float((filtered > 0).mean())


def _median_of_filled(
    ws: Workspace, name: str, depth: np.ndarray, measured: np.ndarray, params: PatchMatchParams
) -> np.ndarray:
    """The pixels filled along rows (``fill_holes``: two views) given the colour-weighted
    median of their window's inverse depths, then every pixel that of its smaller window, as
    ``mvs stereo`` gives its disparities (:func:`mvs_cli.dense.filtering.two_view_median`; for
    a rectified pair the disparity is affine in the inverse depth, so the median is the
    same)."""
    from mvs_cli.dense.filtering import two_view_median

    rgb = ws.load_undistorted_rgb(name, depth.shape)
    if rgb is None:
        return depth
    with np.errstate(divide="ignore"):
        inv = np.where(depth > 0, 1.0 / depth, np.nan)
    inv = two_view_median(inv, measured, rgb, params.sigma_color, params.sigma_spatial_px)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(inv > 0, 1.0 / inv, 0).astype(np.float32)


def _cost_function(task: FilterTask):
    """The matching cost of given planes in the task's view, against its PatchMatch sources
    (the images are read when it is called)."""
    from mvs_cli.dense.patchmatch import plane_costs

    plan, ws = task.plan, task.ws

    def cost_at(rows, cols, depth, normal):
        ref, srcs, poses = _images_and_poses(ws, plan)
        return plane_costs(
            ref,
            plan.ref.K,
            srcs,
            [s.K for s in plan.sources],
            poses,
            task.params,
            (rows, cols),
            depth,
            normal,
        )

    return cost_at


def _init_worker(threads: int) -> None:
    import numba

    from mvs_cli.dense.patchmatch import use_threading_layer

    use_threading_layer()
    # a Dask worker elsewhere may have fewer cores than the client counted
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))


def _warm_up() -> None:
    """Compile (or load from numba's cache) the kernels once, before the workers start, so
    they load the cached machine code instead of each compiling it."""
    rng = np.random.default_rng(0)
    img = rng.random((24, 24)).astype(np.float32)
    K = np.array([[20.0, 0, 12], [0, 20.0, 12], [0, 0, 1]])
    pose = (np.eye(3), np.array([-0.1, 0, 0]))
    patchmatch(
        img,
        K,
        [img],
        [K],
        [pose],
        (1.0, 2.0),
        PatchMatchParams(num_levels=2, coarse_iterations=1, fine_iterations=1),
    )


def _run_pool(fn, tasks: list, workers: int, threads: int, desc: str) -> list:
    """``fn`` on every task through the command's executor (the local process pool, or Dask:
    :mod:`mvs_cli.executors`), ``workers`` at a time locally, with ``threads`` kernel threads
    each; the results in the order they finished."""
    from mvs_cli.executors import current

    results = []
    serial = workers <= 1 or len(tasks) <= 1
    bar = tqdm(total=len(tasks), desc=desc, unit="view", **progress_options())
    try:
        for res in current().map(
            fn,
            tasks,
            init=_init_worker,
            init_args=(threads * max(workers, 1) if serial else threads,),
            workers=1 if serial else workers,
            name=lambda t: t.plan.ref.name,
        ):
            results.append(res)
            bar.update()
    finally:
        bar.close()
    return results


def _raw_fingerprint(
    ws: Workspace, plan: ViewPlan, params: PatchMatchParams, digests: dict[str, str]
) -> str:
    def cam(v: ViewCamera):
        if v.name not in digests:
            digests[v.name] = ws.undistorted_image_digest(v.name)
        return (
            v.name,
            v.K.round(9).tolist(),
            v.cam_from_world.round(12).tolist(),
            digests[v.name],
        )

    seeds = plan.seeds_cam
    return hash_items(
        [
            FORMAT_VERSION,
            dataclasses.asdict(params),
            cam(plan.ref),
            [cam(s) for s in plan.sources],
            np.round(plan.depth_range, 9).tolist(),
            None if plan.init_range is None else np.round(plan.init_range, 9).tolist(),
            (len(seeds), float(np.round(seeds.sum(), 6)) if len(seeds) else 0.0),
        ]
    )


def action(ctx: Context) -> Outcome:
    """Depth maps for the views of ``WS/dense`` (all, or those in ``ctx.inputs.names``)."""
    ws, cfg, force = ctx.ws, ctx.cfg, ctx.force
    names = ctx.inputs.names
    rec = ws.load_dense_model(ctx.stage)
    known = {rec.images[i].name for i in rec.reg_image_ids()}
    if names:
        unknown = sorted(set(names) - known)
        if unknown:
            raise UserInputError(f"--image: {unknown[0]} is not a registered view of the model")
    all_plans, skipped = plan_views(rec, view_settings(cfg))
    plans = all_plans
    if names:
        wanted = set(names)
        plans = [p for p in all_plans if p.ref.name in wanted]
        skipped = [s for s in skipped if s.name in wanted]
    for s in skipped:
        log.warning("depth: %s skipped: %s", s.name, s.reason)
    for p in plans:
        if p.from_cameras:
            log.warning(
                "depth: %s shares too few sparse points with any view; its %d sources are "
                "chosen from the cameras alone (frustum overlap and baseline)",
                p.ref.name,
                len(p.sources),
            )
        if p.narrow:
            log.warning(
                "depth: %s: no source sees its points at %g deg or more (a narrow baseline); "
                "using the %d best at smaller angles: its depths are less precise",
                p.ref.name,
                cfg.min_tri_angle_deg,
                len(p.sources),
            )
    if not plans:
        reason = skipped[0].reason if skipped else "the model has no registered image"
        raise NoDepthViewsError(
            f"no view of {ws.dense_sparse_dir} can get a depth map ({reason}); "
            "check the orientation (`mvs sfm`) and the overlap of the photos"
        )
    params = patchmatch_params(cfg)
    from mvs_cli.procs import available_cores, cores

    all_cores, workers = available_cores(), cores(cfg.num_workers)

    # Pass 1: PatchMatch, for the views whose raw result is missing or stale. Every view's
    # fingerprint is known, so that a view computed alone (`--image`) is still checked against
    # the sources whose raw results from earlier runs are up to date.
    digests: dict[str, str] = {}
    raw_fp = {p.ref.name: _raw_fingerprint(ws, p, params, digests) for p in all_plans}
    raw_tasks = [
        RawTask(ws, plan, params, raw_fp[plan.ref.name])
        for plan in plans
        if force or ws.depth_fingerprint(plan.ref.name, raw=True) != raw_fp[plan.ref.name]
    ]
    times: dict[str, float] = {}
    widened_views: dict[str, list[float]] = {}
    pass1_s = 0.0
    if raw_tasks:
        _warm_up()
        t1 = time.perf_counter()
        n = max(1, min(workers, len(raw_tasks)))
        done = _run_pool(compute_raw, raw_tasks, n, max(1, all_cores // n), "depth")
        pass1_s = time.perf_counter() - t1
        times = {name: s for name, s, _, _ in done}
        for name, _, widened, rng in done:
            if widened:
                log.warning(
                    "depth: %s: depths piled up against the %s bound of its search; widened "
                    "to %.4g-%.4g and searched again",
                    name,
                    " and ".join(widened),
                    *rng,
                )
                widened_views[name] = [round(float(x), 6) for x in rng]

    # Pass 2: filtering against the sources' raw maps.
    settings = filter_settings(cfg)
    # Raw maps to check against: this run's, and others' still up to date (each read once).
    planned = {p.ref.name for p in plans}
    others = {s for p in plans for s in p.check_views if s not in planned}
    current = planned | {
        n for n in others if n in raw_fp and ws.depth_fingerprint(n, raw=True) == raw_fp[n]
    }
    filter_tasks = []
    relayout: list[str] = []
    for plan in plans:
        name = plan.ref.name
        srcs = [s for s in plan.check_views if s in current]
        if len(srcs) < min(cfg.min_consistent_views, len(plan.check_views)):
            log.warning(
                "depth: %s: only %d of the %d views to check it against have depth maps "
                "(compute them too, or run without --image)",
                name,
                len(srcs),
                len(plan.check_views),
            )
        fp = hash_items([raw_fp[name], [raw_fp[s] for s in srcs], dataclasses.asdict(settings)])
        if not force and ws.depth_fingerprint(name) == fp:
            if ws.depth_view_complete(name):
                continue
            if ws.depth_preview_path(name).is_file():
                relayout.append(name)  # only COLMAP's copy is gone (undistort rewrote WS/dense)
                continue
        filter_tasks.append(FilterTask(ws, plan, tuple(srcs), settings, fp, params))
    n = max(1, min(workers, len(filter_tasks)))
    _run_pool(compute_filtered, filter_tasks, n, max(1, all_cores // n), "filter")
    for name in relayout:  # the map is current: its file stays as it is
        dm = ws.load_depth_map(name, maps=("normal",))
        ws.save_colmap_depth(name, dm.depth, dm.normal)

    # Views of earlier runs that are not views any more must not be fused.
    if names is None:
        for name in ws.depth_maps():
            if name not in planned:
                ws.remove_depth_view(name)
        for name in ws.raw_depth_maps():  # and their raw maps (the stage owns WS/depth_raw)
            if name not in planned:
                ws.remove_raw_depth(name)
    existing = ws.depth_maps()
    ws.save_colmap_stereo_configs(
        {p.ref.name: [s.name for s in p.sources] for p in all_plans if p.ref.name in existing}
    )

    valid = [float((ws.load_depth_map(p.ref.name, maps=()).depth > 0).mean()) for p in plans]
    pixels = [p.ref.width_px * p.ref.height_px for p in plans]
    computed = [p for p in plans if p.ref.name in times]
    counts: dict[str, Any] = {
        "views": len(plans),
        "skipped": len(skipped),
        "computed": len(computed),
        "filtered": len(filter_tasks),
        "mean_valid_fraction": round(float(np.mean(valid)), 4),
    }
    if any(p.narrow for p in plans):
        counts["narrow_baseline_views"] = sum(p.narrow for p in plans)
    if any(p.from_cameras for p in plans):
        counts["views_planned_from_cameras"] = sum(p.from_cameras for p in plans)
    if widened_views:
        counts["views_with_widened_range"] = len(widened_views)
    if computed:  # throughput of pass 1 on all cores, not one worker's time
        mpix = sum(p.ref.width_px * p.ref.height_px / 1e6 for p in computed)
        counts["s_per_view"] = round(pass1_s / len(computed), 2)
        counts["s_per_view_mpix"] = round(pass1_s / mpix, 2)
    details = DepthRecord(
        skipped_views={s.name: s.reason for s in skipped},
        sources={p.ref.name: [s.name for s in p.sources] for p in plans},
        depth_ranges={
            p.ref.name: widened_views.get(p.ref.name, [round(x, 6) for x in p.depth_range])
            for p in plans
        },
        max_pixels=int(max(pixels)),
    )
    warnings = tuple(f"{s.name}: {s.reason}" for s in skipped)
    return Outcome(counts, [ws.depth_dir, ws.stereo_dir], details, warnings)


def prepare(ctx: Context) -> list[Any]:
    return [sorted(ctx.inputs.names or [])]


STAGE = Stage(
    "depth",
    "depth",
    action,
    requires=(Needs("undistort", "undistorted images", "mvs undistort {ws}"),),
    prepare=prepare,
    files="the views asked for",
    details=DepthRecord,
    key_counts=(("views", "views"), ("computed", "computed"), ("mean_valid_fraction", "valid")),
    takes=("names",),
    summary="Depth, normal and confidence maps by multi-view PatchMatch.",
    help="Per-view depth maps into WS/depth/<image>.npz (+ preview PNG, COLMAP layout); with "
    "--image, those views only, and their sources too.",
    per_view=True,
)


def record_given_maps(ws: Workspace, source: str) -> None:
    """Record depth maps that were written into ``WS/depth`` by other means (ground truth,
    synthetic views) as the depth stage's result, so that fusion takes them as current;
    ``source`` says where they came from (it is their input hash)."""
    outputs = [ws.relative(ws.depth_dir)]
    ws.save_record(
        StageRecord(
            stage=STAGE.name,
            config={},  # no settings made them
            config_hash="given",
            input_hash=hash_items([source]),
            outputs=outputs,
            wall_time_s=0.0,
            counts={"views": len(ws.depth_maps())},
            details=DepthRecord(skipped_views={}, sources={}, depth_ranges={}, max_pixels=0),
            output_signature=ws.output_signature(outputs),
        )
    )
    ws.forget_readers(STAGE.name)


def run(
    ws: Workspace, cfg: DepthConfig, force: bool = False, names: list[str] | None = None
) -> StageResult:
    """Depth maps for the views of ``WS/dense`` (all, or those in ``names``)."""
    return run_stage(
        STAGE, ws, cfg, force, RunInputs(names=None if names is None else tuple(names))
    )
