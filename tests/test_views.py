"""Source-view selection on narrow baselines: a view whose sources all see it under less than
``min_tri_angle_deg`` still gets the best of them (flagged ``narrow``); only views that no other
view sees with measurable parallax are skipped."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from mvs_cli.dense.views import ViewSettings, plan_views


def _arc_model(angles_deg: list[float], distance: float = 3.2, n: int = 200):
    """Views on an arc around points near the origin (each view sees every point), PINHOLE
    f = 704 px at 640 x 480: the triangulation angle of two views is their angle difference."""
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.6, 0.6, (n, 2)), rng.uniform(-0.3, 0.3, n)]
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 704.0, 640, 480)
    cam.params = [704.0, 704.0, 320.0, 240.0]
    rec.add_camera_with_trivial_rig(cam)
    K = cam.calibration_matrix()
    for i, a in enumerate(np.radians(angles_deg), start=1):
        c = distance * np.array([np.sin(a), 0.0, -np.cos(a)])
        R = Rotation.from_rotvec([0.0, a, 0.0]).as_matrix()  # looking at the origin
        uvw = (pts @ R.T - R @ c) @ K.T
        uv = uvw[:, :2] / uvw[:, 2:]
        im = pycolmap.Image(
            name=f"v{i}.png",
            camera_id=1,
            image_id=i,
            points2D=[pycolmap.Point2D(p) for p in uv],
        )
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c))
    for k, p in enumerate(pts):
        track = pycolmap.Track()
        for i in range(1, len(angles_deg) + 1):
            track.add_element(i, k)
        rec.add_point3D(p, track)
    return rec


def test_narrow_baselines_get_sources_instead_of_being_skipped():
    rec = _arc_model([0.0, 0.5, 1.0, 1.5])  # every angle under the 2 deg of min_tri_angle_deg
    plans, skipped = plan_views(rec, ViewSettings(num_sources=3))
    assert skipped == []
    assert [p.ref.name for p in plans] == ["v1.png", "v2.png", "v3.png", "v4.png"]
    assert all(p.narrow and len(p.sources) == 3 for p in plans)
    assert [s.name for s in plans[0].sources] == ["v4.png", "v3.png", "v2.png"]  # widest first


def test_wide_baselines_are_not_narrow_and_no_parallax_is_skipped():
    plans, skipped = plan_views(_arc_model([0.0, 10.0, 20.0]), ViewSettings(num_sources=3))
    assert skipped == [] and not any(p.narrow for p in plans)
    # 1.5 deg at f = 704 px moves a point about 18 px: under 100 px nothing is measurable
    plans, skipped = plan_views(
        _arc_model([0.0, 0.5, 1.0, 1.5]), ViewSettings(num_sources=3, min_parallax_px=100)
    )
    assert plans == [] and len(skipped) == 4
    assert "move 100 px or more" in skipped[0].reason


def test_the_search_range_reaches_where_parallax_is_lost_and_the_start_is_the_sparse_range():
    """The arc's points lie at depths of about 2.9-3.5, but the search spans the frusta's
    overlap: out to where the widest source's parallax falls to 1 px (about f * baseline),
    narrow or not; the sparse points only give the random start's range (their percentiles,
    widened 25 %)."""
    for angles in ([0.0, 0.5, 1.0, 1.5], [0.0, 10.0, 20.0]):
        plans, _ = plan_views(_arc_model(angles), ViewSettings(num_sources=3))
        first = plans[0]
        baseline = 2 * 3.2 * np.sin(np.radians(angles[-1]) / 2)  # to the widest source
        lo, hi = first.depth_range
        # the parallax is f * angle at the image centre, a little more towards its borders
        assert 0.98 * 704.0 * baseline < hi < 1.1 * 704.0 * baseline
        assert lo < 2.0
        z = first.seeds_cam[:, 2]  # every point, in the reference frame
        assert len(z) == 200
        lo_z, hi_z = np.percentile(z, [1, 99])
        assert first.init_range == pytest.approx((0.75 * lo_z, 1.25 * hi_z))
        assert lo < 0.75 * lo_z and hi > 15 * hi_z
        assert first.start_range == first.init_range and not first.from_cameras


def _rectified_pair(width_px: int, height_px: int, f_px: float, baseline: float, points=None):
    """Two PINHOLE views of a rectified rig (the right one at +baseline along x), with the
    given world points (seen by both) or none."""
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", f_px, width_px, height_px)
    cam.params = [f_px, f_px, width_px / 2, height_px / 2]
    rec.add_camera_with_trivial_rig(cam)
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, float)
    for i, x in enumerate((0.0, baseline), start=1):
        t = np.array([-x, 0.0, 0.0])
        uvw = (pts + t) @ cam.calibration_matrix().T
        uv = uvw[:, :2] / uvw[:, 2:] if len(pts) else np.zeros((0, 2))
        im = pycolmap.Image(
            name=f"v{i}.png",
            camera_id=1,
            image_id=i,
            points2D=[pycolmap.Point2D(p) for p in uv],
        )
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(), t))
    for k, p in enumerate(pts):
        track = pycolmap.Track()
        track.add_element(1, k)
        track.add_element(2, k)
        rec.add_point3D(p, track)
    return rec


def test_a_rectified_pair_without_sparse_points_searches_every_disparity_the_width_allows():
    """No sparse point at all: both views are still planned, from the cameras; the search spans
    disparities from 1 px (min_parallax_px) to the image width, as SGBM's full range would,
    whatever the image size."""
    for w, h, f in ((400, 300, 380.0), (1600, 1200, 1500.0)):
        plans, skipped = plan_views(_rectified_pair(w, h, f, 0.1), ViewSettings())
        assert skipped == [] and [p.ref.name for p in plans] == ["v1.png", "v2.png"]
        for p in plans:
            assert p.from_cameras and p.init_range is None and len(p.seeds_cam) == 0
            assert [s.name for s in p.sources] == ["v2.png" if p.ref.name == "v1.png" else "v1.png"]
            lo, hi = p.depth_range
            fb = f * 0.1
            assert lo == pytest.approx(fb / (w - 0.5), rel=1e-6)  # the far border's pixel
            assert fb * 0.999 < hi < fb * 1.01  # 1 px of disparity
            assert p.start_range == p.depth_range


def test_sparse_points_on_one_side_do_not_cut_the_other():
    """Points only near (or only far): the search range is the same, only the start moves."""
    near = [[x, y, 2.0] for x in np.linspace(-0.5, 0.5, 6) for y in np.linspace(-0.3, 0.3, 4)]
    far = [[4 * x, 4 * y, 8.0] for x, y, _ in near]
    ranges = {}
    for name, pts in (("near", near), ("far", far)):
        plans, _ = plan_views(_rectified_pair(640, 480, 600.0, 0.2, pts), ViewSettings())
        ranges[name] = plans[0]
        assert not plans[0].from_cameras and len(plans[0].seeds_cam) == len(pts)
    assert ranges["near"].depth_range == ranges["far"].depth_range
    lo, hi = ranges["near"].depth_range
    assert lo < 0.5 and hi > 100.0  # 2 and 8 are both far inside
    assert ranges["near"].init_range == pytest.approx((2.0 * 0.75, 2.0 * 1.25))
    assert ranges["far"].init_range == pytest.approx((8.0 * 0.75, 8.0 * 1.25))


def test_check_views_are_the_sources_then_wider_views():
    """The filter checks against the sources first, then the views past
    ``max_tri_angle_deg`` (any angle checks depth), up to ``num_check_views``; never the view
    itself, and never a view under ``min_tri_angle_deg``."""
    rec = _arc_model([0.0, 1.0, 10.0, 20.0, 30.0, 80.0, 90.0])
    cfg = ViewSettings(num_sources=2, num_check_views=4)
    plans, _ = plan_views(rec, cfg)
    first = plans[0]
    assert [s.name for s in first.sources] == ["v4.png", "v5.png"]  # 20 and 30 deg: best
    assert first.check_views[:2] == ("v4.png", "v5.png")
    assert len(first.check_views) == 4
    assert set(first.check_views[2:]) <= {"v3.png", "v6.png", "v7.png"}
    assert "v1.png" not in first.check_views and "v2.png" not in first.check_views
    everything = plan_views(rec, ViewSettings(num_sources=2, num_check_views=20))[0][0]
    assert set(everything.check_views) == {"v3.png", "v4.png", "v5.png", "v6.png", "v7.png"}
