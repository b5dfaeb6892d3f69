"""The numbers of the report, gathered from a workspace: what ``report.json`` holds and what the
page plots. Reads the workspace only.

Per stage: its state (``mvs info``'s), time, peak memory, counts and the settings that differ
from the default preset; per image: registered or not, and why not where it is known; the
cameras before bundle adjustment (the priors `mvs features` wrote) and after; the sparse
model's points, errors and track lengths; the verified matches per pair; the depth maps' valid
fractions.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mvs_cli.config import PipelineConfig, load_config, settings_of, to_plain
from mvs_cli.errors import UserInputError
from mvs_cli.pipeline.summary import key_counts
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)

MAX_PLOT_POINTS = 60_000
"""Sparse points drawn in the 3D view at most (a random subset beyond; the numbers use all)."""


@dataclass
class SparseData:
    """The largest model's arrays for the plots (model units, world frame)."""

    xyz: np.ndarray  # (N, 3) float, a subset of at most MAX_PLOT_POINTS
    rgb: np.ndarray  # (N, 3) uint8
    errors_px: np.ndarray  # every point's mean reprojection error
    track_lengths: np.ndarray  # every point's
    # per registered image: name, K (3x3), cam_from_world (3x4), width, height
    views: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class ReportData:
    """``numbers`` is report.json; the rest feeds the page's plots."""

    numbers: dict[str, Any]
    sparse: SparseData | None
    match_names: list[str]
    match_matrix: np.ndarray | None  # (n, n) verified inliers, symmetric, 0 = no pair


def _hist(values: np.ndarray, bins: np.ndarray) -> dict[str, list[float]]:
    counts, edges = np.histogram(values, bins=bins)
    return {"edges": [float(e) for e in edges], "counts": [int(c) for c in counts]}


def _settings_changed(section: str, recorded: dict[str, Any], preset: Any) -> list[dict]:
    defaults = to_plain(preset)
    out = []
    for s in settings_of(type(preset)):
        if s.key in recorded and recorded[s.key] != defaults.get(s.key):
            out.append(
                {"key": f"{section}.{s.key}", "value": recorded[s.key], "preset": defaults[s.key]}
            )
    return out


def _stages(ws: Workspace, cfg: PipelineConfig) -> list[dict[str, Any]]:
    from mvs_cli.pipeline.runner import STAGES, pipeline_status

    preset = load_config(ws.preset() or "default")
    statuses = {st.stage: st for st in pipeline_status(ws, cfg)}
    out = []
    for stage in STAGES:
        rec = ws.record(stage.name)
        st = statuses.get(stage.name)
        if rec is None and st is None:
            continue
        entry: dict[str, Any] = {
            "stage": stage.name,
            "state": st.state if st is not None else "done",
            "reasons": list(st.reasons) if st is not None else [],
        }
        if rec is not None:
            entry.update(
                finished_at=rec.finished_at,
                wall_time_s=round(rec.wall_time_s, 3),
                peak_memory_mb=rec.peak_memory_mb,
                counts=rec.counts,
                key_counts=key_counts(stage.name, rec.counts),
                settings_changed=_settings_changed(
                    stage.section, rec.config, getattr(preset, stage.section)
                ),
            )
        out.append(entry)
    return out


def _camera_entry(model: str, width: int, height: int, params: list[float]) -> dict[str, Any]:
    import pycolmap

    cam = pycolmap.Camera(model=model, width=width, height=height, params=params)
    names = [n.strip() for n in cam.params_info.split(",")]
    return {
        "model": model,
        "width_px": width,
        "height_px": height,
        "params": {n: float(v) for n, v in zip(names, params, strict=True)},
    }


def _load_models(ws: Workspace) -> list[Any]:
    """The models sfm wrote, largest first (empty when it has not run)."""
    import pycolmap

    rec = ws.details("sfm")
    if rec is None:
        return []
    models = []
    for k in range(len(rec.models)):
        folder = ws.sparse_dir(rec.engine, k)
        if (folder / "images.bin").is_file() or (folder / "images.txt").is_file():
            models.append(pycolmap.Reconstruction(str(folder)))
    return models


def _correspondences(ws: Workspace, model: Any, names: set[str]) -> dict[str, int]:
    """For each image of ``names`` (not registered), how many distinct 3D points of ``model``
    its verified matches reach: the 2D-3D correspondences its registration had."""
    import pycolmap

    from mvs_cli.io.database import open_database

    if not names or not ws.database_path.is_file():
        return {}
    by_name = {im.name: im for im in model.images.values()}
    counts: dict[str, set[int]] = {n: set() for n in names}
    with open_database(ws.database_path) as db:
        db_names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
    for pid, g in zip(pair_ids, geoms, strict=True):
        i, j = pycolmap.pair_id_to_image_pair(pid)
        a, b = db_names.get(i), db_names.get(j)
        m = np.asarray(g.inlier_matches).reshape(-1, 2)
        for lost, found, col in ((a, b, 1), (b, a, 0)):
            if lost in counts and found in by_name and len(m):
                image = by_name[found]
                ids = [image.points2D[int(k)].point3D_id for k in m[:, col]]
                counts[lost].update(p for p in ids if p != pycolmap.INVALID_POINT3D_ID)
    return {n: len(s) for n, s in counts.items()}


