"""Depth that does not depend on where the sparse points happen to be (issue 24): a small
rectified pair whose triangulation angles are all under 1.5 deg, through the whole pipeline
(features, matching, ``sfm --known-poses``, undistortion, depth), with and without sparse
points; and a multi-view scene whose sparse points are cut to one side."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvs_cli.config import load_config
from mvs_cli.eval import stereo
from mvs_cli.io.pfm import write_pfm

from conftest import texture  # isort: skip

pytestmark = pytest.mark.slow  # the whole-pipeline tier

W, H, F_PX, BASELINE = 400, 300, 800.0, 10.0
BACK = (5.0, 4.0)  # the background plane's disparity: 5 px at the left border, 9 at the right
NEAR_D = 18.0
NEAR = (slice(100, 200), slice(150, 260))  # rows, columns of the near square in the left view


def _write_small_pair(folder: Path) -> np.ndarray:
    """A Middlebury-style folder (im0, im1, calib.txt, disp0GT.pfm, gt_colmap) of a slanted
    background plane (disparity 5-9 px) and a fronto-parallel square in front (18 px), 400 x
    300 px at f = 800 px: triangulation angles 0.36-1.3 deg. Returns the true left disparity."""
    folder.mkdir(parents=True, exist_ok=True)
    a, b = BACK[0], BACK[1] / W  # d(u) = a + b * u, u the pixel centre (COLMAP's convention)
    far = cv2.resize(texture(1024, seed=11), (W + 40, H), interpolation=cv2.INTER_AREA)
    near = cv2.resize(texture(512, seed=4), (W, H), interpolation=cv2.INTER_AREA)
    u = np.arange(W) + 0.5
    # the background texture is painted on the plane: left pixel u shows texture column u
    left = far[:, :W].copy()
    # a right pixel u' sees the plane point of the left pixel u with u - d(u) = u'
    src_u = (u + a) / (1 - b)
    map_x = np.broadcast_to((src_u - 0.5).astype(np.float32), (H, W)).copy()
    map_y = np.broadcast_to(np.arange(H, dtype=np.float32)[:, None], (H, W)).copy()
    right = cv2.remap(far, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    rows, cols = NEAR
    left[rows, cols] = near[rows, cols]
    d = int(NEAR_D)
    right[rows, cols.start - d : cols.stop - d] = near[rows, cols]
    truth = np.broadcast_to(a + b * u, (H, W)).copy()
    truth[rows, cols] = NEAR_D
    for name, img in (("im0.png", left), ("im1.png", right)):
        cv2.imwrite(str(folder / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    cx, cy = W / 2, H / 2
    (folder / "calib.txt").write_text(
        f"cam0=[{F_PX} 0 {cx} ; 0 {F_PX} {cy} ; 0 0 1]\n"
        f"cam1=[{F_PX} 0 {cx} ; 0 {F_PX} {cy} ; 0 0 1]\n"
        f"doffs=0\nbaseline={BASELINE}\nwidth={W}\nheight={H}\nndisp=32\nisint=0\n"
    )
    write_pfm(folder / "disp0GT.pfm", truth)
    model = folder / "gt_colmap"
    model.mkdir(exist_ok=True)
    (model / "cameras.txt").write_text(
        f"1 PINHOLE {W} {H} {F_PX} {F_PX} {cx} {cy}\n2 PINHOLE {W} {H} {F_PX} {F_PX} {cx} {cy}\n"
    )
    (model / "images.txt").write_text(
        f"1 1 0 0 0 0 0 0 1 im0.png\n\n2 1 0 0 0 {-BASELINE} 0 0 2 im1.png\n\n"
    )
    (model / "points3D.txt").write_text("")
    return truth


@pytest.fixture(scope="module")
def small_pair(tmp_path_factory) -> tuple[Path, np.ndarray]:
    folder = tmp_path_factory.mktemp("small") / "Small"
    return folder, _write_small_pair(folder)


def _depth_errors(work: Path, truth: np.ndarray) -> tuple[float, float]:
    """(fraction of all pixels within 3 % of the true depth, median relative error of the
    pixels with a depth) of im0's map. 3 % of the depth is 0.15-0.27 px of the background's
    disparity, 0.5 px of the square's."""
    from mvs_cli.workspace import Workspace

    z = Workspace(work / "Small").load_depth_map("im0.png").depth
    z_true = F_PX * BASELINE / truth
    rel = np.abs(z - z_true) / z_true
    has = z > 0
    return float((has & (rel <= 0.03)).mean()), float(np.median(rel[has]))


