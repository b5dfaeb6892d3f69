"""Tests of mvs_cli.eval.sfm on small seeded synthetic models and the Middlebury ground truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from mvs_cli.errors import ModelMismatchError, UserInputError
from mvs_cli.eval.sfm import alignment as se
from mvs_cli.eval.sfm import (
    compare_models,
    exceeds,
    format_comparison,
    pose_auc,
    relative_pose_errors,
    rotation_angle_deg,
)
from mvs_cli.io.colmap_model import load_model

from conftest import dataset

TEMPLE = "middlebury_mview_templeSparseRing"

# A pose is (name, R cam_from_world 3x3, camera centre c in world coordinates).
Pose = tuple[str, np.ndarray, np.ndarray]


def make_model(poses: list[Pose], ids: list[int] | None = None) -> pycolmap.Reconstruction:
    """A reconstruction with one PINHOLE camera and one registered image per pose."""
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 500.0, 640, 480)
    rec.add_camera_with_trivial_rig(cam)
    ids = ids or list(range(1, len(poses) + 1))
    for image_id, (name, R, c) in zip(ids, poses, strict=True):
        im = pycolmap.Image(name=name, camera_id=1, image_id=image_id)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c))
    return rec


def random_poses(n: int, seed: int = 0, centres: np.ndarray | None = None) -> list[Pose]:
    rng = np.random.default_rng(seed)
    rots = Rotation.random(n, random_state=seed).as_matrix()
    c = rng.uniform(-1, 1, (n, 3)) if centres is None else centres
    return [(f"img_{i:03d}.jpg", rots[i], c[i]) for i in range(n)]


def poses_of(rec: pycolmap.Reconstruction) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for im in rec.images.values():
        if im.has_pose:
            T = im.cam_from_world()
            R = T.rotation.matrix()
            out[im.name] = (R, -R.T @ T.translation)
    return out


def similar(
    poses: list[Pose], scale: float = 3.7, seed: int = 1, shuffle: bool = True
) -> list[Pose]:
    """``poses`` in another world (new_from_old = scale, random rotation, translation), using
    pycolmap's own Reconstruction.transform, in shuffled order."""
    rec = make_model(poses)
    R = Rotation.random(random_state=seed).as_matrix()
    rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), np.array([4.0, -2.0, 7.5])))
    new = poses_of(rec)
    out = [(name, *new[name]) for name, _, _ in poses]
    if shuffle:
        order = np.random.default_rng(seed).permutation(len(out))
        out = [out[i] for i in order]
    return out


def rotate_camera(pose: Pose, angle_deg: float, axis=(0.3, -0.5, 0.8)) -> Pose:
    """The same camera (same centre) turned by ``angle_deg`` about ``axis`` (camera frame)."""
    name, R, c = pose
    axis = np.asarray(axis) / np.linalg.norm(axis)
    Q = Rotation.from_rotvec(np.radians(angle_deg) * axis).as_matrix()
    return name, Q @ R, c


def ids_for(n: int) -> list[int]:
    return [100 + 7 * i for i in reversed(range(n))]  # other ids, other order than A's


# --------------------------------------------------------------------------------------------
# Angles and AUC


def test_rotation_angle_is_accurate_and_never_nan():
    rots = Rotation.random(50, random_state=3)
    np.testing.assert_allclose(
        rotation_angle_deg(rots.as_matrix()), np.degrees(rots.magnitude()), atol=1e-9
    )
    tiny = Rotation.from_rotvec([1e-9, 0, 0]).as_matrix()
    assert rotation_angle_deg(tiny) == pytest.approx(math.degrees(1e-9), rel=1e-6)
    # rounding pushes (trace - 1) / 2 outside [-1, 1]: arccos would give nan, this must not
    over = np.eye(3) * (1 + 1e-12)
    flip = np.diag([-1.0, -1.0, 1.0]) * (1 + 1e-12)
    with np.errstate(all="raise"):
        assert rotation_angle_deg(over) == pytest.approx(0.0, abs=1e-9)
        assert rotation_angle_deg(flip) == pytest.approx(180.0, abs=1e-9)
        assert se.angle_between_deg(np.array([1.0, 0, 0]), np.array([2.0, 0, 0])) == 0.0
        assert se.angle_between_deg(np.array([1.0, 0, 0]), np.array([-3.0, 0, 0])) == 180.0


