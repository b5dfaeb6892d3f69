"""Upright models: gravity from the cameras' up vectors, or from the ground plane where the
cameras agree on none; the model turned so that z is up."""

from __future__ import annotations

import numpy as np
import pytest

from mvs_cli.sfm.upright import dominant_plane, estimate_up, rotation_to_z


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _look_at(centre: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """cam_from_world (3x4) of a camera at ``centre`` looking at ``target``, image up ``up``."""
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(z, up)  # image x: right
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image y: down
    R = np.stack([x, y, z])
    return np.hstack([R, (-R @ centre)[:, None]])


def _turned(poses: list[np.ndarray], xyz: np.ndarray, Q: np.ndarray):
    """The same scene in a world turned by ``Q`` (new_from_old): x' = Q x."""
    return [np.hstack([T[:, :3] @ Q.T, T[:, 3:]]) for T in poses], xyz @ Q.T


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_smallest_rotation_takes_the_up_to_z(seed):
    rng = np.random.default_rng(seed)
    for u in [rng.normal(size=3), np.array([0, 0, -1.0]), np.array([0, 0, 2.0])]:
        R = rotation_to_z(u)
        assert R @ (u / np.linalg.norm(u)) == pytest.approx([0, 0, 1], abs=1e-12)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        # smallest: a vector orthogonal to both u and z keeps its place
        axis = np.cross(u, [0, 0, 1.0])
        if np.linalg.norm(axis) > 1e-9:
            assert R @ axis == pytest.approx(axis, abs=1e-9)


def _ring(rng: np.random.Generator, n: int = 12):
    """Cameras on a ring at eye height around objects on the ground (true up +z), each held
    with a few degrees of roll and pitch; points on the ground and on boxes."""
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        centre = np.array([4 * np.cos(a), 4 * np.sin(a), 1.6 + rng.normal(0, 0.1)])
        target = np.array([0, 0, 0.5]) + rng.normal(0, 0.2, 3)
        up = np.array([0, 0, 1.0]) + rng.normal(0, 0.05, 3)  # about 3 deg of roll
        poses.append(_look_at(centre, target, up))
    ground = np.column_stack([rng.uniform(-3, 3, (800, 2)), rng.normal(0, 0.01, 800)])
    box = rng.uniform([-0.5, -0.5, 0], [0.5, 0.5, 1.0], (400, 3))
    return poses, np.vstack([ground, box])


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_turned_ring_of_cameras_comes_back_upright(seed):
    rng = np.random.default_rng(seed)
    poses, xyz = _ring(rng)
    Q = _random_rotation(rng)
    est = estimate_up(*_turned(poses, xyz, Q))
    assert est.source == "cameras" and est.agreement > 0.95
    # the true up, in the turned world, is Q z; the estimate is within 2 deg of it
    assert np.degrees(np.arccos(est.up @ (Q @ [0, 0, 1.0]))) < 2.0
    turned_up = est.rotation() @ Q @ [0, 0, 1.0]  # where the true up ends after the rotation
    assert np.degrees(np.arccos(turned_up[2])) < 2.0


@pytest.mark.parametrize("seed", [0, 1])
def test_a_nadir_survey_in_alternating_headings_takes_the_ground_plane(seed):
    """A drone grid looking straight down, flying the lines one way and back: the cameras' up
    vectors cancel (they point along the flight), so the ground gives the up."""
    rng = np.random.default_rng(seed)
    poses = []
    for line in range(4):
        for k in range(6):
            heading = np.array([1.0, 0, 0]) if line % 2 == 0 else np.array([-1.0, 0, 0])
            centre = np.array([k * 2.0, line * 3.0, 20 + rng.normal(0, 0.3)])
            target = centre - [0, 0, 20] + rng.normal(0, 0.3, 3)  # a degree of tilt or so
            poses.append(_look_at(centre, target, heading))
    ground = np.column_stack([rng.uniform(-5, 15, (1500, 2)), rng.normal(0, 0.05, 1500)])
    trees = rng.uniform([0, 0, 0], [10, 9, 6], (200, 3))
    Q = _random_rotation(rng)
    est = estimate_up(*_turned(poses, np.vstack([ground, trees]), Q))
    assert est.agreement < 0.3 and est.source == "plane"
    assert np.degrees(np.arccos(est.up @ (Q @ [0, 0, 1.0]))) < 1.0  # towards the cameras


def test_no_agreement_and_no_plane_leaves_the_model_as_it_is():
    rng = np.random.default_rng(5)
    poses = [_look_at(rng.normal(size=3) * 5, np.zeros(3), u) for u in np.eye(3)[[0, 1, 2]] * [1]]
    poses += [_look_at(rng.normal(size=3) * 5, np.zeros(3), -u) for u in np.eye(3)]
    xyz = rng.normal(size=(300, 3))  # a blob: no plane
    est = estimate_up(poses, xyz)
    assert est.source == "none" and est.rotation() == pytest.approx(np.eye(3))


def test_the_dominant_plane_is_found_among_outliers():
    rng = np.random.default_rng(7)
    n = np.array([0.3, -0.2, 0.93])
    n /= np.linalg.norm(n)
    basis = np.linalg.svd(n[None, :])[2][1:]
    on = rng.uniform(-2, 2, (600, 2)) @ basis + rng.normal(0, 0.005, (600, 1)) * n
    off = rng.uniform(-2, 2, (400, 3))
    normal, _, fraction = dominant_plane(np.vstack([on, off]), 0.02)
    assert abs(normal @ n) > np.cos(np.radians(0.5)) and 0.6 <= fraction < 0.7


def test_a_self_calibrated_sample_model_comes_out_z_up(still_life_copy, still_life):
    """The sample scene oriented from its photos alone: its true up (+z of the scene) ends
    within 5 deg of the model's +z; with upright off it does not (the first camera's frame)."""
    import dataclasses

    from mvs_cli.config import load_config
    from mvs_cli.io.colmap_model import load_model
    from mvs_cli.sfm.geometry import from_rigid
    from mvs_cli.stages import sfm

    gt = load_model(still_life / "gt" / "sparse")
    gt_R = {im.name: from_rigid(im.cam_from_world())[:, :3] for im in gt.images.values()}

    def true_up_in_model(cfg) -> tuple[float, dict]:
        res = sfm.run(still_life_copy, cfg, force=True)
        _, rec = still_life_copy.load_sfm_model("test")
        # the world rotation between the frames, image by image: x_model = R_i^T R_gt,i x_gt
        ups = [
            from_rigid(im.cam_from_world())[:, :3].T @ gt_R[im.name] @ [0, 0, 1.0]
            for im in (rec.images[i] for i in rec.reg_image_ids())
        ]
        up = np.mean(ups, axis=0)
        return float(np.degrees(np.arccos(up[2] / np.linalg.norm(up)))), res.counts

    cfg = load_config().sfm
    angle, counts = true_up_in_model(cfg)
    assert angle < 5.0 and counts["up_from"] == "cameras", (angle, counts)
    angle_off, counts_off = true_up_in_model(dataclasses.replace(cfg, upright=False))
    assert angle_off > 20.0 and "up_from" not in counts_off, angle_off
