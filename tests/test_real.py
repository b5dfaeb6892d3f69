"""End to end on real images from ../shared/datasets (skipped, with the reason, when absent).

Reference figures (BENCHMARKS.md): COLMAP's defaults give 35 verified pairs on temple and 229 on
lund; pycolmap's mapper registers 13 of temple's 16 images from either database.
"""

from pathlib import Path

import pycolmap
import pytest

from mvs_cli.config import load_config
from mvs_cli.io.database import match_summary
from mvs_cli.stages import features, match, sfm
from mvs_cli.workspace import Workspace

from conftest import dataset

pytestmark = pytest.mark.real
CFG = load_config()


def _features_and_match(images: Path, ws: Workspace):
    f = features.run(images, ws, CFG.features)
    m = match.run(ws, CFG.match)
    return f, m


def test_temple_sparse_ring(tmp_path: Path):
    images = dataset("middlebury_mview_templeSparseRing")
    ws = Workspace(tmp_path / "ws")
    f, m = _features_and_match(images, ws)
    assert f.counts["images"] == 16 and f.counts["cameras"] == 1
    assert f.counts["skipped"] == 7  # README, SOURCE, par/ang and gt_colmap text files
    assert 1300 <= f.counts["keypoints_mean"] <= 1700
    assert m.counts["verified_pairs"] >= 32  # 0.9 x COLMAP's 35
    assert m.counts["images_without_verified_pair"] == 0
    pycolmap.set_random_seed(0)
    models = pycolmap.incremental_mapping(ws.database_path, images, tmp_path / "sparse")
    assert max(r.num_reg_images() for r in models.values()) >= 12


def test_lund_sequence(tmp_path: Path):
    images = dataset("opensfm_lund/images")
    ws = Workspace(tmp_path / "ws")
    f, m = _features_and_match(images, ws)
    assert f.counts["images"] == 29 and f.counts["cameras"] == 1
    (cam,) = ws.details("features").cameras
    assert cam.focal_source == "exif_35mm"
    assert cam.params[0] == pytest.approx(35 / 36 * 1024, abs=0.1)
    assert m.counts["verified_pairs"] >= 206  # 0.9 x COLMAP's 229
    summary = match_summary(ws.database_path)
    assert summary.images_without_verified_pair == ()
    # orientation: pycolmap's mapper is erratic here (2, 11 or 28 of 29); ours is not
    res = sfm.run(ws, CFG.sfm)
    assert res.counts["registered_images"] >= 27
    assert res.counts["mean_reprojection_error_px"] < 1.0
