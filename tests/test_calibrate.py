"""Calibration: camera and rig files (tier 1), rendered chessboard and ChArUco views with known
cameras and a known rig (tier 2), OpenCV's own stereo chessboard pairs against OpenCV's
results (tier 3), and the commands, with `mvs features --camera`."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from mvs_cli.cli import cli
from mvs_cli.errors import CalibrationError, CameraFileError
from mvs_cli.rig.calibrate import (
    calibrate_camera,
    calibrate_stereo,
    image_paths,
    pair_images,
    parse_board,
    rectify,
    rectify_points,
)
from mvs_cli.rig.cameras import (
    CalibratedCamera,
    Rig,
    read_camera_file,
    read_rig_file,
    write_camera_file,
    write_rig_file,
)

from conftest import dataset  # isort: skip
from synth_board import board_poses, default_camera, write_views  # isort: skip

CHESS = "opencv_samples_data/stereo_chessboard_calib"
RIG_R = Rotation.from_euler("xyz", [0.5, 3.0, -0.4], degrees=True).as_matrix()
RIG_T = np.array([-0.12, 0.0015, 0.002])  # baseline 0.12002 m


# ---- tier 1: files and conventions ------------------------------------------------------------
def test_opencv_round_trip_moves_the_principal_point_by_half_a_pixel():
    K = np.array([[500.0, 0, 319.5], [0, 502.0, 239.5], [0, 0, 1]])
    dist = np.array([-0.1, 0.02, 0.001, -0.002, 0.0])
    cam = CalibratedCamera.from_opencv("OPENCV", K, dist, (640, 480))
    assert cam.params == (500.0, 502.0, 320.0, 240.0, -0.1, 0.02, 0.001, -0.002)
    K2, d2 = cam.opencv()
    np.testing.assert_allclose(K2, K)
    np.testing.assert_allclose(d2[:4], dist[:4])
    simple = CalibratedCamera.from_opencv("SIMPLE_RADIAL", K, dist, (640, 480))
    assert simple.params == (500.0, 320.0, 240.0, -0.1)
    half = cam.scaled_to(320, 240)
    assert half.params[:4] == (250.0, 251.0, 160.0, 120.0) and half.params[4:] == cam.params[4:]
    with pytest.raises(ValueError, match="aspect ratio"):
        cam.scaled_to(320, 320)
    with pytest.raises(ValueError, match="takes 8 parameters"):
        CalibratedCamera("OPENCV", (1.0, 2.0), 10, 10)


def test_camera_and_rig_files_read_back(tmp_path: Path):
    cam = CalibratedCamera("OPENCV", (500, 501, 320, 240, -0.1, 0.01, 0, 0), 640, 480)
    write_camera_file(tmp_path / "cam.json", cam, {"rms_px": 0.2})
    assert read_camera_file(tmp_path / "cam.json") == cam
    rig = Rig(cam, cam, np.eye(3), np.array([-0.1, 0, 0]))
    write_rig_file(tmp_path / "rig.json", rig, {})
    back = read_rig_file(tmp_path / "rig.json")
    assert back.left == cam and back.baseline == pytest.approx(0.1)
    assert read_camera_file(tmp_path / "rig.json") == cam  # a rig file gives its left camera
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(CameraFileError, match="bad.json: not a readable camera file"):
        read_camera_file(tmp_path / "bad.json")
    with pytest.raises(CameraFileError, match="is not a rig file"):
        read_rig_file(tmp_path / "cam.json")
    with pytest.raises(CameraFileError, match="no such camera file"):
        read_camera_file(tmp_path / "missing.json")


@pytest.mark.parametrize(
    "args, message",
    [
        (("chessboard", "9by6"), "--board '9by6'"),
        (("chessboard", "1x6"), "at least 2x2"),
        (("charuco", "2x2"), "at least 3x3"),
        (("circles", "9x6"), "--pattern 'circles'"),
        (("chessboard", "9x6", -1.0), "--square -1.0"),
        (("charuco", "5x7", 1.0, 2.0), "--marker 2.0"),
        (("charuco", "5x7", 1.0, None, "DICT_NOPE"), "--dictionary 'DICT_NOPE'"),
    ],
)
def test_bad_boards_are_refused_naming_the_option(args, message):
    with pytest.raises(CalibrationError, match=message.replace("(", r"\(")):
        parse_board(*args)


def test_images_pair_by_the_number_in_their_names(tmp_path: Path):
    left = [tmp_path / f"left{i:02d}.jpg" for i in (1, 2, 3, 5)]
    right = [tmp_path / f"right{i:02d}.jpg" for i in (1, 2, 3, 4)]
    pairs, alone = pair_images(left, right)
    assert [(a.name, b.name) for a, b in pairs] == [
        ("left01.jpg", "right01.jpg"),
        ("left02.jpg", "right02.jpg"),
        ("left03.jpg", "right03.jpg"),
    ]
    assert alone == ["left05.jpg", "right04.jpg"]
    with pytest.raises(CalibrationError, match="2 left and 1 right"):
        pair_images([tmp_path / "a.jpg", tmp_path / "b.jpg"], [tmp_path / "c.jpg"])


# ---- tier 2: rendered views with known cameras ---------------------------------------------------
@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> dict[str, list[Path]]:
    folder = tmp_path_factory.mktemp("boards")
    poses = board_poses(9, seed=1)
    return {
        "left": write_views(folder, "left", default_camera(), poses),
        "right": write_views(folder, "right", default_camera(610, -0.1), poses, rig=(RIG_R, RIG_T)),
    }


def test_a_rendered_camera_is_recovered(rendered):
    board = parse_board("chessboard", "9x6", 0.03)
    cal = calibrate_camera(rendered["left"], board, "OPENCV")
    K, _ = cal.camera.opencv()
    truth = default_camera().K
    assert cal.rms_px < 0.1, cal.rms_px
    np.testing.assert_allclose([K[0, 0], K[1, 1]], [truth[0, 0], truth[1, 1]], rtol=0.005)
    np.testing.assert_allclose(K[:2, 2], truth[:2, 2], atol=1.5)
    assert len(cal.images_used) == 9 and not cal.images_skipped


def test_a_rendered_rig_gives_its_baseline_within_half_a_percent(rendered):
    board = parse_board("chessboard", "9x6", 0.03)
    cal = calibrate_stereo(rendered["left"], rendered["right"], board)
    rig = cal.rig
    assert rig.baseline == pytest.approx(np.linalg.norm(RIG_T), rel=0.005)
    angle = Rotation.from_matrix(rig.right_from_left_rotation @ RIG_R.T).magnitude()
    assert np.rad2deg(angle) < 0.3  # the principal points trade with the rotation a little
    K_r, _ = rig.right.opencv()
    assert K_r[0, 0] == pytest.approx(610, rel=0.005)
    assert cal.left_rms_px < 0.1 and cal.right_rms_px < 0.1
    # rectified, each corner lies on the row of its match in the other image
    assert cal.row_error_px["max"] < 0.5, cal.row_error_px
    assert cal.rectification.baseline == pytest.approx(rig.baseline, rel=1e-9)


def test_charuco_boards_seen_in_part_still_count(tmp_path: Path):
    poses = board_poses(8, seed=4)
    # push the board half out of the frame in some views
    shifted = [(R, c + np.array([0.33 if k % 2 else 0.0, 0, 0])) for k, (R, c) in enumerate(poses)]
    paths = write_views(
        tmp_path, "ch", default_camera(), shifted, "charuco", cols=7, rows=5, square=0.04
    )
    board = parse_board("charuco", "7x5", 0.04)
    cal = calibrate_camera(paths, board, "OPENCV")
    # a view with too few corners is skipped, the others, seen in part, are used
    assert cal.images_skipped == {"ch03.png": "4 ChArUco corners found, 6 needed"}
    partial = [len(cal.detections[p.name].ids) for p in paths[1::2] if p.name != "ch03.png"]
    assert len(partial) == 3 and min(partial) < 24  # of 6 x 4 inner corners
    K, _ = cal.camera.opencv()
    assert K[0, 0] == pytest.approx(600, rel=0.01)
    assert cal.rms_px < 0.2


def test_unreadable_and_odd_sized_images_are_skipped_with_the_reason(rendered, tmp_path: Path):
    folder = tmp_path / "mixed"
    folder.mkdir()
    for p in rendered["left"]:
        (folder / p.name).write_bytes(p.read_bytes())
    (folder / "broken.png").write_bytes(b"not an image")
    small = cv2.resize(cv2.imread(str(rendered["left"][0])), (320, 240))
    cv2.imwrite(str(folder / "small.png"), small)
    cal = calibrate_camera(image_paths([folder]), parse_board("chessboard", "9x6", 0.03))
    assert cal.images_skipped == {
        "broken.png": "not a readable image",
        "small.png": "320x240, not the 640x480 of the others",
    }
    with pytest.raises(CalibrationError, match=r"found in [0-2] of 9 images, 3 are needed"):
        calibrate_camera(rendered["left"], parse_board("chessboard", "12x4"))


# ---- tier 3: OpenCV's stereo chessboard pairs ---------------------------------------------------
def _opencv_matrix(path: Path, key: str) -> np.ndarray:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        return fs.getNode(key).mat()
    finally:
        fs.release()


@pytest.mark.real
def test_opencvs_left_camera_matches_opencvs_calibration():
    data = dataset(CHESS)
    cal = calibrate_camera(
        image_paths([data / "left[0-9]*.jpg"]), parse_board("chessboard", "9x6", 0.025)
    )
    ref = _opencv_matrix(data / "left_intrinsics.yml", "camera_matrix")
    K, _ = cal.camera.opencv()
    assert cal.rms_px < 0.5, cal.rms_px
    np.testing.assert_allclose([K[0, 0], K[1, 1]], [ref[0, 0], ref[1, 1]], rtol=0.01)
    assert len(cal.images_used) == 13


@pytest.mark.real
def test_opencvs_rig_matches_opencvs_stereo_calibration():
    data = dataset(CHESS)
    cal = calibrate_stereo(
        image_paths([data / "left*.jpg"]),
        image_paths([data / "right*.jpg"]),
        parse_board("chessboard", "9x6", 0.025),
    )
    assert cal.pairs_skipped == {"left.jpg | right.jpg": "no 9x6 chessboard found"}
    assert cal.left_rms_px < 0.5 and cal.right_rms_px < 0.5, (cal.left_rms_px, cal.right_rms_px)
    for side, key in (("left", "M1"), ("right", "M2")):
        ref = _opencv_matrix(data / "intrinsics.yml", key)
        K, _ = getattr(cal.rig, side).opencv()
        np.testing.assert_allclose([K[0, 0], K[1, 1]], [ref[0, 0], ref[1, 1]], rtol=0.01)
    # rectified corresponding corners share their row (a few badly found corners aside)
    rows = cal.row_error_px
    assert rows["median"] < 0.5 and rows["mean"] < 0.5 and rows["p95"] < 0.5, rows
    # the same from the rectification of the rig file alone
    rect = rectify(cal.rig)
    dl, dr = cal.left.detections["left01.jpg"], cal.right.detections["right01.jpg"]
    dy = (
        rectify_points(dl.image_px, cal.rig.left, rect.R1, rect.P1)[:, 1]
        - rectify_points(dr.image_px, cal.rig.right, rect.R2, rect.P2)[:, 1]
    )
    assert np.median(np.abs(dy)) < 0.5
    assert cal.rig.baseline == pytest.approx(0.083, rel=0.05)  # about 8 cm, in metres


# ---- the commands --------------------------------------------------------------------------------
def test_calibrate_json_and_the_camera_file_for_features(rendered, tmp_path: Path, planar_dir):
    left = rendered["left"][0].parent
    cam_file = tmp_path / "cam.json"
    r = CliRunner().invoke(
        cli,
        [
            "calibrate",
            str(left / "left*.png"),
            "--board",
            "9x6",
            "--square",
            "0.03",
            "--json",
            "-o",
            str(cam_file),
        ],
    )
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert {"model", "params", "rms_px", "images_used", "images_skipped"} <= out.keys()
    assert out["model"] == "OPENCV" and len(out["params"]) == 8 and out["rms_px"] < 0.1
    assert read_camera_file(cam_file).params == tuple(out["params"])

    # the camera of another folder of 480x360 images: the file's, scaled (same aspect ratio)
    from mvs_cli.config import load_config
    from mvs_cli.stages import features
    from mvs_cli.workspace import Workspace

    cam = CalibratedCamera("OPENCV", (400, 401, 240, 180, -0.05, 0.01, 0, 0), 960, 720)
    write_camera_file(tmp_path / "planar.json", cam, {})
    for fixed in (True, False):
        ws = Workspace(tmp_path / f"ws_{fixed}")
        cfg = load_config(
            overrides={"features": {"camera": str(tmp_path / "planar.json"), "camera_fixed": fixed}}
        )
        features.run(planar_dir, ws, cfg.features)
        (rec,) = ws.details("features").cameras
        assert rec.model == "OPENCV" and rec.params_fixed is fixed
        np.testing.assert_allclose(rec.params, cam.scaled_to(480, 360).params)
        assert rec.focal_source == "calibrated"

    # a changed camera file makes the stage out of date: it runs again with the new camera
    changed = CalibratedCamera("OPENCV", (420, 421, 240, 180, -0.05, 0.01, 0, 0), 960, 720)
    write_camera_file(tmp_path / "planar.json", changed, {})
    res = features.run(planar_dir, ws, cfg.features)
    assert not res.skipped
    assert ws.details("features").cameras[0].params[0] == pytest.approx(210)
    assert features.run(planar_dir, ws, cfg.features).skipped

    # a camera of another aspect ratio is refused, naming the file
    write_camera_file(tmp_path / "square.json", CalibratedCamera("PINHOLE", (1, 1, 1, 1), 9, 9), {})
    r = CliRunner().invoke(
        cli,
        [
            "features",
            str(planar_dir),
            str(tmp_path / "ws_bad"),
            "--camera",
            str(tmp_path / "square.json"),
        ],
    )
    assert r.exit_code == 2 and "square.json: calibrated for 9x9 images" in r.output, r.output


def test_calibrate_stereo_json_and_bad_input(rendered, tmp_path: Path):
    folder = rendered["left"][0].parent
    r = CliRunner().invoke(
        cli,
        [
            "calibrate-stereo",
            str(folder / "left*.png"),
            str(folder / "right*.png"),
            "--board",
            "9x6",
            "--square",
            "0.03",
            "--json",
            "-o",
            str(tmp_path / "rig.json"),
        ],
    )
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert {"left", "right", "R", "t", "baseline", "rms_px"} <= out.keys()
    assert out["baseline"] == pytest.approx(np.linalg.norm(RIG_T), rel=0.005)
    assert len(out["left"]["params"]) == 8 and out["left"]["rms_px"] < 0.1
    assert read_rig_file(tmp_path / "rig.json").baseline == pytest.approx(out["baseline"])

    for args, message in [
        (["calibrate", str(tmp_path / "nope"), "--board", "9x6"], "nope does not exist"),
        (["calibrate", str(folder), "--board", "nine"], "--board 'nine'"),
        (["calibrate", str(tmp_path / "*.png"), "--board", "9x6"], "no file matches"),
    ]:
        r = CliRunner().invoke(cli, args)
        assert r.exit_code == 2, r.output
        assert message in r.output and len(r.output.strip().splitlines()) == 1, r.output
