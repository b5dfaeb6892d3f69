"""Dense stages, tiers 1 and 2: PatchMatch invariants on tiny arrays, and seeded synthetic
two-view scenes (a slanted plane, a sphere) with exact depth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pycolmap
import pytest

from mvs_cli.dense import patchmatch as pm
from mvs_cli.dense.colmap_io import ColmapArrayError, read_colmap_array, write_colmap_array
from mvs_cli.dense.filtering import (
    FilterSettings,
    consensus_depth,
    consistent_views,
    filter_depth,
    remove_small_regions,
    warp_views,
)
from mvs_cli.dense.undistort import undistort_maps, undistort_points, undistorted_camera
from mvs_cli.io.depthmap import DepthMap

W, H = 160, 120
K = np.array([[150.0, 0, W / 2], [0, 150.0, H / 2], [0, 0, 1]])


def _pose(center: np.ndarray, look_at: np.ndarray) -> np.ndarray:
    """3x4 cam_from_world of a camera at ``center`` looking at ``look_at`` (y down)."""
    z = look_at - center
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.hstack([R, (-R @ center)[:, None]])


def _texture(X: np.ndarray, seed: int = 0) -> np.ndarray:
    """A smooth, non-repeating intensity in [0, 1] on 3D points: a sum of random waves."""
    rng = np.random.default_rng(seed)
    out = np.zeros(X.shape[:-1])
    for _ in range(24):
        k = rng.normal(size=3)
        k *= rng.uniform(4, 25) / np.linalg.norm(k)
        out += np.sin(X @ k + rng.uniform(0, 2 * np.pi))
    return (out - out.min()) / (out.max() - out.min())


def _rays(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre and unit world ray directions (H, W, 3) through the pixel centres."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    R, t = P[:, :3], P[:, 3]
    d = d_cam @ R  # R^T d
    return -R.T @ t, d / np.linalg.norm(d, axis=-1, keepdims=True)


def render(P: np.ndarray, scene: str) -> tuple[np.ndarray, np.ndarray]:
    """(image, z-depth) of a textured plane or sphere seen by the camera P (no shading)."""
    c, d = _rays(P)
    if scene == "plane":  # n . X = 4, slanted
        n = np.array([0.25, -0.1, 1.0])
        s = (4.0 - n @ c) / (d @ n)
    else:  # sphere at (0, 0, 4), radius 1.2, in front of a plane z = 6
        o = c - np.array([0.0, 0.0, 4.0])
        b = d @ o
        disc = b**2 - (o @ o - 1.2**2)
        s_sphere = np.where(disc > 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
        s_back = (6.0 - c[2]) / d[..., 2]
        s = np.minimum(s_sphere, s_back)
    X = c + s[..., None] * d
    z = (X @ P[2, :3]) + P[2, 3]
    return _texture(X).astype(np.float32), z.astype(np.float32)


def _two_views(scene: str, baseline: float = 0.6):
    target = np.array([0.0, 0.0, 4.0])
    P_ref = _pose(np.array([0.0, 0.0, 0.0]), target)
    P_srcs = [_pose(np.array([x, y, 0.0]), target) for x, y in ((baseline, 0), (-baseline, 0.2))]
    ref, z = render(P_ref, scene)
    srcs = [render(P, scene)[0] for P in P_srcs]
    poses = pm.relative_poses(P_ref, P_srcs)
    return ref, z, srcs, poses, P_ref, P_srcs


# ---- tier 1: invariants ------------------------------------------------------------------
def test_plane_homography_maps_plane_points_onto_their_projections():
    rng = np.random.default_rng(1)
    n = rng.normal(size=3)
    n = -np.sign(n[2]) * n / np.linalg.norm(n)  # facing the camera
    X = rng.normal(size=(20, 3)) * 0.5 + [0, 0, 5]
    X -= np.outer(X @ n - (X @ n).mean(), n)  # onto the plane n . X = dp
    dp = float((X @ n).mean())
    R = pycolmap.Rotation3d(rng.normal(size=3) * 0.1).matrix()
    t = rng.normal(size=3) * 0.5
    K2 = K.copy()
    K2[0, 0] = 170
    Hm = pm.plane_homography(K, K2, R, t, n, dp)
    x_ref = X @ K.T
    x_ref = x_ref[:, :2] / x_ref[:, 2:]
    mapped = np.c_[x_ref, np.ones(len(X))] @ Hm.T
    x_src = (X @ R.T + t) @ K2.T
    np.testing.assert_allclose(
        mapped[:, :2] / mapped[:, 2:], x_src[:, :2] / x_src[:, 2:], atol=1e-8
    )


def _level(ref, srcs, poses, **kw):
    params = pm.PatchMatchParams(**kw)
    return pm._Level(ref, K, srcs, [K] * len(srcs), poses, params)


def _costs(level, depth, normal, top_k=1):
    cost = np.zeros(depth.shape, np.float32)
    views = np.zeros(depth.shape, np.uint32)
    pm.select_views(depth, normal, cost, views, *level.common, top_k)
    return cost


def test_ncc_of_a_patch_with_itself_is_one():
    ref, z, *_ = _two_views("plane")
    identity = [(np.eye(3), np.zeros(3))]
    level = _level(ref, [ref], identity)
    depth = np.full((H, W), 3.0, np.float32)  # any plane: the homography is the identity
    normal = np.zeros((H, W, 3), np.float32)
    normal[..., 2] = -1
    cost = _costs(level, depth, normal)
    assert np.abs(cost).max() < 1e-4  # cost = 1 - NCC


def test_true_planes_warp_the_sources_onto_the_reference():
    ref, z, srcs, poses, *_ = _two_views("plane")
    level = _level(ref, srcs, poses)
    n = np.array([0.25, -0.1, 1.0])  # the plane's normal, world = reference frame here
    n = -n / np.linalg.norm(n)
    normal = np.broadcast_to(n, (H, W, 3)).astype(np.float32).copy()
    cost_true = _costs(level, z.copy(), normal, top_k=2)
    cost_wrong = _costs(level, z * 1.25, normal, top_k=2)  # about 5 px off
    inner = (slice(10, -10), slice(10, -10))
    assert np.median(cost_true[inner]) < 0.02
    assert np.median(cost_wrong[inner]) > 0.3


def test_propagation_areas_point_at_the_other_colour():
    table, lengths = pm.propagation_areas()
    assert list(lengths) == [7] * 4 + [11] * 4
    for a in range(8):
        offs = table[a, : lengths[a]]
        assert np.all((offs.sum(1) % 2) == 1)
        assert len({tuple(o) for o in offs}) == lengths[a]


def test_window_offsets_include_the_centre():
    oy, ox = pm.window_offsets(5, 2)
    assert len(oy) == 25 and oy.min() == -4 and ox.max() == 4
    assert ((oy == 0) & (ox == 0)).any()
    oy, ox = pm.window_offsets(6, 3)
    assert len(oy) == 25 and ox.max() == 6


def test_colmap_array_round_trip_and_layout(tmp_path):
    depth = np.arange(12, dtype=np.float32).reshape(3, 4)
    normal = np.random.default_rng(0).random((3, 4, 3)).astype(np.float32)
    write_colmap_array(tmp_path / "d.bin", depth)
    write_colmap_array(tmp_path / "n.bin", normal)
    raw = (tmp_path / "d.bin").read_bytes()
    assert raw.startswith(b"4&3&1&")
    assert np.frombuffer(raw[6:], "<f4")[1] == depth[0, 1]  # row-major
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "d.bin"), depth)
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "n.bin"), normal)
    (tmp_path / "bad.bin").write_bytes(b"4&3&")
    with pytest.raises(ColmapArrayError):
        read_colmap_array(tmp_path / "bad.bin")


def test_consistency_counts_agreeing_sources():
    ref, z, srcs, poses, P_ref, P_srcs = _two_views("plane")
    z_srcs = [render(P, "plane")[1] for P in P_srcs]
    ref_view = DepthMap("ref", z, K, P_ref)
    good = [DepthMap("src", d, K, P) for d, P in zip(z_srcs, P_srcs, strict=True)]
    count = consistent_views(ref_view, good, 1.0, 0.01)
    inner = count[10:-10, 10:-10]
    assert (inner == 2).mean() > 0.95
    # 10 % off moves the points 2 px or more in these sources (8 deg away, f = 150 px)
    bad = [DepthMap("src", d * 1.10, K, P) for d, P in zip(z_srcs, P_srcs, strict=True)]
    assert consistent_views(ref_view, bad, 1.0, 0.01).max() == 0


def test_consistency_asks_no_finer_depth_than_a_source_can_measure():
    """Sources 0.7 deg away (baseline 0.05 at depth 4, f = 150 px) move a point about 0.2 px
    for a 10 % change of depth: they cannot contradict a depth 10 % off, while sources 8 deg
    away do (it moves the point 2 px there)."""
    for baseline, agreeing in ((0.05, 2), (0.6, 0)):
        _, z, _, _, P_ref, P_srcs = _two_views("plane", baseline)
        ref_view = DepthMap("ref", z, K, P_ref)
        off = [DepthMap("s", render(P, "plane")[1] * 1.10, K, P) for P in P_srcs]
        inner = consistent_views(ref_view, off, 1.0, 0.01)[10:-10, 10:-10]
        assert (inner == agreeing).mean() > 0.95, baseline


def _plane_normal_cam(P: np.ndarray) -> np.ndarray:
    """The slanted plane's unit normal in the camera frame of P, facing the camera."""
    n_world = np.array([0.25, -0.1, 1.0])
    n = P[:, :3] @ n_world
    n /= np.linalg.norm(n)
    return -n if n[2] > 0 else n


