"""Two-view stereo of a rectified pair: the textbook baselines.

The pair is rectified: the left image ``im0`` and the right image ``im1`` share their rows, and
the left pixel ``(x, y)`` is seen in the right image at ``(x - d, y)``, ``d`` the disparity (in
px, ``d >= 0`` for a scene in front of both cameras).

:func:`block_disparity` is plain window matching. For every candidate disparity ``d`` the right
image is slid ``d`` px to the right and a window cost is computed at every pixel at once: the
per-pixel products or differences are averaged over the window by a box filter, so the only
Python loop runs over the disparities. The costs are zero-mean normalised cross-correlation
(``ncc``, as the cost ``1 - ncc``, insensitive to a gain and an offset between the images), the
mean squared difference (``ssd``) and the mean absolute difference (``sad``). Each pixel keeps the
disparity of its lowest cost (winner takes all) while the loop goes, together with the costs at
the two neighbouring disparities, so no (D, H, W) cost volume is ever stored; a parabola through
those three costs then moves the winner by its vertex, at most half a pixel. A pixel is invalid
(NaN) when its window or its match's window leaves the images, when no candidate has a usable
cost (a window of zero variance for ``ncc``), or when all its costs are equal.

:func:`sgbm_disparity` is OpenCV's semi-global matcher with its usual settings (smoothness
penalties ``P1 = 8 cn w^2`` and ``P2 = 32 cn w^2``, uniqueness, speckle filter, its own
left-right check), as a reference.

The right view's map (a right pixel ``x`` matches the left pixel ``x + d``) is the same matcher
run on the mirrored pair, ``flip(right)`` as the left image and ``flip(left)`` as the right, its
result flipped back (:func:`mirrored`, :func:`block_disparity_right`,
:func:`sgbm_disparity_right`). :func:`left_right_check` keeps the left pixels whose disparity the
right map confirms, which rejects occluded pixels and most mismatches. :func:`disparity_to_depth`
turns disparity into depth ``Z = f b / (d + doffs)`` (:func:`mvs_cli.io.pfm.write_pfm` writes a
map the way Middlebury stores them).
"""

from __future__ import annotations

import functools
import logging
import math
import operator
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import cv2
import numpy as np

from mvs_cli.errors import StereoInputError
from mvs_cli.rig.options import COSTS  # the window costs of block_disparity

log = logging.getLogger(__name__)


_MIN_VARIANCE = 1e-6  # of a window, for ncc, in units of the image's own variance
_FLAT_REL = 1e-5  # all costs of a pixel within this fraction of its largest: flat, invalid

_T = TypeVar("_T")


@dataclass(frozen=True)
class BlockResult:
    """The result of :func:`block_disparity`.

    Attributes
    ----------
    disparity : np.ndarray
        float32 (H, W), subpixel disparity in px; NaN where invalid.
    cost : np.ndarray
        float32 (H, W), the window cost at the chosen integer disparity; NaN where the
        disparity is NaN.
    """

    disparity: np.ndarray
    cost: np.ndarray


# ---- inputs ------------------------------------------------------------------------------------
def _int(value: Any, option: str) -> int:
    if isinstance(value, bool):
        raise StereoInputError(f"{option} {value!r}: must be an integer")
    try:
        return operator.index(value)
    except TypeError:
        raise StereoInputError(f"{option} {value!r}: must be an integer") from None


def _check_range(min_disparity: Any, num_disparities: Any) -> tuple[int, int]:
    d_min = _int(min_disparity, "--min-disparity")
    n = _int(num_disparities, "--num-disparities")
    if n < 1:
        raise StereoInputError(f"--num-disparities {n}: must be at least 1")
    return d_min, n


def _check_window(window_px: Any, shape: tuple[int, ...], smallest: int) -> int:
    w = _int(window_px, "--window-px")
    if w < smallest or w % 2 == 0:
        raise StereoInputError(f"--window-px {w}: must be odd and at least {smallest}")
    if w > min(shape[:2]):
        raise StereoInputError(f"--window-px {w}: larger than the {shape[1]}x{shape[0]} px images")
    return w


