"""Dense stages end to end: the sample scene on its true cameras (undistort, depth, scores,
COLMAP's fusion of our maps, reruns), bad input through the CLI, one Middlebury pair."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from mvs_cli.cli import cli
from mvs_cli.config import load_config
from mvs_cli.dense.colmap_io import read_colmap_array
from mvs_cli.errors import MissingInputError, NoDepthViewsError
from mvs_cli.eval.depth import evaluate_workspace, summarise
from mvs_cli.stages import depth, sfm, undistort
from mvs_cli.workspace import Workspace

from conftest import dataset

pytestmark = pytest.mark.slow  # the whole-pipeline tier

VIEWS = ["view_003.png", "view_004.png", "view_005.png", "view_006.png", "view_007.png"]


@pytest.fixture(scope="module")
def dense_ws(still_life: Path, still_life_ws: Workspace, tmp_path_factory) -> Workspace:
    """A copy of the sample workspace on its true cameras, undistorted, with depth maps of
    five neighbouring views (three sources each)."""
    root = tmp_path_factory.mktemp("dense") / "ws"
    shutil.copytree(still_life_ws.root, root)
    ws = Workspace(root)
    cfg = load_config()
    sfm.run(ws, cfg.sfm, known_poses=still_life / "gt" / "sparse")
    undistort.run(ws, cfg.undistort)
    depth.run(ws, dataclasses.replace(cfg.depth, num_sources=3), names=VIEWS)
    return ws


@pytest.fixture
def dense_copy(dense_ws: Workspace, tmp_path: Path) -> Workspace:
    """A copy of ``dense_ws`` for a test that changes it (the maps are kept: their
    fingerprints hash content, not file times)."""
    shutil.copytree(dense_ws.root, tmp_path / "ws")
    return Workspace(tmp_path / "ws")


def test_undistort_writes_pinhole_images_and_model(dense_ws: Workspace):
    rec = pycolmap.Reconstruction(str(dense_ws.dense_sparse_dir))
    assert rec.num_reg_images() == 20
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"}
    assert len(list(dense_ws.dense_images_dir.glob("*.png"))) == 20


def test_depth_maps_of_the_sample_scene_meet_the_accuracy_target(dense_ws, still_life):
    scores = evaluate_workspace(dense_ws, still_life / "gt" / "depth")
    assert sorted(s.name for s in scores) == VIEWS
    mean = summarise(scores)
    # The target (>= 90 % within 1 % at >= 80 % completeness) is for all 20 views with
    # 5 sources each (make bench-depth: 0.99 at 0.82). Here only five views are computed, so
    # a view's sources outside them cannot confirm its depths: completeness is lower.
    assert mean["accuracy"]["1%"] >= 0.95, mean
    assert mean["completeness"] >= 0.55, mean


def test_depth_files_hold_maps_camera_preview_and_colmap_layout(dense_ws: Workspace):
    name = VIEWS[1]
    with np.load(dense_ws.depth_path(name)) as f:
        d, n, c = f["depth"], f["normal"], f["confidence"]
        assert d.shape == (480, 640) and d.dtype == np.float32
        assert n.shape == (480, 640, 3) and c.shape == d.shape
        assert list(f["size"]) == [640, 480]
        assert f["K"].shape == (3, 3) and f["cam_from_world"].shape == (3, 4)
    valid = d > 0
    assert np.allclose(np.linalg.norm(n[valid], axis=1), 1, atol=1e-3)
    assert (n[valid][:, 2] < 0).mean() > 0.99  # facing the camera
    assert ((c > 0) == valid).all() and c.max() <= 1
    assert dense_ws.depth_preview_path(name).is_file()
    np.testing.assert_array_equal(read_colmap_array(dense_ws.colmap_depth_path(name)), d)
    cfg = (dense_ws.stereo_dir / "fusion.cfg").read_text().split()
    assert cfg == VIEWS


def test_colmap_fusion_reads_our_depth_maps(dense_ws: Workspace, tmp_path: Path):
    out = tmp_path / "fused.ply"
    pycolmap.stereo_fusion(
        str(out),
        str(dense_ws.dense_dir),
        workspace_format="COLMAP",
        input_type="geometric",
        output_type="PLY",
    )
    import trimesh

    cloud = trimesh.load(out)
    assert len(cloud.vertices) > 10_000


def test_rerun_skips_and_a_filter_change_keeps_the_patchmatch_results(dense_copy: Workspace):
    cfg = dataclasses.replace(load_config().depth, num_sources=3)
    res = depth.run(dense_copy, cfg, names=VIEWS)
    assert res.skipped
    raw = dense_copy.depth_raw_path(VIEWS[0])
    before = raw.stat().st_mtime_ns
    res = depth.run(dense_copy, dataclasses.replace(cfg, max_cost=0.6), names=VIEWS)
    assert not res.skipped and res.counts["computed"] == 0
    assert raw.stat().st_mtime_ns == before


def test_no_overlap_is_a_clear_error(dense_copy: Workspace):
    cfg = dataclasses.replace(load_config().depth, min_source_points=10**6)
    with pytest.raises(NoDepthViewsError, match="can get a depth map"):
        depth.run(dense_copy, cfg, names=VIEWS[:1])


def test_cli_bad_input(tmp_path: Path, still_life_copy: Workspace):
    runner = CliRunner()
    ws = still_life_copy.root
    shutil.rmtree(ws / "sparse", ignore_errors=True)
    Workspace(ws).invalidate("sfm")
    r = runner.invoke(cli, ["undistort", str(ws)])
    assert r.exit_code == 2 and "mvs sfm" in r.output and "Traceback" not in r.output
    r = runner.invoke(cli, ["depth", str(ws)])
    assert r.exit_code == 2 and "mvs undistort" in r.output
    r = runner.invoke(cli, ["depth-eval", str(ws), "--gt-depth", str(tmp_path / "none")])
    assert r.exit_code == 2 and "--gt-depth" in r.output
    with pytest.raises(MissingInputError):
        depth.run(Workspace(tmp_path / "empty"), load_config().depth)


def test_cli_depth_eval_reports_means(dense_ws: Workspace, still_life: Path):
    """A row per view, then the mean of each column (the median for the median error), as
    the library computes them."""
    gt = still_life / "gt" / "depth"
    r = CliRunner().invoke(cli, ["depth-eval", str(dense_ws.root), "--gt-depth", str(gt)])
    assert r.exit_code == 0, r.output
    head, *body, last = [ln.split() for ln in r.output.strip().splitlines()]
    assert " ".join(head) == (
        "view complete within 0.5% within 1% within 2% acc 0.5% acc 1% acc 2% med rel err"
    )
    assert sorted(row[0] for row in body) == VIEWS and last[0] == "mean"
    views = np.array([[float(x) for x in row[1:]] for row in body])
    mean = np.array([float(x) for x in last[1:]])
    assert views.shape == (len(VIEWS), 8) and mean.shape == (8,)
    # printed to 3 decimals (the median error to 4): a mean of rounded values is within 1e-3
    np.testing.assert_allclose(mean[:7], views[:, :7].mean(axis=0), atol=1e-3)
    assert mean[7] == pytest.approx(np.median(views[:, 7]), abs=1e-4)
    m = summarise(evaluate_workspace(dense_ws, gt))
    want = [m["completeness"], *m["within"].values(), *m["accuracy"].values()]
    np.testing.assert_allclose(mean, [*want, m["median_rel_error"]], atol=6e-4)
    assert mean[5] >= 0.95  # accuracy within 1 %, as in the test of the target above


@pytest.mark.real
def test_middlebury_pair_beats_a_bound(tmp_path: Path):
    from mvs_cli.eval import stereo

    data = dataset("middlebury_stereo_2014_trainingQ")
    # a pair of fold B: the two-view settings were not chosen on it (stereo.TUNED_ON)
    assert "Motorcycle" not in stereo.TUNED_ON
    (result,) = stereo.evaluate(data, tmp_path, load_config(), scenes=["Motorcycle"])
    # OpenCV's StereoSGBM gives 0.215 / 0.128 here (missing counted bad); we gave 0.112.
    assert result.bad2_all < 0.15, result
    assert result.bad2_nonocc < 0.10, result

    # `mvs stereo` on the same pair, with its calib.txt alone (no orientation): as good
    from mvs_cli.rig.twoview import StereoOptions, run

    scene = data / "Motorcycle"
    out = tmp_path / "stereo"
    run(
        scene / "im0.png",
        scene / "im1.png",
        out,
        StereoOptions(),
        load_config().depth,
        calib_path=scene / "calib.txt",
    )
    disp = stereo.read_pfm(out / "disparity.pfm")
    disp[~np.isfinite(disp)] = np.nan
    ours = stereo.bad_pixels(disp, stereo.read_pfm(scene / "disp0GT.pfm"), None)
    assert ours <= result.bad2_all, (ours, result.bad2_all)


def test_fuse_engine_colmap_agrees_with_our_fusion(dense_copy: Workspace):
    from mvs_cli.stages import fuse

    res = fuse.run_colmap(dense_copy, load_config().fuse)
    c = res.counts
    assert dense_copy.colmap_fused_path.is_file()
    assert c["colmap_points_in_region"] > 10_000, c
    # COLMAP's fused points lie on our TSDF surface (within a voxel), and ours near theirs.
    assert c["colmap_to_ours_median_voxels"] < 1.0, c
    assert c["ours_to_colmap_median_voxels"] < 2.0, c


def test_one_view_alone_is_checked_against_its_computed_sources(dense_copy: Workspace):
    cfg = dataclasses.replace(load_config().depth, num_sources=3)
    name = VIEWS[2]
    with np.load(dense_copy.depth_path(name)) as f:
        before = f["depth"].copy()
    res = depth.run(dense_copy, cfg, force=True, names=[name])
    assert res.counts["computed"] == 1
    with np.load(dense_copy.depth_path(name)) as f:
        np.testing.assert_array_equal(f["depth"], before)  # same sources, same filter
    assert (dense_copy.stereo_dir / "fusion.cfg").read_text().split() == VIEWS


def test_a_damaged_result_is_computed_again(dense_copy: Workspace):
    cfg = dataclasses.replace(load_config().depth, num_sources=3)
    dense_copy.depth_raw_path(VIEWS[4]).write_bytes(b"not a zip")
    res = depth.run(dense_copy, dataclasses.replace(cfg, max_cost=0.79), names=VIEWS)
    assert res.counts["computed"] == 1
    assert dense_copy.load_depth_map(VIEWS[4], raw=True).fingerprint


def test_a_deleted_depth_map_is_made_again_alone(dense_copy: Workspace):
    """Up to date means the outputs are as the stage left them: a deleted map makes the depth
    stage run again, which refilters that view only (its raw map is current), and fusion
    refuses the stale set meanwhile."""
    from mvs_cli.stages import fuse

    cfg = dataclasses.replace(load_config().depth, num_sources=3)
    name = VIEWS[1]
    before = dense_copy.load_depth_map(name).depth
    untouched = dense_copy.depth_path(VIEWS[0]).stat().st_mtime_ns
    dense_copy.depth_path(name).unlink()
    with pytest.raises(MissingInputError, match="changed since `mvs depth` made them"):
        fuse.run(dense_copy, load_config().fuse)
    res = depth.run(dense_copy, cfg, names=VIEWS)
    assert not res.skipped and res.counts["computed"] == 0  # no PatchMatch again
    np.testing.assert_array_equal(dense_copy.load_depth_map(name).depth, before)
    assert dense_copy.depth_path(VIEWS[0]).stat().st_mtime_ns == untouched
    assert depth.run(dense_copy, cfg, names=VIEWS).skipped


def test_a_lost_colmap_layout_is_written_again(dense_copy: Workspace):
    """The stereo layout is the depth stage's output too: without it (undistort replaces
    WS/dense) the views are refiltered, though their maps are current."""
    cfg = dataclasses.replace(load_config().depth, num_sources=3)
    shutil.rmtree(dense_copy.stereo_dir)
    res = depth.run(dense_copy, cfg, names=VIEWS)
    assert not res.skipped and res.counts["computed"] == 0
    for name in VIEWS:
        d = read_colmap_array(dense_copy.colmap_depth_path(name))
        np.testing.assert_array_equal(d, dense_copy.load_depth_map(name, maps=()).depth)