def _plane_map(name: str, P: np.ndarray, scale: float = 1.0) -> DepthMap:
    z = render(P, "plane")[1] * scale
    normal = np.broadcast_to(_plane_normal_cam(P), (H, W, 3)).astype(np.float32).copy()
    return DepthMap(name, z, K, P, normal=normal)


def test_warped_views_give_the_reference_depth_and_normal():
    """Each source's plane, seen from the reference, is the reference's own depth (the four
    pixels around every projected point are covered, so no holes inside the overlap)."""
    _, z, _, _, P_ref, P_srcs = _two_views("plane")
    ref = DepthMap("ref", z, K, P_ref)
    warped, normals = warp_views(ref, [_plane_map(f"s{i}", P) for i, P in enumerate(P_srcs)])
    assert warped.shape == (2, H, W) and normals.shape == (2, H, W, 3)
    inner = (slice(15, -15), slice(15, -15))
    for k in range(2):
        w = warped[k][inner]
        assert (w > 0).mean() > 0.97
        rel = np.abs(w[w > 0] - z[inner][w > 0]) / z[inner][w > 0]
        assert np.percentile(rel, 99) < 1e-3
        n = normals[k][inner][w > 0]
        assert np.abs(n @ _plane_normal_cam(P_ref) - 1).max() < 1e-4


