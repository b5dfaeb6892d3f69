"""``mvs depth WS``: a depth, normal and confidence map for every undistorted view.

Two passes, each over the views in a process pool (``num_workers``; the numba kernels of a
worker use the remaining cores):

1. PatchMatch (:mod:`mvs_cli.dense.patchmatch`) per view with its source views
   (:mod:`mvs_cli.dense.views`) into ``WS/depth_raw/<name>.npz``;
2. filtering (:mod:`mvs_cli.dense.filtering`) against the raw maps of the sources into
   ``WS/depth/<name>.npz`` (``depth``, ``normal``, ``confidence``, ``K``, ``cam_from_world``,
   ``size``), a preview ``WS/depth/<name>.png`` and COLMAP's layout in ``WS/dense/stereo/``.

Each file records a fingerprint of its inputs and settings: a rerun recomputes only the views
whose fingerprint changed, and views finished before an interruption are kept.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import logging
import multiprocessing
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mvs_cli.config import DepthConfig, config_hash, to_plain
from mvs_cli.dense.patchmatch import PatchMatchParams, patchmatch, relative_poses
from mvs_cli.dense.views import ViewCamera, ViewPlan, plan_views
from mvs_cli.errors import MissingInputError, UserInputError
from mvs_cli.stages.common import StageResult, hash_items, progress_enabled
from mvs_cli.workspace import StageRecord, Workspace, atomic_path

log = logging.getLogger(__name__)

STAGE = "depth"
FORMAT_VERSION = 1


class NoDepthViewsError(UserInputError):
    """No view of the model can get a depth map."""


def patchmatch_params(cfg: DepthConfig) -> PatchMatchParams:
    fields = {f.name for f in dataclasses.fields(PatchMatchParams)}
    return PatchMatchParams(**{k: v for k, v in to_plain(cfg).items() if k in fields})


def _filter_settings(cfg: DepthConfig):
    from mvs_cli.dense.filtering import FilterSettings

    return FilterSettings(
        cfg.max_cost,
        cfg.min_consistent_views,
        cfg.geom_max_error_px,
        cfg.geom_max_rel_depth,
        cfg.min_region_px,
        cfg.region_max_rel_step,
        cfg.fill_holes,
    )


# ---- tasks (picklable; run in worker processes) ---------------------------------------------
@dataclass(frozen=True)
class RawTask:
    plan: ViewPlan
    image_dir: Path
    out: Path
    params: PatchMatchParams
    fingerprint: str


@dataclass(frozen=True)
class FilterTask:
    ref: ViewCamera
    raw: Path
    source_raws: tuple[Path, ...]
    settings: Any
    out: Path
    preview: Path
    colmap_depth: Path
    colmap_normal: Path
    fingerprint: str


def _load_gray(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise MissingInputError(f"cannot read undistorted image {path}: rerun `mvs undistort`")
    return img.astype(np.float32) / 255.0


def _stored_fingerprint(path: Path) -> str | None:
    try:
        with np.load(path) as f:
            return str(f["fingerprint"])
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None  # missing or damaged: computed again


def _save_npz(path: Path, compress: bool = True, **arrays: Any) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        (np.savez_compressed if compress else np.savez)(f, **arrays)


def compute_raw(task: RawTask) -> tuple[str, float]:
    """PatchMatch of one view into its raw file; returns (name, seconds)."""
    t0 = time.perf_counter()
    plan = task.plan
    ref = _load_gray(task.image_dir / plan.ref.name)
    srcs = [_load_gray(task.image_dir / s.name) for s in plan.sources]
    poses = relative_poses(plan.ref.cam_from_world, [s.cam_from_world for s in plan.sources])
    result = patchmatch(
        ref,
        plan.ref.K,
        srcs,
        [s.K for s in plan.sources],
        poses,
        plan.depth_range,
        task.params,
        seeds_cam=plan.seeds_cam,
    )
    _save_npz(  # uncompressed: written once, read by every view it is a source of
        task.out,
        compress=False,
        depth=result.depth,
        normal=result.normal,
        cost=result.cost,
        K=plan.ref.K,
        cam_from_world=plan.ref.cam_from_world,
        depth_range=np.array(plan.depth_range),
        sources=np.array([s.name for s in plan.sources]),
        fingerprint=np.array(task.fingerprint),
    )
    return plan.ref.name, time.perf_counter() - t0


def preview_image(depth: np.ndarray) -> np.ndarray:
    """RGB preview: inverse depth colour-mapped (near = warm), black where there is none."""
    import cv2

    valid = depth > 0
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not valid.any():
        return out
    inv = np.where(valid, 1.0 / np.where(valid, depth, 1), 0)
    lo, hi = np.percentile(inv[valid], [2, 98])
    scaled = np.clip((inv - lo) / max(hi - lo, 1e-12), 0, 1)
    colours = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[valid] = colours[valid][:, ::-1]
    return out


def compute_filtered(task: FilterTask) -> tuple[str, float]:
    """Filter one raw map against its sources' raw maps; returns (name, valid fraction)."""
    from PIL import Image

    from mvs_cli.dense.colmap_io import write_colmap_array
    from mvs_cli.dense.filtering import DepthView, filter_depth

    settings = task.settings
    with np.load(task.raw) as f:
        depth, normal, cost = f["depth"], f["normal"], f["cost"]
    sources = []
    for path in task.source_raws:
        with np.load(path) as f:
            d = np.where(f["cost"] <= settings.max_cost, f["depth"], 0)
            sources.append(DepthView(d, f["K"], f["cam_from_world"]))
    ref = DepthView(depth, task.ref.K, task.ref.cam_from_world)
    filtered, confidence = filter_depth(ref, cost, sources, settings)
    normal = np.where((filtered > 0)[..., None], normal, 0).astype(np.float32)
    _save_npz(
        task.out,
        depth=filtered,
        normal=normal,
        confidence=confidence,
        K=task.ref.K,
        cam_from_world=task.ref.cam_from_world,
        size=np.array([task.ref.width_px, task.ref.height_px]),
        fingerprint=np.array(task.fingerprint),
        format_version=np.array(FORMAT_VERSION),
        name=np.array(task.ref.name),
    )
    with atomic_path(task.preview) as tmp:
        Image.fromarray(preview_image(filtered)).save(tmp, format="PNG")
    write_colmap_array(task.colmap_depth, filtered)
    write_colmap_array(task.colmap_normal, normal)
    return task.ref.name, float((filtered > 0).mean())


