"""Which source views serve each reference view, its depth range and its sparse seeds.

As COLMAP and OpenMVS choose them: a source view must share sparse points with the reference,
seen under a useful triangulation angle (a few degrees up to about 60) and at a similar scale
(depth ratio, focal lengths considered). Each shared point adds ``min(angle / best, 1) ** 1.5``
to the source's score (narrow angles give poor depth, so they count less); the ``num_sources``
best sources are used. The filter checks each pixel against more views: the
``num_check_views`` best by the same score (the sources first), since a point near the image
border or behind an occluder from one side is often seen by none or one of the few sources.

A view with no such source (an aerial strip, a short stereo rig, a distant facade: every angle
under ``min_tri_angle_deg``) is not skipped: its sources are then chosen among the views whose
shared points still move by ``min_parallax_px`` or more between the two images (an angle of
``min_parallax_px / focal`` radians; below that no depth can be told apart), by the same score,
and its plan says so (``narrow``); its depth range reaches out to where that parallax is lost
(:func:`_measurable_far_bound`). Only a view that no other view sees with any measurable
parallax is skipped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np
import pycolmap

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ViewSettings:
    """How source views are chosen; :class:`mvs_cli.config.DepthConfig` documents each."""

    num_sources: int = 8
    min_source_points: int = 10
    min_tri_angle_deg: float = 2.0
    max_tri_angle_deg: float = 60.0
    best_tri_angle_deg: float = 10.0
    max_scale_ratio: float = 2.0
    min_parallax_px: float = 1.0
    num_check_views: int = 16
    depth_margin: float = 0.25
    seed_from_points: bool = True


@dataclass(frozen=True)
class ViewCamera:
    """A view of the undistorted model: PINHOLE intrinsics and pose."""

    name: str
    K: np.ndarray  # 3x3, COLMAP convention (pixel centres at +0.5)
    cam_from_world: np.ndarray  # 3x4
    width_px: int
    height_px: int

    @property
    def center(self) -> np.ndarray:
        R, t = self.cam_from_world[:, :3], self.cam_from_world[:, 3]
        return -R.T @ t


@dataclass(frozen=True)
class ViewPlan:
    """Everything the depth of one reference view needs, besides the images themselves."""

    ref: ViewCamera
    sources: tuple[ViewCamera, ...]
    source_scores: tuple[float, ...]
    depth_range: tuple[float, float]
    seeds_cam: np.ndarray = field(repr=False)  # (N, 3) sparse points in the reference frame
    narrow: bool = False  # sources under min_tri_angle_deg (no better one): less precise
    check_views: tuple[str, ...] = ()  # raw maps the filter checks it against (sources first)


@dataclass(frozen=True)
class SkippedView:
    name: str
    reason: str


def view_cameras(rec: pycolmap.Reconstruction) -> dict[int, ViewCamera]:
    """Registered images of a PINHOLE model, by image id."""
    out = {}
    for image_id in rec.reg_image_ids():
        im = rec.images[image_id]
        cam = rec.cameras[im.camera_id]
        if cam.model.name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise ValueError(f"{im.name}: camera model {cam.model.name} is not undistorted")
        out[image_id] = ViewCamera(
            im.name,
            cam.calibration_matrix(),
            im.cam_from_world().matrix(),
            cam.width,
            cam.height,
        )
    return out


def _observed_points(rec: pycolmap.Reconstruction) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """Per image, the row indices (into the returned xyz array) of the points it sees."""
    ids = np.array(sorted(rec.point3D_ids()), dtype=np.int64)
    xyz = np.array([rec.points3D[int(i)].xyz for i in ids]).reshape(-1, 3)
    row = {int(pid): k for k, pid in enumerate(ids)}
    seen = {}
    for image_id in rec.reg_image_ids():
        im = rec.images[image_id]
        rows = {row[p.point3D_id] for p in im.points2D if p.has_point3D()}
        seen[image_id] = np.array(sorted(rows), dtype=np.int64)
    return seen, xyz


def _depths(view: ViewCamera, xyz: np.ndarray) -> np.ndarray:
    return xyz @ view.cam_from_world[2, :3] + view.cam_from_world[2, 3]


def depth_range_of(
    view: ViewCamera, xyz_seen: np.ndarray, xyz_all: np.ndarray, margin: float
) -> tuple[float, float] | None:
    """(min, max) depth from the sparse points the view sees (1st-99th percentiles, widened
    by ``margin``); from every model point that projects into the view when it sees fewer
    than 10; None when there are none in front of it."""
    z = _depths(view, xyz_seen)
    z = z[z > 0]
    if len(z) < 10:
        z_all = _depths(view, xyz_all)
        front = z_all > 1e-9
        uvw = (xyz_all[front] @ view.cam_from_world[:, :3].T + view.cam_from_world[:, 3]) @ (
            view.K.T
        )
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        inside = (u >= 0) & (u < view.width_px) & (v >= 0) & (v < view.height_px)
        z = np.concatenate([z, z_all[front][inside]])
    if len(z) == 0:
        return None
    return widened_range(z, margin)


def widened_range(z: np.ndarray, margin: float) -> tuple[float, float]:
    """(min, max) of positive depths ``z``: their 1st-99th percentiles (all of them below 20),
    widened by ``margin``."""
    lo, hi = np.percentile(z, [1, 99]) if len(z) >= 20 else (z.min(), z.max())
    lo, hi = float(lo) * (1 - margin), float(hi) * (1 + margin)
    lo = max(lo, 1e-6 * hi)
    if hi <= lo:
        hi = lo * 1.5
    return lo, hi


def source_scores(
    ref: ViewCamera,
    other: ViewCamera,
    xyz_shared: np.ndarray,
    cfg: ViewSettings,
    min_angle_deg: float | None = None,
) -> float:
    """Score of ``other`` as a source of ``ref`` from the points both see (0 = unusable);
    ``min_angle_deg`` replaces ``cfg.min_tri_angle_deg`` (the narrow-baseline fallback)."""
    low = cfg.min_tri_angle_deg if min_angle_deg is None else min_angle_deg
    if len(xyz_shared) < cfg.min_source_points:
        return 0.0
    a = xyz_shared - ref.center
    b = xyz_shared - other.center
    cos = np.sum(a * b, 1) / np.maximum(
        np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12
    )
    angle_deg = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    usable = (angle_deg >= low) & (angle_deg <= cfg.max_tri_angle_deg)
    if usable.sum() < cfg.min_source_points:
        return 0.0
    z_ref = _depths(ref, xyz_shared[usable])
    z_other = _depths(other, xyz_shared[usable])
    ok = (z_ref > 0) & (z_other > 0)
    if ok.sum() < cfg.min_source_points:
        return 0.0
    # Ratio of pixel footprints: the source sees the surface this much coarser.
    scale = np.median(z_other[ok] / z_ref[ok]) * (ref.K[0, 0] / other.K[0, 0])
    if not (1 / cfg.max_scale_ratio <= scale <= cfg.max_scale_ratio):
        return 0.0
    w = np.minimum(angle_deg[usable][ok] / cfg.best_tri_angle_deg, 1.0) ** 1.5
    return float(w.sum())


def plan_views(
    rec: pycolmap.Reconstruction, cfg: ViewSettings, names: list[str] | None = None
) -> tuple[list[ViewPlan], list[SkippedView]]:
    """A plan for every registered image (or those in ``names``), sorted by name, and the
    views that cannot get a depth map, with the reason."""
    cams = view_cameras(rec)
    seen, xyz = _observed_points(rec)
    sets = {i: set(rows.tolist()) for i, rows in seen.items()}
    plans, skipped = [], []
    wanted = None if names is None else set(names)
    for image_id in sorted(cams, key=lambda i: cams[i].name):
        ref = cams[image_id]
        if wanted is not None and ref.name not in wanted:
            continue
        candidates = []
        for other_id, other in cams.items():
            if other_id == image_id:
                continue
            shared = sets[image_id] & sets[other_id]
            if len(shared) >= cfg.min_source_points:
                candidates.append((other, xyz[np.fromiter(shared, dtype=np.int64)]))
        scored = _best_sources(ref, candidates, cfg, None)
        narrow = False
        if not scored:  # narrow baselines: angles that still give measurable parallax
            floor_deg = float(np.degrees(cfg.min_parallax_px / ref.K[0, 0]))
            scored = _best_sources(ref, candidates, cfg, min(floor_deg, cfg.min_tri_angle_deg))
            narrow = bool(scored)
        if not scored:
            skipped.append(
                SkippedView(
                    ref.name,
                    f"no source view shares {cfg.min_source_points} or more sparse points "
                    f"that move {cfg.min_parallax_px:g} px or more between the two",
                )
            )
            continue
        rng = depth_range_of(ref, xyz[seen[image_id]], xyz, cfg.depth_margin)
        if rng is None:
            skipped.append(SkippedView(ref.name, "no sparse point lies in front of it"))
            continue
        check = _check_views(ref, candidates, cfg, [o.name for _, _, o in scored])
        if narrow:
            rng = _measurable_far_bound(ref, [o for _, _, o in scored], rng, cfg)
        R, t = ref.cam_from_world[:, :3], ref.cam_from_world[:, 3]
        seeds = xyz[seen[image_id]] @ R.T + t if cfg.seed_from_points else np.zeros((0, 3))
        plans.append(
            ViewPlan(
                ref,
                tuple(o for _, _, o in scored),
                tuple(round(s, 3) for s, _, _ in scored),
                rng,
                seeds.astype(np.float64),
                narrow,
                check,
            )
        )
    return plans, skipped


_MAX_FAR_EXTENSION = 10.0  # a narrow view's far bound: at most this times the sparse points'


def _measurable_far_bound(
    ref: ViewCamera, sources: list[ViewCamera], rng: tuple[float, float], cfg: ViewSettings
) -> tuple[float, float]:
    """A narrow-baseline view's depth range, its far end moved out to the depth where its
    widest source's parallax falls to ``min_parallax_px`` (f * baseline / parallax): SfM keeps
    no point under its own least triangulation angle, so on narrow baselines the sparse points
    stop well short of the far surfaces and their range would clip them. PatchMatch samples
    inverse depth, so the longer range costs little."""
    baseline = max(float(np.linalg.norm(s.center - ref.center)) for s in sources)
    far = ref.K[0, 0] * baseline / cfg.min_parallax_px
    lo, hi = rng
    return lo, max(hi, min(far, _MAX_FAR_EXTENSION * hi))


def _best_sources(
    ref: ViewCamera,
    candidates: list[tuple[ViewCamera, np.ndarray]],
    cfg: ViewSettings,
    min_angle_deg: float | None,
) -> list[tuple[float, str, ViewCamera]]:
    """The ``num_sources`` best (score, name, view) among ``candidates`` (view, shared points)."""
    scored = []
    for other, xyz_shared in candidates:
        s = source_scores(ref, other, xyz_shared, cfg, min_angle_deg)
        if s > 0:
            scored.append((s, other.name, other))
    scored.sort(key=lambda t: (-t[0], t[1]))
    return scored[: cfg.num_sources]


def _check_views(
    ref: ViewCamera,
    candidates: list[tuple[ViewCamera, np.ndarray]],
    cfg: ViewSettings,
    sources: list[str],
) -> tuple[str, ...]:
    """The views the filter checks ``ref``'s depths against: its sources, then the views of
    the best scores with no upper bound on the angle (a view across the object checks depth
    as well as a neighbour, better even), up to ``num_check_views``."""
    wide = replace(cfg, max_tri_angle_deg=180.0, num_sources=len(candidates))
    names = list(sources)
    for _, name, _ in _best_sources(ref, candidates, wide, None):
        if len(names) >= cfg.num_check_views:
            break
        if name not in names:
            names.append(name)
    return tuple(names)