def _pair(left: Any, right: Any) -> tuple[np.ndarray, np.ndarray]:
    """Both images as arrays of one shape, (H, W) or (H, W, C), with finite values."""
    images = []
    for name, image in (("left", left), ("right", right)):
        a = np.asarray(image)
        if a.ndim == 3 and a.shape[2] == 1:
            a = a[:, :, 0]
        if a.ndim == 3 and a.shape[2] == 4:
            a = a[:, :, :3]  # alpha dropped
        if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)) or a.size == 0:
            raise StereoInputError(
                f"{name} image of shape {a.shape}: must be grey (H, W) or colour (H, W, 3)"
            )
        if a.dtype.kind not in "uif" and a.dtype != np.bool_:
            raise StereoInputError(f"{name} image of type {a.dtype}: must hold numbers")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise StereoInputError(f"{name} image holds NaN or infinite values")
        images.append(a)
    a, b = images
    if a.shape != b.shape:
        raise StereoInputError(
            f"left image {a.shape} and right image {b.shape}: a rectified pair has one size"
        )
    return a, b


def _grey(image: np.ndarray) -> np.ndarray:
    """float32 grey: the mean of the colour channels, values kept as they are."""
    if image.ndim == 3:
        return image.astype(np.float32).mean(axis=2, dtype=np.float32)
    return image.astype(np.float32)