def test_pose_auc_hand_computed():
    # errors 1 and 3: curve (0,0) (1,.5) (3,1)
    # T=2: 0.5*1*0.5 + 1*0.5 (flat at .5 from 1 to 2) = 0.75 -> /2
    # T=5: 0.25 + (0.5+1)/2*2 + 2*1 = 3.75 -> /5
    # T=1: an error equal to the threshold does not count (searchsorted "left", as in the
    # reference implementation): flat at recall 0 -> 0
    auc = pose_auc(np.array([3.0, 1.0]), (1, 2, 5))
    assert auc == pytest.approx({1: 0.0, 2: 0.375, 5: 0.75})
    # T=1.5: 0.25 + 0.5 * 0.5 = 0.5 -> /1.5
    assert pose_auc(np.array([3.0, 1.0]), (1.5,))[1] == pytest.approx(0.5 / 1.5)
    assert pose_auc(np.zeros(7)) == pytest.approx({1: 1.0, 2: 1.0, 5: 1.0, 10: 1.0})
    assert pose_auc(np.full(3, 20.0)) == pytest.approx({1: 0.0, 2: 0.0, 5: 0.0, 10: 0.0})
    # 3 of 4 exact, one failed (nan): recall 0.75 from 0 on
    assert pose_auc(np.array([0.0, 0.0, 0.0, np.nan]), (10,)) == pytest.approx({10: 0.75})
    # one error of 4 deg: triangle up to 4 (area 2), then flat at 1 up to 10
    assert pose_auc(np.array([4.0]), (10,)) == pytest.approx({10: (2 + 6) / 10})
    assert pose_auc(np.array([]), (5,)) == {5: 0.0}


def test_pair_errors_match_the_definition():
    a = random_poses(6, seed=4)
    b = random_poses(6, seed=5)  # unrelated poses: big errors of all sizes
    stats = relative_pose_errors(make_model(a), make_model(b))
    ra, rb, da, db = [], [], [], []
    for i in range(6):
        for j in range(i + 1, 6):
            for poses, rot, dirs in ((a, ra, da), (b, rb, db)):
                Ri, Rj = poses[i][1], poses[j][1]
                ti, tj = -Ri @ poses[i][2], -Rj @ poses[j][2]
                Rij = Rj @ Ri.T
                rot.append(Rij)
                dirs.append(tj - Rij @ ti)
    rot_err = [rotation_angle_deg(x @ y.T) for x, y in zip(ra, rb, strict=True)]
    dir_err = [
        math.degrees(math.acos(np.clip(x @ y / np.linalg.norm(x) / np.linalg.norm(y), -1, 1)))
        for x, y in zip(da, db, strict=True)
    ]
    assert stats.num_pairs == 15
    assert stats.rotation_median_deg == pytest.approx(np.median(rot_err), abs=1e-9)
    assert stats.rotation_max_deg == pytest.approx(np.max(rot_err), abs=1e-9)
    assert stats.direction_median_deg == pytest.approx(np.median(dir_err), abs=1e-7)
    assert stats.direction_max_deg == pytest.approx(np.max(dir_err), abs=1e-7)
    assert stats.auc == pytest.approx(pose_auc(np.maximum(rot_err, dir_err)))


def test_zero_baseline_pairs_are_skipped_for_directions():
    a = random_poses(3, seed=6)
    a[1] = (a[1][0], a[1][1], a[0][2].copy())  # images 0 and 1 share a centre
    b = [rotate_camera(p, 0.0) for p in a]
    stats = relative_pose_errors(make_model(a), make_model(b))
    assert stats.num_pairs == 3 and stats.direction_max_deg == pytest.approx(0, abs=1e-9)
    two = relative_pose_errors(make_model(a[:2]), make_model([rotate_camera(a[0], 3), a[1]]))
    assert two.num_pairs == 1 and math.isnan(two.direction_median_deg)
    assert two.rotation_max_deg == pytest.approx(3.0)


# --------------------------------------------------------------------------------------------
# Comparisons


def test_identity_gives_zero_errors():
    a = make_model(random_poses(10))
    c = compare_models(a, a)
    assert (c.num_images_a, c.num_images_b, c.num_common) == (10, 10, 10)
    assert c.only_in_a == () and c.only_in_b == ()
    assert c.rotation_max_deg < 1e-9 and c.position_max < 1e-9 and c.position_max_rel < 1e-9
    assert c.pairs.rotation_max_deg < 1e-9 and c.pairs.direction_max_deg < 1e-9
    assert c.pairs.auc == {1: 1.0, 2: 1.0, 5: 1.0, 10: 1.0}
    assert c.alignment["scale"] == pytest.approx(1.0) and c.alignment["num_inliers"] == 10
    cs = np.array([p[2] for p in random_poses(10)])
    size = np.median(np.linalg.norm(cs - cs.mean(axis=0), axis=1))
    assert c.scene_size_a == pytest.approx(size) and size > 0


