"""Source-view selection on narrow baselines: a view whose sources all see it under less than
``min_tri_angle_deg`` still gets the best of them (flagged ``narrow``); only views that no other
view sees with measurable parallax are skipped."""

from __future__ import annotations

import numpy as np
import pycolmap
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


def test_a_narrow_views_depth_range_reaches_where_parallax_is_lost():
    """The arc's points lie at depths 2.6-3.8; SfM would keep no point farther off on so
    narrow a baseline, so the far bound comes from the parallax: f * baseline / 1 px, at most
    10x the points' far end."""
    narrow, _ = plan_views(_arc_model([0.0, 0.5, 1.0, 1.5]), ViewSettings(num_sources=3))
    wide, _ = plan_views(_arc_model([0.0, 10.0, 20.0]), ViewSettings(num_sources=3))
    lo_w, hi_w = wide[0].depth_range
    assert hi_w < 5.0  # the sparse points' range, widened by its 25 % margin
    lo_n, hi_n = narrow[0].depth_range
    assert lo_n == lo_w
    baseline = 2 * 3.2 * np.sin(np.radians(1.5) / 2)  # to the widest source, 1.5 deg away
    assert np.isclose(hi_n, min(704.0 * baseline / 1.0, 10 * hi_w))
    assert hi_n > 5 * hi_w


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