@pytest.mark.parametrize("points", ["narrow points", "no points"])
def test_a_small_low_disparity_pair_gets_its_depth(small_pair, tmp_path: Path, points: str):
    """Every triangulation angle is under 1.5 deg (tri_min_angle_deg): the known-poses
    triangulation keeps the pair's narrow points where it would keep none (or, with
    known_min_points 0, none at all), and the depth stage plans both views from the cameras
    when no point is left. Either way the disparities come back: bad-2.0 and the depth error
    are asserted, not just that a map exists."""
    from mvs_cli.workspace import Workspace

    folder, truth = small_pair
    cfg = load_config()
    if points == "no points":
        cfg = dataclasses.replace(cfg, sfm=dataclasses.replace(cfg.sfm, known_min_points=0))
    result = stereo.evaluate_scene(folder, tmp_path, cfg)
    ws = Workspace(tmp_path / "Small")
    n_points = ws.record("sfm").counts["points3D"]
    depth_counts = ws.record("depth").counts
    if points == "no points":
        assert n_points == 0
        assert depth_counts["views_planned_from_cameras"] == 2
    else:
        assert n_points >= 20
        assert "views_planned_from_cameras" not in depth_counts
    within, median_rel = _depth_errors(tmp_path, truth)
    # SGBM on this pair: see benchmarks; the near square's occluded strip (18 px x 100 rows)
    # and the right border the background leaves the second view through are most of the bad
    assert result.bad2_all < 0.10, result
    assert within > 0.80 and median_rel < 0.01, (within, median_rel)


VIEW = "view_005.png"


@pytest.fixture(scope="module")
def undistorted(still_life: Path, still_life_ws, tmp_path_factory):
    """The sample scene on its true cameras, undistorted (640 x 480)."""
    import shutil

    from mvs_cli.stages import sfm, undistort
    from mvs_cli.workspace import Workspace

    root = tmp_path_factory.mktemp("ranges") / "ws"
    shutil.copytree(still_life_ws.root, root)
    ws = Workspace(root)
    cfg = load_config()
    sfm.run(ws, cfg.sfm, known_poses=still_life / "gt" / "sparse")
    undistort.run(ws, cfg.undistort)
    return ws


def _raw_depth(ws, plan, depth_range, init_range, widen: bool = True):
    from mvs_cli.dense.patchmatch import patchmatch, relative_poses
    from mvs_cli.stages.depth import patchmatch_params

    ref = ws.load_undistorted_gray(plan.ref.name)
    srcs = [ws.load_undistorted_gray(s.name) for s in plan.sources]
    poses = relative_poses(plan.ref.cam_from_world, [s.cam_from_world for s in plan.sources])
    params = dataclasses.replace(patchmatch_params(load_config().depth), widen_piled_bounds=widen)
    return patchmatch(
        ref,
        plan.ref.K,
        srcs,
        [s.K for s in plan.sources],
        poses,
        depth_range,
        params,
        plan.seeds_cam,
        init_range=init_range,
    ).depth


@pytest.mark.parametrize("kept", ["near", "far"])
def test_the_side_without_sparse_points_comes_back(undistorted, still_life: Path, kept: str):
    """The sample scene with the sparse points of a view deleted but its nearest fifth (or its
    farthest twentieth): PatchMatch's raw depth where the truth lies beyond the points' 80th
    percentile (or before their 10th) is about as good as with every point, because the
    search spans the frusta's overlap and the points only centre the start. Searching the
    remaining points' range alone (the old rule) loses much of it: this is what the test
    tells apart."""
    from mvs_cli.dense.views import plan_views
    from mvs_cli.eval.depth import load_gt_depth
    from mvs_cli.stages.depth import view_settings

    rec = undistorted.load_dense_model("depth")
    settings = dataclasses.replace(view_settings(load_config().depth), num_sources=4)  # time
    (full,) = plan_views(rec, settings, names=[VIEW])[0]
    z_near, z_far = np.percentile(full.seeds_cam[:, 2], [20, 80] if kept == "near" else [10, 95])
    R, t = full.ref.cam_from_world[:, :3], full.ref.cam_from_world[:, 3]
    for pid in list(rec.point3D_ids()):
        z = float(R[2] @ rec.points3D[pid].xyz + t[2])
        if (z > z_near) if kept == "near" else (z < z_far):
            rec.delete_point3D(pid)
    (cut,) = plan_views(rec, settings, names=[VIEW])[0]
    assert 20 < len(cut.seeds_cam) < 0.25 * len(full.seeds_cam)
    gt = load_gt_depth(still_life / "gt" / "depth" / f"{VIEW}.npz")
    # the search still spans every true depth, far beyond the points left
    assert cut.depth_range[0] < 0.5 * gt[gt > 0].min() and cut.depth_range[1] > 10 * gt.max()
    lost = (gt > z_far) if kept == "near" else ((gt > 0) & (gt < z_near))
    assert lost.mean() > 0.05

    def within_1pct(depth):
        return float((np.abs(depth - gt)[lost] <= 0.01 * gt[lost]).mean())

    every = within_1pct(_raw_depth(undistorted, full, full.depth_range, full.start_range))
    ours = within_1pct(_raw_depth(undistorted, cut, cut.depth_range, cut.start_range))
    # the old rule: the points' range alone, and nothing widened where depths pile up at it
    clipped = within_1pct(_raw_depth(undistorted, cut, cut.init_range, None, widen=False))
    assert ours >= every - 0.1, (ours, every)
    assert clipped < ours - 0.1, (clipped, ours)


