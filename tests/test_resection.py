"""Resection of one camera from 3D-2D correspondences (mvs_cli.rig.resection)."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mvs_cli.errors import CorrespondenceFileError, ResectionError, UserInputError
from mvs_cli.rig.resection import (
    Resection,
    decompose_camera_matrix,
    dlt_camera_matrix,
    read_correspondences,
    resect,
)

K_TRUE = np.array([[800.0, 0.0, 320.3], [0.0, 780.0, 241.7], [0.0, 0.0, 1.0]])
R_TRUE = Rotation.from_euler("zyx", [25.0, -35.0, 50.0], degrees=True).as_matrix()
T_TRUE = np.array([0.4, -0.3, 2.5])
C_TRUE = -R_TRUE.T @ T_TRUE
P_TRUE = K_TRUE @ np.hstack([R_TRUE, T_TRUE[:, None]])
SIZE_PX = (640, 480)


def rel(est: np.ndarray, true: np.ndarray) -> float:
    return float(np.linalg.norm(est - true) / np.linalg.norm(true))


def scene(n: int, seed: int = 0, noise_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` world points seen by the true camera inside a 640 x 480 image at depths 3 to 8,
    and their pixels with Gaussian noise of ``noise_px``."""
    rng = np.random.default_rng(seed)
    px = rng.uniform([20.0, 20.0], [SIZE_PX[0] - 20.0, SIZE_PX[1] - 20.0], (n, 2))
    depth = rng.uniform(3.0, 8.0, n)
    rays = np.linalg.solve(K_TRUE, np.hstack([px, np.ones((n, 1))]).T).T
    cam = rays * depth[:, None]
    world = (cam - T_TRUE) @ R_TRUE  # R^T (X_cam - t), row-wise
    return world, px + rng.normal(0.0, noise_px, px.shape)


def reproject(world: np.ndarray) -> np.ndarray:
    x = np.hstack([world, np.ones((len(world), 1))]) @ P_TRUE.T
    return x[:, :2] / x[:, 2:]


def test_scene_is_consistent():
    world, px = scene(20)
    np.testing.assert_allclose(reproject(world), px, atol=1e-9)


@pytest.mark.parametrize("refine", [True, False])
def test_recovers_synthetic_camera_without_noise(refine):
    world, px = scene(20)
    res = resect(world, px, refine=refine)
    assert isinstance(res, Resection) and res.num_points == 20
    R, t = res.cam_from_world[:, :3], res.cam_from_world[:, 3]
    assert rel(res.K, K_TRUE) < 1e-6
    assert rel(R, R_TRUE) < 1e-6
    assert rel(t, T_TRUE) < 1e-6
    assert rel(res.center_world, C_TRUE) < 1e-6
    assert res.rms_px < 1e-6 and res.dlt_rms_px < 1e-6
    assert res.residuals_px.shape == (20,) and res.residuals_px.max() < 1e-6
    assert res.K[2, 2] == 1.0 and abs(res.K[0, 1]) < 1e-6


def test_dlt_alone_without_noise():
    world, px = scene(20, seed=3)
    P = dlt_camera_matrix(world, px)
    assert np.linalg.norm(P) == pytest.approx(1.0) and np.linalg.det(P[:, :3]) > 0
    assert rel(P, P_TRUE / np.linalg.norm(P_TRUE)) < 1e-6
    K, R, t = decompose_camera_matrix(P)
    assert rel(K, K_TRUE) < 1e-6 and rel(R, R_TRUE) < 1e-6 and rel(t, T_TRUE) < 1e-6


def test_dlt_does_not_depend_on_units():
    world, px = scene(20, seed=4)
    K, R, t = decompose_camera_matrix(dlt_camera_matrix(world * 1000.0 + 5e4, px))
    assert rel(K, K_TRUE) < 1e-6 and rel(R, R_TRUE) < 1e-6
    assert rel(-R.T @ t, C_TRUE * 1000.0 + 5e4) < 1e-9


@pytest.mark.parametrize("seed", range(20))
def test_rq_decomposition_invariants_on_random_matrices(seed):
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(3, 4)) * rng.uniform(0.01, 100.0)
    K, R, t = decompose_camera_matrix(P)
    assert K[1, 0] == K[2, 0] == K[2, 1] == 0.0
    assert (np.diag(K) > 0).all() and K[2, 2] == 1.0
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    C = -R.T @ t
    rebuilt = K @ R @ np.hstack([np.eye(3), -C[:, None]])
    # equal up to a scale of either sign
    scale = (rebuilt.ravel() @ P.ravel()) / (P.ravel() @ P.ravel())
    np.testing.assert_allclose(rebuilt, scale * P, atol=1e-10 * np.abs(rebuilt).max())
    # and the centre is P's null vector
    np.testing.assert_allclose(P @ np.append(C, 1.0), 0.0, atol=1e-10 * np.abs(P).max())


