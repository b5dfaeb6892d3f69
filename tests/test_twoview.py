"""`mvs stereo`: a synthetic rectified pair with exact disparities through every method (tier 2),
OpenCV's stereo chessboard rig rectified with our own rig file (tier 3), and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from mvs_cli.cli import cli
from mvs_cli.config import load_config
from mvs_cli.io.pfm import read_pfm
from mvs_cli.io.ply import read_header
from mvs_cli.rig.twoview import StereoOptions, run

from conftest import dataset, texture  # isort: skip

F_PX, BASELINE = 500.0, 100.0
BACK_D, FRONT_D = 10, 20
FRONT = (slice(35, 85), slice(60, 120))  # rows, columns of the near square in the left image


def _write_pair(folder: Path) -> np.ndarray:
    """im0, im1 and calib.txt of two fronto-parallel planes; returns the true left disparity."""
    folder.mkdir(parents=True, exist_ok=True)
    tex = cv2.resize(texture(512, seed=3), (200, 120), interpolation=cv2.INTER_AREA)
    far = texture(512, seed=5)[:120, :200]
    left = far.copy()
    left[FRONT] = tex[FRONT]
    right = np.zeros_like(left)
    right[:, : 200 - BACK_D] = far[:, BACK_D:]  # the background, moved by its disparity
    rows, cols = FRONT
    right[rows, cols.start - FRONT_D : cols.stop - FRONT_D] = tex[FRONT]  # the near square
    truth = np.full(left.shape[:2], float(BACK_D))
    truth[FRONT] = FRONT_D
    for name, img in (("im0.png", left), ("im1.png", right)):
        cv2.imwrite(str(folder / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    (folder / "calib.txt").write_text(
        f"cam0=[{F_PX} 0 100 ; 0 {F_PX} 60 ; 0 0 1]\ncam1=[{F_PX} 0 100 ; 0 {F_PX} 60 ; 0 0 1]\n"
        f"doffs=0\nbaseline={BASELINE}\nwidth=200\nheight=120\nndisp=32\nisint=0\nvmin=8\n"
        "vmax=22\n"
    )
    return truth


@pytest.fixture(scope="module")
def pair(tmp_path_factory) -> tuple[Path, np.ndarray]:
    folder = tmp_path_factory.mktemp("pair")
    return folder, _write_pair(folder)


def _interior() -> np.ndarray:
    """Pixels away from the borders and the square's edges (occlusions, windows)."""
    mask = np.zeros((120, 200), bool)
    mask[8:-8, 30:-8] = True
    rows, cols = FRONT
    edge = np.zeros_like(mask)
    edge[rows.start - 6 : rows.stop + 6, cols.start - 6 - FRONT_D : cols.stop + 6] = True
    inner = np.zeros_like(mask)
    inner[rows.start + 6 : rows.stop - 6, cols.start + 6 : cols.stop - 6] = True
    return mask & (~edge | inner)


@pytest.mark.parametrize(
    "opts",
    [
        StereoOptions(method="patchmatch"),
        StereoOptions(method="sgbm"),
        StereoOptions(method="block", cost="ncc"),
        StereoOptions(method="block", cost="ssd"),
        StereoOptions(method="block", cost="sad"),
    ],
    ids=["patchmatch", "sgbm", "block-ncc", "block-ssd", "block-sad"],
)
def test_every_method_recovers_the_disparities_and_writes_its_files(pair, tmp_path, opts):
    folder, truth = pair
    out = tmp_path / "out"
    result = run(
        folder / "im0.png",
        folder / "im1.png",
        out,
        opts,
        load_config().depth,
        calib_path=folder / "calib.txt",
    )
    disp = read_pfm(out / "disparity.pfm")
    disp[~np.isfinite(disp)] = np.nan
    inside = _interior()
    err = np.abs(disp - truth)[inside]
    assert np.nanmedian(err) < 0.3, (opts.method, np.nanmedian(err))
    assert np.mean(err < 1.0) > 0.9, (opts.method, np.mean(err < 1.0))

    with np.load(out / "depth.npz") as f:
        depth, measured = f["depth"], f["measured"]
        assert f["baseline"] == BASELINE and f["K"][0, 0] == F_PX
    good = np.isfinite(disp) & (disp > 0)
    np.testing.assert_allclose(depth[good], F_PX * BASELINE / disp[good], rtol=1e-5)
    assert read_header(out / "cloud.ply").num_vertices == int((measured & (depth > 0)).sum())
    assert cv2.imread(str(out / "preview.png")).shape == (120, 200, 3)
    summary = json.loads((out / "stereo.json").read_text())
    assert summary["method"] == opts.method and summary["disparity_range"] == [0, 32]
    if opts.method == "patchmatch":  # calib.txt's ndisp is searched whole: disparity 0.5 .. 32
        fb = F_PX * BASELINE
        assert summary["depth_range"] == pytest.approx([fb / 32, fb / 0.5])
    assert result.measured_fraction > 0.6 and result.valid_fraction > 0.9  # block: not its rims


