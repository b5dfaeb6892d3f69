"""The state the native engine's steps share: a model under construction and the observations.

:class:`Model` holds one model's poses, refined cameras, triangulated tracks and inlier
observations (plus the bundle adjuster's pycolmap.Reconstruction, see
:mod:`mvs_cli.sfm.bundle`); :class:`Observations` the tracks' keypoint observations as arrays
sorted by track, read by triangulation, bundle adjustment and registration alike. Also the
small helpers they share (a new empty model, camera copies, segment ids, timing).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pycolmap

from mvs_cli.sfm.data import MatchGraph


@dataclass
class Model:
    """One reconstructed model: poses, refined cameras and triangulated tracks.

    ``X[t]`` is valid where ``triangulated[t]``; ``inlier[g]`` says whether the keypoint with
    global index ``g`` currently observes its track's point (only for registered images).
    """

    poses: dict[int, np.ndarray]
    cameras: dict[int, pycolmap.Camera]
    X: np.ndarray
    triangulated: np.ndarray
    inlier: np.ndarray
    # the bundle adjuster's pycolmap.Reconstruction, kept across adjustments and brought up
    # to date before each one (see mvs_cli.sfm.bundle.BundleAdjuster.sync): point id per track
    # (-1: none), observations it holds (per global keypoint), tracks whose X changed outside it
    rec: pycolmap.Reconstruction | None = None
    rec_point: np.ndarray | None = None
    rec_inlier: np.ndarray | None = None
    moved: np.ndarray | None = None

    @property
    def num_images(self) -> int:
        return len(self.poses)

    @property
    def num_points(self) -> int:
        return int(self.triangulated.sum())


class Observations:
    """Every keypoint that belongs to a track, sorted by track (stable).

    ``order[k]`` is the global keypoint index of observation ``k``; ``track``, ``image``,
    ``xy`` (pixels) and ``camera`` its track, image, position and camera id; ``num_ids`` the
    largest image id + 1 (the length of arrays indexed by image id).
    """

    def __init__(self, graph: MatchGraph):
        self.order, _ = graph.track_observations()
        self.track = graph.track_of[self.order]
        self.image = graph.image_of[self.order]
        self.xy = (
            np.concatenate([graph.keypoints[i] for i in graph.image_ids])[self.order]
            if len(self.order)
            else np.zeros((0, 2))
        )
        camera_of = np.zeros(int(graph.image_ids.max()) + 1, dtype=np.int64)
        for i, cid in graph.camera_of.items():
            camera_of[i] = cid
        self.camera = camera_of[self.image]
        self.num_ids = int(graph.image_ids.max()) + 1

    def registered(self, model: Model) -> np.ndarray:
        """Mask over observations whose image is registered in ``model``."""
        reg = np.zeros(self.num_ids, dtype=bool)
        reg[list(model.poses)] = True
        return reg[self.image]


def new_model(graph: MatchGraph) -> Model:
    """An empty model with copies of the graph's (prior) cameras."""
    return Model(
        poses={},
        cameras={cid: copy_camera(c) for cid, c in graph.cameras.items()},
        X=np.zeros((graph.num_tracks, 3)),
        triangulated=np.zeros(graph.num_tracks, dtype=bool),
        inlier=np.zeros(len(graph.track_of), dtype=bool),
    )


def copy_camera(cam: pycolmap.Camera) -> pycolmap.Camera:
    """A new pycolmap.Camera with the same id, model, size, parameters and focal prior flag."""
    c = pycolmap.Camera.create_from_model_name(
        cam.camera_id, cam.model.name, 1.0, cam.width, cam.height
    )
    c.params = list(cam.params)
    c.has_prior_focal_length = cam.has_prior_focal_length
    return c


def segments(sorted_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(sorted_ids, return_inverse=True)`` for a sorted array, without sorting."""
    if len(sorted_ids) == 0:
        return sorted_ids[:0], np.zeros(0, dtype=np.int64)
    new = np.r_[True, sorted_ids[1:] != sorted_ids[:-1]]
    return sorted_ids[new], np.cumsum(new) - 1


def add_time(timings: dict[str, float], key: str, t0: float) -> None:
    """Add the seconds since ``t0`` (``time.perf_counter()``) to ``timings[key]``."""
    timings[key] = timings.get(key, 0.0) + time.perf_counter() - t0
