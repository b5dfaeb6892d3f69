"""Points of a model from its poses and cameras: triangulation, track completion, filtering.

:class:`Triangulator` triangulates tracks by the midpoint of their rays (dropping rays that
reproject badly and triangulating again), adds observations of existing points that
reproject within ``max_reproj_error_px`` (track completion), and filters observations by
reprojection error and depth and points by their number of observations and triangulation
angle. It caches the pose arrays of the model's current poses and the camera-frame rays of
the observations (per camera parameters), which every step reuses.
"""

from __future__ import annotations

import time

import numpy as np

from mvs_cli.config import SfmConfig
from mvs_cli.sfm.geometry import max_pair_angle, triangulate_midpoint
from mvs_cli.sfm.model import Model, Observations, add_time, segments


class Triangulator:
    """Triangulation, completion and filtering of a model's points.

    Args:
        obs: the tracks' observations.
        num_tracks: the number of tracks.
        cfg: the ``sfm`` configuration.
        timings: seconds per step, added to (keys ``triangulate``, ``complete``, ``filter``).
    """

    def __init__(
        self, obs: Observations, num_tracks: int, cfg: SfmConfig, timings: dict[str, float]
    ):
        self.obs = obs
        self.num_tracks = num_tracks
        self.cfg = cfg
        self.timings = timings
        # (model, key of its poses, (R, t, centres), the pose arrays); see pose_arrays
        self._pose_cache: tuple | None = None
        # camera-frame rays per observation, valid while the camera's parameters are the key
        self._ray_key: dict[int, tuple[float, ...]] = {}
        self._rays_cam = np.zeros((len(obs.order), 3))
        self._rays_valid = np.zeros(len(obs.order), dtype=bool)

    # ------------------------------------------------------------------ geometry
    def pose_arrays(self, model: Model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(R, t, centres) indexed by image id: (max_id + 1, 3, 3), (max_id + 1, 3) and
        (max_id + 1, 3); identity for unregistered images."""
        # every pose update stores a new array, so their ids tell whether the cache is current
        key = tuple((i, id(p)) for i, p in model.poses.items())
        cached = self._pose_cache
        if cached is not None and cached[0] is model and cached[1] == key:
            return cached[2]
        R = np.broadcast_to(np.eye(3), (self.obs.num_ids, 3, 3)).copy()
        t = np.zeros((self.obs.num_ids, 3))
        for i, pose in model.poses.items():
            R[i], t[i] = pose[:, :3], pose[:, 3]
        centres = -np.einsum("nji,nj->ni", R, t)  # c = -R^T t
        # the pose arrays stay referenced, so that their ids are not reused
        self._pose_cache = (model, key, (R, t, centres), list(model.poses.values()))
        return R, t, centres

    def centres(self, model: Model, idx: np.ndarray) -> np.ndarray:
        """Camera centres of observations ``idx``."""
        return self.pose_arrays(model)[2][self.obs.image[idx]]

    def cam_rays(self, model: Model, idx: np.ndarray) -> np.ndarray:
        """Unit rays in the camera frame of observations ``idx`` (computed when first asked
        for, cached while their camera's parameters stay the same)."""
        obs, rays, valid = self.obs, self._rays_cam, self._rays_valid
        cams = obs.camera[idx]
        for cid in np.unique(cams).tolist():
            key = tuple(model.cameras[cid].params)
            if self._ray_key.get(cid) != key:
                valid[obs.camera == cid] = False
                self._ray_key[cid] = key
        todo = idx[~valid[idx]]
        for cid in np.unique(obs.camera[todo]).tolist():
            sel = todo[obs.camera[todo] == cid]
            xy = np.ascontiguousarray(obs.xy[sel])
            rays[sel] = model.cameras[cid].cam_ray_from_img(xy)
            valid[sel] = True
        return rays[idx]

    def rays(self, model: Model, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World rays (origins, unit directions) of observations ``idx``."""
        R, _, centres = self.pose_arrays(model)
        img = self.obs.image[idx]
        dirs = np.einsum("mji,mj->mi", R[img], self.cam_rays(model, idx))  # R^T d
        return centres[img], dirs

    def reproject(
        self, model: Model, idx: np.ndarray, X: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reprojection error (px) and depth of observations ``idx`` against points ``X``."""
        R, t, _ = self.pose_arrays(model)
        img = self.obs.image[idx]
        Xc = np.einsum("mij,mj->mi", R[img], X) + t[img]
        depth = Xc[:, 2]
        safe = np.where(depth[:, None] > 1e-12, Xc, np.array([0.0, 0.0, 1.0]))
        err = np.full(len(idx), np.inf)
        cams = self.obs.camera[idx]
        for cid in np.unique(cams):
            sel = cams == cid
            xy = model.cameras[int(cid)].img_from_cam(np.ascontiguousarray(safe[sel]), False)
            err[sel] = np.linalg.norm(np.asarray(xy) - self.obs.xy[idx[sel]], axis=1)
        err[~np.isfinite(err) | (depth <= 1e-12)] = np.inf
        return err, depth

    # ------------------------------------------------------------------ points
    def triangulate(self, model: Model, tracks: np.ndarray | None = None) -> int:
        """Triangulate untriangulated tracks (all, or those in ``tracks``) that have at least
        two observations in registered images. Returns the number of new points."""
        t0 = time.perf_counter()
        obs, cfg = self.obs, self.cfg
        cand = ~model.triangulated
        if tracks is not None:
            sel = np.zeros_like(cand)
            sel[tracks] = True
            cand &= sel
        mask = obs.registered(model) & cand[obs.track]
        counts = np.bincount(obs.track[mask], minlength=self.num_tracks)
        mask &= counts[obs.track] >= 2
        if not mask.any():
            add_time(self.timings, "triangulate", t0)
            return 0
        idx = np.flatnonzero(mask)
        # work on the candidate tracks only, numbered 0 .. T - 1
        tracks_used, local = segments(obs.track[idx])
        T = len(tracks_used)
        keep = np.ones(len(idx), dtype=bool)
        for _ in range(cfg.tri_num_passes):  # triangulate, drop outlying rays, triangulate again
            s = np.flatnonzero(keep)
            origins, dirs = self.rays(model, idx[s])
            X, ok = triangulate_midpoint(local[s], origins, dirs, T)
            err, depth = self.reproject(model, idx[s], np.nan_to_num(X[local[s]]))
            good = (err <= cfg.max_reproj_error_px) & (depth > 0) & ok[local[s]]
            if good.all():
                break
            keep[s[~good]] = False
        s = np.flatnonzero(keep)
        n_ok = np.bincount(local[s], minlength=T)
        origins = self.centres(model, idx[s])
        angle = max_pair_angle(local[s], origins, np.nan_to_num(X), T)
        new_local = (n_ok >= 2) & (angle >= np.deg2rad(cfg.tri_min_angle_deg))
        new_local &= np.isfinite(X).all(axis=1)
        tracks_new = tracks_used[new_local]
        model.X[tracks_new] = X[new_local]
        model.triangulated[tracks_new] = True
        if model.moved is not None:
            model.moved[tracks_new] = True
        good_obs = idx[s][new_local[local[s]]]
        model.inlier[obs.order[good_obs]] = True
        add_time(self.timings, "triangulate", t0)
        return len(tracks_new)

    def complete_tracks(self, model: Model, images: list[int] | None = None) -> int:
        """Add observations of existing points in registered images (optionally only in
        ``images``) that reproject within the threshold. Returns how many were added."""
        t0 = time.perf_counter()
        obs = self.obs
        mask = obs.registered(model) & model.triangulated[obs.track]
        mask &= ~model.inlier[obs.order]
        if images is not None:
            mask &= np.isin(obs.image, images)
        idx = np.flatnonzero(mask)
        if len(idx) == 0:
            add_time(self.timings, "complete", t0)
            return 0
        err, depth = self.reproject(model, idx, model.X[obs.track[idx]])
        good = idx[(err <= self.cfg.max_reproj_error_px) & (depth > 0)]
        model.inlier[obs.order[good]] = True
        add_time(self.timings, "complete", t0)
        return len(good)

    def filter(self, model: Model, tracks: np.ndarray | None = None) -> tuple[int, int]:
        """Drop observations above the reprojection threshold or behind their camera, then
        points with fewer than two observations or too small a triangulation angle; only
        among ``tracks`` (a mask over tracks) when given.
        Returns (observations dropped, points dropped)."""
        t0 = time.perf_counter()
        obs, cfg, n = self.obs, self.cfg, self.num_tracks
        considered = model.triangulated if tracks is None else model.triangulated & tracks
        mask = obs.registered(model) & considered[obs.track]
        mask &= model.inlier[obs.order]
        idx = np.flatnonzero(mask)
        err, depth = self.reproject(model, idx, model.X[obs.track[idx]])
        bad = idx[(err > cfg.max_reproj_error_px) | (depth <= 0)]
        model.inlier[obs.order[bad]] = False
        keep = idx[(err <= cfg.max_reproj_error_px) & (depth > 0)]
        tracks_used, local = segments(obs.track[keep])
        n_ok = np.zeros(n, dtype=np.int64)
        n_ok[tracks_used] = np.bincount(local, minlength=len(tracks_used))
        origins = self.centres(model, keep)
        angle = np.zeros(n)
        angle[tracks_used] = max_pair_angle(local, origins, model.X[tracks_used], len(tracks_used))
        drop = considered & ((n_ok < 2) | (angle < np.deg2rad(cfg.tri_min_angle_deg)))
        model.triangulated &= ~drop
        model.inlier[obs.order[drop[obs.track]]] = False
        add_time(self.timings, "filter", t0)
        return len(bad), int(drop.sum())

    def filter_image(self, model: Model, image_id: int) -> int:
        """Drop the observations in ``image_id`` above the reprojection threshold or behind the
        camera (the points keep their other observations, two at least). Returns how many."""
        obs = self.obs
        mask = (obs.image == image_id) & model.triangulated[obs.track]
        idx = np.flatnonzero(mask & model.inlier[obs.order])
        err, depth = self.reproject(model, idx, model.X[obs.track[idx]])
        bad = idx[(err > self.cfg.max_reproj_error_px) | (depth <= 0)]
        model.inlier[obs.order[bad]] = False
        return len(bad)
