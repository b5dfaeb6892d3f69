"""Our incremental structure from motion (the ``native`` engine): the main loop.

:class:`NativeMapper` chooses the initial pair, grows each model and retries when it stalls;
the steps it composes live beside it: :mod:`mvs_cli.sfm.model` (the model state and the
observation tables), :mod:`mvs_cli.sfm.triangulation` (triangulation, track completion,
filtering), :mod:`mvs_cli.sfm.bundle` (bundle adjustment and its pycolmap.Reconstruction),
:mod:`mvs_cli.sfm.registration` (next view, absolute pose). Settings are ``sfm.*``
(:class:`~mvs_cli.config.SfmConfig`).

The decisions are ours; pycolmap supplies building blocks only (relative pose from the verified
two-view geometry, P3P/PnP RANSAC with refinement, Ceres bundle adjustment, camera models):

1. initial pair: many verified inliers, well spread over both images, a configuration that
   allows a pose (not planar or pure rotation), and a large median triangulation angle;
   thresholds relax step by step when no pair passes (``init_relax_steps`` levels, each
   scaled by ``init_relax_factor``);
2. next-best view: the unregistered image seeing the most triangulated tracks, weighted by their
   spread (COLMAP's visibility pyramid); robust absolute pose, refined;
3. after each registration: track completion (observations of existing points in the new
   image), triangulation of the tracks it makes possible, local bundle adjustment of the image
   and its best-connected neighbours (the images sharing their points held constant), filtering;
4. global bundle adjustment (refining focal length and distortion per camera) whenever the
   model has grown by ``global_ba_ratio`` (and for the first ``global_ba_first_images``
   images), followed by retriangulation of tracks that failed before and filtering by
   reprojection error and triangulation angle; adjustments before the last use a plain loss on
   points seen ``ba_interim_min_track_length`` times or more and stop at
   ``ba_interim_function_tolerance``, the last one a soft-L1 loss, then the points it left out
   (two-view) or whose observations changed with the cameras fixed;
5. when no image can be added, one global adjustment with retriangulation and another try,
   then the images left out with relaxed thresholds (each kept only when its pose agrees with
   its verified pairs);
6. then a new model starts. Grown over any image, it is merged into an earlier model when the
   two agree on their shared images and points (:mod:`mvs_cli.sfm.merge`); else it is a model
   of the unused images (built again without the earlier models' images if it holds some), so
   that disconnected groups give several models. A model's final adjustment waits until no
   later model can be merged into it.

Tracks come from :mod:`mvs_cli.sfm.data` (connected components of all verified matches). Each
model keeps one pycolmap.Reconstruction for the bundle adjuster, brought up to date before each
adjustment (only what changed), and written out at the end (:meth:`NativeMapper.reconstruction`).
``Model`` is importable from here as before.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import numpy as np
import pycolmap

from mvs_cli.config import SfmConfig
from mvs_cli.errors import NoInitialPairError
from mvs_cli.sfm.bundle import BundleAdjuster
from mvs_cli.sfm.data import MatchGraph, PairData
from mvs_cli.sfm.geometry import from_rigid, grid_coverage
from mvs_cli.sfm.model import Model, Observations, copy_camera, new_model
from mvs_cli.sfm.registration import Registrar
from mvs_cli.sfm.triangulation import Triangulator

__all__ = ["Model", "NativeMapper", "NoInitialPairError"]

log = logging.getLogger(__name__)


class NativeMapper:
    """Incremental SfM over a :class:`MatchGraph`.

    Args:
        graph: images, keypoints, pairs and tracks from the database.
        cfg: the ``sfm`` configuration.
        fixed_intrinsics: camera ids whose intrinsics stay as given.
        progress: called with (registered images, total images) after each registration.

    Its parts, sharing the observation tables ``obs`` and the ``timings`` (seconds per step):
    ``tri`` (:class:`~mvs_cli.sfm.triangulation.Triangulator`), ``ba``
    (:class:`~mvs_cli.sfm.bundle.BundleAdjuster`) and ``reg``
    (:class:`~mvs_cli.sfm.registration.Registrar`).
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
        self.obs = Observations(graph)
        self.timings: dict[str, float] = {}
        self.tri = Triangulator(self.obs, graph.num_tracks, cfg, self.timings)
        self.ba = BundleAdjuster(
            graph, self.obs, self.tri, cfg, self.fixed_intrinsics, self.timings
        )
        self.reg = Registrar(graph, self.obs, cfg, self.fixed_intrinsics, self.timings)
        self.merge_rng = np.random.default_rng(cfg.seed)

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
        min_points = min(min_inliers, self.cfg.init_min_num_points)
        n = self.tri.triangulate(model)
        if n < min_points:
            return None
        self.ba.adjust(model, {i, j}, set(), refine_intrinsics=False)
        self.tri.filter(model)
        if model.num_points < min_points:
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
        cfg = self.cfg
        min_inl, min_ang = cfg.init_min_num_inliers, cfg.init_min_tri_angle_deg
        for step in range(cfg.init_relax_steps):
            for _, pair in cands[: cfg.init_max_pairs]:
                model = self._try_initial_pair(pair, min_inl, min_ang)
                if model is not None:
                    return model
            min_inl = max(cfg.init_relax_min_num_inliers, int(min_inl * cfg.init_relax_factor))
            min_ang = min_ang * cfg.init_relax_factor
            log.debug(
                "no initial pair at step %d; relaxing to %d inliers, %.1f deg",
                step,
                min_inl,
                min_ang,
            )
        raise NoInitialPairError(
            f"no initial image pair found among {len(cands)} candidates (the best has "
            f"{cands[0][1].num_inliers} inliers): the images may overlap too little or be "
            "taken from one spot; try more overlapping photos, `mvs match --guided-matching` "
            "(slow), or known intrinsics (--camera / --camera-params)"
        )

    # ------------------------------------------------------------------ growth
    def _global_due(self, model: Model, last_global: int) -> bool:
        """Whether the model (``last_global`` images at the last global adjustment) is due
        one now."""
        n = model.num_images
        return n >= self.cfg.global_ba_ratio * last_global or n <= self.cfg.global_ba_first_images

    def _images_left(self, model: Model, used: set[int]) -> bool:
        """Whether any image is neither in ``model`` nor in ``used``."""
        return len(self.g.image_ids) > len(set(model.poses) | used)

    def grow(
        self,
        model: Model,
        used: set[int],
        stop: Callable[[Model], bool] | None = None,
        final: bool = True,
    ) -> None:
        """Register images into ``model`` until none can be added, even after a global
        adjustment with retriangulation (or until ``stop(model)`` holds after a
        registration); then the final adjustment, unless ``final`` is false (the caller
        gives it later)."""
        trials: dict[int, int] = {}
        last_global = model.num_images
        total = len(self.g.image_ids)
        while True:
            added = False
            for _, image_id in self.reg.next_images(model, used):
                if trials.get(image_id, 0) >= self.cfg.max_reg_trials:
                    continue
                if not self.reg.register(model, image_id):
                    trials[image_id] = trials.get(image_id, 0) + 1
                    continue
                added = True
                self.tri.complete_tracks(model, [image_id])
                mine = np.unique(self.obs.track[self.obs.image == image_id])
                self.tri.triangulate(model, mine)
                # a model grown to be merged (``stop``) gets local adjustments only: the joint
                # adjustment after merging refines it with the rest. Once no image is left to
                # register, the final adjustment is the next one and takes the place of both.
                if stop is None and not self._images_left(model, used):
                    pass
                elif self._global_due(model, last_global) and stop is None:
                    self.ba.global_ba(model)
                    last_global = model.num_images
                else:
                    self.ba.local_ba(model, image_id)
                if self.progress:
                    self.progress(model.num_images, total)
                trials.clear()
                if stop is not None and stop(model):
                    return  # the caller merges it (or builds it again): no final adjustment
                break
            if not added:
                left = self._images_left(model, used)
                if left and last_global == model.num_images and self._register_relaxed(model, used):
                    self.ba.global_ba(model)
                    last_global = model.num_images
                    trials.clear()
                    continue
                if not left or last_global == model.num_images:
                    break
                # stalled since the last global adjustment: adjust and retriangulate, which
                # may give the remaining images enough points to register, and try again
                self.ba.global_ba(model)
                last_global = model.num_images
                trials.clear()
        if final:
            self.ba.global_ba(model, final=True)

    def _register_relaxed(self, model: Model, used: set[int]) -> bool:
        """Once growth has stalled after a global adjustment: the images left out, with the
        relaxed thresholds ``reg_relaxed_*``, each kept only when its pose agrees with its
        verified pairs (:meth:`Registrar.agrees_with_pairs`). Returns whether one was added."""
        cfg = self.cfg
        if cfg.reg_relaxed_min_num_inliers <= 0:
            return False
        added = False
        for _, image_id in self.reg.next_images(model, used, cfg.reg_relaxed_min_num_inliers):
            if not self.reg.register(
                model,
                image_id,
                cfg.reg_relaxed_min_num_inliers,
                cfg.reg_relaxed_min_inlier_ratio,
            ):
                continue
            if not self.reg.agrees_with_pairs(model, image_id, cfg.reg_relaxed_max_rotation_deg):
                log.debug("relaxed registration of %s refused: its pairs disagree", image_id)
                self.reg.unregister(model, image_id)
                continue
            log.debug("image %s registered with the relaxed thresholds", self.g.names[image_id])
            self.tri.complete_tracks(model, [image_id])
            mine = np.unique(self.obs.track[self.obs.image == image_id])
            self.tri.triangulate(model, mine)
            added = True
        return added

    # ------------------------------------------------------------------ known poses
    def reconstruction(self, model: Model) -> pycolmap.Reconstruction:
        """The model as a pycolmap.Reconstruction: the bundle adjuster's own, brought up to
        date with every point (no copy; points without colour)."""
        return self.ba.reconstruction(model)

    def triangulate_known(
        self, poses: dict[int, np.ndarray], cameras: dict[int, pycolmap.Camera]
    ) -> Model:
        """Keep the given poses and cameras fixed; triangulate, refine points only, filter.

        An image left with fewer than ``known_min_points`` points (a stereo pair or a strip
        whose baselines are all short: every angle under ``tri_min_angle_deg``) has its tracks
        triangulated again down to the angle of ``known_min_parallax_px`` at its focal length:
        with the poses given, such points are still good depths for the dense stages' seeds,
        and the other images' points keep the usual least angle."""
        model = new_model(self.g)
        model.poses = {i: p.copy() for i, p in poses.items()}
        for cid, cam in cameras.items():
            model.cameras[cid] = copy_camera(cam)
        fixed = set(model.poses)
        self._triangulate_fixed(model, fixed, None)
        few = [i for i, n in self._points_per_image(model).items() if n < self.cfg.known_min_points]
        if few:
            focal = max(float(model.cameras[self.g.camera_of[i]].mean_focal_length()) for i in few)
            angle = min(self.cfg.tri_min_angle_deg, float(np.degrees(
                self.cfg.known_min_parallax_px / focal)))  # fmt: skip
            tracks = np.unique(self.obs.track[np.isin(self.obs.image, few)])
            before = model.num_points
            cfg = self.tri.cfg
            self.tri.cfg = dataclasses.replace(cfg, tri_min_angle_deg=angle)
            try:
                self._triangulate_fixed(model, fixed, tracks)
            finally:
                self.tri.cfg = cfg
            log.info(
                "known poses: %d image(s) had fewer than %d points; their tracks triangulated "
                "again down to %.3g deg: %d points more",
                len(few),
                self.cfg.known_min_points,
                angle,
                model.num_points - before,
            )
        return model

    def _triangulate_fixed(self, model: Model, fixed: set[int], tracks: np.ndarray | None) -> None:
        """Triangulate (only ``tracks``, when given), complete, filter and refine the points of
        a model whose poses are fixed, twice."""
        for _ in range(2):
            self.tri.triangulate(model, tracks)
            self.tri.complete_tracks(model)
            self.tri.filter(model)
            self.ba.adjust(model, set(), fixed, refine_intrinsics=False)
            self.tri.filter(model)

    def _points_per_image(self, model: Model) -> dict[int, int]:
        """Each posed image's number of points (its inlier observations of triangulated
        tracks)."""
        obs = self.obs
        mask = model.inlier[obs.order] & model.triangulated[obs.track]
        counts = np.bincount(obs.image[mask], minlength=obs.num_ids)
        return {int(i): int(counts[i]) for i in model.poses}

    # ------------------------------------------------------------------ driver
    def run(self) -> list[Model]:
        """Reconstruct every model that can be made; largest first. With ``merge_models`` a
        later model may register the images of earlier ones, and is merged into the first one
        it agrees with (:mod:`mvs_cli.sfm.merge`), which then grows on. Each model's final
        adjustment waits until no later model can be merged into it (a merged model gets the
        one after merging)."""
        models: list[Model] = []
        used: set[int] = set()
        defer = self.cfg.merge_models and self.cfg.multiple_models
        unfinished: list[Model] = []
        while True:
            try:
                model = self.initialise(used)
            except NoInitialPairError:
                if models:
                    break
                raise
            target = None
            alone = True  # to be grown below over the unused images only
            if models and self.cfg.merge_models:
                # grown over any image, with its final adjustment (the merge needs it)
                target = self._grow_and_merge(model, models, used)
                if target is not None:  # finished by the growth after merging
                    unfinished = [m for m in unfinished if m is not target]
                # not merged, but it holds images of earlier models: the model of the unused
                # images alone instead (one that holds none is that model already)
                alone = target is None and bool(set(model.poses) & used)
                if alone:
                    model = self.initialise(used)
            if alone:
                self.grow(model, used, final=not defer)
                if defer:
                    unfinished.append(model)
            if target is None and model.num_images >= self.cfg.min_model_size:
                models.append(model)
            used = set().union(*(set(m.poses) for m in models)) | set(model.poses)
            kept = model if target is None else target
            log.debug(
                "model %d: %d images, %d points", len(models), kept.num_images, kept.num_points
            )
            if not self.cfg.multiple_models:
                break
            if len(self.g.image_ids) - len(used) < self.cfg.min_model_size:
                break
        for m in unfinished:
            if any(m is k for k in models):
                self.ba.global_ba(m, final=True)
        if not models:
            raise NoInitialPairError(
                f"no model of at least {self.cfg.min_model_size} images could be built"
            )
        models.sort(key=lambda m: (-m.num_images, -m.num_points))
        return models

    def _grow_and_merge(self, model: Model, models: list[Model], used: set[int]) -> Model | None:
        """Grow ``model`` over any image until it shares ``merge_max_shared_images`` with an
        earlier model, then merge it into the first of ``models`` it agrees with and grow that
        one on; returns the model merged into, or None."""
        from mvs_cli.sfm.merge import align, merge_into

        most = self.cfg.merge_max_shared_images

        def shares_enough(m: Model) -> bool:
            return any(len(set(m.poses) & set(a.poses)) >= most for a in models)

        self.grow(model, set(), stop=shares_enough)
        for target in models:
            sim = align(target, model, self.cfg, self.merge_rng)
            if sim is None:
                continue
            new = merge_into(target, model, sim, self.obs)
            self.tri.complete_tracks(target, new)
            mine = np.unique(self.obs.track[np.isin(self.obs.image, new)])
            self.tri.triangulate(target, mine)
            others = set().union(*(set(m.poses) for m in models if m is not target))
            if self._images_left(target, others):
                self.ba.global_ba(target)
            log.debug(
                "merged a model of %d images into one of %d: %d new images",
                model.num_images,
                target.num_images - len(new),
                len(new),
            )
            self.grow(target, others)
            return target
        return None
