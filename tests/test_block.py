"""Two-view stereo baselines of a rectified pair (``mvs_cli.rig.block``) on seeded synthetic
pairs whose disparity is known: a constant shift, a subpixel shift, a fronto-parallel step with
its occluded strip; depth conversion, the PFM writer, and the errors of bad inputs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mvs_cli.errors import StereoInputError, UserInputError
from mvs_cli.io.pfm import read_pfm, write_pfm
from mvs_cli.rig.block import (
    COSTS,
    BlockResult,
    block_disparity,
    block_disparity_right,
    disparity_to_depth,
    left_right_check,
    mirrored,
    sgbm_disparity,
    sgbm_disparity_right,
)

H, W = 120, 160
MARGIN_PX = 20  # left strip without a match for the largest tested shift, and the borders


def _texture(seed: int, width_px: int = W + 16) -> np.ndarray:
    """Smoothed Gaussian noise, float32, zero mean, (H, width_px)."""
    noise = np.random.default_rng(seed).normal(size=(H, width_px)).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), 1.5)


def _shifted(d_px: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A pair at the constant disparity d_px: left(x) = right(x - d_px)."""
    tex = _texture(seed)
    return tex[:, :W], tex[:, d_px : d_px + W]


def _interior() -> np.ndarray:
    inner = np.zeros((H, W), bool)
    inner[MARGIN_PX:-MARGIN_PX, MARGIN_PX:-MARGIN_PX] = True
    return inner


# A fronto-parallel step: a foreground rectangle at disparity 12 before a background at 4.
XA, XB, YA, YB = 60, 130, 30, 90
D_BACK, D_FRONT = 4, 12


def _step() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """left, right, the left's true disparity, the right's, and the left's occluded pixels."""
    back, front = _texture(1), _texture(2)
    x, y = np.arange(W)[None, :], np.arange(H)[:, None]
    rows = (y >= YA) & (y < YB)
    front_l = rows & (x >= XA) & (x < XB)
    front_r = rows & (x + D_FRONT >= XA) & (x + D_FRONT < XB)  # right x sees left x + d
    left = np.where(front_l, front[:, :W], back[:, :W])
    right = np.where(front_r, front[:, D_FRONT : D_FRONT + W], back[:, D_BACK : D_BACK + W])
    gt_l = np.where(front_l, D_FRONT, D_BACK).astype(np.float32)
    gt_r = np.where(front_r, D_FRONT, D_BACK).astype(np.float32)
    occluded = rows & (x >= XA - (D_FRONT - D_BACK)) & (x < XA)  # background hidden in im1
    return left, right, gt_l, gt_r, occluded


def _away_from_step(radius_px: int = 10) -> np.ndarray:
    front = np.zeros((H, W), np.uint8)
    front[YA:YB, XA:XB] = 1
    kernel = np.ones((2 * radius_px + 1, 2 * radius_px + 1), np.uint8)
    near = cv2.dilate(front, kernel) != cv2.erode(front, kernel)
    return _interior() & ~near


# ---- block matching ----------------------------------------------------------------------------
@pytest.mark.parametrize("cost", COSTS)
def test_each_cost_recovers_a_constant_shift(cost: str):
    res = block_disparity(*_shifted(7), 0, 16, cost=cost, window_px=9)
    assert isinstance(res, BlockResult)
    assert res.disparity.dtype == np.float32 and res.cost.dtype == np.float32
    assert res.disparity.shape == res.cost.shape == (H, W)
    d, inner = res.disparity, _interior()
    assert np.isfinite(d[inner]).mean() >= 0.99
    valid = inner & np.isfinite(d)
    assert np.mean(np.rint(d[valid]) == 7) >= 0.95
    assert np.isnan(res.cost[~np.isfinite(d)]).all()
    assert np.isfinite(res.cost[valid]).all() and (res.cost[valid] >= 0).all()


@pytest.mark.parametrize("cost", COSTS)
def test_each_cost_recovers_both_sides_of_a_step(cost: str):
    left, right, gt, _, _ = _step()
    d = block_disparity(left, right, 0, 16, cost=cost).disparity
    valid = _away_from_step() & np.isfinite(d)
    assert valid.sum() >= 0.95 * _away_from_step().sum()
    assert np.mean(np.rint(d[valid]) == gt[valid]) >= 0.95
    assert (gt[valid] == D_FRONT).sum() > 500 and (gt[valid] == D_BACK).sum() > 500


