"""features + match end to end on the default sample scene, scored with its ground truth."""

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from mvs_cli.config import load_config
from mvs_cli.io.database import open_database
from mvs_cli.stages import features, match
from mvs_cli.workspace import Workspace

pytestmark = pytest.mark.slow  # the whole-pipeline tier


def _fundamental(K: np.ndarray, a: pycolmap.Image, b: pycolmap.Image) -> np.ndarray:
    rel = b.cam_from_world() * a.cam_from_world().inverse()
    t = rel.translation
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(K)
    return Ki.T @ tx @ rel.rotation.matrix() @ Ki


def test_verified_pairs_agree_with_ground_truth(still_life: Path, still_life_ws: Workspace):
    cfg = load_config()
    ws = still_life_ws
    f = features.run(still_life / "images", ws, cfg.features)
    m = match.run(ws, cfg.match)
    assert f.skipped and m.skipped  # made by the fixture with the same settings
    assert f.counts["images"] == 20 and f.counts["cameras"] == 1
    assert f.counts["keypoints_min"] > 2000
    assert m.counts["verified_pairs"] >= 160  # of 190 pairs
    assert m.counts["images_without_verified_pair"] == 0

    gt = pycolmap.Reconstruction(still_life / "gt" / "sparse")
    by_name = {im.name: im for im in gt.images.values()}
    K = next(iter(gt.cameras.values())).calibration_matrix()
    good_pairs, bad_pairs, neighbour_inliers = 0, 0, []
    with open_database(ws.database_path) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        for pid, g in zip(*db.read_two_view_geometries(), strict=True):
            i, j = pycolmap.pair_id_to_image_pair(pid)
            if len(g.inlier_matches) < 15:
                continue
            k1, k2 = db.read_keypoints(i)[:, :2], db.read_keypoints(j)[:, :2]
            x1 = np.c_[k1[g.inlier_matches[:, 0]], np.ones(len(g.inlier_matches))]
            x2 = np.c_[k2[g.inlier_matches[:, 1]], np.ones(len(g.inlier_matches))]
            lines = x1 @ _fundamental(K, by_name[names[i]], by_name[names[j]]).T
            dist_px = np.abs((lines * x2).sum(1)) / np.linalg.norm(lines[:, :2], axis=1)
            if np.mean(dist_px < 2.0) >= 0.5:
                good_pairs += 1
            else:
                bad_pairs += 1
            if abs(i - j) in (1, 19):
                neighbour_inliers.append(len(g.inlier_matches))
                assert np.median(dist_px) < 0.5, (names[i], names[j])
    # a pair is wrong when most of its inliers are off the true epipolar lines
    assert bad_pairs <= 0.05 * (good_pairs + bad_pairs)
    assert len(neighbour_inliers) == 20 and min(neighbour_inliers) >= 200
