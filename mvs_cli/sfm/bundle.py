"""Bundle adjustment of a model, and the pycolmap.Reconstruction it is solved on.

:class:`BundleAdjuster` keeps one pycolmap.Reconstruction per model (``Model.rec``) and brings
it up to date before each adjustment, touching only what changed (:meth:`BundleAdjuster.sync`):
cameras, registered images and poses, points with their inlier observations. The adjustment
itself is pycolmap's Ceres bundle adjuster, with our choice of variable and constant images
and points, loss, iterations and tolerance; the results are copied back into the model.
:meth:`~BundleAdjuster.local_ba` and :meth:`~BundleAdjuster.global_ba` are the two schedules
the mapper runs after registrations, each followed by the
:class:`~mvs_cli.sfm.triangulation.Triangulator`'s filtering (and, globally, retriangulation
and track completion).
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import pycolmap

from mvs_cli.config import SfmConfig
from mvs_cli.sfm.data import MatchGraph
from mvs_cli.sfm.geometry import from_rigid, to_rigid
from mvs_cli.sfm.model import Model, Observations, add_time, copy_camera
from mvs_cli.sfm.triangulation import Triangulator

log = logging.getLogger(__name__)


class BundleAdjuster:
    """Bundle adjustment of models over one match graph.

    Args:
        graph: images, keypoints and tracks.
        obs: the tracks' observations.
        tri: filtering, retriangulation and track completion after the adjustments.
        cfg: the ``sfm`` configuration.
        fixed_intrinsics: camera ids whose intrinsics stay as given.
        timings: seconds per step, added to (keys ``bundle_adjust``, ``ba_solve``,
            ``principal_point_covariance``).
    """

    def __init__(
        self,
        graph: MatchGraph,
        obs: Observations,
        tri: Triangulator,
        cfg: SfmConfig,
        fixed_intrinsics: set[int],
        timings: dict[str, float],
    ):
        self.graph = graph
        self.obs = obs
        self.tri = tri
        self.cfg = cfg
        self.fixed_intrinsics = fixed_intrinsics
        self.timings = timings

    def _refine_intrinsics(self, camera_id: int) -> bool:
        return camera_id not in self.fixed_intrinsics

    def _principal_points_determined(
        self,
        rec: pycolmap.Reconstruction,
        bundle: pycolmap.CeresBundleAdjuster,
        camera_ids: list[int],
        sigma_px: float,
        num_images: int,
    ) -> bool:
        """Whether the adjustment ``bundle`` (built with the principal points free) pins every
        camera of ``camera_ids``'s principal point down: its standard deviation along the worst
        direction at most ``principal_point_max_std_rel`` of the image's larger side.

        The covariance is pycolmap's (Schur complement of the adjustment's Jacobian, at the
        current estimate), which assumes residuals of unit variance; it is scaled by
        ``sigma_px**2``, the reprojection errors' per-axis variance (estimated by the caller
        from their median, robust to the errors of points a merge has not adjusted yet).
        A principal point the images barely constrain (few views, a short arc) would take up
        pose and point errors; one they determine (a closed ring) corrects a centre that is
        off. False where the covariance cannot be computed.
        """
        options = pycolmap.BACovarianceOptions()
        options.params = pycolmap.BACovarianceOptionsParams.ALL
        cov = pycolmap.estimate_ba_covariance(options, rec, bundle)
        ok = cov is not None and sigma_px > 0
        for cid in camera_ids if ok else []:
            cam = rec.camera(cid)
            c = cov.get_other_params_cov(cam.params)
            if c is None:
                ok = False
                break
            free = np.ones(len(cam.params), dtype=bool)
            if not self.cfg.refine_focal_length:
                free[list(cam.focal_length_idxs())] = False
            if not self.cfg.refine_extra_params:
                free[list(cam.extra_params_idxs())] = False
            pos = np.cumsum(free) - 1  # a parameter's row among the free ones
            pp = pos[list(cam.principal_point_idxs())]
            if c.shape[0] != int(free.sum()):
                ok = False
                break
            std_px = sigma_px * math.sqrt(max(float(np.linalg.eigvalsh(c[np.ix_(pp, pp)])[-1]), 0))
            limit_px = self.cfg.principal_point_max_std_rel * max(cam.width, cam.height)
            ok = std_px <= limit_px
            log.log(
                logging.INFO if ok else logging.DEBUG,
                "camera %d: principal point %s in the last adjustment of %d images (standard "
                "deviation %.1f px, at most %.1f px to refine it)",
                cid,
                "refined" if ok else "kept",
                num_images,
                std_px,
                limit_px,
            )
            if not ok:
                break
        return ok

    def sync(self, model: Model, min_track_length: int = 2) -> pycolmap.Reconstruction:
        """Bring the model's pycolmap.Reconstruction up to date: cameras, registered images and
        their poses, points (triangulated tracks with ``min_track_length`` or more inlier
        observations, two at least) with their observations. Only what changed since the last
        call is touched."""
        g = self.graph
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
        return self.sync(model, 2)

    def adjust(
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
        rec = self.sync(model, min_track_length)
        pid = model.rec_point
        images = sorted(variable | constant)
        obs = model.rec_inlier[self.obs.order]
        n = np.bincount(self.obs.track[obs], minlength=self.graph.num_tracks)
        use = (pid >= 0) & (n >= max(2, min_track_length))
        reg = np.zeros(int(self.graph.image_ids.max()) + 1, dtype=bool)
        reg[sorted(variable) if variable else images] = True
        seen = np.zeros(self.graph.num_tracks, dtype=bool)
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
        cam_ids = sorted({self.graph.camera_of[i] for i in images})
        refine = {cid: refine_intrinsics and self._refine_intrinsics(cid) for cid in cam_ids}
        for cid, r in refine.items():
            if not r:
                config.set_constant_cam_intrinsics(cid)
        opts = pycolmap.BundleAdjustmentOptions()
        opts.print_summary = False
        opts.min_track_length = max(2, min_track_length)
        opts.refine_focal_length = self.cfg.refine_focal_length
        refine_pp = self.cfg.refine_principal_point or (
            final and self.cfg.refine_principal_point_last
        )
        opts.refine_principal_point = refine_pp
        opts.refine_extra_params = self.cfg.refine_extra_params
        opts.ceres.loss_function_type = (
            pycolmap.LossFunctionType.SOFT_L1 if robust else pycolmap.LossFunctionType.TRIVIAL
        )
        opts.ceres.loss_function_scale = self.cfg.ba_loss_scale_px
        opts.ceres.solver_options.max_num_iterations = (
            self.cfg.ba_max_iterations if final else self.cfg.ba_interim_max_iterations
        )
        tolerance = self.cfg.ba_function_tolerance
        if not (variable and final):
            # the next registrations need good poses, not the last 0.01 %: about 1.5x fewer
            # solver iterations; the final adjustment of poses runs to ba_function_tolerance.
            # Points alone (cameras fixed) are as many small independent problems: one trust
            # region for all makes the last 0.01 % of their cost take 4x the iterations
            # (temple, final: 19 instead of 4, the cost 0.05 % lower)
            tolerance = max(tolerance, self.cfg.ba_interim_function_tolerance)
        opts.ceres.solver_options.function_tolerance = tolerance
        # small problems solve faster on one thread (no thread start-up per iteration); two
        # residuals per observation
        small = 2 * int(n[points].sum()) < self.cfg.ba_single_thread_max_residuals
        threads = -1 if self.cfg.num_threads is None else self.cfg.num_threads
        opts.ceres.solver_options.num_threads = 1 if small else threads
        bundle = None
        free = [cid for cid, r in refine.items() if r]
        if final and variable and free and not refine_pp and self.cfg.principal_point_max_std_rel:
            # the principal points free where the model determines them (their covariance
            # at the estimate the adjustment starts from)
            t_pp = time.perf_counter()
            opts.refine_principal_point = True
            bundle = pycolmap.create_default_ceres_bundle_adjuster(opts, config, rec)
            idx = np.flatnonzero(obs & use[self.obs.track])
            err = self.tri.reproject(model, idx, model.X[self.obs.track[idx]])[0]
            # the median length of an isotropic 2D Gaussian error is sigma * sqrt(2 ln 2)
            sigma_px = float(np.median(err[np.isfinite(err)])) / math.sqrt(2 * math.log(2))
            if not self._principal_points_determined(rec, bundle, free, sigma_px, len(variable)):
                opts.refine_principal_point = False
                bundle = None
            add_time(self.timings, "principal_point_covariance", t_pp)
        t_solve = time.perf_counter()
        if bundle is None:
            bundle = pycolmap.create_default_bundle_adjuster(opts, config, rec)
        summary = bundle.solve()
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
        refined = self.adjust(
            model,
            images,
            set(),
            refine_intrinsics=model.num_images >= self.cfg.intrinsics_min_images,
            robust=final,
            final=final,
            min_track_length=self.interim_track_length(model),
        )
        inlier = model.inlier.copy()
        self.tri.filter(model)
        self.tri.triangulate(model)
        self.tri.complete_tracks(model)
        if final:
            # the points the adjustment left out (two-view ones) or whose observations have
            # changed since (new, completed, filtered)
            changed = np.zeros(self.graph.num_tracks, dtype=bool)
            g = np.flatnonzero(model.inlier != inlier)
            changed[self.graph.track_of[g]] = True
            self.adjust(
                model, set(), images, refine_intrinsics=False, final=True, only=~refined | changed
            )
            self.tri.filter(model)

    def local_ba(self, model: Model, image_id: int) -> None:
        """Adjust ``image_id`` and the images sharing most points with it; the other images
        that observe those points are held constant."""
        obs = self.obs.registered(model) & model.triangulated[self.obs.track]
        obs &= model.inlier[self.obs.order]
        mine = np.zeros(self.graph.num_tracks, dtype=bool)
        mine[self.obs.track[obs & (self.obs.image == image_id)]] = True
        shared = obs & mine[self.obs.track] & (self.obs.image != image_id)
        ids, counts = np.unique(self.obs.image[shared], return_counts=True)
        order = np.argsort(-counts, kind="stable")
        local = {image_id} | {int(i) for i in ids[order[: self.cfg.local_ba_num_images]]}
        # images observing the local points but outside the local set stay fixed
        pts = np.zeros(self.graph.num_tracks, dtype=bool)
        pts[self.obs.track[obs & np.isin(self.obs.image, sorted(local))]] = True
        others = {int(i) for i in np.unique(self.obs.image[obs & pts[self.obs.track]])}
        constant = others - local
        if len(local) == len(model.poses):
            constant = set()
        self.tri.filter_image(model, image_id)  # its PnP inliers above the threshold go first
        self.adjust(
            model,
            local,
            constant,
            refine_intrinsics=False,
            robust=False,
            min_track_length=self.interim_track_length(model),
        )
        self.tri.filter(model, pts)  # only the local points moved

    def interim_track_length(self, model: Model) -> int:
        """Points that adjustments before the final one use: those seen
        ``ba_interim_min_track_length`` times or more once the model has
        ``ba_interim_track_min_images`` images (two-view points add little to the poses but half
        the cost), every point before; the final adjustment refines every point."""
        cfg = self.cfg
        return (
            cfg.ba_interim_min_track_length
            if model.num_images >= cfg.ba_interim_track_min_images
            else 2
        )