def _images(ws: Workspace, cfg: PipelineConfig, models: list[Any]) -> list[dict[str, Any]]:
    feats = ws.details("features")
    if feats is None:
        return []
    match = ws.details("match")
    unpaired = set(match.unmatched_images) if match is not None else set()
    model_of: dict[str, int] = {}
    for k, m in enumerate(models):
        for image_id in m.reg_image_ids():
            model_of.setdefault(m.images[image_id].name, k)
    lost = {n for n in feats.keypoints_per_image if n not in model_of and n not in unpaired}
    corr = _correspondences(ws, models[0], lost) if models and ws.details("sfm") else {}
    need = cfg.sfm.abs_pose_min_num_inliers
    out = []
    for name in sorted(feats.keypoints_per_image):
        w, h, orientation = feats.image_geometry.get(name, [0, 0, 1])
        k = model_of.get(name)
        if k == 0:
            reason = None
        elif k is not None:
            size = models[k].num_reg_images()
            reason = f"left in a smaller model (model {k}, {size} images)"
        elif match is None:
            reason = "not matched yet"
        elif name in unpaired:
            reason = "no verified pair"
        elif not models:
            reason = "not oriented yet"
        elif corr.get(name, 0) < need:
            reason = (
                f"too few 2D-3D correspondences ({corr.get(name, 0)} < {need}, "
                "sfm.abs_pose_min_num_inliers)"
            )
        else:
            reason = (
                f"its pose did not verify ({corr.get(name, 0)} 2D-3D correspondences, "
                "too few inliers)"
            )
        out.append(
            {
                "name": name,
                "registered": k == 0,
                "model": k,
                "reason": reason,
                "keypoints": feats.keypoints_per_image[name],
                "width_px": w,
                "height_px": h,
            }
        )
    for path, why in _skipped(feats):
        if why.startswith("unsupported format"):
            continue  # not an image (notes, ground truth): listed apart, see _other_files
        out.append(
            {
                "name": path,
                "registered": False,
                "model": None,
                "reason": f"not read: {why}",
                "keypoints": 0,
                "width_px": 0,
                "height_px": 0,
            }
        )
    return out


def _skipped(feats: Any) -> list[tuple[str, str]]:
    """(path in the image folder, reason) of the files `mvs features` skipped."""
    out = []
    for message in feats.skipped_files:  # "skipping PATH: reason"
        path, _, why = message.removeprefix("skipping ").partition(": ")
        try:
            path = Path(path).relative_to(feats.image_dir).as_posix()
        except ValueError:
            path = Path(path).name
        out.append((path, why))
    return out


def _other_files(ws: Workspace) -> list[str]:
    """Files of the image folder that are not images (an unsupported format), by path."""
    feats = ws.details("features")
    if feats is None:
        return []
    return [p for p, why in _skipped(feats) if why.startswith("unsupported format")]


def _cameras(ws: Workspace, models: list[Any]) -> list[dict[str, Any]]:
    feats = ws.details("features")
    if feats is None:
        return []
    after = dict(models[0].cameras.items()) if models else {}
    out = []
    for c in feats.cameras:
        entry: dict[str, Any] = {
            "camera_id": c.camera_id,
            "focal_source": c.focal_source,
            "params_fixed": c.params_fixed,
            "num_images": c.num_images,
            "before": _camera_entry(c.model, c.width_px, c.height_px, list(c.params)),
            "after": None,
        }
        cam = after.get(c.camera_id)
        if cam is not None:
            entry["after"] = _camera_entry(
                cam.model.name, cam.width, cam.height, [float(v) for v in cam.params]
            )
        out.append(entry)
    return out


def _sparse(model: Any, seed: int = 0) -> SparseData:
    model.update_point_3d_errors()
    pts = list(model.points3D.values())
    xyz = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3)
    errors = np.array([p.error for p in pts], dtype=np.float64)
    tracks = np.array([p.track.length() for p in pts], dtype=np.int64)
    if len(xyz) > MAX_PLOT_POINTS:
        keep = np.random.default_rng(seed).choice(len(xyz), MAX_PLOT_POINTS, replace=False)
        xyz, rgb = xyz[keep], rgb[keep]
    views = []
    for image_id in sorted(model.reg_image_ids(), key=lambda i: model.images[i].name):
        im = model.images[image_id]
        cam = model.cameras[im.camera_id]
        views.append(
            {
                "name": im.name,
                "K": cam.calibration_matrix(),
                "cam_from_world": im.cam_from_world().matrix(),
                "width_px": cam.width,
                "height_px": cam.height,
            }
        )
    return SparseData(xyz, rgb, errors, tracks, views)