def test_consensus_takes_the_nearest_depth_enough_views_agree_on():
    d = np.array(
        [
            [[2.0, 0.0, 5.0]],
            [[2.01, 3.0, 5.02]],
            [[4.0, 0.0, 1.0]],
            [[4.02, 3.01, 9.0]],
        ],
        np.float32,
    )  # (V=4, 1, 3): three pixels
    normals = np.zeros(d.shape + (3,), np.float32)
    normals[..., 2] = -np.arange(1, 5)[:, None, None]  # tells the views apart
    depth, normal, count = consensus_depth(d, normals, need=2, max_rel_depth=0.01)
    # pixel 0: two pairs agree (2.0 and 4.0): the nearer; pixel 1: only 3.0 and 3.01;
    # pixel 2: no two agree within 1 % (5.0 and 5.02 are 0.4 % apart: they do)
    np.testing.assert_allclose(depth[0], [2.0, 3.0, 5.0])
    np.testing.assert_array_equal(count[0], [2, 2, 2])
    assert normal[0, 0, 2] == -1 and normal[0, 1, 2] == -2
    depth3, _, count3 = consensus_depth(d, normals, need=3, max_rel_depth=0.01)
    assert (depth3 == 0).all() and (count3 == 0).all()


def test_filter_fills_a_wrong_plane_from_the_views_that_agree():
    """A block of the reference map is off by 20 %: the geometric check rejects it, and the
    filling takes the true plane back from the sources where the image matches it (and
    leaves it empty when the costs say the image does not)."""
    ref_img, z, srcs, poses, P_ref, P_srcs = _two_views("plane")
    n_ref = _plane_normal_cam(P_ref)
    raw = z.copy()
    raw[40:80, 60:110] *= 0.8
    normal = np.broadcast_to(n_ref, (H, W, 3)).astype(np.float32).copy()
    ref = DepthMap("ref", raw, K, P_ref, normal=normal)
    views = [_plane_map(f"s{i}", P) for i, P in enumerate(P_srcs)]
    cost = np.zeros((H, W), np.float32)
    settings = FilterSettings(min_region_px=0)

    def matching(rows, cols, depth, normal):
        return pm.plane_costs(
            ref_img, K, srcs, [K] * 2, poses, pm.PatchMatchParams(top_k=2), (rows, cols),
            depth, normal,
        )  # fmt: skip

    block = (slice(45, 75), slice(65, 105))
    plain, _, _ = filter_depth(ref, cost, views, replace(settings, fill_from_views=False))
    assert (plain[block] == 0).all()
    filled, conf, filled_normal = filter_depth(ref, cost, views, settings, matching)
    assert (filled[block] > 0).mean() > 0.99
    assert np.abs(filled[block] - z[block]).max() / z[block].min() < 1e-3
    assert np.abs(filled_normal[block] @ n_ref - 1).max() < 1e-4
    assert (conf[block] > 0).all()
    refused, _, _ = filter_depth(
        ref, cost, views, settings, lambda r, c, d, n: np.full(len(r), 1.5)
    )
    assert (refused[block] == 0).all()


