"""The ``lawn`` sample scene (ground under the cameras) and the near-ground scorer.

The scene is rendered once, small (160x120, 3 views, a couple of seconds); the scorer's
arithmetic is checked on tiny hand-made views whose ground truth is known in closed form.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from mvs_cli.errors import GroundTruthError, MissingInputError, ToleranceError
from mvs_cli.eval.ground import (
    GroundViewScore,
    ground_plane_mask,
    near_ground_mask,
    score_near_ground,
    score_view,
    summarise,
)
from mvs_cli.io.colmap_model import load_model
from mvs_cli.io.depthmap import DepthMap
from mvs_cli.sample import list_scenes, scenes, writer
from mvs_cli.workspace import Workspace

SMALL_W, SMALL_H, SMALL_VIEWS = 160, 120, 3


# ---------------------------------------------------------------------- the scene


def test_lawn_is_listed() -> None:
    described = dict(list_scenes())
    assert "lawn" in described and "640x480" in described["lawn"]


def test_lawn_rig_at_eye_height_on_a_short_arc() -> None:
    spec = scenes.get_scene("lawn")
    assert (spec.rig.width_px, spec.rig.height_px, spec.rig.num_views) == (640, 480, 9)
    centres = np.array([-R.T @ t for R, t in scenes.camera_poses(spec)])
    assert np.all((centres[:, 2] > 1.45) & (centres[:, 2] < 1.75))  # eye height
    assert np.ptp(centres[:, 2]) > 0.08  # not coplanar
    # Triangulation angles on the facade: 2.5-3.5 deg between neighbours (2.5 deg of azimuth,
    # the elevations alternating by 1.5), 10 over 4 steps, 20 end to end.
    target = np.asarray(scenes.LAWN_TARGET)
    rays = target - centres
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    angle = np.rad2deg(np.arccos(np.clip(np.sum(rays[:-1] * rays[1:], axis=1), -1, 1)))
    assert np.all((angle > 2.0) & (angle < 4.0))
    assert 9.0 < np.rad2deg(np.arccos(rays[0] @ rays[4])) < 11.0
    assert 18.0 < np.rad2deg(np.arccos(rays[0] @ rays[-1])) < 22.0


@pytest.fixture(scope="module")
def small_lawn(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The lawn scene at 160x120 (focal length scaled with it), 3 views, one ray per pixel."""
    spec = scenes.get_scene("lawn")
    rig = dataclasses.replace(
        spec.rig,
        width_px=SMALL_W,
        height_px=SMALL_H,
        focal_px=spec.rig.focal_px * SMALL_W / spec.rig.width_px,
        num_views=SMALL_VIEWS,
    )
    spec = dataclasses.replace(spec, rig=rig, supersample=1)
    out = tmp_path_factory.mktemp("lawn") / "lawn"
    with mock.patch.object(writer, "get_scene", lambda name: spec):
        summary = writer.write_scene("lawn", out)
    assert (summary.width_px, summary.height_px, summary.num_views) == (SMALL_W, SMALL_H, 3)
    return out