def _init_worker(threads: int) -> None:
    import numba

    from mvs_cli.dense.patchmatch import use_threading_layer

    use_threading_layer()
    numba.set_num_threads(max(1, threads))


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
    results = []
    bar = tqdm(total=len(tasks), desc=desc, unit="view", disable=progress_enabled())
    try:
        if workers <= 1 or len(tasks) <= 1:
            _init_worker(threads * max(workers, 1))
            for t in tasks:
                results.append(fn(t))
                bar.update()
            return results
        ctx = multiprocessing.get_context("spawn")
        with cf.ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_init_worker, initargs=(threads,)
        ) as pool:
            futures = [pool.submit(fn, t) for t in tasks]
            try:
                for fut in cf.as_completed(futures):
                    results.append(fut.result())
                    bar.update()
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise
    finally:
        bar.close()
    return results


def _cores() -> int:
    n = os.cpu_count() or 1
    with_affinity = getattr(os, "sched_getaffinity", None)
    if with_affinity is not None:
        n = len(with_affinity(0))
    return n


def _image_digest(path: Path, cache: dict[Path, str]) -> str:
    """Hash of an undistorted image's bytes (its content, not its file time: copies of a
    workspace and reruns of `mvs undistort` that write the same pixels keep their maps)."""
    if path not in cache:
        try:
            cache[path] = hashlib.sha1(path.read_bytes()).hexdigest()
        except FileNotFoundError:
            raise MissingInputError(
                f"undistorted image {path} is missing: rerun `mvs undistort`"
            ) from None
    return cache[path]