def test_similarity_with_other_ids_and_order_is_aligned_away():
    a = random_poses(10)
    b = similar(a, scale=3.7)
    assert [p[0] for p in b] != [p[0] for p in a]
    c = compare_models(make_model(a), make_model(b, ids=ids_for(10)))
    assert c.num_common == 10
    assert c.rotation_max_deg < 1e-6 and c.position_max_rel < 1e-6
    assert c.pairs.rotation_max_deg < 1e-6 and c.pairs.direction_max_deg < 1e-6
    assert c.alignment["scale"] == pytest.approx(1 / 3.7, rel=1e-9)
    assert c.alignment["method"] == "centres"
    R = np.array(c.alignment["rotation"])
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert [e.name for e in c.per_image] == sorted(p[0] for p in a)


def test_one_camera_turned_by_2_degrees():
    a = random_poses(10)
    b = similar(a)
    k = next(i for i, p in enumerate(b) if p[0] == "img_004.jpg")
    b[k] = rotate_camera(b[k], 2.0)
    c = compare_models(make_model(a), make_model(b, ids=ids_for(10)))
    errs = {e.name: e for e in c.per_image}
    assert errs["img_004.jpg"].rotation_error_deg == pytest.approx(2.0, abs=1e-6)
    assert max(e.rotation_error_deg for n, e in errs.items() if n != "img_004.jpg") < 1e-6
    assert c.position_max < 1e-6  # the centre did not move
    assert c.rotation_max_deg == pytest.approx(2.0, abs=1e-6)
    assert c.pairs.rotation_max_deg == pytest.approx(2.0, abs=1e-6)
    assert c.pairs.direction_max_deg <= 2.0 + 1e-6
    # 36 of 45 pairs exact, 9 at 2 deg: @1: flat 0.8; @5: (0.8 + 0.8 + 1/45) / 2 * 2 + 3, / 5
    assert c.pairs.auc[1] == pytest.approx(0.8, abs=1e-6)
    assert c.pairs.auc[5] == pytest.approx((0.8 + 0.8 + 1 / 45 + 3) / 5, abs=1e-6)
    assert c.pairs.auc[10] == pytest.approx((0.8 + 0.8 + 1 / 45 + 8) / 10, abs=1e-6)


def test_exceeds_reports_reasons():
    a = random_poses(10)
    b = [rotate_camera(p, 2.0) if p[0] == "img_002.jpg" else p for p in similar(a)]
    c = compare_models(make_model(a), make_model(b))
    assert exceeds(c, None, None) == []
    assert exceeds(c, 2.5, 1e-6) == []
    reasons = exceeds(c, 1.0, None)
    assert len(reasons) == 1 and "img_002.jpg" in reasons[0] and "1 of 10" in reasons[0]
    b2 = [(n, R, c0 + 0.1) if n == "img_007.jpg" else (n, R, c0) for n, R, c0 in b]
    c2 = compare_models(make_model(a), make_model(b2))
    both = exceeds(c2, 1.0, 1e-3)
    assert len(both) == 2 and "position" in both[1] and "img_007.jpg" in both[1]


def test_outlier_does_not_spoil_the_alignment():
    a = random_poses(12, seed=2)
    b = similar(a, scale=0.5)
    k = next(i for i, p in enumerate(b) if p[0] == "img_005.jpg")
    name, R, c0 = b[k]
    b[k] = (name, R, c0 + np.array([30.0, -10.0, 5.0]))  # far away (B's units)
    c = compare_models(make_model(a), make_model(b))
    assert c.alignment["outliers"] == ["img_005.jpg"] and c.alignment["num_inliers"] == 11
    good = [e for e in c.per_image if e.name != "img_005.jpg"]
    assert max(e.position_error_rel for e in good) < 1e-6
    assert max(e.rotation_error_deg for e in good) < 1e-6
    bad = next(e for e in c.per_image if e.name == "img_005.jpg")
    assert bad.position_error_rel > 10 and c.position_max == bad.position_error
    assert c.position_median_rel < 1e-6
    assert c.pairs.direction_max_deg > 1  # pairs with the outlier see it without alignment


