"""Adding an image to a model: the choice of the next view and its absolute pose.

:class:`Registrar` ranks the unregistered images by how many triangulated tracks they see,
weighted by their spread over the image (COLMAP's visibility pyramid), and estimates an
image's pose from its 2D-3D correspondences with pycolmap's P3P RANSAC and refinement (its
focal length and distortion too when its camera is not shared with a registered image and
not fixed). Its random generator, seeded by ``sfm.seed``, gives each RANSAC its seed.
"""

from __future__ import annotations

import time

import numpy as np
import pycolmap

from mvs_cli.config import SfmConfig
from mvs_cli.sfm.data import MatchGraph
from mvs_cli.sfm.geometry import from_rigid, pyramid_score, rotation_angle_deg
from mvs_cli.sfm.model import Model, Observations, add_time


class Registrar:
    """Next-view choice and absolute pose over one match graph.

    Args:
        graph: images, keypoints and cameras.
        obs: the tracks' observations.
        cfg: the ``sfm`` configuration.
        fixed_intrinsics: camera ids whose intrinsics stay as given.
        timings: seconds per step, added to (key ``register``).
    """

    def __init__(
        self,
        graph: MatchGraph,
        obs: Observations,
        cfg: SfmConfig,
        fixed_intrinsics: set[int],
        timings: dict[str, float],
    ):
        self.graph = graph
        self.obs = obs
        self.cfg = cfg
        self.fixed_intrinsics = fixed_intrinsics
        self.timings = timings
        self.rng = np.random.default_rng(cfg.seed)

    def next_images(
        self, model: Model, used: set[int], min_count: int | None = None
    ) -> list[tuple[float, int]]:
        """(score, image id) of the images neither in ``model`` nor in ``used`` that see at
        least ``min_count`` (``abs_pose_min_num_inliers``) triangulated tracks, best first."""
        least = self.cfg.abs_pose_min_num_inliers if min_count is None else min_count
        g, obs = self.graph, self.obs
        tri = model.triangulated[obs.track]
        scores = []
        for image_id in g.image_ids:
            i = int(image_id)
            if i in model.poses or i in used:
                continue
            sel = tri & (obs.image == i)
            n = int(sel.sum())
            if n < least:
                continue
            cam = g.cameras[g.camera_of[i]]
            scores.append((pyramid_score(obs.xy[sel], cam.width, cam.height), i))
        scores.sort(key=lambda x: -x[0])
        return scores

    def register(
        self,
        model: Model,
        image_id: int,
        min_inliers: int | None = None,
        min_inlier_ratio: float | None = None,
    ) -> bool:
        """Estimate the pose of ``image_id`` from its 2D-3D correspondences; on success (at
        least ``min_inliers`` inliers, ``abs_pose_min_num_inliers`` by default, and a fraction
        ``min_inlier_ratio``, ``abs_pose_min_inlier_ratio``) store it in ``model`` with its
        inlier observations."""
        t0 = time.perf_counter()
        g, obs, cfg = self.graph, self.obs, self.cfg
        sel = np.flatnonzero(model.triangulated[obs.track] & (obs.image == image_id))
        points2D = obs.xy[sel]
        points3D = model.X[obs.track[sel]]
        cid = g.camera_of[image_id]
        cam = model.cameras[cid]
        shared = any(g.camera_of[i] == cid for i in model.poses)
        refine = cid not in self.fixed_intrinsics and not shared
        # the estimator's own RANSAC defaults (100 to 10000 trials, confidence 0.99999);
        # pycolmap.RANSACOptions() would start at 1000 trials, several times slower
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = cfg.abs_pose_max_error_px
        est.ransac.min_inlier_ratio = cfg.abs_pose_ransac_min_inlier_ratio
        est.ransac.random_seed = int(self.rng.integers(2**31 - 1))
        ref = pycolmap.AbsolutePoseRefinementOptions()
        ref.refine_focal_length = refine and cfg.refine_focal_length
        ref.refine_extra_params = refine and cfg.refine_extra_params
        res = pycolmap.estimate_and_refine_absolute_pose(points2D, points3D, cam, est, ref)
        add_time(self.timings, "register", t0)
        if res is None:
            return False
        mask = np.asarray(res["inlier_mask"]).reshape(-1)
        n = int(mask.sum())
        least = cfg.abs_pose_min_num_inliers if min_inliers is None else min_inliers
        ratio = cfg.abs_pose_min_inlier_ratio if min_inlier_ratio is None else min_inlier_ratio
        if n < least or n < ratio * len(sel):
            return False
        model.poses[image_id] = from_rigid(res["cam_from_world"])
        model.inlier[obs.order[sel[mask]]] = True
        return True

    def unregister(self, model: Model, image_id: int) -> None:
        """Undo :meth:`register` of an image nothing else has used yet (no track completion,
        triangulation or adjustment since)."""
        del model.poses[image_id]
        mine = self.obs.image == image_id
        model.inlier[self.obs.order[mine]] = False

    def agrees_with_pairs(self, model: Model, image_id: int, max_rotation_deg: float) -> bool:
        """Whether the registered pose of ``image_id`` gives, to each of its three
        best-verified registered neighbours (pairs that allow a relative pose), the rotation
        their two-view geometry gives, within ``max_rotation_deg``; False without such a
        neighbour."""
        g = self.graph
        pairs = [
            p
            for p in g.pairs
            if image_id in (p.image_id1, p.image_id2)
            and p.allows_pose
            and (p.image_id2 if p.image_id1 == image_id else p.image_id1) in model.poses
        ]
        pairs.sort(key=lambda p: -p.num_inliers)
        if not pairs:
            return False
        for p in pairs[:3]:
            i, j = p.image_id1, p.image_id2
            c1, c2 = model.cameras[g.camera_of[i]], model.cameras[g.camera_of[j]]
            geom = p.geometry
            if not pycolmap.estimate_two_view_geometry_pose(
                c1, g.keypoints[i], c2, g.keypoints[j], geom
            ):
                return False
            R_pair = geom.cam2_from_cam1.rotation.matrix()
            R_model = model.poses[j][:, :3] @ model.poses[i][:, :3].T
            if rotation_angle_deg(R_pair @ R_model.T) > max_rotation_deg:
                return False
        return True