def _raw_fingerprint(
    plan: ViewPlan, image_dir: Path, params: PatchMatchParams, digests: dict[Path, str]
) -> str:
    def cam(v: ViewCamera):
        return (
            v.name,
            v.K.round(9).tolist(),
            v.cam_from_world.round(12).tolist(),
            _image_digest(image_dir / v.name, digests),
        )

    seeds = plan.seeds_cam
    return hash_items(
        [
            FORMAT_VERSION,
            dataclasses.asdict(params),
            cam(plan.ref),
            [cam(s) for s in plan.sources],
            np.round(plan.depth_range, 9).tolist(),
            (len(seeds), float(np.round(seeds.sum(), 6)) if len(seeds) else 0.0),
        ]
    )


def _write_colmap_configs(ws: Workspace, plans: list[ViewPlan]) -> None:
    """fusion.cfg (the views to fuse) and patch-match.cfg (their sources), as COLMAP's."""
    ws.stereo_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(ws.stereo_dir / "fusion.cfg") as tmp:
        tmp.write_text("".join(f"{p.ref.name}\n" for p in plans))
    with atomic_path(ws.stereo_dir / "patch-match.cfg") as tmp:
        tmp.write_text(
            "".join(f"{p.ref.name}\n{', '.join(s.name for s in p.sources)}\n" for p in plans)
        )


