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
and its plan says so (``narrow``). Only a view that no other view sees with any measurable
parallax is skipped.

**Depth ranges come from the geometry, not from the sparse points.** The range a view's
PatchMatch searches is where its frustum overlaps its sources' (:func:`frustum_depth_range`):
the depths along its rays that some source sees inside its image, nearer than where that
source's parallax falls under ``min_parallax_px`` and farther than where the two rays meet at
``max_tri_angle_deg``. The sparse points only say where the random start should look first
(``ViewPlan.init_range``: their 1st-99th percentiles, widened), so a surface the sparse points
miss (the ground in front of the cameras, a far background) is still inside the search.

**Nothing needs sparse points.** A view that shares too few points with every other view (a
stereo pair whose triangulation angles are all small, a textureless scene) is planned from the
cameras alone: its candidate sources are scored on virtual points, samples along its rays at
the depths each candidate sees (:func:`_virtual_points`), by the same score.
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
    init_range: tuple[float, float] | None = None  # where the random start looks (sparse)
    from_cameras: bool = False  # sources chosen from the cameras alone (too few sparse points)

    @property
    def start_range(self) -> tuple[float, float]:
        """The depths PatchMatch's random start draws from first: the sparse points' range
        within the search range, or the whole search range without one."""
        return self.depth_range if self.init_range is None else self.init_range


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


def _ray_samples(view: ViewCamera, grid: tuple[int, int] = (9, 7)) -> np.ndarray:
    """(P, 3) unit rays (camera frame) through a grid of pixels spanning the whole image, its
    borders included (COLMAP's pixel convention)."""
    u = np.linspace(0.5, view.width_px - 0.5, grid[0])
    v = np.linspace(0.5, view.height_px - 0.5, grid[1])
    uu, vv = np.meshgrid(u, v)
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=1)
    rays = pix @ np.linalg.inv(view.K).T
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _visible_intervals(
    ref: ViewCamera,
    src: ViewCamera,
    rays: np.ndarray,
    max_angle_deg: float,
    min_parallax_px: float,
) -> tuple[np.ndarray, np.ndarray]:
    """For each unit ray of ``ref`` (camera frame), the (near, far) distances along it at which
    ``src`` sees the point inside its image and in front of it, with a triangulation angle of
    at most ``max_angle_deg`` (near) and a parallax of at least ``min_parallax_px`` (far: the
    angle between the point and the ray's vanishing point, seen from ``src``, is the
    triangulation angle, so the parallax is about ``f_src * angle``). Empty where near >= far.

    The projection of ``dist * ray`` is ``(a + w b) / (a_z + w b_z)`` with ``w = 1 / dist``,
    ``a = K_s R ray`` and ``b = K_s t``: each image border is a linear bound on ``w``. The
    angle at a point ``dist`` along the ray from a source centre ``C`` satisfies ``tan(angle)
    = |ray x C| / (dist - ray . C)``, so each angle bound is a bound on ``dist``.
    """
    R_rel = src.cam_from_world[:, :3] @ ref.cam_from_world[:, :3].T
    t_rel = src.cam_from_world[:, 3] - R_rel @ ref.cam_from_world[:, 3]
    a = rays @ (src.K @ R_rel).T  # (P, 3)
    b = src.K @ t_rel  # (3,)
    w_lo = np.zeros(len(rays))
    w_hi = np.full(len(rays), np.inf)
    # alpha + w * beta >= 0 for: in front (z), left, right, top, bottom borders
    alphas = [a[:, 2], a[:, 0], src.width_px * a[:, 2] - a[:, 0], a[:, 1]]
    betas = [b[2], b[0], src.width_px * b[2] - b[0], b[1]]
    alphas.append(src.height_px * a[:, 2] - a[:, 1])
    betas.append(src.height_px * b[2] - b[1])
    empty = np.zeros(len(rays), dtype=bool)
    for alpha, beta in zip(alphas, betas, strict=True):
        if beta > 0:
            w_lo = np.maximum(w_lo, -alpha / beta)
        elif beta < 0:
            w_hi = np.minimum(w_hi, -alpha / beta)
        else:
            empty |= alpha < 0
    with np.errstate(divide="ignore"):
        vis_near = 1.0 / w_hi
        vis_far = np.where(w_lo > 0, 1.0 / np.where(w_lo > 0, w_lo, 1.0), np.inf)
    C = -R_rel.T @ t_rel  # the source's centre in the reference frame
    along = rays @ C
    across = np.linalg.norm(np.cross(rays, C), axis=1)
    tan_max = np.tan(np.radians(min(max_angle_deg, 89.0)))
    tan_min = np.tan(min_parallax_px / float(src.K[0, 0]))
    near = np.maximum(along + across / tan_max, vis_near)
    far = np.minimum(along + across / tan_min, vis_far)
    near = np.maximum(near, 0.0)
    far = np.where(empty | (across <= 1e-12 * np.linalg.norm(C)), 0.0, far)
    return near, far