def test_invalid_where_the_window_or_its_match_leaves_the_images():
    r = 4  # window_px 9
    d = block_disparity(*_shifted(7), 0, 16, window_px=9).disparity
    assert np.isnan(d[:r]).all() and np.isnan(d[-r:]).all()  # rows
    assert np.isnan(d[:, :r]).all() and np.isnan(d[:, -r:]).all()  # the left window
    x = np.broadcast_to(np.arange(W, dtype=np.float32)[None, :], (H, W))
    found = np.isfinite(d)
    assert (x[found] - np.rint(d[found]) - r >= 0).all()  # the match's window fits
    assert (x[found] - np.rint(d[found]) + r <= W - 1).all()
    assert np.isfinite(d[r:-r, 7 + r : -r]).mean() > 0.99  # where the true match fits


def test_flat_and_zero_variance_windows_are_invalid():
    left, right = _shifted(7)
    left, right = left.copy(), right.copy()
    left[40:80, 60:100] = 3.0  # a blank patch: ncc undefined, ssd/sad flat
    right[40:80, 53:93] = 3.0
    for cost in COSTS:
        d = block_disparity(left, right, 0, 16, cost=cost).disparity
        assert np.isnan(d[50:70, 75:85]).all(), cost
    blank = np.full((H, W), 5.0, np.float32)
    for cost in COSTS:
        assert np.isnan(block_disparity(blank, blank, 0, 8, cost=cost).disparity).all(), cost


@pytest.mark.parametrize("cost", ["ncc", "ssd"])
def test_subpixel_shift_is_recovered(cost: str):
    tex = _texture(3)
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    right = cv2.remap(tex, xs + np.float32(5.3), ys, cv2.INTER_LINEAR)
    d = block_disparity(tex[:, :W], right, 0, 16, cost=cost).disparity
    error = np.abs(d[_interior()] - 5.3)
    assert np.isfinite(error).mean() >= 0.99
    assert np.nanmedian(error) <= 0.15
    assert np.nanmax(error) <= 0.5 + 0.3  # the winner is right, the parabola moves <= 0.5


def test_no_refinement_at_the_ends_of_the_range():
    # True disparity 7 outside the range [2, 6]: the winner is its end, kept whole.
    d = block_disparity(*_shifted(7), 2, 5, cost="ssd").disparity
    valid = _interior() & np.isfinite(d)
    assert np.mean(d[valid] == 6.0) >= 0.95
    single = block_disparity(*_shifted(7), 7, 1, cost="ncc").disparity
    assert np.all(single[np.isfinite(single)] == 7.0)
    assert np.isfinite(single[_interior()]).all()


def test_colour_uint8_and_a_negative_range():
    left, right = _shifted(7)
    to8 = lambda a: np.clip(a * 60 + 128, 0, 255).astype(np.uint8)  # noqa: E731
    colour_l = np.repeat(to8(left)[:, :, None], 3, axis=2)
    colour_r = np.repeat(to8(right)[:, :, None], 3, axis=2)
    d = block_disparity(colour_l, colour_r, -4, 16, cost="sad").disparity
    valid = _interior() & np.isfinite(d)
    assert np.mean(np.rint(d[valid]) == 7) >= 0.95
    # The pair swapped has disparity -7, found in a range below zero.
    swapped = block_disparity(right, left, -12, 10, cost="ncc").disparity
    valid = _interior() & np.isfinite(swapped)
    assert valid.sum() > 0.9 * _interior().sum()
    assert np.mean(np.rint(swapped[valid]) == -7) >= 0.95


# ---- the right view and the left-right check --------------------------------------------------
def test_right_view_maps_by_mirroring():
    left, right = _shifted(7)
    res = block_disparity_right(left, right, 0, 16)
    assert isinstance(res, BlockResult)
    d_r = res.disparity  # a right pixel x matches the left pixel x + 7
    x = np.broadcast_to(np.arange(W, dtype=np.float32)[None, :], (H, W))
    found = np.isfinite(d_r)
    assert (x[found] + np.rint(d_r[found]) + 4 <= W - 1).all()  # the match's window fits
    valid = _interior() & np.isfinite(d_r)
    assert valid.sum() > 0.95 * _interior().sum()
    assert np.mean(np.rint(d_r[valid]) == 7) >= 0.95
    generic = mirrored(block_disparity)(left, right, 0, 16)
    np.testing.assert_array_equal(generic.disparity, d_r)