def test_small_regions_are_removed_and_large_ones_kept():
    depth = np.zeros((50, 50), np.float32)
    depth[5:30, 5:30] = 2.0  # 625 px
    depth[40:43, 40:43] = 2.0  # 9 px blob
    depth[10:13, 10:13] = 4.0  # an island at another depth inside the large region
    out = remove_small_regions(depth, 50, 0.02)
    assert out[20, 20] == 2.0 and out[41, 41] == 0 and out[11, 11] == 0


def test_undistortion_maps_and_points_agree_with_the_camera():
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV", 300.0, 320, 240)
    cam.params = [300, 310, 160, 120, -0.2, 0.05, 0.001, -0.002]
    cfg = __import__("mvs_cli.config", fromlist=["UndistortConfig"]).UndistortConfig()
    pin = undistorted_camera(cam, cfg)
    assert pin.model.name == "PINHOLE"
    map_x, map_y = undistort_maps(cam, pin)
    # A pinhole pixel and the distorted position it reads from see the same ray.
    j, i = 40, 200
    distorted = np.array([[map_x[i, j] + 0.5, map_y[i, j] + 0.5]])
    ray = cam.cam_from_img(distorted)[0]
    Kp = pin.calibration_matrix()
    np.testing.assert_allclose(
        [Kp[0, 0] * ray[0] + Kp[0, 2], Kp[1, 1] * ray[1] + Kp[1, 2]], [j + 0.5, i + 0.5], atol=1e-6
    )
    np.testing.assert_allclose(
        undistort_points(distorted, cam, pin), [[j + 0.5, i + 0.5]], atol=1e-6
    )


# ---- tier 2: synthetic scenes with exact depth ----------------------------------------------
def _run(scene: str, seed: int = 0):
    ref, z, srcs, poses, *_ = _two_views(scene)
    params = pm.PatchMatchParams(top_k=1, seed=seed)
    r = pm.patchmatch(ref, K, srcs, [K, K], poses, (2.0, 8.0), params)
    return r, z