def test_the_ground_in_front_of_the_cameras_gets_its_depth(tmp_path: Path):
    """The ``lawn`` scene (a facade photographed from a lawn at eye height), rendered at 320 x
    240 with 5 of its views: no sparse point lies on the near lawn (the nearest are 4.4 units
    off, the near lawn 2.2-3.4), so a range from the points cuts it off (0.03 of it within 1 %
    at 640 x 480 before). At least 80 % of the near lawn's pixels must be within 1 % of the
    truth; the facade's accuracy is checked over the whole view."""
    from unittest import mock

    from mvs_cli.eval.depth import evaluate_workspace, summarise
    from mvs_cli.eval.ground import score_near_ground
    from mvs_cli.pipeline.lifecycle import RunInputs
    from mvs_cli.pipeline.runner import run_pipeline
    from mvs_cli.sample import scenes, writer
    from mvs_cli.workspace import Workspace

    spec = scenes.get_scene("lawn")
    w, h = 320, 240
    rig = dataclasses.replace(
        spec.rig, width_px=w, height_px=h, focal_px=spec.rig.focal_px * w / spec.rig.width_px,
        num_views=5,
    )  # fmt: skip
    spec = dataclasses.replace(spec, rig=rig, supersample=1)
    scene = tmp_path / "lawn"
    with mock.patch.object(writer, "get_scene", lambda name: spec):
        writer.write_scene("lawn", scene)
    ws = Workspace(tmp_path / "ws")
    known = RunInputs(known_poses=scene / "gt" / "sparse")
    run_pipeline(ws, load_config(), scene / "images", until="depth", inputs=known)
    near = score_near_ground(ws, scene / "gt" / "depth", scene / "gt" / "sparse")
    assert near.near_pixels > 0.08 * 5 * w * h  # the near lawn: the bottom fifth or so
    assert near.within >= 0.80, near.within
    whole = summarise(evaluate_workspace(ws, scene / "gt" / "depth"))
    assert whole["within"]["1%"] >= 0.85 and whole["completeness"] >= 0.9, whole


@pytest.mark.parametrize("widen", [True, False])
def test_depths_piled_up_against_the_far_bound_widen_it(widen: bool):
    """A textured plane at 0.5 px of disparity, beyond the frusta rule's far bound (1 px of
    parallax): its depths pile up there after the coarsest level, the far bound moves out to
    4x (0.25 px) and the plane gets its depth; without widening it stays at the bound."""
    from mvs_cli.dense.patchmatch import PatchMatchParams, patchmatch
    from mvs_cli.dense.views import ViewCamera, ViewSettings, frustum_depth_range

    w, h, f, b = 240, 180, 240.0, 0.1
    tex = cv2.cvtColor(texture(512, seed=9), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255
    tex = cv2.resize(tex, (w + 20, h), interpolation=cv2.INTER_AREA)
    left = np.ascontiguousarray(tex[:, :w])
    xs = np.arange(w, dtype=np.float32)[None, :] + 0.5  # right pixel u sees left u + 0.5
    right = cv2.remap(tex, np.broadcast_to(xs, (h, w)).copy(),
                      np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)).copy(),
                      cv2.INTER_CUBIC)  # fmt: skip
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    views = [
        ViewCamera(n, K, np.hstack([np.eye(3), [[-x], [0.0], [0.0]]]), w, h)
        for n, x in (("left", 0.0), ("right", b))
    ]
    rng = frustum_depth_range(views[0], [views[1]], ViewSettings())
    assert rng[1] == pytest.approx(f * b, rel=0.02)  # 1 px of disparity
    params = PatchMatchParams(top_k=1, widen_piled_bounds=widen)
    pose = (np.eye(3), np.array([-b, 0.0, 0.0]))
    r = patchmatch(left, K, [right], [K], [pose], rng, params)
    inner = r.depth[20:-20, 20:-20]
    z_true = f * b / 0.5
    if widen:
        assert r.widened == ("far",) and r.depth_range[1] == pytest.approx(4 * rng[1])
        # 20 % of the depth is 0.1 px of disparity here (measured: 11 %, 0.055 px)
        assert np.median(np.abs(inner - z_true) / z_true) < 0.2
    else:
        assert r.widened == () and r.depth_range == rng
        assert np.median(inner) < 0.55 * z_true