def test_many_images_with_outliers_is_robust_and_deterministic():
    a = random_poses(40, seed=8)  # C(40, 3) > iteration cap: random sampling
    b = similar(a, scale=2.0, seed=9)
    rng = np.random.default_rng(10)
    moved = {p[0] for p in b[:8]}
    b = [(n, R, c0 + rng.uniform(-5, 5, 3)) if n in moved else (n, R, c0) for n, R, c0 in b]
    ma, mb = make_model(a), make_model(b)
    c1 = compare_models(ma, mb, seed=3)
    c2 = compare_models(ma, mb, seed=3)
    assert c1.to_dict() == c2.to_dict()
    assert set(c1.alignment["outliers"]) == moved
    assert max(e.position_error_rel for e in c1.per_image if e.name not in moved) < 1e-6


def test_collinear_cameras_give_no_false_rotation_error():
    n = 8
    centres = np.outer(np.linspace(-2, 2, n), [0.6, 0.0, 0.8]) + np.array([0.5, 1.0, -1.0])
    a = random_poses(n, seed=11, centres=centres)
    b = similar(a, scale=3.7, seed=12)
    c = compare_models(make_model(a), make_model(b, ids=ids_for(n)))
    assert c.alignment["method"] == "orientations+centres"
    assert c.alignment["collinearity"] < 1e-9
    assert c.rotation_max_deg < 1e-6 and c.position_max_rel < 1e-6
    assert c.alignment["scale"] == pytest.approx(1 / 3.7)
    # two common images: a line too
    two = compare_models(make_model(a[:2]), make_model(similar(a[:2])))
    assert two.num_common == 2 and two.rotation_max_deg < 1e-6 and two.position_max_rel < 1e-6


def test_nearly_collinear_noisy_cameras_fountain_case():
    """Centres close to a line, B with 2% position noise and ~0.03 deg rotation noise: a
    centre-only Umeyama fit turns about the line and reports a false, nearly constant
    rotation error on every image; the orientation average does not."""
    n = 11
    rng = np.random.default_rng(13)
    line = np.outer(np.linspace(-1, 1, n), [1.0, 0.0, 0.0])
    centres = line + rng.normal(0, 0.01, (n, 3))
    a = random_poses(n, seed=14, centres=centres)
    size = np.median(np.linalg.norm(centres - centres.mean(axis=0), axis=1))
    b = [
        (name, Rotation.from_rotvec(rng.normal(0, 3e-4, 3)).as_matrix() @ R, c0)
        for name, R, c0 in a
    ]
    b = [(nm, R, c0 + rng.normal(0, 0.02 * size, 3)) for nm, R, c0 in similar(b, shuffle=False)]
    c = compare_models(make_model(a), make_model(b))
    assert c.alignment["method"] == "orientations+centres"
    assert c.rotation_median_deg < 0.05 and c.rotation_max_deg < 0.1
    # what a centre-only alignment would report
    pa = np.array([p[2] for p in a])
    pb = np.array([p[2] for p in b])
    _, R, _ = se._umeyama(pa[None], pb[None])
    Ra = np.array([p[1] for p in a])
    Rb = np.array([p[1] for p in b])
    umeyama_err = rotation_angle_deg(Ra @ np.swapaxes(Rb @ R[0].T, 1, 2))
    assert np.median(umeyama_err) > 0.5 and np.ptp(umeyama_err) < 0.1


def test_registration_sets_differ():
    a = random_poses(10)
    rec_a = make_model(a[:8])
    unreg = pycolmap.Image(name="unregistered.jpg", camera_id=1, image_id=99)
    rec_a.add_image_with_trivial_frame(unreg)  # no pose: not registered
    assert not rec_a.images[99].has_pose
    rec_b = make_model(similar(a[2:]), ids=ids_for(8))
    c = compare_models(rec_a, rec_b)
    assert (c.num_images_a, c.num_images_b, c.num_common) == (8, 8, 6)
    assert c.only_in_a == ("img_000.jpg", "img_001.jpg")
    assert c.only_in_b == ("img_008.jpg", "img_009.jpg")
    assert c.rotation_max_deg < 1e-6 and c.position_max_rel < 1e-6
    text = format_comparison(c, "gt", "ours")
    assert "only in gt (2): img_000.jpg, img_001.jpg" in text
    assert "only in ours (2): img_008.jpg, img_009.jpg" in text


