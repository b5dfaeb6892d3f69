"""Our incremental structure from motion (the ``native`` engine).

The decisions are ours; pycolmap supplies building blocks only (relative pose from the verified
two-view geometry, P3P/PnP RANSAC with refinement, Ceres bundle adjustment, camera models):

1. initial pair: many verified inliers, well spread over both images, a configuration that
   allows a pose (not planar or pure rotation), and a large median triangulation angle;
   thresholds relax step by step when no pair passes;
2. next-best view: the unregistered image seeing the most triangulated tracks, weighted by their
   spread (COLMAP's visibility pyramid); robust absolute pose, refined;
3. after each registration: track completion (observations of existing points in the new
   image), triangulation of the tracks it makes possible, local bundle adjustment of the image
   and its best-connected neighbours (the images sharing their points held constant), filtering;
4. global bundle adjustment (refining focal length and distortion per camera) whenever the
   model has grown by ``global_ba_ratio`` (and for the first five images), followed by
   retriangulation of tracks that failed before and filtering by reprojection error and
   triangulation angle; adjustments before the last use a plain loss on points seen three
   times or more and stop at a 1e-4 relative cost change, the last one a soft-L1 loss, then
   the points it left out (two-view) or whose observations changed with the cameras fixed;
5. when no image can be added, one global adjustment with retriangulation and another try;
   then a new model starts from the unused images (disconnected groups give several models).

Tracks come from :mod:`mvs_cli.sfm.data` (connected components of all verified matches). Each
model keeps one pycolmap.Reconstruction for the bundle adjuster, brought up to date before each
adjustment (only what changed), and written out at the end.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np
import pycolmap

from mvs_cli.config import SfmConfig
from mvs_cli.errors import UserInputError
from mvs_cli.sfm.data import MatchGraph, PairData
from mvs_cli.sfm.geometry import (
    from_rigid,
    grid_coverage,
    pyramid_score,
    to_rigid,
)
from mvs_cli.sfm.model import (
    Model,
    Observations,
    add_time,
    copy_camera,
    new_model,
)
from mvs_cli.sfm.triangulation import Triangulator

SMALL_BA_RESIDUALS = 50_000  # below this many residuals bundle adjustment runs on one thread

log = logging.getLogger(__name__)


class NoInitialPairError(UserInputError):
    """No image pair is good enough to start a model."""


class NativeMapper:
    """Incremental SfM over a :class:`MatchGraph`.

    Args:
        graph: images, keypoints, pairs and tracks from the database.
        cfg: the ``sfm`` configuration.
        fixed_intrinsics: camera ids whose intrinsics stay as given.
        progress: called with (registered images, total images) after each registration.
    """

    def __init__(
        self,
        graph: MatchGraph,
        cfg: SfmConfig,
        fixed_intrinsics: set[int] | frozenset[int] = frozenset(),
        progress: Callable[[int, int], None] | None = None,
    ):
        self.g = graph
        self.cfg = cfg
        self.fixed_intrinsics = set(fixed_intrinsics)
        self.progress = progress
        self.rng = np.random.default_rng(cfg.seed)
        self.obs = Observations(graph)
        self.timings: dict[str, float] = {}
        self.tri = Triangulator(self.obs, graph.num_tracks, cfg, self.timings)

    # ------------------------------------------------------------------ helpers
    def _refine_intrinsics(self, camera_id: int) -> bool:
        return camera_id not in self.fixed_intrinsics

    # ------------------------------------------------------------------ bundle adjustment
    def _sync(self, model: Model, min_track_length: int = 2) -> pycolmap.Reconstruction:
        """Bring the model's pycolmap.Reconstruction up to date: cameras, registered images and
        their poses, points (triangulated tracks with ``min_track_length`` or more inlier
        observations, two at least) with their observations. Only what changed since the last
        call is touched."""
        g = self.g
        if model.rec is None:
            model.rec = pycolmap.Reconstruction()
            model.rec_point = np.full(g.num_tracks, -1, dtype=np.int64)
            model.rec_inlier = np.zeros(len(g.track_of), dtype=bool)
            model.moved = np.zeros(g.num_tracks, dtype=bool)
        rec, pid = model.rec, model.rec_point
        for i in sorted(model.poses):
            cid = g.camera_of[i]
            if not rec.exists_camera(cid):
                rec.add_camera_with_trivial_rig(copy_camera(model.cameras[cid]))
            else:
                rec.camera(cid).params = model.cameras[cid].params
            if not rec.exists_image(i):
                im = pycolmap.Image(
                    name=g.names[i], keypoints=g.keypoints[i], camera_id=cid, image_id=i
                )
                rec.add_image_with_trivial_frame(im, to_rigid(model.poses[i]))
            else:
                rec.frame(rec.image(i).frame_id).rig_from_world = to_rigid(model.poses[i])

        obs_inl = model.inlier[self.obs.order]
        n_inl = np.bincount(self.obs.track[obs_inl], minlength=g.num_tracks)
        want = model.triangulated & (n_inl >= max(2, min_track_length))
        drop = (pid >= 0) & (~want | model.moved)
        for t in np.flatnonzero(drop).tolist():
            rec.delete_point3D(int(pid[t]))
        if drop.any():
            pid[drop] = -1
            model.rec_inlier[self.obs.order[drop[self.obs.track]]] = False
        model.moved[:] = False
        in_rec = model.rec_inlier[self.obs.order]

        # observations of kept points that came or went
        kept = pid >= 0
        sel = kept[self.obs.track]
        img, kp = self.obs.image, g.kp_of[self.obs.order]
        for k in np.flatnonzero(sel & obs_inl & ~in_rec).tolist():
            rec.add_observation(
                int(pid[self.obs.track[k]]), pycolmap.TrackElement(int(img[k]), int(kp[k]))
            )
        for k in np.flatnonzero(sel & ~obs_inl & in_rec).tolist():
            rec.delete_observation(int(img[k]), int(kp[k]))
        model.rec_inlier[self.obs.order[sel]] = obs_inl[sel]

        # new points
        idx = np.flatnonzero((want & ~kept)[self.obs.track] & obs_inl)
        if len(idx):
            tracks = self.obs.track[idx]
            img_l, kp_l = img[idx].tolist(), kp[idx].tolist()
            bounds = np.flatnonzero(np.diff(tracks)) + 1
            starts = np.r_[0, bounds].tolist()
            ends = np.r_[bounds, len(idx)].tolist()
            X = model.X
            for s, e in zip(starts, ends, strict=True):
                track = pycolmap.Track()
                for k in range(s, e):
                    track.add_element(img_l[k], kp_l[k])
                t = int(tracks[s])
                pid[t] = rec.add_point3D(X[t], track)
            model.rec_inlier[self.obs.order[idx]] = True
        return rec

    def reconstruction(self, model: Model) -> pycolmap.Reconstruction:
        """The model as a pycolmap.Reconstruction: the adjuster's own, brought up to date with
        every point (no copy; points without colour)."""
        return self._sync(model, 2)

    def bundle_adjust(
        self,
        model: Model,
        variable: set[int],
        constant: set[int],
        refine_intrinsics: bool,
        robust: bool = True,
        min_track_length: int = 2,
        final: bool = False,
        only: np.ndarray | None = None,
    ) -> np.ndarray:
        """Refine the poses of ``variable`` images, the points they observe (seen at least
        ``min_track_length`` times; when nothing is variable, the points of the ``constant``
        images, or only those of them in the track mask ``only``) and, optionally, free
        intrinsics. Observations in images that are not variable enter with their poses held
        fixed. Returns the mask of tracks whose points were refined."""
        t0 = time.perf_counter()
        rec = self._sync(model, min_track_length)
        pid = model.rec_point
        images = sorted(variable | constant)
        obs = model.rec_inlier[self.obs.order]
        n = np.bincount(self.obs.track[obs], minlength=self.g.num_tracks)
        use = (pid >= 0) & (n >= max(2, min_track_length))
        reg = np.zeros(int(self.g.image_ids.max()) + 1, dtype=bool)
        reg[sorted(variable) if variable else images] = True
        seen = np.zeros(self.g.num_tracks, dtype=bool)
        seen[self.obs.track[obs & reg[self.obs.image]]] = True
        use &= seen
        if only is not None and not variable:
            use &= only
        points = np.flatnonzero(use)
        if len(points) == 0:
            add_time(self.timings, "bundle_adjust", t0)
            return use

        config = pycolmap.BundleAdjustmentConfig()
        if variable:
            for i in sorted(variable):
                config.add_image(i)
            if constant:
                # the points' observations in the other images, with those poses fixed
                for p in pid[points].tolist():
                    config.add_variable_point(p)
            if len(constant) < 2:
                config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        else:
            # points only: no image in the problem, so every pose and camera stays fixed
            for p in pid[points].tolist():
                config.add_variable_point(p)
        cam_ids = sorted({self.g.camera_of[i] for i in images})
        refine = {cid: refine_intrinsics and self._refine_intrinsics(cid) for cid in cam_ids}
        for cid, r in refine.items():
            if not r:
                config.set_constant_cam_intrinsics(cid)
        opts = pycolmap.BundleAdjustmentOptions()
        opts.print_summary = False
        opts.min_track_length = max(2, min_track_length)
        opts.refine_focal_length = self.cfg.refine_focal_length
        opts.refine_principal_point = self.cfg.refine_principal_point
        opts.refine_extra_params = self.cfg.refine_extra_params
        opts.ceres.loss_function_type = (
            pycolmap.LossFunctionType.SOFT_L1 if robust else pycolmap.LossFunctionType.TRIVIAL
        )
        opts.ceres.loss_function_scale = self.cfg.ba_loss_scale_px
        opts.ceres.solver_options.max_num_iterations = (
            self.cfg.ba_max_iterations if final else self.cfg.ba_interim_max_iterations
        )
        tolerance = self.cfg.ba_function_tolerance
        if variable and not final:
            # the next registrations need good poses, not the last 0.01 %: about 1.5x fewer
            # solver iterations; the final adjustment runs to ba_function_tolerance
            tolerance = max(tolerance, self.cfg.ba_interim_function_tolerance)
        opts.ceres.solver_options.function_tolerance = tolerance
        # small problems solve faster on one thread (no thread start-up per iteration)
        small = 2 * int(n[points].sum()) < SMALL_BA_RESIDUALS
        opts.ceres.solver_options.num_threads = 1 if small else self.cfg.num_threads
        t_solve = time.perf_counter()
        summary = pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()
        add_time(self.timings, "ba_solve", t_solve)
        log.debug(
            "BA %d+%d images, %d points: %s",
            len(variable),
            len(constant),
            len(points),
            getattr(summary, "brief_report", lambda: "")(),
        )

        for i in variable:
            model.poses[i] = from_rigid(rec.image(i).cam_from_world())
        for cid, r in refine.items():
            if r:
                model.cameras[cid].params = list(rec.camera(cid).params)
        X = model.X
        for t, p in zip(points.tolist(), pid[points].tolist(), strict=True):
            X[t] = rec.point3D(p).xyz
        add_time(self.timings, "bundle_adjust", t0)
        return use

    def global_ba(self, model: Model, final: bool = False) -> None:
        """Adjust every image, points and free intrinsics; then filter, retriangulate and
        complete tracks (new points and observations pass the filter's tests as they come).

        Intermediate adjustments use a plain least-squares loss (outliers were filtered at
        ``max_reproj_error_px``; it converges in a few iterations) and the points seen three
        times or more. The final one uses the robust soft-L1 loss on the same points for the
        poses and intrinsics, then refines the other points (two-view ones) and those whose
        observations changed since, with the cameras held fixed.
        """
        images = set(model.poses)
        refined = self.bundle_adjust(
            model,
            images,
            set(),
            refine_intrinsics=model.num_images >= self.cfg.intrinsics_min_images,
            robust=final,
            final=final,
            min_track_length=self._interim_track_length(model),
        )
        inlier = model.inlier.copy()
        self.tri.filter(model)
        self.tri.triangulate(model)
        self.tri.complete_tracks(model)
        if final:
            # the points the adjustment left out (two-view ones) or whose observations have
            # changed since (new, completed, filtered)
            changed = np.zeros(self.g.num_tracks, dtype=bool)
            g = np.flatnonzero(model.inlier != inlier)
            changed[self.g.track_of[g]] = True
            self.bundle_adjust(
                model, set(), images, refine_intrinsics=False, final=True, only=~refined | changed
            )
            self.tri.filter(model)

    def local_ba(self, model: Model, image_id: int) -> None:
        """Adjust ``image_id`` and the images sharing most points with it; the other images
        that observe those points are held constant."""
        obs = self.obs.registered(model) & model.triangulated[self.obs.track]
        obs &= model.inlier[self.obs.order]
        mine = np.zeros(self.g.num_tracks, dtype=bool)
        mine[self.obs.track[obs & (self.obs.image == image_id)]] = True
        shared = obs & mine[self.obs.track] & (self.obs.image != image_id)
        ids, counts = np.unique(self.obs.image[shared], return_counts=True)
        order = np.argsort(-counts, kind="stable")
        local = {image_id} | {int(i) for i in ids[order[: self.cfg.local_ba_num_images]]}
        # images observing the local points but outside the local set stay fixed
        pts = np.zeros(self.g.num_tracks, dtype=bool)
        pts[self.obs.track[obs & np.isin(self.obs.image, sorted(local))]] = True
        others = {int(i) for i in np.unique(self.obs.image[obs & pts[self.obs.track]])}
        constant = others - local
        if len(local) == len(model.poses):
            constant = set()
        self.tri.filter_image(model, image_id)  # its PnP inliers above the threshold go first
        self.bundle_adjust(
            model,
            local,
            constant,
            refine_intrinsics=False,
            robust=False,
            min_track_length=self._interim_track_length(model),
        )
        self.tri.filter(model, pts)  # only the local points moved

    def _interim_track_length(self, model: Model) -> int:
        """Points that adjustments before the final one use: those seen three times or more
        once the model has four images (two-view points add little to the poses but half the
        cost); the final adjustment refines every point."""
        return 3 if model.num_images >= 4 else 2

    # ------------------------------------------------------------------ initialisation
    def _pair_candidates(self, used: set[int]) -> list[tuple[float, PairData]]:
        out = []
        for p in self.g.pairs:
            if p.image_id1 in used or p.image_id2 in used or not p.allows_pose:
                continue
            k1 = self.g.keypoints[p.image_id1][p.matches[:, 0]]
            k2 = self.g.keypoints[p.image_id2][p.matches[:, 1]]
            c1 = self.g.cameras[self.g.camera_of[p.image_id1]]
            c2 = self.g.cameras[self.g.camera_of[p.image_id2]]
            spread = min(
                grid_coverage(k1, c1.width, c1.height), grid_coverage(k2, c2.width, c2.height)
            )
            out.append((p.num_inliers * spread, p))
        out.sort(key=lambda x: -x[0])
        return out

    def _try_initial_pair(
        self, pair: PairData, min_inliers: int, min_angle_deg: float
    ) -> Model | None:
        g = self.g
        i, j = pair.image_id1, pair.image_id2
        if pair.num_inliers < min_inliers:
            return None
        geom = pair.geometry
        c1, c2 = g.cameras[g.camera_of[i]], g.cameras[g.camera_of[j]]
        if not pycolmap.estimate_two_view_geometry_pose(
            c1, g.keypoints[i], c2, g.keypoints[j], geom
        ):
            return None
        if np.rad2deg(geom.tri_angle) < min_angle_deg:
            return None
        model = new_model(self.g)
        model.poses[i] = np.c_[np.eye(3), np.zeros(3)]
        model.poses[j] = from_rigid(geom.cam2_from_cam1)
        n = self.tri.triangulate(model)
        if n < min(min_inliers, 50):
            return None
        self.bundle_adjust(model, {i, j}, set(), refine_intrinsics=False)
        self.tri.filter(model)
        if model.num_points < min(min_inliers, 50):
            return None
        log.debug(
            "initial pair %s / %s: %d points, median angle %.1f deg",
            g.names[i],
            g.names[j],
            model.num_points,
            np.rad2deg(geom.tri_angle),
        )
        return model

    def initialise(self, used: set[int]) -> Model:
        """Find an initial pair among images not in ``used``; thresholds relax in steps."""
        cands = self._pair_candidates(used)
        if not cands:
            raise NoInitialPairError(
                "no verified image pair allows a relative pose (every pair is a plane seen "
                "from afar or a pure rotation): try photos taken while moving around the "
                "scene, not only turning the camera"
            )
        min_inl, min_ang = self.cfg.init_min_num_inliers, self.cfg.init_min_tri_angle_deg
        for step in range(4):
            for _, pair in cands[: self.cfg.init_max_pairs]:
                model = self._try_initial_pair(pair, min_inl, min_ang)
                if model is not None:
                    return model
            min_inl, min_ang = max(15, min_inl // 2), min_ang / 2
            log.debug(
                "no initial pair at step %d; relaxing to %d inliers, %.1f deg",
                step,
                min_inl,
                min_ang,
            )
        raise NoInitialPairError(
            f"no initial image pair found among {len(cands)} candidates (the best has "
            f"{cands[0][1].num_inliers} inliers): the images may overlap too little or be "
            "taken from one spot; try more overlapping photos, `mvs match --guided`, or known "
            "intrinsics (--camera-params)"
        )

    # ------------------------------------------------------------------ registration
    def _next_images(self, model: Model, used: set[int]) -> list[tuple[float, int]]:
        obs = model.triangulated[self.obs.track]
        scores = []
        for image_id in self.g.image_ids:
            i = int(image_id)
            if i in model.poses or i in used:
                continue
            sel = obs & (self.obs.image == i)
            n = int(sel.sum())
            if n < self.cfg.abs_pose_min_num_inliers:
                continue
            cam = self.g.cameras[self.g.camera_of[i]]
            scores.append((pyramid_score(self.obs.xy[sel], cam.width, cam.height), i))
        scores.sort(key=lambda x: -x[0])
        return scores

    def register(self, model: Model, image_id: int) -> bool:
        """Estimate the pose of ``image_id`` from its 2D-3D correspondences."""
        t0 = time.perf_counter()
        sel = np.flatnonzero(model.triangulated[self.obs.track] & (self.obs.image == image_id))
        points2D = self.obs.xy[sel]
        points3D = model.X[self.obs.track[sel]]
        cid = self.g.camera_of[image_id]
        cam = model.cameras[cid]
        shared = any(self.g.camera_of[i] == cid for i in model.poses)
        refine = self._refine_intrinsics(cid) and not shared
        # the estimator's own RANSAC defaults (100 to 10000 trials, confidence 0.99999);
        # pycolmap.RANSACOptions() would start at 1000 trials, several times slower
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = self.cfg.abs_pose_max_error_px
        est.ransac.min_inlier_ratio = 0.1
        est.ransac.random_seed = int(self.rng.integers(2**31 - 1))
        ref = pycolmap.AbsolutePoseRefinementOptions()
        ref.refine_focal_length = refine and self.cfg.refine_focal_length
        ref.refine_extra_params = refine and self.cfg.refine_extra_params
        res = pycolmap.estimate_and_refine_absolute_pose(points2D, points3D, cam, est, ref)
        add_time(self.timings, "register", t0)
        if res is None:
            return False
        mask = np.asarray(res["inlier_mask"]).reshape(-1)
        n = int(mask.sum())
        if n < self.cfg.abs_pose_min_num_inliers or n < self.cfg.abs_pose_min_inlier_ratio * len(
            sel
        ):
            return False
        model.poses[image_id] = from_rigid(res["cam_from_world"])
        model.inlier[self.obs.order[sel[mask]]] = True
        return True

    def _global_due(self, model: Model, last_global: int) -> bool:
        """Whether the model (``last_global`` images at the last global adjustment) is due
        one now."""
        n = model.num_images
        return n >= self.cfg.global_ba_ratio * last_global or n <= 5

    def grow(self, model: Model, used: set[int]) -> None:
        """Register images into ``model`` until none can be added, even after a global
        adjustment with retriangulation."""
        trials: dict[int, int] = {}
        last_global = model.num_images
        total = len(self.g.image_ids)
        while True:
            added = False
            for _, image_id in self._next_images(model, used):
                if trials.get(image_id, 0) >= self.cfg.max_reg_trials:
                    continue
                if not self.register(model, image_id):
                    trials[image_id] = trials.get(image_id, 0) + 1
                    continue
                added = True
                self.tri.complete_tracks(model, [image_id])
                mine = np.unique(self.obs.track[self.obs.image == image_id])
                self.tri.triangulate(model, mine)
                if self._global_due(model, last_global):
                    self.global_ba(model)
                    last_global = model.num_images
                else:
                    self.local_ba(model, image_id)
                if self.progress:
                    self.progress(model.num_images, total)
                trials.clear()
                break
            if not added:
                left = set(self.g.image_ids.tolist()) - used - set(model.poses)
                if not left or last_global == model.num_images:
                    break
                # stalled since the last global adjustment: adjust and retriangulate, which
                # may give the remaining images enough points to register, and try again
                self.global_ba(model)
                last_global = model.num_images
                trials.clear()
        self.global_ba(model, final=True)

    # ------------------------------------------------------------------ known poses
    def triangulate_known(
        self, poses: dict[int, np.ndarray], cameras: dict[int, pycolmap.Camera]
    ) -> Model:
        """Keep the given poses and cameras fixed; triangulate, refine points only, filter."""
        model = new_model(self.g)
        model.poses = {i: p.copy() for i, p in poses.items()}
        for cid, cam in cameras.items():
            model.cameras[cid] = copy_camera(cam)
        fixed = set(model.poses)
        for _ in range(2):
            self.tri.triangulate(model)
            self.tri.complete_tracks(model)
            self.tri.filter(model)
            self.bundle_adjust(model, set(), fixed, refine_intrinsics=False)
            self.tri.filter(model)
        return model

    # ------------------------------------------------------------------ driver
    def run(self) -> list[Model]:
        """Reconstruct every model that can be made; largest first."""
        models: list[Model] = []
        used: set[int] = set()
        while True:
            try:
                model = self.initialise(used)
            except NoInitialPairError:
                if models:
                    break
                raise
            self.grow(model, used)
            if model.num_images >= self.cfg.min_model_size:
                models.append(model)
            used |= set(model.poses)
            log.debug(
                "model %d: %d images, %d points", len(models), model.num_images, model.num_points
            )
            if not self.cfg.multiple_models:
                break
            if len(self.g.image_ids) - len(used) < self.cfg.min_model_size:
                break
        if not models:
            raise NoInitialPairError(
                f"no model of at least {self.cfg.min_model_size} images could be built"
            )
        models.sort(key=lambda m: (-m.num_images, -m.num_points))
        return models