def run(
    ws: Workspace, cfg: DepthConfig, force: bool = False, names: list[str] | None = None
) -> StageResult:
    """Depth maps for the views of ``WS/dense`` (all, or those in ``names``)."""
    import pycolmap

    t0 = time.perf_counter()
    if ws.stage_record("undistort") is None or not ws.dense_sparse_dir.is_dir():
        raise MissingInputError(
            f"no undistorted images in {ws.root}: run `mvs undistort {ws.root}` before `mvs depth`"
        )
    ws.ensure_writable()
    h_in = hash_items([ws.fingerprint("undistort") or "", sorted(names or [])])
    h_cfg = config_hash(cfg)
    if not force and ws.is_up_to_date(STAGE, h_in, h_cfg):
        rec = ws.stage_record(STAGE) or {}
        return StageResult(STAGE, True, 0.0, rec.get("counts", {}), (ws.depth_dir,))

    rec = pycolmap.Reconstruction(str(ws.dense_sparse_dir))
    known = {rec.images[i].name for i in rec.reg_image_ids()}
    if names:
        unknown = sorted(set(names) - known)
        if unknown:
            raise UserInputError(f"--image: {unknown[0]} is not a registered view of the model")
    all_plans, skipped = plan_views(rec, cfg)
    plans = all_plans
    if names:
        wanted = set(names)
        plans = [p for p in all_plans if p.ref.name in wanted]
        skipped = [s for s in skipped if s.name in wanted]
    for s in skipped:
        log.warning("depth: %s skipped: %s", s.name, s.reason)
    if not plans:
        reason = skipped[0].reason if skipped else "the model has no registered image"
        raise NoDepthViewsError(
            f"no view of {ws.dense_sparse_dir} can get a depth map ({reason}); "
            "check the orientation (`mvs sfm`) and the overlap of the photos"
        )
    image_dir = ws.dense_images_dir
    params = patchmatch_params(cfg)
    cores = _cores()
    workers = cores if cfg.num_workers <= 0 else cfg.num_workers

    # Pass 1: PatchMatch, for the views whose raw result is missing or stale. Every view's
    # fingerprint is known, so that a view computed alone (`--image`) is still checked against
    # the sources whose raw results from earlier runs are up to date.
    digests: dict[Path, str] = {}
    raw_fp = {p.ref.name: _raw_fingerprint(p, image_dir, params, digests) for p in all_plans}
    raw_tasks = []
    for plan in plans:
        fp = raw_fp[plan.ref.name]
        path = ws.depth_raw_path(plan.ref.name)
        if force or _stored_fingerprint(path) != fp:
            raw_tasks.append(RawTask(plan, image_dir, path, params, fp))
    times: dict[str, float] = {}
    pass1_s = 0.0
    if raw_tasks:
        _warm_up()
        t1 = time.perf_counter()
        n = max(1, min(workers, len(raw_tasks)))
        times = dict(_run_pool(compute_raw, raw_tasks, n, max(1, cores // n), "depth"))
        pass1_s = time.perf_counter() - t1

    # Pass 2: filtering against the sources' raw maps.
    settings = _filter_settings(cfg)
    # Raw maps to check against: this run's, and others' still up to date (each read once).
    planned = {p.ref.name for p in plans}
    others = {s.name for p in plans for s in p.sources if s.name not in planned}
    current = planned | {
        n for n in others if n in raw_fp and _stored_fingerprint(ws.depth_raw_path(n)) == raw_fp[n]
    }
    filter_tasks = []
    for plan in plans:
        name = plan.ref.name
        srcs = [s.name for s in plan.sources if s.name in current]
        if len(srcs) < min(cfg.min_consistent_views, len(plan.sources)):
            log.warning(
                "depth: %s: only %d of its %d sources have depth maps to check it against "
                "(compute them too, or run without --image)",
                name,
                len(srcs),
                len(plan.sources),
            )
        fp = hash_items([raw_fp[name], [raw_fp[s] for s in srcs], dataclasses.asdict(settings)])
        if not force and _stored_fingerprint(ws.depth_path(name)) == fp:
            continue
        filter_tasks.append(
            FilterTask(
                plan.ref,
                ws.depth_raw_path(name),
                tuple(ws.depth_raw_path(s) for s in srcs),
                settings,
                ws.depth_path(name),
                ws.depth_preview_path(name),
                ws.colmap_depth_path(name),
                ws.colmap_normal_path(name),
                fp,
            )
        )
    n = max(1, min(workers, len(filter_tasks)))
    _run_pool(compute_filtered, filter_tasks, n, max(1, cores // n), "filter")

    # Views of earlier runs that are not views any more must not be fused.
    if names is None:
        for name, path in ws.depth_maps().items():
            if name not in planned:
                for stale in (
                    path,
                    ws.depth_preview_path(name),
                    ws.colmap_depth_path(name),
                    ws.colmap_normal_path(name),
                ):
                    stale.unlink(missing_ok=True)
    existing = ws.depth_maps()
    _write_colmap_configs(ws, [p for p in all_plans if p.ref.name in existing])

    valid = []
    for plan in plans:
        with np.load(ws.depth_path(plan.ref.name)) as f:
            valid.append(float((f["depth"] > 0).mean()))
    pixels = [p.ref.width_px * p.ref.height_px for p in plans]
    computed = [p for p in plans if p.ref.name in times]
    counts: dict[str, Any] = {
        "views": len(plans),
        "skipped": len(skipped),
        "computed": len(computed),
        "mean_valid_fraction": round(float(np.mean(valid)), 4),
    }
    if computed:  # throughput of pass 1 on all cores, not one worker's time
        mpix = sum(p.ref.width_px * p.ref.height_px / 1e6 for p in computed)
        counts["s_per_view"] = round(pass1_s / len(computed), 2)
        counts["s_per_view_mpix"] = round(pass1_s / mpix, 2)
    wall = time.perf_counter() - t0
    extra = {
        "skipped_views": {s.name: s.reason for s in skipped},
        "sources": {p.ref.name: [s.name for s in p.sources] for p in plans},
        "depth_ranges": {p.ref.name: [round(x, 6) for x in p.depth_range] for p in plans},
        "max_pixels": int(max(pixels)),
    }
    ws.record_stage(
        StageRecord(
            STAGE,
            to_plain(cfg),
            h_cfg,
            h_in,
            [str(ws.depth_dir.relative_to(ws.root))],
            wall,
            counts,
            extra,
        )
    )
    ws.invalidate("fuse", "mesh")
    return StageResult(
        STAGE,
        False,
        wall,
        counts,
        (ws.depth_dir,),
        tuple(f"{s.name}: {s.reason}" for s in skipped),
    )
