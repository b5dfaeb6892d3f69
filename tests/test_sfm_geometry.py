"""Invariants of the SfM geometry helpers on tiny arrays."""

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from mvs_cli.sfm.geometry import (
    from_rigid,
    grid_coverage,
    max_pair_angle,
    pyramid_score,
    to_rigid,
    triangulate_midpoint,
)

CAM = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 500.0, 640, 480)


def _pose(rotvec, c) -> np.ndarray:
    R = Rotation.from_rotvec(rotvec).as_matrix()
    return np.c_[R, -R @ np.asarray(c, float)]


def _centre(pose: np.ndarray) -> np.ndarray:
    return -pose[:, :3].T @ pose[:, 3]


def test_pose_helpers_round_trip():
    pose = _pose([0.1, -0.2, 0.3], [1.0, 2.0, -3.0])
    rigid = to_rigid(pose)
    assert np.allclose(rigid.inverse().translation, [1, 2, -3])  # the camera centre
    assert np.allclose(from_rigid(rigid), pose)
    assert np.allclose(pose[:, :3] @ pose[:, :3].T, np.eye(3))


def test_rays_reproject_and_midpoint_recovers_points():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (20, 3)) + [0, 0, 6]
    poses = [_pose([0, a, 0], [3 * np.sin(-a), 0, 6 - 6 * np.cos(a)]) for a in (0.0, 0.2, -0.3)]
    idx, orig, dirs = [], [], []
    for pose in poses:
        Xc = X @ pose[:, :3].T + pose[:, 3]
        assert (Xc[:, 2] > 0).all()
        xy = CAM.img_from_cam(Xc)
        d = CAM.cam_ray_from_img(xy) @ pose[:, :3]  # world ray directions R^T d
        assert np.allclose(np.linalg.norm(d, axis=1), 1)
        # the ray through a point's projection passes through the point
        v = X - _centre(pose)
        assert np.allclose(np.cross(d, v), 0, atol=1e-9)
        idx.append(np.arange(20))
        orig.append(np.repeat(_centre(pose)[None], 20, 0))
        dirs.append(d)
    idx, orig, dirs = np.concatenate(idx), np.concatenate(orig), np.concatenate(dirs)
    Xt, ok = triangulate_midpoint(idx, orig, dirs, 20)
    assert ok.all() and np.allclose(Xt, X, atol=1e-9)
    ang = max_pair_angle(idx, orig, Xt, 20)
    assert (ang > np.deg2rad(2)).all() and (ang < np.deg2rad(40)).all()


def test_parallel_rays_are_not_triangulated():
    d = np.array([[0, 0, 1.0], [0, 0, 1.0]])
    o = np.array([[0, 0, 0.0], [0, 0, 1.0]])
    _, ok = triangulate_midpoint(np.array([0, 0]), o, d, 1)
    assert not ok[0]


def test_max_pair_angle_exact():
    X = np.zeros((1, 3))
    o = np.array([[1.0, 0, 0], [0, 1.0, 0], [1.0, 1.0, 0]])
    assert max_pair_angle(np.zeros(3, int), o, X, 1)[0] == pytest.approx(np.pi / 2)


def test_scores_reward_spread():
    rng = np.random.default_rng(1)
    spread = rng.uniform(0, 1, (100, 2)) * [640, 480]
    clumped = rng.uniform(0, 0.1, (100, 2)) * [640, 480]
    assert pyramid_score(spread, 640, 480) > pyramid_score(clumped, 640, 480)
    assert grid_coverage(spread, 640, 480) > 0.7 > grid_coverage(clumped, 640, 480)
    assert pyramid_score(np.zeros((0, 2)), 640, 480) == 0.0


def test_similarity_from_points_with_outliers():
    from mvs_cli.sfm.merge import robust_similarity, umeyama

    rng = np.random.default_rng(4)
    xb = rng.normal(size=(40, 3))
    R = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    xa = 2.5 * xb @ R.T + np.array([1.0, -2.0, 0.5])
    exact = umeyama(xa, xb)
    assert exact is not None and exact.scale == pytest.approx(2.5)
    np.testing.assert_allclose(exact.rotation, R, atol=1e-12)
    np.testing.assert_allclose(exact.apply(xb), xa, atol=1e-12)
    noisy = xa.copy()
    noisy[:10] += rng.normal(scale=5.0, size=(10, 3))  # a quarter of wrong correspondences
    sim, inliers = robust_similarity(noisy, xb, np.full(40, 0.05), rng)
    assert inliers[10:].all() and not inliers[:10].any()
    np.testing.assert_allclose(sim.rotation, R, atol=1e-9)
    # a camera pose carried by the similarity keeps the camera where the points say it is
    pose_b = np.c_[np.eye(3), np.zeros(3)]  # at the origin of B's frame
    pose_a = sim.pose(pose_b)
    centre_a = -pose_a[:, :3].T @ pose_a[:, 3]
    np.testing.assert_allclose(centre_a, sim.apply(np.zeros((1, 3)))[0], atol=1e-9)
    assert umeyama(xa[:1].repeat(3, 0), xb[:1].repeat(3, 0)) is None  # degenerate