def test_fewer_than_two_common_images_raises():
    a = random_poses(4)
    b = [(f"other_{i}.jpg", R, c) for i, (_, R, c) in enumerate(a)]
    b[0] = a[0]
    with pytest.raises(ModelMismatchError, match="share 1 registered image") as err:
        compare_models(make_model(a), make_model(b))
    assert isinstance(err.value, UserInputError) and "\n" not in str(err.value)
    with pytest.raises(ModelMismatchError):
        relative_pose_errors(make_model(a), make_model(b))
    with pytest.raises(UserInputError, match="threshold"):
        compare_models(make_model(a), make_model(a), ransac_threshold_rel=0)


def test_format_and_to_dict():
    a = random_poses(5)
    b = [rotate_camera(p, 1.5) if p[0] == "img_001.jpg" else p for p in similar(a)]
    c = compare_models(make_model(a), make_model(b))
    d = json.loads(json.dumps(c.to_dict(), allow_nan=False))
    assert d["num_common"] == 5 and len(d["per_image"]) == 5
    assert set(d["pairs"]["auc"]) == {"1", "2", "5", "10"}
    assert len(d["alignment"]["rotation"]) == 3
    text = format_comparison(c, "A", "B")
    assert "img_001.jpg" in text and "AUC" in text and "rotation [deg]" in text
    assert "img_001.jpg" not in format_comparison(c, per_image=False)
    # the JSON holds the comparison's own numbers: the turned camera's error is 1.5 deg
    worst = max(d["per_image"], key=lambda e: e["rotation_error_deg"])
    assert worst["name"] == "img_001.jpg"
    assert worst["rotation_error_deg"] == pytest.approx(1.5, abs=0.05)


# --------------------------------------------------------------------------------------------
# Loading


def test_load_model_text_and_binary(tmp_path: Path):
    rec = make_model(random_poses(5))
    (tmp_path / "txt").mkdir()
    (tmp_path / "bin").mkdir()
    rec.write_text(str(tmp_path / "txt"))
    rec.write_binary(str(tmp_path / "bin"))
    for sub in ("txt", "bin"):
        loaded = load_model(tmp_path / sub)
        assert loaded.num_reg_images() == 5
        assert compare_models(rec, loaded).rotation_max_deg < 1e-6


def test_load_model_errors_name_the_path(tmp_path: Path):
    with pytest.raises(UserInputError, match="does not exist"):
        load_model(tmp_path / "missing")
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(UserInputError, match="not a folder"):
        load_model(tmp_path / "file.txt")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(UserInputError, match="holds no COLMAP model") as err:
        load_model(empty)
    assert str(empty) in str(err.value)
    make_model(random_poses(3)).write_binary(str(_mkdir(empty / "0")))
    with pytest.raises(UserInputError, match="subfolders 0"):
        load_model(empty)
    bad = _mkdir(tmp_path / "bad")
    for n in ("cameras", "images", "points3D"):
        (bad / f"{n}.txt").write_text("1 garbage\n")
    with pytest.raises(UserInputError, match="cannot read") as err:
        load_model(bad)
    assert str(bad) in str(err.value) and "\n" not in str(err.value)
    none = _mkdir(tmp_path / "none")
    (none / "cameras.txt").write_text("1 PINHOLE 640 480 500 500 320 240\n")
    (none / "images.txt").write_text("")
    (none / "points3D.txt").write_text("")
    with pytest.raises(UserInputError, match="no registered image"):
        load_model(none)


def _mkdir(p: Path) -> Path:
    p.mkdir(parents=True)
    return p


@pytest.mark.real
def test_temple_ground_truth(tmp_path: Path):
    gt = load_model(dataset(TEMPLE) / "gt_colmap")
    assert gt.num_reg_images() == 16
    c = compare_models(gt, gt)
    assert c.num_common == 16 and c.rotation_max_deg < 1e-9 and c.position_max_rel < 1e-9
    assert c.pairs.auc[1] == 1.0
    # a similarity-transformed binary copy (pycolmap's transform) compares as equal too
    moved = pycolmap.Reconstruction(gt)
    R = Rotation.random(random_state=5).as_matrix()
    moved.transform(pycolmap.Sim3d(2.5, pycolmap.Rotation3d(R), np.array([1.0, 2.0, 3.0])))
    moved.write_binary(str(_mkdir(tmp_path / "moved")))
    c2 = compare_models(gt, load_model(tmp_path / "moved"))
    assert c2.rotation_max_deg < 1e-6 and c2.position_max_rel < 1e-6
    assert c2.alignment["scale"] == pytest.approx(1 / 2.5)