def _gt_view(root: Path, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rec = load_model(root / "gt" / "sparse")
    image = next(im for im in rec.images.values() if im.name == name)
    K = np.asarray(rec.cameras[image.camera_id].calibration_matrix())
    with np.load(root / "gt" / "depth" / f"{name}.npz") as f:
        depth = f["depth"]
    return depth, K, np.asarray(image.cam_from_world().matrix())


def test_small_lawn_near_ground_in_the_bottom_rows(small_lawn: Path) -> None:
    for name in ("view_000.png", "view_002.png"):
        depth, K, cam_from_world = _gt_view(small_lawn, name)
        assert depth.shape == (SMALL_H, SMALL_W)
        ground = ground_plane_mask(depth, K, cam_from_world)
        near, max_depth = near_ground_mask(depth, ground)
        assert 0.32 < ground.mean() < 0.42  # the lawn: over a third of the view
        assert ground[int(0.7 * SMALL_H) :].mean() > 0.95  # ... all the bottom 30 %
        assert not ground[: SMALL_H // 2].any()  # the facade fills the middle
        assert 0.16 < near.mean() < 0.21  # the nearest half of it
        assert near[int(0.82 * SMALL_H) :].mean() > 0.98  # ... is the bottom 18 %
        assert not near[: int(0.78 * SMALL_H)].any()
        assert 3.0 < max_depth < 3.5  # the near lawn 2.2-3.4 units from the camera
        assert 2.1 < depth[near].min() < 2.5
        facade = (depth > 0) & ~ground
        assert 5.0 < np.median(depth[facade]) < 6.5  # the facade 5.5 units away


def test_small_lawn_scores_its_own_ground_truth(small_lawn: Path, tmp_path: Path) -> None:
    """score_near_ground on a workspace holding the ground truth (a part of it off by 2 %)."""
    ws = Workspace(tmp_path / "ws")
    gt_dir, gt_cameras = small_lawn / "gt" / "depth", small_lawn / "gt" / "sparse"
    names = [f"view_{i:03d}.png" for i in range(SMALL_VIEWS)]
    with pytest.raises(MissingInputError):
        score_near_ground(ws, gt_dir, gt_cameras)
    ws.depth_dir.mkdir(parents=True)
    for i, name in enumerate(names):
        depth, K, cam_from_world = _gt_view(small_lawn, name)
        if i == 1:  # the right half of this view 2 % too far
            depth = depth.copy()
            depth[:, SMALL_W // 2 :] *= 1.02
        ws.save_depth_map(DepthMap(name, depth, K, cam_from_world))
    score = score_near_ground(ws, gt_dir, gt_cameras)
    assert [v.name for v in score.views] == names
    by_name = {v.name: v for v in score.views}
    assert by_name["view_000.png"].within == 1.0 and by_name["view_002.png"].within == 1.0
    off = by_name["view_001.png"]
    depth, K, cam_from_world = _gt_view(small_lawn, "view_001.png")
    near, _ = near_ground_mask(depth, ground_plane_mask(depth, K, cam_from_world))
    left = near[:, : SMALL_W // 2].sum() / near.sum()
    assert off.within == pytest.approx(left, abs=1e-12) and 0.3 < left < 0.7
    assert off.completeness == 1.0
    assert score.completeness == 1.0
    assert score.near_pixels == sum(v.near_pixels for v in score.views)
    pooled = sum(v.within * v.near_pixels for v in score.views) / score.near_pixels
    assert score.within == pytest.approx(pooled)
    assert score.within_view_mean == pytest.approx((2.0 + left) / 3.0)
    with pytest.raises(GroundTruthError, match="not a folder"):
        score_near_ground(ws, tmp_path / "nothing", gt_cameras)


# ---------------------------------------------------------------------- the scorer, math


def _tiny_view(
    height_m: float = 1.5, wall_m: float = 6.0, w: int = 8, h: int = 12
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A camera ``height_m`` above the ground looking level along world +y (x right, z up)
    at a wall ``wall_m`` away: true z-depths in closed form, the lower rows on the ground.
    ``(depth, K, cam_from_world)``."""
    f = 4.0
    K = np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # cam x, y, z = wx, -wz, wy
    centre = np.array([0.0, 0.0, height_m])
    cam_from_world = np.column_stack([R, -R @ centre])
    rows = np.arange(h) + 0.5
    y_n = (rows - h / 2) / f  # downwards per unit of depth
    ground_z = np.where(y_n > 0, height_m / np.maximum(y_n, 1e-12), np.inf)
    depth = np.minimum(ground_z, wall_m)[:, None] * np.ones((1, w))
    return depth.astype(np.float32), K, cam_from_world


def test_ground_mask_is_the_rows_below_the_wall_base() -> None:
    depth, K, cam_from_world = _tiny_view()
    ground = ground_plane_mask(depth, K, cam_from_world)
    # Row r looks down by (r + 0.5 - 6) / 4: on the ground nearer than the wall from row 7.
    y_n = (np.arange(12) + 0.5 - 6) / 4
    expected_rows = (y_n > 0) & (1.5 / np.maximum(y_n, 1e-12) < 6.0)
    assert np.array_equal(ground.all(axis=1), expected_rows)
    assert np.array_equal(ground.any(axis=1), expected_rows)
    no_depth = depth.copy()
    no_depth[-1] = 0.0
    assert not ground_plane_mask(no_depth, K, cam_from_world)[-1].any()


def test_near_ground_is_the_nearest_half() -> None:
    depth, K, cam_from_world = _tiny_view()
    ground = ground_plane_mask(depth, K, cam_from_world)  # rows 7..11, depths 4 down to 1.09
    near, max_depth = near_ground_mask(depth, ground)
    assert max_depth == pytest.approx(1.5 / 0.875)  # the median of the five rows: row 9
    assert np.array_equal(near.all(axis=1), np.arange(12) >= 9)
    all_of_it, _ = near_ground_mask(depth, ground, near_quantile=1.0)
    assert np.array_equal(all_of_it, ground)
    none, nan = near_ground_mask(depth, np.zeros_like(ground))
    assert not none.any() and np.isnan(nan)


def test_score_view_truth_perturbed_and_missing() -> None:
    depth, K, cam_from_world = _tiny_view()
    ground = ground_plane_mask(depth, K, cam_from_world)
    near, _ = near_ground_mask(depth, ground)  # rows 9..11, 8 columns: 24 pixels
    exact = score_view("v", depth, depth, ground)
    assert exact == GroundViewScore("v", 40, 24, pytest.approx(1.5 / 0.875), 1.0, 1.0)
    est = depth.copy()
    est[9:, :3] *= 1.02  # 9 near pixels 2 % off
    est[10, 7] = 0.0  # one missing
    est[:7] = 0.0  # the wall and the far ground: not scored
    s = score_view("v", est, depth, ground)
    assert s.within == pytest.approx(14 / 24) and s.completeness == pytest.approx(23 / 24)
    assert score_view("v", est, depth, ground, tolerance=0.03).within == pytest.approx(23 / 24)
    est[9, 3] = np.nan  # non-finite counts as missing
    assert score_view("v", est, depth, ground).completeness == pytest.approx(22 / 24)
    # An estimate of another size is resampled to the ground truth's (nearest).
    big = np.repeat(np.repeat(depth, 2, axis=0), 2, axis=1)
    assert score_view("v", big, depth, ground).within == 1.0


def test_summarise_pools_pixels() -> None:
    a = GroundViewScore("a", 10, 10, 1.0, 1.0, 1.0)
    b = GroundViewScore("b", 60, 30, 1.0, 0.5, 0.8)
    none = GroundViewScore("c", 0, 0, float("nan"), float("nan"), float("nan"))
    s = summarise([a, b, none], 0.01, 0.5)
    assert s.near_pixels == 40 and len(s.views) == 3
    assert s.within == pytest.approx((10 + 15) / 40)
    assert s.completeness == pytest.approx((10 + 24) / 40)
    assert s.within_view_mean == pytest.approx(0.75)


def test_bad_inputs_raise() -> None:
    depth, K, cam_from_world = _tiny_view()
    ground = ground_plane_mask(depth, K, cam_from_world)
    with pytest.raises(GroundTruthError, match=r"\(3, 3\)"):
        ground_plane_mask(depth, K[:2], cam_from_world)
    with pytest.raises(GroundTruthError, match="differ"):
        near_ground_mask(depth, ground[:-1])
    with pytest.raises(GroundTruthError, match=r"\(H, W\)"):
        score_view("v", depth[None], depth, ground)
    with pytest.raises(ToleranceError, match="-0.01"):
        score_view("v", depth, depth, ground, tolerance=-0.01)
    with pytest.raises(ValueError, match="near_quantile"):
        near_ground_mask(depth, ground, near_quantile=0.0)