def _as_uint8(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pair as uint8; other types scaled to 0..255 together (one mapping for both)."""
    if left.dtype == np.uint8:
        return np.ascontiguousarray(left), np.ascontiguousarray(right)
    lo = float(min(left.min(), right.min()))
    hi = float(max(left.max(), right.max()))
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    out = []
    for image in (left, right):
        scaled = (image.astype(np.float64) - lo) * scale
        out.append(np.clip(np.rint(scaled), 0, 255).astype(np.uint8))
    return out[0], out[1]


# ---- block matching ----------------------------------------------------------------------------
def _box(image: np.ndarray, window_px: int) -> np.ndarray:
    """Mean over the window_px x window_px window centred on each pixel (float32)."""
    return cv2.boxFilter(
        image, cv2.CV_32F, (window_px, window_px), normalize=True, borderType=cv2.BORDER_REPLICATE
    )


def _window_stats(image: np.ndarray, window_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Window mean and 1 / standard deviation (NaN for a window of near-zero variance)."""
    mean = _box(image, window_px)
    mean64 = mean.astype(np.float64)
    var = _box(image * image, window_px).astype(np.float64) - mean64 * mean64
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_std = np.where(var > _MIN_VARIANCE, 1.0 / np.sqrt(var), np.nan)
    return mean, inv_std.astype(np.float32)


def _normalised(image: np.ndarray) -> np.ndarray:
    """Zero mean, unit variance over the whole image (ncc ignores both; float32 precision)."""
    centred = image - np.float32(image.mean(dtype=np.float64))
    std = float(centred.std(dtype=np.float64))
    return centred / np.float32(std) if std > 0 else centred


def block_disparity(
    left: Any,
    right: Any,
    min_disparity: int,
    num_disparities: int,
    cost: str = "ncc",
    window_px: int = 9,
) -> BlockResult:
    """Disparity of the left image by window matching along rows, winner takes all.

    Parameters
    ----------
    left, right : array_like
        The rectified pair, (H, W) grey (any number type and range) or (H, W, 3) colour
        (averaged to grey).
    min_disparity, num_disparities : int
        Candidate disparities in px: ``min_disparity .. min_disparity + num_disparities - 1``.
    cost : str
        ``"ncc"`` (``1 -`` zero-mean normalised cross-correlation), ``"ssd"`` or ``"sad"``
        (mean squared / absolute difference over the window).
    window_px : int
        Side of the square window, odd, at least 3.

    Returns
    -------
    BlockResult
        Subpixel disparity (parabola through the costs at ``d - 1, d, d + 1``, none at the ends
        of the range) and its cost; NaN where invalid.
    """
    if cost not in COSTS:
        raise StereoInputError(f"--cost {cost!r}: must be one of {', '.join(COSTS)}")
    left_image, right_image = _pair(left, right)
    d_min, n_disp = _check_range(min_disparity, num_disparities)
    w = _check_window(window_px, left_image.shape, 3)
    started = time.perf_counter()
    L, R = _grey(left_image), _grey(right_image)
    H, W = L.shape
    r = w // 2
    d_max = d_min + n_disp - 1

    # The right image padded with its edge columns, so that the view R_d (R_d[:, x] =
    # R[:, x - d]) of every candidate is a slice; the padded windows are invalid in the end.
    pad_left, pad_right = max(d_max, 0), max(-d_min, 0)
    if cost == "ncc":
        L, R = _normalised(L), _normalised(R)
    R_pad = cv2.copyMakeBorder(R, 0, 0, pad_left, pad_right, cv2.BORDER_REPLICATE)
    if cost == "ncc":
        mean_l, inv_std_l = _window_stats(L, w)
        mean_r_pad, inv_std_r_pad = _window_stats(R_pad, w)

    best = np.full((H, W), np.inf, np.float32)
    best_k = np.full((H, W), -1, np.int32)
    best_prev = np.full((H, W), np.nan, np.float32)  # cost at the winner's d - 1
    best_next = np.full((H, W), np.nan, np.float32)  # cost at the winner's d + 1
    largest = np.full((H, W), np.nan, np.float32)
    prev = np.full((H, W), np.nan, np.float32)
    c = np.empty((H, W), np.float32)
    tmp = np.empty((H, W), np.float32)
    better = np.empty((H, W), bool)
    for k in range(n_disp):
        start = pad_left - (d_min + k)
        R_d = R_pad[:, start : start + W]
        if cost == "ncc":
            np.multiply(L, R_d, out=tmp)
            cv2.boxFilter(tmp, cv2.CV_32F, (w, w), dst=c, borderType=cv2.BORDER_REPLICATE)
            np.multiply(mean_l, mean_r_pad[:, start : start + W], out=tmp)
            np.subtract(c, tmp, out=c)  # covariance
            np.multiply(c, inv_std_l, out=c)
            np.multiply(c, inv_std_r_pad[:, start : start + W], out=c)  # ncc, NaN: degenerate
            np.clip(c, -1.0, 1.0, out=c)
            np.subtract(np.float32(1.0), c, out=c)
        else:
            np.subtract(L, R_d, out=tmp)
            if cost == "ssd":
                np.multiply(tmp, tmp, out=tmp)
            else:
                np.abs(tmp, out=tmp)
            cv2.boxFilter(tmp, cv2.CV_32F, (w, w), dst=c, borderType=cv2.BORDER_REPLICATE)
        if k > 0:  # the winners of the previous candidate learn their right neighbour
            np.copyto(best_next, c, where=best_k == k - 1)
        np.less(c, best, out=better)  # NaN never wins
        np.copyto(best, c, where=better)
        np.copyto(best_k, k, where=better)
        np.copyto(best_prev, prev, where=better)
        np.copyto(best_next, np.float32(np.nan), where=better)
        np.fmax(largest, c, out=largest)
        prev, c = c, prev

    with np.errstate(invalid="ignore", divide="ignore"):
        curvature = best_prev - 2.0 * best + best_next
        offset = np.where(curvature > 0, (best_prev - best_next) / (2.0 * curvature), 0.0)
    offset = np.clip(np.nan_to_num(offset, nan=0.0), -0.5, 0.5).astype(np.float32)

    valid = np.isfinite(best)
    if n_disp > 1:  # flat: no candidate stands out
        with np.errstate(invalid="ignore"):
            valid &= (largest - best) > _FLAT_REL * np.abs(largest)
    d_int = (d_min + best_k).astype(np.float32)
    x = np.arange(W, dtype=np.float32)[None, :]
    y = np.arange(H)[:, None]
    valid &= (x - d_int - r >= 0) & (x - d_int + r <= W - 1)  # the match's window
    valid &= (x >= r) & (x <= W - 1 - r) & (y >= r) & (y <= H - 1 - r)  # the left window

    disparity = np.where(valid, d_int + offset, np.nan).astype(np.float32)
    cost_map = np.where(valid, best, np.nan).astype(np.float32)
    log.debug(
        "block %s %dx%d px, %d disparities, window %d px: %.2f s, %.1f %% valid",
        cost,
        W,
        H,
        n_disp,
        w,
        time.perf_counter() - started,
        100.0 * valid.mean(),
    )
    return BlockResult(disparity, cost_map)


# ---- semi-global matching ----------------------------------------------------------------------
def sgbm_disparity(
    left: Any, right: Any, min_disparity: int, num_disparities: int, window_px: int = 5
) -> np.ndarray:
    """Disparity of the left image by OpenCV's StereoSGBM (MODE_SGBM_3WAY).

    Parameters
    ----------
    left, right : array_like
        The rectified pair, (H, W) grey or (H, W, 3) colour; uint8 is used as it is, other
        types are scaled to 0..255 together (one mapping for both images).
    min_disparity, num_disparities : int
        Candidate disparities in px; ``num_disparities`` is rounded up to a multiple of 16
        (OpenCV's rule), so a few larger disparities may be found too.
    window_px : int
        Block size, odd, at least 1.

    Returns
    -------
    np.ndarray
        float32 (H, W), disparity in px; NaN where OpenCV found none.
    """
    left_image, right_image = _pair(left, right)
    d_min, n_disp = _check_range(min_disparity, num_disparities)
    w = _check_window(window_px, left_image.shape, 1)
    a, b = _as_uint8(left_image, right_image)
    channels = 1 if a.ndim == 2 else a.shape[2]
    n16 = 16 * math.ceil(n_disp / 16)
    matcher = cv2.StereoSGBM_create(
        minDisparity=d_min,
        numDisparities=n16,
        blockSize=w,
        P1=8 * channels * w * w,
        P2=32 * channels * w * w,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    raw = matcher.compute(a, b)  # int16, 16 x disparity; (min_disparity - 1) * 16: none
    return np.where(raw >= 16 * d_min, raw.astype(np.float32) / 16.0, np.nan).astype(np.float32)


# ---- the right view and the left-right check --------------------------------------------------
def _flip(value: _T) -> _T:
    if isinstance(value, BlockResult):
        return BlockResult(_flip(value.disparity), _flip(value.cost))  # type: ignore[return-value]
    return np.ascontiguousarray(np.asarray(value)[:, ::-1])  # type: ignore[return-value]


def mirrored(fn: Callable[..., _T]) -> Callable[..., _T]:
    """The right view's version of a matcher of the left view.

    ``mirrored(fn)(left, right, ...)`` runs ``fn(flip(right), flip(left), ...)`` (images flipped
    left to right) and flips the result back: a disparity map (or :class:`BlockResult`) of the
    right image, whose pixel ``x`` matches the left pixel ``x + d``, with the same positive
    disparities and the same other arguments as ``fn``.
    """

    @functools.wraps(fn)
    def right_view(left: Any, right: Any, *args: Any, **kwargs: Any) -> _T:
        a, b = _pair(left, right)
        return _flip(fn(_flip(b), _flip(a), *args, **kwargs))

    right_view.__doc__ = f"The right view's map by {fn.__name__} on the mirrored pair."
    return right_view


def block_disparity_right(
    left: Any,
    right: Any,
    min_disparity: int,
    num_disparities: int,
    cost: str = "ncc",
    window_px: int = 9,
) -> BlockResult:
    """:func:`block_disparity` of the right image (pixel ``x`` matches left ``x + d``)."""
    return mirrored(block_disparity)(left, right, min_disparity, num_disparities, cost, window_px)


def sgbm_disparity_right(
    left: Any, right: Any, min_disparity: int, num_disparities: int, window_px: int = 5
) -> np.ndarray:
    """:func:`sgbm_disparity` of the right image (pixel ``x`` matches left ``x + d``)."""
    return mirrored(sgbm_disparity)(left, right, min_disparity, num_disparities, window_px)


def left_right_check(
    disp_left: np.ndarray, disp_right: np.ndarray, max_diff_px: float = 1.0
) -> np.ndarray:
    """Left pixels whose disparity the right view's map confirms.

    Parameters
    ----------
    disp_left : np.ndarray
        (H, W) disparity of the left image (pixel ``x`` matches right ``x - d``), NaN: none.
    disp_right : np.ndarray
        (H, W) disparity of the right image (pixel ``x`` matches left ``x + d``), NaN: none.
    max_diff_px : float
        Largest accepted ``|d_L(x) - d_R(x - d_L(x))|``, the right pixel the nearest one.

    Returns
    -------
    np.ndarray
        bool (H, W); False where either disparity is NaN or the match leaves the image.
    """
    d_l = np.asarray(disp_left, dtype=np.float64)
    d_r = np.asarray(disp_right, dtype=np.float64)
    if d_l.ndim != 2 or d_l.shape != d_r.shape:
        raise StereoInputError(
            f"disparity maps {d_l.shape} and {d_r.shape}: must be two (H, W) maps of one size"
        )
    if not max_diff_px >= 0:
        raise StereoInputError(f"--max-diff-px {max_diff_px!r}: must be at least 0")
    H, W = d_l.shape
    with np.errstate(invalid="ignore"):
        x_r = np.floor(np.arange(W)[None, :] - d_l + 0.5)  # nearest, halves up
        inside = np.isfinite(x_r) & (x_r >= 0) & (x_r <= W - 1)
    cols = np.where(inside, x_r, 0).astype(np.intp)
    rows = np.broadcast_to(np.arange(H)[:, None], (H, W))
    seen = d_r[rows, cols]
    with np.errstate(invalid="ignore"):
        return inside & (np.abs(d_l - seen) <= max_diff_px)


# ---- depth and files ---------------------------------------------------------------------------
def disparity_to_depth(
    disparity: np.ndarray, f_px: float, baseline: float, doffs_px: float = 0.0
) -> np.ndarray:
    """Depth ``Z = f_px * baseline / (d + doffs_px)``, in the baseline's units.

    Parameters
    ----------
    disparity : np.ndarray
        Disparity in px, NaN: none.
    f_px : float
        Focal length in px, > 0.
    baseline : float
        Distance between the camera centres, > 0.
    doffs_px : float
        Difference of the principal points' x (Middlebury's ``doffs``), in px.

    Returns
    -------
    np.ndarray
        float32, same shape; 0 where the disparity is NaN or ``d + doffs_px <= 0``.
    """
    for option, value in (("--f-px", f_px), ("--baseline", baseline)):
        if not (math.isfinite(value) and value > 0):
            raise StereoInputError(f"{option} {value!r}: must be a positive number")
    if not math.isfinite(doffs_px):
        raise StereoInputError(f"--doffs-px {doffs_px!r}: must be a finite number")
    d = np.asarray(disparity, dtype=np.float64) + doffs_px
    with np.errstate(invalid="ignore", divide="ignore"):
        positive = d > 0  # False for NaN
        depth = np.where(positive, f_px * baseline / np.where(positive, d, 1.0), 0.0)
    return depth.astype(np.float32)