def test_stereo_command_and_its_bad_input(pair, tmp_path: Path):
    folder, _ = pair
    im0, im1, calib = (str(folder / n) for n in ("im0.png", "im1.png", "calib.txt"))
    r = CliRunner().invoke(
        cli,
        ["stereo", im0, im1, str(tmp_path / "o"), "--calib", calib, "--method", "block", "--json"],
    )
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["method"] == "block"

    (tmp_path / "small.png").write_bytes(cv2.imencode(".png", np.zeros((10, 10, 3)))[1].tobytes())
    (tmp_path / "file").write_text("x")
    (tmp_path / "calib_bad.txt").write_text("nothing here\n")
    cases = [
        ([im0, im1, str(tmp_path / "o")], "give one of --rig FILE and --calib"),
        (
            [im0, str(tmp_path / "small.png"), str(tmp_path / "o"), "--calib", calib],
            "a pair needs one size",
        ),
        (
            [im0, im1, str(tmp_path / "o"), "--calib", str(tmp_path / "calib_bad.txt")],
            "not a Middlebury calib.txt",
        ),
        (
            [im0, str(tmp_path / "none.png"), str(tmp_path / "o"), "--calib", calib],
            "none.png does not exist",
        ),
        (
            [
                im0,
                im1,
                str(tmp_path / "o"),
                "--calib",
                calib,
                "--window-px",
                "4",
                "--method",
                "block",
            ],
            "--window-px 4",
        ),
        ([im0, im1, str(tmp_path / "o"), "--rig", calib], "not a readable rig file"),
    ]
    for args, message in cases:
        r = CliRunner().invoke(cli, ["stereo", *args])
        assert r.exit_code == 2, (args, r.output)
        assert message in r.output and len(r.output.strip().splitlines()) == 1, r.output


@pytest.mark.real
def test_a_real_rig_is_rectified_with_its_rig_file(tmp_path: Path):
    """OpenCV's chessboard rig: calibrated by us, one pair rectified by `mvs stereo --rig`; in
    the rectified images the board's corners share their rows, and their disparities give the
    board's distance that its pose gives."""
    data = dataset("opencv_samples_data/stereo_chessboard_calib")
    rig_file = tmp_path / "rig.json"
    r = CliRunner().invoke(
        cli,
        [
            "calibrate-stereo",
            str(data / "left*.jpg"),
            str(data / "right*.jpg"),
            "--board",
            "9x6",
            "--square",
            "0.025",
            "-o",
            str(rig_file),
        ],
    )
    assert r.exit_code == 0, r.output
    out = tmp_path / "out"
    r = CliRunner().invoke(
        cli,
        [
            "stereo",
            str(data / "left03.jpg"),
            str(data / "right03.jpg"),
            str(out),
            "--rig",
            str(rig_file),
            "--method",
            "sgbm",
        ],
    )
    assert r.exit_code == 0, r.output
    found = []
    for name in ("rectified_left.png", "rectified_right.png"):
        grey = cv2.imread(str(out / name), cv2.IMREAD_GRAYSCALE)
        ok, corners = cv2.findChessboardCorners(grey, (9, 6))
        assert ok, name
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
        found.append(cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1), crit).reshape(-1, 2))
    left, right = found
    assert np.median(np.abs(left[:, 1] - right[:, 1])) < 0.5
    with np.load(out / "depth.npz") as f:
        K, baseline = f["K"], float(f["baseline"])
        depth = f["depth"]
    z_corners = K[0, 0] * baseline / (left[:, 0] - right[:, 0])
    # the board's pose in the rectified left camera (no distortion there)
    xs, ys = np.meshgrid(np.arange(9), np.arange(6))
    board = np.stack([xs.ravel(), ys.ravel(), np.zeros(54)], 1) * 0.025
    K_cv = K.copy()
    K_cv[:2, 2] -= 0.5
    _, rvec, tvec = cv2.solvePnP(board, left, K_cv, None)
    R = cv2.Rodrigues(rvec)[0]
    z_pose = (board @ R.T + tvec.ravel())[:, 2]
    np.testing.assert_allclose(z_corners, z_pose, rtol=0.02)
    # SGBM's depth on the board agrees with the corners' (median over the corners)
    px = np.round(left).astype(int)
    z_map = depth[px[:, 1], px[:, 0]]
    ok = z_map > 0
    assert ok.mean() > 0.5 and np.median(np.abs(z_map[ok] / z_pose[ok] - 1)) < 0.03


def test_the_median_filter_gives_filled_pixels_the_disparity_of_their_colour():
    """Two regions of two colours; a streak of the red one was filled with the blue one's
    disparity (as filling along rows does next to an edge): the weighted median gives it the
    red region's back; measured and unknown pixels are left as they are."""
    from mvs_cli.dense.filtering import weighted_median_fill

    rgb = np.zeros((30, 40, 3), np.uint8)
    rgb[:, :20] = (0, 0, 255)
    rgb[:, 20:] = (255, 0, 0)
    disp = np.where(np.arange(40)[None, :] < 20, 10.0, 30.0) * np.ones((30, 1))
    measured = np.ones(disp.shape, bool)
    measured[10:20, 20:22] = False  # the streak, filled with the blue side's 10
    disp[10:20, 20:22] = 10.0
    disp[0, 0] = np.nan  # unknown: stays unknown
    measured[0, 0] = False
    out = weighted_median_fill(disp, measured, rgb, 5, 0.1, 5.0)
    np.testing.assert_array_equal(out[10:20, 20:22], 30.0)
    np.testing.assert_array_equal(out[measured], disp[measured])
    assert np.isnan(out[0, 0])


@pytest.mark.parametrize("method", ["patchmatch", "block"])
def test_no_fill_leaves_the_rejected_pixels_without_a_disparity(pair, tmp_path, method):
    folder, _ = pair
    out = tmp_path / "out"
    opts = StereoOptions(method=method, fill=False)
    run(folder / "im0.png", folder / "im1.png", out, opts, load_config().depth,
        calib_path=folder / "calib.txt")  # fmt: skip
    disp = read_pfm(out / "disparity.pfm")
    with np.load(out / "depth.npz") as f:
        measured = f["measured"]
    assert (~measured).sum() > 100  # the occlusion left of the square at least
    np.testing.assert_array_equal(np.isfinite(disp), measured)