@pytest.mark.parametrize("scene", ["plane", "sphere"])
def test_patchmatch_recovers_synthetic_depth(scene):
    r, z = _run(scene)
    rel = np.abs(r.depth - z) / z
    inner = (slice(6, -6), slice(6, -6))
    within = (rel[inner] < 0.01).mean()
    assert within > (0.9 if scene == "plane" else 0.8), within
    assert np.median(rel[inner]) < 0.003
    # normals are unit length and face the camera: against the ray through every pixel
    assert np.allclose(np.linalg.norm(r.normal, axis=-1), 1, atol=1e-4)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    facing = (r.normal * rays).sum(-1)
    assert (facing < 0).all(), np.argwhere(facing >= 0)[:5]
    # and they are the surface's: the reference camera is the world frame (at 0, looking +z)
    X = rays * z[..., None]
    if scene == "plane":
        true_normal = np.broadcast_to(_plane_normal_cam(np.eye(3, 4)), X.shape)
    else:  # the sphere (centre (0, 0, 4), radius 1.2), else the plane z = 6 behind it
        on_sphere = np.abs(np.linalg.norm(X - [0, 0, 4], axis=-1) - 1.2) < 1e-3
        true_normal = np.where(on_sphere[..., None], (X - [0, 0, 4]) / 1.2, [0, 0, -1.0])
    cos = np.clip((r.normal * true_normal).sum(-1), -1, 1)
    angle_deg = np.degrees(np.arccos(cos[inner]))
    # measured: median 1.9 deg (plane), 4.5 deg (sphere: its rim is seen edge-on)
    assert np.median(angle_deg) < (4.0 if scene == "plane" else 8.0), np.median(angle_deg)


def test_patchmatch_is_deterministic_for_a_seed():
    a, _ = _run("plane", seed=3)
    b, _ = _run("plane", seed=3)
    c, _ = _run("plane", seed=4)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert not np.array_equal(a.depth, c.depth)


def test_patchmatch_rejects_bad_arguments():
    ref, z, srcs, poses, *_ = _two_views("plane")
    with pytest.raises(ValueError, match="depth range"):
        pm.patchmatch(ref, K, srcs, [K, K], poses, (5.0, 2.0), pm.PatchMatchParams())
    with pytest.raises(ValueError, match="source"):
        pm.patchmatch(ref, K, [], [], [], (2.0, 5.0), pm.PatchMatchParams())


def test_fill_along_rows_takes_the_farther_neighbour():
    from mvs_cli.dense.filtering import fill_along_rows

    depth = np.array([[2.0, 0, 0, 5.0, 0], [0, 0, 0, 0, 0], [0, 3.0, 0, 0, 0]], np.float32)
    out = fill_along_rows(depth)
    np.testing.assert_array_equal(out[0], [2, 5, 5, 5, 5])
    assert (out[1] == 0).all()  # nothing to fill from
    np.testing.assert_array_equal(out[2], [3, 3, 3, 3, 3])


