"""The SfM engine's view of the database: images, cameras, keypoints, verified pairs, tracks.

Every keypoint of every image gets a *global index* ``g = offset[image] + k``. Verified inlier
matches are edges between global indices; their connected components are the feature tracks
(each a candidate 3D point), as in OpenSfM. A wrong match that slipped through verification
can chain two tracks, or many, into one; such a component shows itself by holding two
keypoints of one image. Those components are rebuilt by a greedy union-find that takes the
matches of the strongest pairs first and refuses any union that would put two keypoints of
one image into one track. Components without such a conflict (nearly all, on real data) stay
as they are, so the Python loop only visits the few conflicting edges.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from mvs_cli.io.database import open_database

log = logging.getLogger(__name__)

# Two-view configurations from which a relative pose can be started (not planar/rotation).
_POSE_CONFIGS = {
    int(pycolmap.TwoViewGeometryConfiguration.CALIBRATED),
    int(pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED),
}


@dataclass
class PairData:
    """A verified image pair: inlier matches (M x 2 keypoint indices) and its configuration."""

    image_id1: int
    image_id2: int
    matches: np.ndarray
    config: int
    geometry: pycolmap.TwoViewGeometry

    @property
    def num_inliers(self) -> int:
        return len(self.matches)

    @property
    def allows_pose(self) -> bool:
        return self.config in _POSE_CONFIGS


@dataclass
class MatchGraph:
    """Everything the mapper needs from the database, as arrays.

    Attributes:
        image_ids: (I,) database image ids, sorted.
        names: image id -> name.
        camera_of: image id -> camera id.
        cameras: camera id -> pycolmap.Camera (the priors; refined copies live in the mapper).
        keypoints: image id -> (N, 2) float64 pixel coordinates (COLMAP convention, +0.5).
        offset: image id -> first global keypoint index of the image.
        pairs: list of verified pairs with at least ``min_num_matches`` inliers.
        track_of: (G,) track id of every global keypoint, -1 when it has no match.
        image_of: (G,) image id of every global keypoint.
        kp_of: (G,) keypoint index within its image.
        num_tracks: number of tracks (ids 0 .. num_tracks - 1).
    """

    image_ids: np.ndarray
    names: dict[int, str]
    camera_of: dict[int, int]
    cameras: dict[int, pycolmap.Camera]
    keypoints: dict[int, np.ndarray]
    offset: dict[int, int]
    pairs: list[PairData]
    track_of: np.ndarray
    image_of: np.ndarray
    kp_of: np.ndarray
    num_tracks: int

    def track_observations(self) -> tuple[np.ndarray, np.ndarray]:
        """(order, starts): global indices sorted by track, and where each track starts.

        Observations of track t are ``order[starts[t]:starts[t + 1]]``.
        """
        valid = np.flatnonzero(self.track_of >= 0)
        order = valid[np.argsort(self.track_of[valid], kind="stable")]
        counts = np.bincount(self.track_of[order], minlength=self.num_tracks)
        starts = np.concatenate([[0], np.cumsum(counts)])
        return order, starts


def _conflict_free_tracks(
    a: np.ndarray, b: np.ndarray, strength: np.ndarray, image_of: np.ndarray, total: int
) -> np.ndarray:
    """Track label per global keypoint (-1 for none) from match edges ``a``-``b``.

    Connected components are kept where no image appears twice; the others are rebuilt by a
    greedy union-find over their edges in ``strength`` order (ascending) that refuses unions
    joining two keypoints of one image.
    """
    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(total, total))
    _, labels = connected_components(graph, directed=False)
    labels = labels.astype(np.int64)
    matched = np.zeros(total, dtype=bool)
    matched[a] = True
    matched[b] = True
    labels[~matched] = -1
    nodes = np.flatnonzero(matched)
    key = labels[nodes] * (int(image_of.max()) + 1) + image_of[nodes]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    bad = np.unique(labels[nodes[counts[inv] > 1]])
    if len(bad) == 0:
        return labels
    in_bad = np.isin(labels[a], bad)
    order = np.flatnonzero(in_bad)[np.argsort(strength[in_bad], kind="stable")]
    parent: dict[int, int] = {}
    images: dict[int, set[int]] = {}

    def find(x: int) -> int:
        root = x
        while parent.get(root, root) != root:
            root = parent[root]
        while parent.get(x, x) != root:  # path compression
            parent[x], x = root, parent[x]
        return root

    img = image_of.tolist()
    for e in order.tolist():
        u, v = int(a[e]), int(b[e])
        ru, rv = find(u), find(v)
        if ru == rv:
            continue
        iu = images.setdefault(ru, {img[ru]})
        iv = images.setdefault(rv, {img[rv]})
        if not iu.isdisjoint(iv):
            continue  # the union would see one image twice
        if len(iu) < len(iv):
            ru, rv, iu, iv = rv, ru, iv, iu
        parent[rv] = ru
        iu |= iv
        del images[rv]
    rebuilt = np.flatnonzero(np.isin(labels, bad))
    base = int(labels.max()) + 1
    roots = np.array([find(int(x)) for x in rebuilt], dtype=np.int64)
    # keypoints left alone by the refusals are no track
    _, root_inv, root_counts = np.unique(roots, return_inverse=True, return_counts=True)
    labels[rebuilt] = np.where(root_counts[root_inv] > 1, base + roots, -1)
    return labels


def load_match_graph(db_path: Path, min_num_matches: int = 15) -> MatchGraph:
    """Read the database and build tracks from its verified inlier matches."""
    with open_database(db_path) as db:
        images = sorted(db.read_all_images(), key=lambda im: im.image_id)
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        keypoints = {
            im.image_id: np.asarray(db.read_keypoints(im.image_id)[:, :2], dtype=np.float64)
            for im in images
        }
        pair_ids, geoms = db.read_two_view_geometries()
    image_ids = np.array([im.image_id for im in images], dtype=np.int64)
    offset, total = {}, 0
    for im in images:
        offset[im.image_id] = total
        total += len(keypoints[im.image_id])
    image_of = (
        np.concatenate([np.full(len(keypoints[i]), i, dtype=np.int64) for i in image_ids])
        if total
        else np.zeros(0, np.int64)
    )
    kp_of = (
        np.concatenate([np.arange(len(keypoints[i]), dtype=np.int64) for i in image_ids])
        if total
        else np.zeros(0, np.int64)
    )

    pairs: list[PairData] = []
    edges_a, edges_b, pair_inliers = [], [], []
    for pid, g in zip(pair_ids, geoms, strict=True):
        m = np.asarray(g.inlier_matches, dtype=np.int64).reshape(-1, 2)
        if len(m) < min_num_matches:
            continue
        i, j = (int(x) for x in pycolmap.pair_id_to_image_pair(pid))
        if i not in offset or j not in offset:
            continue
        pairs.append(PairData(i, j, m, int(g.config), g))
        pair_inliers.append(len(m))
        edges_a.append(offset[i] + m[:, 0])
        edges_b.append(offset[j] + m[:, 1])
    pairs.sort(key=lambda p: (p.image_id1, p.image_id2))

    track_of = np.full(total, -1, dtype=np.int64)
    num_tracks = 0
    if edges_a:
        strength = np.concatenate(
            [
                np.full(len(e), -p, dtype=np.int64)
                for e, p in zip(edges_a, pair_inliers, strict=True)
            ]
        )
        a, b = np.concatenate(edges_a), np.concatenate(edges_b)
        labels = _conflict_free_tracks(a, b, strength, image_of, total)
        matched = labels >= 0
        uniq, track_ids = np.unique(labels[matched], return_inverse=True)
        track_of[matched] = track_ids
        num_tracks = len(uniq)
    log.debug("match graph: %d images, %d pairs, %d tracks", len(image_ids), len(pairs), num_tracks)
    return MatchGraph(
        image_ids=image_ids,
        names={im.image_id: im.name for im in images},
        camera_of={im.image_id: im.camera_id for im in images},
        cameras=cameras,
        keypoints=keypoints,
        offset=offset,
        pairs=pairs,
        track_of=track_of,
        image_of=image_of,
        kp_of=kp_of,
        num_tracks=num_tracks,
    )