def frustum_depth_range(
    ref: ViewCamera, sources: list[ViewCamera], cfg: ViewSettings
) -> tuple[float, float] | None:
    """(min, max) depth (z in ``ref``'s frame) where ``ref``'s frustum overlaps at least one of
    ``sources``' with a measurable parallax (:func:`_visible_intervals`, over rays through the
    whole image); None when no source sees any of it."""
    rays = _ray_samples(ref)
    lo, hi = np.inf, 0.0
    for src in sources:
        near, far = _visible_intervals(ref, src, rays, cfg.max_tri_angle_deg, cfg.min_parallax_px)
        ok = far > near
        if ok.any():
            lo = min(lo, float(np.min(near[ok] * rays[ok, 2])))
            hi = max(hi, float(np.max(far[ok] * rays[ok, 2])))
    if not hi > lo or not np.isfinite(hi):
        return None
    return max(lo, 1e-6 * hi), hi


def _virtual_points(
    ref: ViewCamera, other: ViewCamera, cfg: ViewSettings, per_ray: int = 5
) -> np.ndarray:
    """(N, 3) world points along ``ref``'s rays that ``other`` sees (:func:`_visible_intervals`,
    angles from the parallax floor to ``max_tri_angle_deg``), ``per_ray`` on each ray evenly in
    inverse depth: what the two views would share if the scene filled their common frustum;
    the stand-in for shared sparse points when there are none."""
    rays = _ray_samples(ref)
    near, far = _visible_intervals(ref, other, rays, cfg.max_tri_angle_deg, cfg.min_parallax_px)
    ok = far > near
    if not ok.any():
        return np.zeros((0, 3))
    f = (np.arange(per_ray) + 0.5) / per_ray
    inv_far, inv_near = 1 / far[ok, None], 1 / np.maximum(near[ok, None], 1e-12)
    inv = inv_far + f[None, :] * (inv_near - inv_far)
    pts_cam = (rays[ok, None, :] / inv[..., None]).reshape(-1, 3)
    R, t = ref.cam_from_world[:, :3], ref.cam_from_world[:, 3]
    return (pts_cam - t) @ R


def _choose_sources(
    ref: ViewCamera, candidates: list[tuple[ViewCamera, np.ndarray]], cfg: ViewSettings
) -> tuple[list[tuple[float, str, ViewCamera]], bool]:
    """The best sources among ``candidates`` (view, shared points), and whether they are
    narrow (under ``min_tri_angle_deg``: the angles that still give measurable parallax)."""
    scored = _best_sources(ref, candidates, cfg, None)
    if scored:
        return scored, False
    floor_deg = float(np.degrees(cfg.min_parallax_px / ref.K[0, 0]))
    scored = _best_sources(ref, candidates, cfg, min(floor_deg, cfg.min_tri_angle_deg))
    return scored, bool(scored)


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
        scored, narrow = _choose_sources(ref, candidates, cfg)
        from_cameras = no_shared = not candidates
        if no_shared:  # no view shares enough sparse points: the cameras alone
            candidates = [
                (other, _virtual_points(ref, other, cfg))
                for other_id, other in sorted(cams.items())
                if other_id != image_id
            ]
            scored, narrow = _choose_sources(ref, candidates, cfg)
            from_cameras = bool(scored)
        if not scored:
            why = (
                f"no other view sees its frustum with {cfg.min_parallax_px:g} px of parallax "
                "or more"
                if no_shared
                else f"no source view shares {cfg.min_source_points} or more sparse points "
                f"that move {cfg.min_parallax_px:g} px or more between the two"
            )
            skipped.append(SkippedView(ref.name, why))
            continue
        sources = [o for _, _, o in scored]
        rng = frustum_depth_range(ref, sources, cfg)
        if rng is None:
            skipped.append(SkippedView(ref.name, "no source sees any part of its frustum"))
            continue
        sparse = depth_range_of(ref, xyz[seen[image_id]], xyz, cfg.depth_margin)
        init = None
        if sparse is not None and not from_cameras:
            lo, hi = max(sparse[0], rng[0]), min(sparse[1], rng[1])
            init = (lo, hi) if hi > lo else None
        check = _check_views(ref, candidates, cfg, [o.name for o in sources])
        R, t = ref.cam_from_world[:, :3], ref.cam_from_world[:, 3]
        seeds = xyz[seen[image_id]] @ R.T + t if cfg.seed_from_points else np.zeros((0, 3))
        seeds = seeds[(seeds[:, 2] >= rng[0]) & (seeds[:, 2] <= rng[1])]
        plans.append(
            ViewPlan(
                ref,
                tuple(sources),
                tuple(round(s, 3) for s, _, _ in scored),
                rng,
                seeds.astype(np.float64),
                narrow,
                check,
                init,
                from_cameras,
            )
        )
    return plans, skipped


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