def _matches(ws: Workspace, names: list[str]) -> np.ndarray | None:
    from mvs_cli.io.database import verified_pairs

    if not names or ws.details("match") is None:
        return None
    index = {n: i for i, n in enumerate(names)}
    matrix = np.zeros((len(names), len(names)), dtype=np.int64)
    for (a, b), n in verified_pairs(ws.database_path, min_inliers=1).items():
        if a in index and b in index:
            matrix[index[a], index[b]] = matrix[index[b], index[a]] = n
    return matrix


def _depth(ws: Workspace) -> list[dict[str, Any]]:
    rec = ws.record("depth")
    if rec is None:
        return []
    details = rec.details
    out = []
    for name in sorted(ws.depth_maps()):
        try:
            dm = ws.load_depth_map(name, maps=())
        except UserInputError as e:
            log.warning("report: skipping the depth map of %s: %s", name, e)
            continue
        valid = float(np.count_nonzero(dm.depth > 0)) / max(dm.depth.size, 1)
        out.append(
            {
                "name": name,
                "valid_fraction": round(valid, 4),
                "width_px": dm.size_px[0],
                "height_px": dm.size_px[1],
                "depth_range": details.depth_ranges.get(name),
            }
        )
    for name, why in sorted(details.skipped_views.items()):
        out.append({"name": name, "valid_fraction": 0.0, "skipped": why})
    return out


def _render_scores(ws: Workspace) -> dict[str, Any] | None:
    """The last `mvs render-eval`'s scores, with whether the mesh it rendered is still the
    one it scored (``current``)."""
    scores = ws.render_scores()
    if scores is None:
        return None
    from mvs_cli.eval.render import file_sha256

    mesh = Path(scores.get("mesh", ""))
    scores["current"] = mesh.is_file() and file_sha256(mesh) == scores.get("mesh_sha256")
    return scores


def collect(ws: Workspace) -> ReportData:
    """Everything the report shows that is a number or a name (see the module docstring)."""
    from mvs_cli import __version__

    cfg = load_config(None, workspace_config=ws.config_path)
    models = _load_models(ws)
    images = _images(ws, cfg, models)
    sparse = _sparse(models[0]) if models else None
    numbers: dict[str, Any] = {
        "format": 1,
        "mvs_version": __version__,
        "workspace": str(ws.root.resolve()),
        "preset": ws.preset() or "default",
        "stages": _stages(ws, cfg),
        "images": images,
        "other_files": _other_files(ws),
        "cameras": _cameras(ws, models),
        "depth": _depth(ws),
        "render": _render_scores(ws),
    }
    done = [s for s in numbers["stages"] if "wall_time_s" in s]
    numbers["totals"] = {
        "wall_time_s": round(sum(s["wall_time_s"] for s in done), 2),
        "peak_memory_mb": max((s["peak_memory_mb"] for s in done), default=0.0),
        "images": len(images),
        "registered_images": sum(1 for im in images if im["registered"]),
    }
    if sparse is not None:
        err, tl = sparse.errors_px, sparse.track_lengths
        numbers["sparse"] = {
            "models": len(models),
            "registered_images": len(sparse.views),
            "points": int(len(err)),
            "mean_track_length": round(float(tl.mean()), 3) if len(tl) else 0.0,
            "mean_reprojection_error_px": round(float(err.mean()), 4) if len(err) else 0.0,
            "reprojection_error_hist": _hist(
                err, np.linspace(0, max(4.0, float(np.ceil(err.max()))) if len(err) else 4.0, 41)
            ),
            "track_length_hist": _hist(
                tl, np.arange(1.5, max(int(tl.max()) if len(tl) else 2, 2) + 1.5)
            ),
        }
    names = [im["name"] for im in images if im["keypoints"] > 0]
    matrix = _matches(ws, names)
    if matrix is not None:
        numbers["matches"] = {
            "images": names,
            "pairs": [
                [int(i), int(j), int(matrix[i, j])]
                for i, j in zip(*np.nonzero(np.triu(matrix)), strict=True)
            ],
        }
    return ReportData(numbers, sparse, names, matrix)


def as_plain(obj: Any) -> Any:
    """numpy values and dataclasses as JSON-able data."""
    if dataclasses.is_dataclass(obj):
        return as_plain(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(k): as_plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [as_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj
