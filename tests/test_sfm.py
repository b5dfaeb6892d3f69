"""Orientation: the native engine on seeded synthetic scenes, the stage, known poses, errors."""

from __future__ import annotations

import dataclasses
import json
import logging
import re
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from mvs_cli.cli import cli
from mvs_cli.config import SfmEngine, load_config
from mvs_cli.errors import ConfigError, MissingInputError, NoInitialPairError, UserInputError
from mvs_cli.eval.sfm import compare_models
from mvs_cli.io.colmap_model import load_model
from mvs_cli.io.database import open_database
from mvs_cli.sfm.data import load_match_graph
from mvs_cli.sfm.export import mapper_reconstruction
from mvs_cli.sfm.mapper import NativeMapper
from mvs_cli.stages import features, match, sfm
from mvs_cli.workspace import Workspace

from conftest import dataset, planar_views, write_views

CFG = load_config().sfm


def synthetic_db(
    path: Path,
    num_images: int = 12,
    seed: int = 1,
    outlier_ratio: float = 0.1,
    focal_error: float = 1.08,
) -> pycolmap.Reconstruction:
    """A pycolmap synthetic scene (0.5 px keypoint noise) written to ``path``; a fraction of
    wrong matches is injected into every verified pair, and the camera's focal length prior is
    off by ``focal_error``. Returns the ground-truth reconstruction."""
    pycolmap.set_random_seed(seed)
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs, opts.num_cameras_per_rig = 1, 1
    opts.num_frames_per_rig = num_images
    opts.num_points3D = 400
    with open_database(path) as db:
        gt = pycolmap.synthesize_dataset(opts, db)
        noise = pycolmap.SyntheticNoiseOptions()
        noise.point2D_stddev = 0.5
        pycolmap.synthesize_noise(noise, gt, db)
        rng = np.random.default_rng(seed)
        n_kp = {im.image_id: len(db.read_keypoints(im.image_id)) for im in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
        for pid, g in zip(pair_ids, geoms, strict=True):
            i, j = pycolmap.pair_id_to_image_pair(pid)
            m = np.asarray(g.inlier_matches)
            k = int(outlier_ratio * len(m))
            wrong = np.c_[rng.integers(0, n_kp[i], k), rng.integers(0, n_kp[j], k)]
            g.inlier_matches = np.concatenate([m, wrong]).astype(np.uint32)
            db.update_two_view_geometry(i, j, g)
        cam = db.read_camera(1)
        cam.params = [cam.params[0] * focal_error, *list(cam.params)[1:]]
        db.update_camera(cam)
    return gt


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> tuple[Path, pycolmap.Reconstruction]:
    path = tmp_path_factory.mktemp("synth") / "database.db"
    return path, synthetic_db(path)


def test_native_registers_all_with_small_errors(synth):
    path, gt = synth
    graph = load_match_graph(path)
    mapper = NativeMapper(graph, CFG)
    (model,) = mapper.run()
    rec = mapper_reconstruction(mapper, model)
    assert rec.num_reg_images() == 12
    c = compare_models(gt, rec)
    assert c.pairs.rotation_median_deg < 0.1 and c.pairs.rotation_max_deg < 0.3
    assert c.pairs.direction_median_deg < 0.5
    true_f = next(iter(gt.cameras.values())).params[0]
    assert next(iter(rec.cameras.values())).params[0] == pytest.approx(true_f, rel=0.01)
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 1.0
    # the injected wrong matches are not in the model: 400 true points at most
    assert 300 <= rec.num_points3D() <= 400
    for im in rec.images.values():  # rotations are orthonormal
        R = im.cam_from_world().rotation.matrix()
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)


def _split_in_two(path: Path, num_shared_points: int = 20) -> pycolmap.Reconstruction:
    """A synthetic scene in two overlapping groups: images 1-6 match each other on one half of
    the points, images 8-12 on the other half, image 7 sees and matches both halves, and
    ``num_shared_points`` points are matched in every image (too few for an image of one group
    to register into the other group's model)."""
    gt = synthetic_db(path, num_images=12, seed=3, outlier_ratio=0.0, focal_error=1.0)
    ids = sorted(gt.images)
    group_a, shared, group_b = set(ids[:6]), {ids[6]}, set(ids[7:])
    rng = np.random.default_rng(0)
    points = np.array(sorted(gt.points3D))
    side = dict(zip(points.tolist(), rng.choice(["A", "B"], len(points)), strict=True))
    for p in rng.choice(points, num_shared_points, replace=False).tolist():
        side[p] = "both"
    point_of = {
        i: np.array([p.point3D_id if p.has_point3D() else -1 for p in gt.images[i].points2D])
        for i in ids
    }
    with open_database(path) as db:
        pair_ids, geoms = db.read_two_view_geometries()
        for pid, geom in zip(pair_ids, geoms, strict=True):
            i, j = pycolmap.pair_id_to_image_pair(pid)
            m = np.asarray(geom.inlier_matches)
            sides = np.array([side.get(int(p), "") for p in point_of[i][m[:, 0]]])
            in_a = {i, j} <= group_a | shared
            in_b = {i, j} <= group_b | shared
            keep = (sides == "both") | ((sides == "A") & in_a) | ((sides == "B") & in_b)
            geom.inlier_matches = m[keep].astype(np.uint32)
            db.update_two_view_geometry(i, j, geom)
    return gt


def test_two_overlapping_groups_end_in_one_model(tmp_path: Path):
    path = tmp_path / "database.db"
    gt = _split_in_two(path)
    graph = load_match_graph(path)
    # without merging (and without the relaxed retry, which can join these too): two models,
    # each image of one group seeing too few of the other's points
    alone = dataclasses.replace(CFG, reg_relaxed_min_num_inliers=0)
    split = NativeMapper(graph, dataclasses.replace(alone, merge_models=False)).run()
    assert sorted(m.num_images for m in split) == [6, 6]
    assert NativeMapper(graph, CFG).run()[0].num_images == 12  # the defaults
    mapper = NativeMapper(graph, alone)  # merged
    (model,) = mapper.run()
    rec = mapper_reconstruction(mapper, model)
    assert rec.num_reg_images() == 12
    c = compare_models(gt, rec)
    assert c.pairs.rotation_median_deg < 0.1 and c.pairs.rotation_max_deg < 0.3, c.pairs
    assert c.position_max_rel < 0.01
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 1.0


def test_models_that_disagree_are_not_merged(tmp_path: Path):
    """The same split, with the orientation check made impossible to pass: two models."""
    path = tmp_path / "database.db"
    _split_in_two(path)
    graph = load_match_graph(path)
    strict = dataclasses.replace(CFG, merge_max_rotation_deg=1e-9, reg_relaxed_min_num_inliers=0)
    assert sorted(m.num_images for m in NativeMapper(graph, strict).run()) == [6, 6]


def test_an_image_seeing_few_points_is_registered_when_its_pairs_agree(tmp_path: Path):
    """The last image keeps the matches of 22 points only: fewer than the registration's 30
    inliers, enough for the relaxed retry, whose pose is then checked against its pairs."""
    path = tmp_path / "database.db"
    gt = synthetic_db(path, num_images=12, seed=5, outlier_ratio=0.0, focal_error=1.0)
    last = max(gt.images)
    rng = np.random.default_rng(1)
    few = set(rng.choice(sorted(gt.points3D), 22, replace=False).tolist())
    point_of = np.array([p.point3D_id if p.has_point3D() else -1 for p in gt.images[last].points2D])
    with open_database(path) as db:
        pair_ids, geoms = db.read_two_view_geometries()
        for pid, geom in zip(pair_ids, geoms, strict=True):
            i, j = pycolmap.pair_id_to_image_pair(pid)
            if last not in (i, j):
                continue
            m = np.asarray(geom.inlier_matches)
            col = 0 if i == last else 1
            geom.inlier_matches = m[np.isin(point_of[m[:, col]], list(few))].astype(np.uint32)
            db.update_two_view_geometry(i, j, geom)
    graph = load_match_graph(path)
    strict = dataclasses.replace(CFG, reg_relaxed_min_num_inliers=0)
    assert max(m.num_images for m in NativeMapper(graph, strict).run()) == 11
    mapper = NativeMapper(graph, CFG)
    (model,) = mapper.run()
    assert model.num_images == 12
    c = compare_models(gt, mapper_reconstruction(mapper, model))
    (err,) = [e.rotation_error_deg for e in c.per_image if e.name == gt.images[last].name]
    assert err < 0.2 and c.pairs.rotation_median_deg < 0.1
    # a pose turned by 5 degrees does not agree with the image's pairs
    R5 = pycolmap.Rotation3d(np.deg2rad([0.0, 5.0, 0.0])).matrix()
    good = model.poses[last].copy()
    assert mapper.reg.agrees_with_pairs(model, last, CFG.reg_relaxed_max_rotation_deg)
    model.poses[last] = np.c_[R5 @ good[:, :3], good[:, 3]]
    assert not mapper.reg.agrees_with_pairs(model, last, CFG.reg_relaxed_max_rotation_deg)


def test_principal_point_is_refined_where_the_model_determines_it(synth, caplog):
    """Twelve views of 400 points with 0.5 px noise pin the principal point down to about a
    pixel: the last adjustment frees it by default and it ends near the truth. With the bound
    at 0, or one the model does not meet, it stays at the image centre; the
    ``refine_principal_point_last`` switch frees it whatever its spread."""
    path, gt = synth
    graph = load_match_graph(path)
    centre = np.asarray(graph.cameras[1].params[1:3])
    true_pp = np.asarray(next(iter(gt.cameras.values())).params[1:3])
    cam = graph.cameras[1]
    with caplog.at_level(logging.INFO, logger="mvs_cli.sfm.bundle"):
        auto = NativeMapper(graph, CFG).run()[0]
    pp = np.asarray(auto.cameras[1].params[1:3])
    assert not np.array_equal(pp, centre) and np.abs(pp - true_pp).max() < 2.0
    (line,) = [r.getMessage() for r in caplog.records if "principal point" in r.getMessage()]
    std_px = float(re.search(r"standard deviation ([0-9.]+) px", line).group(1))
    assert "refined" in line and 0.05 < std_px < 2.0
    limit_px = CFG.principal_point_max_std_rel * max(cam.width, cam.height)
    assert f"at most {limit_px:.1f} px" in line
    for rel in (0.0, 0.5 * std_px / max(cam.width, cam.height)):
        fixed = NativeMapper(graph, dataclasses.replace(CFG, principal_point_max_std_rel=rel))
        assert np.array_equal(fixed.run()[0].cameras[1].params[1:3], centre)
    forced = dataclasses.replace(
        CFG, principal_point_max_std_rel=0.0, refine_principal_point_last=True
    )
    model = NativeMapper(graph, forced).run()[0]
    assert np.abs(np.asarray(model.cameras[1].params[1:3]) - true_pp).max() < 2.0


def test_native_is_deterministic(synth):
    path, _ = synth
    graph = load_match_graph(path)
    a = NativeMapper(graph, CFG).run()[0]
    b = NativeMapper(graph, CFG).run()[0]
    assert a.poses.keys() == b.poses.keys()
    for i in a.poses:
        assert np.array_equal(a.poses[i], b.poses[i])


def test_initial_pair_relaxation_follows_the_settings(synth):
    """Far too many inliers asked for: the default relaxation (halving, 4 steps) never gets
    down to a pair's count (400 points at most); a steep factor does, at the third level
    (1e6, then 1000, then the floor of 15), and only if that many levels are tried."""
    path, _ = synth
    graph = load_match_graph(path)
    strict = dataclasses.replace(CFG, init_min_num_inliers=1_000_000)
    with pytest.raises(NoInitialPairError, match="no initial image pair found"):
        NativeMapper(graph, strict).run()
    steep = dataclasses.replace(strict, init_relax_factor=0.001)
    (model,) = NativeMapper(graph, steep).run()
    assert model.num_images == 12
    with pytest.raises(NoInitialPairError, match="no initial image pair found"):
        NativeMapper(graph, dataclasses.replace(steep, init_relax_steps=2)).run()


def test_mapper_settings_defaults_and_checks():
    s = load_config().sfm
    assert (s.init_min_num_points, s.init_relax_steps, s.init_relax_factor) == (50, 4, 0.5)
    assert (s.init_relax_min_num_inliers, s.abs_pose_ransac_min_inlier_ratio) == (15, 0.1)
    assert (s.tri_num_passes, s.global_ba_first_images) == (2, 5)
    assert (s.ba_interim_min_track_length, s.ba_interim_track_min_images) == (3, 4)
    assert s.ba_single_thread_max_residuals == 50_000
    bad = {
        "init_min_num_points": (0, ">= 1"),
        "init_relax_steps": (0, ">= 1"),
        "init_relax_factor": (1.5, r"in \(0, 1\]"),
        "init_relax_min_num_inliers": (4, ">= 5"),
        "abs_pose_ransac_min_inlier_ratio": (0, r"in \(0, 1\]"),
        "tri_num_passes": (0, ">= 1"),
        "global_ba_first_images": (-1, ">= 0"),
        "ba_interim_min_track_length": (1, ">= 2"),
        "ba_interim_track_min_images": (1, ">= 2"),
        "ba_single_thread_max_residuals": (-1, ">= 0"),
        "principal_point_max_std_rel": (1.0, r"in \[0, 1\)"),
    }
    for key, (value, rule) in bad.items():
        with pytest.raises(ConfigError, match=rf"sfm\.{key} = .* must be {rule}"):
            load_config(overrides={"sfm": {key: value}})
    assert load_config(overrides={"sfm": {"init_relax_factor": 1}}).sfm.init_relax_factor == 1.0


def test_disconnected_groups_give_two_models(tmp_path: Path):
    path = tmp_path / "database.db"
    synthetic_db(path, num_images=12, outlier_ratio=0.0)
    with open_database(path) as db:
        for pid in db.read_two_view_geometries()[0]:
            i, j = pycolmap.pair_id_to_image_pair(pid)
            if (i <= 6) != (j <= 6):
                db.delete_two_view_geometry(i, j)
    graph = load_match_graph(path)
    mapper = NativeMapper(graph, CFG)
    calls: list[tuple[int, bool]] = []
    adjust = mapper.ba.global_ba

    def spy(model, final=False):
        calls.append((id(model), final))
        adjust(model, final=final)

    mapper.ba.global_ba = spy
    models = mapper.run()
    assert [m.num_images for m in models] == [6, 6]
    assert {frozenset(m.poses) for m in models} == {frozenset(range(1, 7)), frozenset(range(7, 13))}
    # the second model, which holds no image of the first, is kept as it was grown (not built
    # a second time), and each model's last global adjustment is its one final adjustment
    for m in models:
        mine = [final for k, final in calls if k == id(m)]
        assert mine[-1] and mine.count(True) == 1, mine
    assert len({k for k, _ in calls}) == 2


def test_no_pair_allows_a_pose(tmp_path: Path):
    """Planar views only yield homographies: no initial pair, a message saying what to try."""
    images = tmp_path / "images"
    write_views(images, planar_views(4, (320, 240)))
    ws = Workspace(tmp_path / "ws")
    cfg = load_config()
    features.run(images, ws, cfg.features)
    match.run(ws, cfg.match)
    with pytest.raises(UserInputError, match="pose|initial"):
        sfm.run(ws, cfg.sfm)
    res = CliRunner().invoke(cli, ["sfm", str(ws.root)])
    assert res.exit_code == 2 and "try" in res.stderr and "Traceback" not in res.stderr
    assert not ws.sparse_dir("native", 0).exists()


def test_stage_needs_matches(tmp_path: Path):
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(MissingInputError, match="run `mvs features"):
        sfm.run(ws, CFG)
    images = tmp_path / "images"
    write_views(images, planar_views(2, (200, 150)))
    features.run(images, ws, load_config().features)
    with pytest.raises(MissingInputError, match=r"run `mvs match .*` before `mvs sfm`"):
        sfm.run(ws, CFG)


@pytest.mark.slow
def test_sample_scene_both_engines(still_life: Path, still_life_copy: Workspace):
    ws = still_life_copy
    gt = load_model(still_life / "gt" / "sparse")
    errors = {}
    for engine in (SfmEngine.PYCOLMAP, SfmEngine.GLOBAL, SfmEngine.NATIVE):
        res = sfm.run(ws, dataclasses.replace(CFG, engine=engine))
        assert res.counts["registered_images"] == 20 and res.counts["models"] == 1
        c = compare_models(gt, load_model(ws.sparse_dir(engine.value, 0)))
        errors[engine] = c.pairs.rotation_median_deg
        assert c.pairs.rotation_max_deg < 0.2
        assert c.position_max_rel < 0.01
    best_reference = min(errors[SfmEngine.PYCOLMAP], errors[SfmEngine.GLOBAL])
    assert errors[SfmEngine.NATIVE] <= best_reference + 0.05, errors
    assert errors[SfmEngine.NATIVE] < 0.05
    rec = ws.record("sfm")
    assert rec.details.engine == "native" and rec.counts["mean_reprojection_error_px"] < 1.0
    # every point's error is written (COLMAP's tools read it; -1 would show as no error)
    for engine in ("native", "pycolmap", "global"):
        errors = np.array([p.error for p in load_model(ws.sparse_dir(engine, 0)).points3D.values()])
        assert (errors > 0).all(), engine
    errors = np.array([p.error for p in load_model(ws.sparse_dir("native", 0)).points3D.values()])
    assert errors.mean() == pytest.approx(rec.counts["mean_reprojection_error_px"], abs=1e-3)
    assert sfm.run(ws, CFG).skipped  # same inputs and settings

    runner = CliRunner()
    res = runner.invoke(
        cli,
        [
            "sfm-eval",
            str(ws.sparse_dir("native", 0)),
            "--gt",
            str(still_life / "gt" / "sparse"),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["num_common"] == 20 and data["pairs"]["auc"]["5"] > 0.95
    res = runner.invoke(
        cli,
        [
            "sfm-compare",
            str(ws.sparse_dir("native", 0)),
            str(ws.sparse_dir("pycolmap", 0)),
            "--max-rotation-deg",
            "1e-6",
        ],
    )
    assert res.exit_code == 1 and "exceeded" in res.stdout
    # against both references at once, and `mvs sfm --check` (every engine is up to date)
    res = runner.invoke(
        cli,
        [
            "sfm-compare",
            *(str(ws.sparse_dir(e, 0)) for e in ("native", "pycolmap", "global")),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    rows = json.loads(res.stdout)
    assert [Path(r["model"]).parent.name for r in rows] == ["pycolmap", "global"]
    assert all(r["num_common"] == 20 for r in rows)
    res = runner.invoke(cli, ["sfm", str(ws.root), "--check"])
    assert res.exit_code == 0, res.output
    assert "native against" not in res.output
    assert "pycolmap vs native" in res.output and "global vs native" in res.output
    check = ws.details("sfm").check
    assert check["compared"] == ["pycolmap", "global"]
    # the stage owns WS/sparse: an engine's models made from another database go when it runs
    (ws.sparse_dir("pycolmap").parent / "made_from.json").write_text('{"features": "old"}')
    sfm.run(ws, CFG, force=True)
    assert ws.sparse_engines() == ["global", "native"]


@pytest.mark.slow
def test_known_poses_on_sample_scene(still_life: Path, still_life_copy: Workspace):
    ws = still_life_copy
    gt_dir = still_life / "gt" / "sparse"
    res = sfm.run(ws, CFG, known_poses=gt_dir)
    assert res.counts["registered_images"] == 20
    assert res.counts["points3D"] > 5000
    assert res.counts["mean_reprojection_error_px"] < 0.5
    rec = load_model(ws.sparse_dir("native", 0))
    gt = load_model(gt_dir)
    gt_by_name = {im.name: im for im in gt.images.values()}
    for im in rec.images.values():  # poses and intrinsics are exactly the given ones
        ref = gt_by_name[im.name]
        assert np.allclose(im.cam_from_world().matrix(), ref.cam_from_world().matrix())
        assert np.allclose(rec.camera(im.camera_id).params, gt.camera(ref.camera_id).params)
    # the points lie on the ground-truth surface
    from mvs_cli.o3d import open3d

    o3d = open3d()
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(
        o3d.io.read_triangle_mesh(str(still_life / "gt" / "mesh.ply"))
    )
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    xyz = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float32)
    dist = scene.compute_distance(o3d.core.Tensor(xyz)).numpy()
    assert np.median(dist) < 0.002 and np.quantile(dist, 0.95) < 0.02


def test_known_poses_bad_input(still_life_copy: Workspace, tmp_path: Path):
    with pytest.raises(UserInputError, match="--known-poses"):
        sfm.run(still_life_copy, CFG, known_poses=tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    res = CliRunner().invoke(
        cli, ["sfm", str(still_life_copy.root), "--known-poses", str(tmp_path / "empty")]
    )
    assert res.exit_code == 2 and "--known-poses" in res.stderr


@pytest.mark.real
def test_temple_against_ground_truth(tmp_path: Path):
    images = dataset("middlebury_mview_templeSparseRing")
    ws = Workspace(tmp_path / "ws")
    cfg = load_config()
    features.run(images, ws, cfg.features)
    match.run(ws, cfg.match)
    res = sfm.run(ws, cfg.sfm)
    assert res.counts["registered_images"] >= 13  # pycolmap: 13 of 16
    c = compare_models(load_model(images / "gt_colmap"), load_model(ws.sparse_dir("native", 0)))
    assert c.pairs.rotation_median_deg < 1.0  # pycolmap: 0.89 deg here
    assert c.pairs.auc[5] > 0.7


def test_images_without_matches(tmp_path: Path):
    """Two unrelated images: matching verifies no pair; sfm says there is nothing to orient."""
    rng = np.random.default_rng(3)
    images = tmp_path / "images"
    noise = [
        np.repeat(rng.integers(0, 255, (240, 320, 1), dtype=np.uint8), 3, axis=2) for _ in range(2)
    ]
    write_views(images, noise)
    ws = Workspace(tmp_path / "ws")
    cfg = load_config()
    features.run(images, ws, cfg.features)
    assert match.run(ws, cfg.match).counts["verified_pairs"] == 0
    res = CliRunner().invoke(cli, ["sfm", str(ws.root)])
    assert res.exit_code == 2
    assert "verified matches: nothing to orient" in res.stderr


@pytest.mark.slow
def test_the_default_settings_give_the_same_model_on_every_run(still_life_ws, tmp_path):
    """Bit for bit: a rerun, a batch or a Dask run must not depend on thread timing."""
    import shutil

    from mvs_cli.config import load_config
    from mvs_cli.stages import sfm
    from mvs_cli.workspace import Workspace

    files = []
    for k in range(2):
        shutil.copytree(still_life_ws.root, tmp_path / f"ws{k}")
        ws = Workspace(tmp_path / f"ws{k}")
        sfm.run(ws, load_config().sfm)
        folder = ws.sparse_dir("native")
        files.append({p.name: p.read_bytes() for p in sorted(folder.glob("*.bin"))})
    assert files[0] == files[1] and "images.bin" in files[0]