def test_decompose_keeps_skew():
    K_skew = K_TRUE + np.array([[0.0, 3.5, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    K, R, t = decompose_camera_matrix(-7.0 * K_skew @ np.hstack([R_TRUE, T_TRUE[:, None]]))
    assert rel(K, K_skew) < 1e-12 and rel(R, R_TRUE) < 1e-12 and rel(t, T_TRUE) < 1e-12


def test_refinement_with_noise_lowers_rms_and_recovers_focal():
    world, px = scene(50, seed=1, noise_px=0.5)
    dlt = resect(world, px, refine=False)
    assert dlt.rms_px == dlt.dlt_rms_px
    full = resect(world, px, zero_skew=False)
    assert full.dlt_rms_px == pytest.approx(dlt.dlt_rms_px, rel=1e-12)
    assert full.rms_px <= full.dlt_rms_px + 1e-9
    assert 0.3 < full.rms_px < 0.7  # about the noise
    zero = resect(world, px)  # zero skew: one parameter fewer than the DLT and the full fit,
    assert zero.K[0, 1] == 0.0  # so its RMS is above the full fit's, and near the DLT's
    assert full.rms_px <= zero.rms_px + 1e-9
    assert zero.rms_px == pytest.approx(dlt.dlt_rms_px, rel=0.1)
    for res in (full, zero):
        assert res.K[0, 0] == pytest.approx(800.0, rel=0.01)
        assert res.K[1, 1] == pytest.approx(780.0, rel=0.01)
        assert rel(res.center_world, C_TRUE) < 0.02
        assert np.sqrt(np.mean(res.residuals_px**2)) == pytest.approx(res.rms_px)


def test_exactly_six_points():
    world, px = scene(6, seed=2)
    res = resect(world, px)
    assert res.num_points == 6
    assert rel(res.K, K_TRUE) < 1e-6 and rel(res.center_world, C_TRUE) < 1e-6


def test_five_points_raise():
    world, px = scene(5)
    with pytest.raises(ResectionError, match="at least 6 correspondences, got 5"):
        resect(world, px)


def test_coplanar_points_raise():
    world, px = scene(20)
    world[:, 2] = 1.0  # any plane
    with pytest.raises(ResectionError, match="coplanar.*mvs calibrate"):
        resect(world, px)
    tilted = np.c_[world[:, :2], world[:, :2] @ [0.3, -0.2] + 4.0] @ R_TRUE
    with pytest.raises(ResectionError, match="coplanar"):
        dlt_camera_matrix(tilted, px)


def test_non_finite_values_raise_with_the_value():
    world, px = scene(10)
    world[4, 1] = np.nan
    with pytest.raises(ResectionError, match=r"points_world\[4\] = \[.*nan.*\] is not finite"):
        resect(world, px)
    world, px = scene(10)
    px[7, 0] = np.inf
    with pytest.raises(ResectionError, match=r"points_px\[7\].*inf"):
        resect(world, px)


def test_bad_shapes_raise():
    world, px = scene(10)
    with pytest.raises(ResectionError, match=r"shape \(N, 3\), got \(10, 2\)"):
        resect(world[:, :2], px)
    with pytest.raises(ResectionError, match="10 points but points_px has 9"):
        resect(world, px[:9])
    with pytest.raises(ResectionError, match=r"shape \(3, 4\), got \(3, 3\)"):
        decompose_camera_matrix(np.eye(3))
    with pytest.raises(ResectionError, match="singular"):
        decompose_camera_matrix(np.hstack([np.zeros((3, 3)), np.ones((3, 1))]))


def test_points_behind_the_camera_raise():
    world, px = scene(12)
    mirrored = np.c_[px[:, 0], SIZE_PX[1] - px[:, 1]]  # v growing upwards: not a real camera
    with pytest.raises(ResectionError, match="behind the camera"):
        resect(world, mirrored)


def test_errors_are_user_input_errors():
    assert issubclass(ResectionError, UserInputError)
    assert issubclass(CorrespondenceFileError, ResectionError)
    e = pickle.loads(pickle.dumps(CorrespondenceFileError("a.txt", 3, "bad")))
    assert str(e) == "a.txt, line 3: bad" and e.line == 3


def test_to_dict_is_json_ready():
    world, px = scene(20)
    d = resect(world, px).to_dict()
    assert json.loads(json.dumps(d)) == d
    assert set(d) == {
        "K", "R", "t", "center", "fx", "fy", "cx", "cy", "skew",
        "rms_px", "dlt_rms_px", "num_points", "residuals_px",
    }  # fmt: skip
    assert d["fx"] == pytest.approx(800.0) and d["cy"] == pytest.approx(241.7)
    assert d["num_points"] == 20 and len(d["residuals_px"]) == 20
    np.testing.assert_allclose(d["center"], C_TRUE, rtol=1e-6)


def test_resection_is_read_only():
    world, px = scene(20)
    res = resect(world, px)
    with pytest.raises(ValueError):
        res.K[0, 0] = 1.0
    with pytest.raises(AttributeError):
        res.rms_px = 0.0  # type: ignore[misc]


def test_read_correspondences_round_trip(tmp_path):
    world, px = scene(8, seed=5)
    lines = ["# surveyed points, metres and pixels", "", "X, Y, Z, u, v  # header"]
    for i, (X, x) in enumerate(zip(world, px, strict=True)):
        values = [repr(float(v)) for v in (*X, *x)]
        if i % 2:
            lines.append(", ".join(values) + f"  # target {i}")
        else:
            lines.append("\t ".join(values))
        if i == 3:
            lines += ["   ", "# a comment between rows"]
    path = tmp_path / "points.txt"
    path.write_text("\n".join(lines) + "\n")
    read_world, read_px = read_correspondences(path)
    np.testing.assert_array_equal(read_world, world)
    np.testing.assert_array_equal(read_px, px)
    res = resect(read_world, read_px)
    assert rel(res.K, K_TRUE) < 1e-6


def test_read_correspondences_without_header(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("1,2,3,4,5\n6 7 8 9 10\n")
    world, px = read_correspondences(str(path))
    assert world.tolist() == [[1, 2, 3], [6, 7, 8]] and px.tolist() == [[4, 5], [9, 10]]


@pytest.mark.parametrize(
    ("body", "line", "problem"),
    [
        ("# c\n1 2 3 4 5\n\n1 2 x 4 5\n", 4, "'x' is not a number"),
        ("1 2 3 4 5\n1 2 3 4\n", 2, "expected 5 values X Y Z u v, got 4"),
        ("1 2 3 4 5 6\n", 1, "got 6"),
        ("X Y Z u v\n1 2 3 4 5\nX Y Z u v\n", 3, "'X' is not a number"),  # header only first
        ("1 2 3 4 5\n1 2 nan 4 5\n", 2, "not finite"),
    ],
)
def test_read_correspondences_bad_line_names_file_and_line(tmp_path, body, line, problem):
    path = tmp_path / "bad.txt"
    path.write_text(body)
    with pytest.raises(CorrespondenceFileError) as info:
        read_correspondences(path)
    assert str(info.value).startswith(f"{path}, line {line}: ")
    assert problem in str(info.value) and info.value.line == line


def test_read_correspondences_missing_or_empty_file(tmp_path):
    with pytest.raises(CorrespondenceFileError, match="cannot be read"):
        read_correspondences(tmp_path / "absent.txt")
    (tmp_path / "empty.txt").write_text("# nothing\nX Y Z u v\n")
    with pytest.raises(CorrespondenceFileError, match="no correspondences"):
        read_correspondences(tmp_path / "empty.txt")


def test_the_command_prints_the_camera_and_refuses_bad_files(tmp_path):
    from click.testing import CliRunner

    from mvs_cli.cli import cli

    world, px = scene(12, seed=7)
    path = tmp_path / "points.txt"
    path.write_text(
        "# X Y Z u v\n"
        + "\n".join(" ".join(f"{v:.12f}" for v in (*w, *p)) for w, p in zip(world, px, strict=True))
    )
    r = CliRunner().invoke(cli, ["resection", str(path), "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert rel(np.asarray(out["K"]), K_TRUE) < 1e-6 and out["num_points"] == 12
    r = CliRunner().invoke(cli, ["resection", str(path)])
    assert r.exit_code == 0 and "resection: 12 points" in r.output
    path.write_text("1 2 3 4 5\n1 2 3 4\n")
    r = CliRunner().invoke(cli, ["resection", str(path)])
    assert r.exit_code == 2 and "points.txt, line 2" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1