def test_left_right_check_on_small_maps():
    nan = np.nan
    d_l = np.array([[0.0, 1.0, 2.0, 1.0, nan], [3.0, 0.4, 2.6, 5.0, 1.0]])
    d_r = np.array([[0.0, 1.0, 9.0, 1.0, 0.0], [nan, 0.0, 2.0, 2.0, 3.5]])
    ok = left_right_check(d_l, d_r, max_diff_px=1.0)
    # row 0: x=0 -> 0 ok; x=1 -> 0 (0 vs 1) ok; x=2 -> 0 (0 vs 2) fails; x=3 -> 2 (9) fails;
    # x=4 NaN. row 1: x=0 -> -3 outside; x=1 -> round(0.6)=1 (0) ok; x=2 -> round(-0.6)=-1
    # outside; x=3 -> -2 outside; x=4 -> 3 (2.0 vs 1.0) ok.
    expected = [[True, True, False, False, False], [False, True, False, False, True]]
    np.testing.assert_array_equal(ok, expected)
    assert ok.dtype == np.bool_
    np.testing.assert_array_equal(
        left_right_check(d_l, d_r, max_diff_px=0.5)[1], [False, True, False, False, False]
    )
    half = left_right_check(np.array([[0.0, 0.5, 0.0]]), np.array([[0.0, 9.0, 0.5]]))
    np.testing.assert_array_equal(half, [[True, False, True]])  # 1 - 0.5 rounds to 1


def test_left_right_check_with_true_maps_rejects_exactly_the_occluded_pixels():
    _, _, gt_l, gt_r, occluded = _step()
    ok = left_right_check(gt_l, gt_r, max_diff_px=0.5)
    x = np.arange(W)[None, :]
    in_view = np.broadcast_to(x - gt_l >= 0, (H, W))
    np.testing.assert_array_equal(ok, in_view & ~occluded)


@pytest.mark.parametrize("cost", COSTS)
def test_left_right_check_keeps_consistent_and_rejects_occluded_block_pixels(cost: str):
    left, right, gt, _, occluded = _step()
    d_l = block_disparity(left, right, 0, 16, cost=cost).disparity
    d_r = block_disparity_right(left, right, 0, 16, cost=cost).disparity
    ok = left_right_check(d_l, d_r)
    far = _away_from_step()
    assert ok[far].mean() >= 0.95
    assert 1 - ok[occluded].mean() >= 0.5  # windows fatten the front on both views alike
    assert np.mean(np.abs(d_l[ok] - gt[ok]) > 1) <= 0.04
    assert np.mean(np.abs(d_l[np.isfinite(d_l)] - gt[np.isfinite(d_l)]) > 1) > np.mean(
        np.abs(d_l[ok] - gt[ok]) > 1
    )


# ---- semi-global matching ----------------------------------------------------------------------
def test_sgbm_recovers_a_constant_shift():
    left, right = _shifted(7)
    d = sgbm_disparity(left, right, 0, 16)
    assert d.dtype == np.float32 and d.shape == (H, W)
    # OpenCV leaves the left strip of min_disparity + num_disparities columns without a value.
    scored = d[:, 16:]
    assert np.mean(np.abs(scored - 7) <= 0.5) >= 0.90
    assert not np.isfinite(d[:, :7]).any()  # no match exists there: NaN, not OpenCV's -1
    assert np.nanmin(d) >= 0


def test_sgbm_uint8_colour_rounds_the_range_up_and_mirrors():
    left, right = _shifted(7)
    to8 = lambda a: np.clip(a * 60 + 128, 0, 255).astype(np.uint8)  # noqa: E731
    colour_l = np.repeat(to8(left)[:, :, None], 3, axis=2)
    colour_r = np.repeat(to8(right)[:, :, None], 3, axis=2)
    d = sgbm_disparity(colour_l, colour_r, 0, 10)  # searched as 16
    assert np.mean(np.abs(d[:, 16:] - 7) <= 0.5) >= 0.90
    d_r = sgbm_disparity_right(left, right, 0, 16)
    assert np.mean(np.abs(d_r[:, : W - 16] - 7) <= 0.5) >= 0.90
    assert np.isnan(d_r[:, W - 7 :]).all()
    ok = left_right_check(sgbm_disparity(left, right, 0, 16), d_r)
    assert ok[:, 16:].mean() >= 0.90