@pytest.mark.parametrize("size", [(60, 80), (480, 640)])
def test_fill_gaps_closes_short_gaps_on_a_surface_and_nothing_else(size):
    """On a slanted plane (inverse depth affine in the pixels) the closed gaps get the plane's
    depth; a gap longer than the limit, one at the border and one across a depth step stay
    empty; normals are interpolated unit vectors, confidences the lower end's. At 80 x 60 and
    640 x 480: the limit is in pixels, and what it closes is decided by the two ends."""
    from mvs_cli.dense.filtering import fill_gaps

    h, w = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = 1.0 / (0.2 + 0.0002 * u + 0.0001 * v)  # a plane seen by the camera
    z[:, w // 2 :] *= np.where(np.arange(h) < 10, 1.5, 1.0)[:, None]  # a step in rows 0-9
    depth = z.astype(np.float32)
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 2] = -1
    normal[:, w // 2 :, 0] = -1  # the right half's normals lean: interpolation shows
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    conf = np.full((h, w), 0.9, np.float32)
    conf[:, w // 2 :] = 0.5
    holes = np.zeros((h, w), bool)
    holes[20, w // 2 - 3 : w // 2 + 3] = True  # 6 px across the halves: closed
    holes[28:36, 10:18] = True  # 8 x 8 px: too long both ways
    holes[38:46, 0:3] = True  # at the border, and 8 px tall
    holes[0:9, w // 2 - 2 : w // 2 + 2] = True  # across the step, and at the top border
    holes[50:55, 30] = True  # a vertical run of 5: closed along the column
    holes[50:55, 29] = True
    holes[50:55, 31] = True
    d_in = np.where(holes, 0, depth)
    d, n, c = fill_gaps(d_in, normal, conf, max_gap_px=7, max_rel_step=0.025)
    closed = holes & (d > 0)
    assert closed[20].sum() == 6 and closed[50:55, 29:32].all()
    assert not closed[28:36, 10:18].any() and not closed[38:46, :3].any()
    assert not closed[0:9].any()
    rel = np.abs(d[closed] - depth[closed]) / depth[closed]
    assert rel.max() < 1e-4, rel.max()  # inverse depth interpolation is exact on a plane
    np.testing.assert_allclose(np.linalg.norm(n[closed], axis=-1), 1, atol=1e-5)
    assert (n[20, w // 2 - 3 : w // 2 + 3, 0] < 0).all()  # between the two halves' normals
    assert (n[20, w // 2 - 3 : w // 2 + 3, 0] > -np.sqrt(0.5)).all()
    assert c[20, w // 2 - 3 : w // 2 + 3].max() == pytest.approx(0.5)
    np.testing.assert_array_equal(d[~holes], depth[~holes])  # nothing else changes
    d0, _, _ = fill_gaps(d_in, normal, conf, max_gap_px=0, max_rel_step=0.025)
    np.testing.assert_array_equal(d0, d_in)


def test_fill_gaps_leaves_the_pixels_next_to_a_depth_step_empty():
    """With a step clearance, a gap whose two ends lie on one surface is still closed far from
    an occluding edge, but not within the clearance of one (where the measured depths are the
    least reliable); without it both are closed. The depth stage's default takes it."""
    from mvs_cli.config import load_config
    from mvs_cli.dense.filtering import depth_steps, fill_gaps
    from mvs_cli.stages.depth import filter_settings

    h, w = 40, 60
    depth = np.full((h, w), 2.0, np.float32)
    depth[:, 30:] = 3.0  # a foreground at 2 next to a background at 3: a step at x = 29 | 30
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 2] = -1
    conf = np.full((h, w), 0.8, np.float32)
    holes = np.zeros((h, w), bool)
    holes[20, 5:9] = True  # on the foreground, 21 px from the step
    holes[10, 25:28] = True  # on the foreground too, 2 px from the step
    d_in = np.where(holes, 0, depth)
    steps = depth_steps(d_in, 0.025)
    assert steps[:, 29:31].all() and steps.sum() == 2 * h
    d, n, c = fill_gaps(d_in, normal, conf, 15, 0.025, step_clearance_px=8)
    np.testing.assert_allclose(d[20, 5:9], 2.0, rtol=1e-6)
    assert (d[10, 25:28] == 0).all() and (n[10, 25:28] == 0).all() and (c[10, 25:28] == 0).all()
    np.testing.assert_array_equal(d[~holes], d_in[~holes])  # measured pixels are kept
    d0, _, _ = fill_gaps(d_in, normal, conf, 15, 0.025, step_clearance_px=0)
    np.testing.assert_allclose(d0[holes], 2.0, rtol=1e-6)
    cfg = load_config().depth
    assert filter_settings(cfg).fill_gap_step_clearance_px == cfg.fill_gap_step_clearance_px == 8


def test_depth_range_of_a_view_without_its_own_sparse_points():
    from mvs_cli.dense.views import ViewCamera, depth_range_of

    P = _pose(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 4.0]))
    view = ViewCamera("v", K, P, W, H)
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1, 1, (200, 2)), rng.uniform(3, 5, 200)]
    lo, hi = depth_range_of(view, pts, pts, 0.25)
    assert 2.2 < lo < 3.0 and 5.0 < hi < 6.3
    # It sees none of them itself: the model's points that project into it give the range.
    lo2, hi2 = depth_range_of(view, np.zeros((0, 3)), pts, 0.25)
    assert (lo2, hi2) == pytest.approx((lo, hi), rel=0.05)
    behind = pts * [1, 1, -1]
    assert depth_range_of(view, np.zeros((0, 3)), behind, 0.25) is None


def test_pyramid_levels_keep_the_coarsest_level_near_one_size():
    auto = pm.PatchMatchParams()
    assert pm.pyramid_levels((480, 640), auto) == 2  # 320 px at the top
    assert pm.pyramid_levels((667, 1000), auto) == 2  # 500
    assert pm.pyramid_levels((1333, 2000), auto) == 3  # 500
    assert pm.pyramid_levels((2048, 3072), auto) == 4  # 384
    assert pm.pyramid_levels((100, 120), auto) == 1
    assert pm.pyramid_levels((1333, 2000), pm.PatchMatchParams(num_levels=2)) == 2