# ---- depth and files ---------------------------------------------------------------------------
def test_disparity_to_depth_exact_values():
    d = np.array([[10.0, 20.0, np.nan], [-2.0, 0.0, 3.0]], np.float32)
    z = disparity_to_depth(d, f_px=100.0, baseline=0.5, doffs_px=2.0)
    assert z.dtype == np.float32 and z.shape == d.shape
    # 100 * 0.5 / (d + 2); NaN, d + doffs = 0 and d + doffs < 0 give 0.
    np.testing.assert_allclose(z, [[50 / 12, 50 / 22, 0.0], [0.0, 25.0, 10.0]], rtol=1e-6)
    np.testing.assert_array_equal(
        disparity_to_depth(np.array([1.0, -1.0, 0.0]), 10.0, 2.0), [20.0, 0.0, 0.0]
    )


def test_pfm_round_trip_with_nan_as_inf(tmp_path: Path):
    image = np.arange(12, dtype=np.float32).reshape(3, 4) * 0.25 - 1.0
    image[0, 1] = np.nan
    image[2, 3] = 1e30
    path = tmp_path / "disp0.pfm"
    write_pfm(path, image)
    raw = path.read_bytes()
    assert raw.startswith(b"Pf\n4 3\n-1.0\n")
    assert len(raw) == len(b"Pf\n4 3\n-1.0\n") + 12 * 4
    # Bottom row first, little endian.
    first = np.frombuffer(raw[len(b"Pf\n4 3\n-1.0\n") :][:16], "<f4")
    np.testing.assert_array_equal(first, image[2])
    back = read_pfm(path)
    assert back.shape == (3, 4)
    assert back[0, 1] == np.inf
    expected = np.where(np.isnan(image), np.inf, image).astype(np.float64)
    np.testing.assert_array_equal(back, expected)
    write_pfm(path, np.zeros((2, 5), np.float64))  # replaced, other types converted
    np.testing.assert_array_equal(read_pfm(path), np.zeros((2, 5)))


# ---- bad inputs --------------------------------------------------------------------------------
def test_bad_inputs_raise_stereo_input_errors(tmp_path: Path):
    left, right = _shifted(7)
    assert issubclass(StereoInputError, UserInputError)
    with pytest.raises(StereoInputError, match=r"--cost 'zncc'"):
        block_disparity(left, right, 0, 16, cost="zncc")
    with pytest.raises(StereoInputError, match=r"left image \(120, 160\) and right image"):
        block_disparity(left, right[:, :-1], 0, 16)
    with pytest.raises(StereoInputError, match=r"right image \(120, 160\)"):
        sgbm_disparity(left[:-1], right, 0, 16)
    for n in (0, -3):
        with pytest.raises(StereoInputError, match=rf"--num-disparities {n}"):
            block_disparity(left, right, 0, n)
        with pytest.raises(StereoInputError, match=rf"--num-disparities {n}"):
            sgbm_disparity(left, right, 0, n)
    with pytest.raises(StereoInputError, match=r"--num-disparities 2.5"):
        block_disparity(left, right, 0, 2.5)  # type: ignore[arg-type]
    for w in (4, 1, 0):
        with pytest.raises(StereoInputError, match=rf"--window-px {w}"):
            block_disparity(left, right, 0, 16, window_px=w)
    with pytest.raises(StereoInputError, match=r"--window-px 121: larger"):
        block_disparity(left, right, 0, 16, window_px=121)
    with pytest.raises(StereoInputError, match=r"--window-px 6"):
        sgbm_disparity(left, right, 0, 16, window_px=6)
    with pytest.raises(StereoInputError, match=r"shape \(120, 160, 2\)"):
        block_disparity(np.zeros((H, W, 2)), np.zeros((H, W, 2)), 0, 16)
    bad = left.copy()
    bad[3, 3] = np.nan
    with pytest.raises(StereoInputError, match="NaN"):
        block_disparity(bad, right, 0, 16)
    with pytest.raises(StereoInputError, match="disparity maps"):
        left_right_check(np.zeros((3, 4)), np.zeros((3, 5)))
    with pytest.raises(StereoInputError, match="--f-px 0.0"):
        disparity_to_depth(np.ones(3), 0.0, 1.0)
    with pytest.raises(StereoInputError, match="--baseline -1.0"):
        disparity_to_depth(np.ones(3), 10.0, -1.0)
    with pytest.raises(StereoInputError, match=r"PFM image of shape \(2, 2, 3\)"):
        write_pfm(tmp_path / "x.pfm", np.zeros((2, 2, 3), np.float32))
    assert not (tmp_path / "x.pfm").exists()
