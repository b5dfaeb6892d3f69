"""``mvs stereo LEFT RIGHT OUT``: depth from one calibrated pair.

The pair comes with a rig file (``mvs calibrate-stereo``), and is then rectified with it first,
or with Middlebury's ``calib.txt`` for a pair rectified already. The left image's disparity
(a left pixel ``x`` is seen at ``x - d`` in the right image) comes from one of:

- ``patchmatch``: our multi-view PatchMatch (:mod:`mvs_cli.dense.patchmatch`) with the right
  image as the only source, for both views, then the left-right check of the depth stage's
  filter (:mod:`mvs_cli.dense.filtering`); the settings are the two-view ones of
  :func:`two_view_config`. Sparse SIFT matches along the rows give it seeds; it searches
  the declared disparity range whole (``ndisp`` or ``--num-disparities``); without one, every
  disparity the image width allows (the depth stage's frustum rule), the seeds' depths only
  centring its random start;
- ``sgbm``: OpenCV's semi-global matcher;
- ``block``: plain window matching along the rows (:mod:`mvs_cli.rig.block`), the textbook
  baseline.

Every method gets the same left-right check against the right view's map, and the pixels it
rejects are filled along their row from the farther neighbour (occlusions see the background),
then given the colour-weighted median of their window (PatchMatch Stereo's post-processing),
and then every pixel, measured or filled, the colour-weighted median of its smaller window
(:func:`mvs_cli.dense.filtering.two_view_median`).
Depth is ``Z = f * baseline / (d + doffs)``, in the baseline's units. Written to OUT:
``disparity.pfm`` (inf where unknown), ``depth.npz`` (depth, the measured mask, K, baseline),
``cloud.ply`` (the measured pixels, coloured, in the left rectified camera's frame),
``preview.png`` and ``stereo.json`` (what was done, its figures); with a rig also
``rectified_left.png`` and ``rectified_right.png``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mvs_cli.atomic import atomic_path, atomic_write_text
from mvs_cli.config import DepthConfig
from mvs_cli.errors import GroundTruthError, StereoInputError
from mvs_cli.io.pfm import write_pfm
from mvs_cli.rig import block
from mvs_cli.rig.cameras import Rig
from mvs_cli.rig.options import StereoOptions

log = logging.getLogger(__name__)

SEED_FEATURES = 4000  # SIFT features per image for the seeds
# the weighted median filter over the filled pixels: its window's radius
# (filtering.MEDIAN_RADIUS_PX, 10 px), chosen on fold A (stereo.TUNED_ON; patchmatch's mean
# bad-2.0 0.2062 unfiltered, 0.1997 / 0.1970 / 0.1961 with radius 5 / 10 / 17 px): within
# 0.001 of 17 px at a third of its time. The second weighted median, over every pixel after
# it (filtering.SMOOTH_RADIUS_PX, 7 px), was chosen later on fold A alone, the rest as
# shipped (stereo-eval's depth stage, mean bad-2.0 0.1938 without it; 0.1901 / 0.1890 /
# 0.1880 / 0.1870 / 0.1856 with radius 2 / 3 / 4 / 5 / 7 px; the 10 px median over every
# pixel in one pass instead, 0.1863, at twice the time)


def two_view_config(cfg: DepthConfig) -> DepthConfig:
    """The depth settings for a stereo pair.

    One source, so the cost is that source's and the geometric filter is the left-right check
    with it, at 2 px and without the multi-view depth tolerance (a stereo pair's depth error
    grows with depth squared). With a single view to match, wide textureless areas decide the
    score: one more pyramid level, an 11 px window sampled every 2 px, sharper bilateral
    weights, and two iterations at each finer level. These were chosen by
    ``benchmarks/cv_stereo.py`` on fold A of the Middlebury 2014 Q pairs (Adirondack,
    Jadeplant, MotorcycleE, PianoL, Playroom, PlaytableP, Shelves, Vintage); fold B (ArtL,
    Motorcycle, Piano, Pipes, Playtable, Recycle, Teddy) is held out, and tests score only its
    pairs. The pixels the left-right check rejects are filled from
    their farther row neighbour (mostly occlusions, which see the background), with
    confidence 0. The colour sigma was lowered from 0.1 to 0.05 later, by a sweep on fold A
    alone with the rest fixed (0.03, 0.05, 0.07, 0.1 gave mean bad-2.0 0.198, 0.194, 0.195,
    0.201); short gaps are not interpolated (``fill_gap_px`` 0: on fold A 7 px gave 0.195 and
    15 px 0.194 against 0.194 without, the row fill and the median doing that job here).
    """
    return dataclasses.replace(
        cfg,
        num_sources=1,
        top_k=1,
        min_consistent_views=1,
        geom_max_error_px=2.0,
        geom_max_rel_depth=0.1,
        max_cost=2.0,
        num_levels=3,
        fine_iterations=2,
        window_radius_px=5,
        window_step_px=2,
        sigma_color=0.05,
        fill_holes=True,
        fill_gap_px=0,
    )


# ---- the rectified pair -----------------------------------------------------------------------
@dataclass(frozen=True)
class RectifiedPair:
    """Two rectified colour images (RGB uint8) with their pinhole cameras (COLMAP's pixel
    convention): the right camera sits at ``+baseline`` along the left one's x axis;
    ``doffs_px`` = cx_right - cx_left. ``range_declared``: the disparity range was given (by
    ``calib.txt``'s ``ndisp`` or ``--num-disparities``) rather than guessed from the width."""

    left_rgb: np.ndarray
    right_rgb: np.ndarray
    K_left: np.ndarray
    K_right: np.ndarray
    baseline: float
    min_disparity: int
    num_disparities: int
    rectified_here: bool
    range_declared: bool = True

    @property
    def f_px(self) -> float:
        return float(self.K_left[0, 0])

    @property
    def doffs_px(self) -> float:
        return float(self.K_right[0, 2] - self.K_left[0, 2])

    @property
    def shape(self) -> tuple[int, int]:
        return self.left_rgb.shape[:2]  # type: ignore[return-value]


def read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        what = "does not exist" if not Path(path).exists() else "is not a readable image"
        raise StereoInputError(f"{path} {what}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _check_sizes(left: np.ndarray, right: np.ndarray, lp: Path, rp: Path) -> None:
    if left.shape != right.shape:
        raise StereoInputError(
            f"{lp} is {left.shape[1]}x{left.shape[0]} but {rp} is "
            f"{right.shape[1]}x{right.shape[0]}: a pair needs one size"
        )


def pair_from_calib(
    left_path: Path, right_path: Path, calib_path: Path, opts: StereoOptions
) -> RectifiedPair:
    """A Middlebury 2014 pair (rectified) with its ``calib.txt``."""
    from mvs_cli.io.middlebury import read_calib

    if not Path(calib_path).is_file():
        raise StereoInputError(f"--calib {calib_path}: no such file")
    try:
        calib = read_calib(Path(calib_path))
    except GroundTruthError as e:
        raise StereoInputError(f"--calib {e}") from None
    left, right = read_rgb(left_path), read_rgb(right_path)
    _check_sizes(left, right, left_path, right_path)
    if (left.shape[1], left.shape[0]) != (calib.width_px, calib.height_px):
        raise StereoInputError(
            f"{left_path} is {left.shape[1]}x{left.shape[0]} but {calib_path} describes "
            f"{calib.width_px}x{calib.height_px} images"
        )
    lo = 0 if opts.min_disparity is None else opts.min_disparity
    num = calib.ndisp if opts.num_disparities is None else opts.num_disparities
    return RectifiedPair(left, right, calib.K0, calib.K1, calib.baseline, lo, num, False)


def pair_from_rig(
    left_path: Path, right_path: Path, rig: Rig, opts: StereoOptions
) -> tuple[RectifiedPair, Any]:
    """A raw pair of a calibrated rig, rectified (:func:`mvs_cli.rig.calibrate.rectify`)."""
    from mvs_cli.rig.calibrate import rectification_maps, rectify

    left, right = read_rgb(left_path), read_rgb(right_path)
    _check_sizes(left, right, left_path, right_path)
    size = (left.shape[1], left.shape[0])
    if size != rig.left.size_px:
        raise StereoInputError(
            f"{left_path} is {size[0]}x{size[1]} but the rig was calibrated on "
            f"{rig.left.width_px}x{rig.left.height_px} images"
        )
    rect = rectify(rig, opts.alpha)
    ml = rectification_maps(rig.left, rect.R1, rect.P1, size)
    mr = rectification_maps(rig.right, rect.R2, rect.P2, size)
    left_r = cv2.remap(left, ml[0], ml[1], cv2.INTER_LINEAR)
    right_r = cv2.remap(right, mr[0], mr[1], cv2.INTER_LINEAR)
    K0 = rect.P1[:3, :3].copy()
    K1 = rect.P2[:3, :3].copy()
    K0[:2, 2] += 0.5  # OpenCV's pixel convention to COLMAP's
    K1[:2, 2] += 0.5
    lo = 0 if opts.min_disparity is None else opts.min_disparity
    num = opts.num_disparities or max(16, size[0] // 4)
    declared = opts.num_disparities is not None
    pair = RectifiedPair(left_r, right_r, K0, K1, rect.baseline, lo, num, True, declared)
    return pair, rect


# ---- matching ---------------------------------------------------------------------------------
def _grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0


def row_matches(pair: RectifiedPair, max_dy_px: float = 1.5) -> np.ndarray:
    """(N, 3) ``u, v, d``: left pixels (COLMAP convention) and disparities of OpenCV SIFT
    matches (Lowe's ratio test at ``match.max_ratio``, mutual) that lie on one row (within
    ``max_dy_px``) and in the disparity range (a declared one; else up to the width)."""
    from mvs_cli.config import MatchConfig

    sift = cv2.SIFT_create(nfeatures=SEED_FEATURES)
    kl, dl = sift.detectAndCompute(cv2.cvtColor(pair.left_rgb, cv2.COLOR_RGB2GRAY), None)
    kr, dr = sift.detectAndCompute(cv2.cvtColor(pair.right_rgb, cv2.COLOR_RGB2GRAY), None)
    if dl is None or dr is None or len(kl) < 2 or len(kr) < 2:
        return np.zeros((0, 3))
    ratio = MatchConfig().max_ratio
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    back = {m.queryIdx: m.trainIdx for m in matcher.match(dr, dl)}
    pairs = [
        (m.queryIdx, m.trainIdx)
        for m, n in (p for p in matcher.knnMatch(dl, dr, k=2) if len(p) == 2)
        if m.distance < ratio * n.distance and back.get(m.trainIdx) == m.queryIdx
    ]
    if not pairs:
        return np.zeros((0, 3))
    idx = np.asarray(pairs)
    a = np.array([kl[i].pt for i in idx[:, 0]])
    b = np.array([kr[i].pt for i in idx[:, 1]])
    d = a[:, 0] - b[:, 0]
    lo, hi = pair.min_disparity, pair.min_disparity + pair.num_disparities
    if not pair.range_declared:  # a guessed range: any disparity the width allows
        hi = pair.shape[1]
    keep = (np.abs(a[:, 1] - b[:, 1]) <= max_dy_px) & (d >= lo) & (d <= hi)
    return np.column_stack([a[keep] + 0.5, d[keep]])


def _depth_range(
    z_seeds: np.ndarray, bounds: tuple[float, float], margin: float
) -> tuple[float, float]:
    """The depth stage's rule (:func:`mvs_cli.dense.views.widened_range`) within the bounds
    the disparity range allows; those bounds alone with fewer than 20 seeds."""
    from mvs_cli.dense.views import widened_range

    lo_b, hi_b = bounds
    if len(z_seeds) < 20:
        return lo_b, hi_b
    lo, hi = widened_range(z_seeds, margin)
    lo, hi = max(lo, lo_b), min(hi, hi_b)
    return (lo, hi) if hi > lo else (lo_b, hi_b)


def _frustum_range(pair: RectifiedPair, cfg: DepthConfig) -> tuple[float, float]:
    """The depths where either view's frustum overlaps the other's with measurable parallax
    (:func:`mvs_cli.dense.views.frustum_depth_range`, the depth stage's rule): disparities
    from ``min_parallax_px`` up to the image width."""
    from mvs_cli.dense.views import ViewCamera, frustum_depth_range
    from mvs_cli.stages.depth import view_settings

    h, w = pair.shape
    left = ViewCamera("left", pair.K_left, np.hstack([np.eye(3), np.zeros((3, 1))]), w, h)
    right = ViewCamera(
        "right", pair.K_right, np.hstack([np.eye(3), [[-pair.baseline], [0.0], [0.0]]]), w, h
    )
    settings = view_settings(cfg)
    ranges = [frustum_depth_range(a, [b], settings) for a, b in ((left, right), (right, left))]
    found = [r for r in ranges if r is not None]
    if not found:
        raise StereoInputError(
            "the two rectified views do not overlap: check the rig file or the pair's order"
        )
    return min(r[0] for r in found), max(r[1] for r in found)


def _disparity_bounds_as_depth(pair: RectifiedPair) -> tuple[float, float]:
    fb = pair.f_px * pair.baseline
    d_hi = pair.min_disparity + pair.num_disparities + pair.doffs_px
    d_lo = max(pair.min_disparity + pair.doffs_px, 0.5)
    if d_hi <= d_lo:
        raise StereoInputError(
            f"the disparity range {pair.min_disparity}..{pair.min_disparity + pair.num_disparities}"
            f" with doffs {pair.doffs_px:.3f} holds no positive depth"
        )
    return fb / d_hi, fb / d_lo


def patchmatch_disparity(
    pair: RectifiedPair, depth_cfg: DepthConfig
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """(left disparity, NaN where unknown; the measured mask; figures) by PatchMatch of both
    views and the depth stage's filter (its left-right check)."""
    from mvs_cli.dense.filtering import filter_depth
    from mvs_cli.dense.patchmatch import patchmatch
    from mvs_cli.io.depthmap import DepthMap, backproject
    from mvs_cli.stages.depth import filter_settings, patchmatch_params

    cfg = two_view_config(depth_cfg)
    params, settings = patchmatch_params(cfg), filter_settings(cfg)
    B, fb = pair.baseline, pair.f_px * pair.baseline
    seeds = row_matches(pair)
    z = fb / (seeds[:, 2] + pair.doffs_px) if len(seeds) else np.zeros(0)
    front = z > 0
    seeds, z = seeds[front], z[front]
    K0, K1 = pair.K_left, pair.K_right
    xyz_l = backproject(K0, np.eye(3, 4), seeds[:, 0], seeds[:, 1], z)
    xyz_r = xyz_l - np.array([B, 0.0, 0.0])
    # A declared range is searched whole (the seeds miss textureless and far regions; chosen
    # on fold A, stereo.TUNED_ON, with the median filter on: mean bad-2.0 0.1955 against
    # 0.1969 for the seeds' range, and no pair worse than stereo-eval's either way). Without
    # one, the search spans every disparity the image width allows, as the depth stage's
    # frustum rule gives it (from min_parallax_px up to the width); the seeds, where there are
    # 20 or more, only centre the random start.
    depth_range = (
        _disparity_bounds_as_depth(pair) if pair.range_declared else _frustum_range(pair, cfg)
    )
    init_range = _depth_range(z, depth_range, cfg.depth_margin) if len(z) >= 20 else None
    gl, gr = _grey(pair.left_rgb), _grey(pair.right_rgb)
    eye = np.eye(3)
    P0 = np.hstack([eye, np.zeros((3, 1))])
    P1 = np.hstack([eye, np.array([[-B], [0.0], [0.0]])])
    t0 = time.perf_counter()
    raw_l = patchmatch(
        gl, K0, [gr], [K1], [(eye, P1[:, 3])], depth_range, params, xyz_l, init_range=init_range
    )
    raw_r = patchmatch(
        gr, K1, [gl], [K0], [(eye, -P1[:, 3])], depth_range, params, xyz_r, init_range=init_range
    )
    t_pm = time.perf_counter() - t0
    src = DepthMap(
        "right",
        np.where(raw_r.cost <= settings.max_cost, raw_r.depth, 0),
        K1,
        P1,
        normal=raw_r.normal,
    )
    ref = DepthMap("left", raw_l.depth, K0, P0, normal=raw_l.normal)
    filtered, confidence, _ = filter_depth(ref, raw_l.cost, [src], settings)
    measured = confidence > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        disp = np.where(filtered > 0, fb / filtered - pair.doffs_px, np.nan).astype(np.float32)
    figures = {
        "seeds": int(len(z)),
        "depth_range": [round(float(v), 6) for v in depth_range],
        "start_range": None if init_range is None else [round(float(v), 6) for v in init_range],
        "patchmatch_s": round(t_pm, 2),
    }
    return disp, measured, figures


def window_disparity(
    pair: RectifiedPair, opts: StereoOptions
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """(left disparity, NaN where unknown; the measured mask; figures) by ``block`` or
    ``sgbm``, both views, the left-right check, then the rejected pixels filled along rows."""
    from mvs_cli.dense.filtering import fill_along_rows

    lo, num = pair.min_disparity, pair.num_disparities
    if opts.method == "block":
        gl, gr = _grey(pair.left_rgb), _grey(pair.right_rgb)
        left = block.block_disparity(gl, gr, lo, num, opts.cost, opts.window).disparity
        right = block.block_disparity_right(gl, gr, lo, num, opts.cost, opts.window).disparity
    else:
        gl = cv2.cvtColor(pair.left_rgb, cv2.COLOR_RGB2GRAY)
        gr = cv2.cvtColor(pair.right_rgb, cv2.COLOR_RGB2GRAY)
        left = block.sgbm_disparity(gl, gr, lo, num, opts.window)
        right = block.sgbm_disparity_right(gl, gr, lo, num, opts.window)
    measured = block.left_right_check(left, right, opts.max_diff_px)
    disp = np.where(measured, left, np.nan).astype(np.float32)
    if opts.fill:
        # fill in depth (larger is farther); disparity d -> 1 / (d + doffs - lo + 1) keeps the
        # order and stays positive
        shift = pair.doffs_px - lo + 1.0
        inv = np.where(measured, 1.0 / (disp + shift), 0).astype(np.float32)
        filled = fill_along_rows(inv)
        with np.errstate(divide="ignore"):
            disp = np.where(filled > 0, 1.0 / filled - shift, np.nan).astype(np.float32)
    return disp, measured, {"measured_fraction": round(float(measured.mean()), 4)}


# ---- the command ------------------------------------------------------------------------------
@dataclass(frozen=True)
class StereoResult:
    out_dir: Path
    method: str
    seconds: float
    valid_fraction: float  # pixels with a disparity (measured or filled)
    measured_fraction: float  # pixels the left-right check kept
    figures: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {
            "out": str(self.out_dir),
            "method": self.method,
            "seconds": round(self.seconds, 3),
            "valid_fraction": round(self.valid_fraction, 4),
            "measured_fraction": round(self.measured_fraction, 4),
            **self.figures,
        }


def disparity_preview(disp: np.ndarray) -> np.ndarray:
    """RGB preview of a disparity map: near (large disparity) warm, black where unknown."""
    from mvs_cli.io.depthmap import false_colour

    return false_colour(disp, np.isfinite(disp))


def _write_png(path: Path, rgb: np.ndarray) -> None:
    with atomic_path(path, keep_suffix=True) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise StereoInputError(f"cannot write {path}")


def write_outputs(
    out_dir: Path, pair: RectifiedPair, disp: np.ndarray, measured: np.ndarray
) -> dict[str, str]:
    """The files of OUT (see the module's doc); returns name -> path."""
    from mvs_cli.io.depthmap import backproject
    from mvs_cli.io.ply import write_points

    out_dir.mkdir(parents=True, exist_ok=True)
    depth = block.disparity_to_depth(disp, pair.f_px, pair.baseline, pair.doffs_px)
    files = {
        "disparity": out_dir / "disparity.pfm",
        "depth": out_dir / "depth.npz",
        "cloud": out_dir / "cloud.ply",
        "preview": out_dir / "preview.png",
    }
    write_pfm(files["disparity"], disp)
    with atomic_path(files["depth"], keep_suffix=True) as tmp:
        np.savez_compressed(
            tmp,
            depth=depth,
            measured=measured,
            K=pair.K_left,
            baseline=np.float64(pair.baseline),
            doffs_px=np.float64(pair.doffs_px),
        )
    rows, cols = np.nonzero(measured & (depth > 0))
    xyz = backproject(
        pair.K_left,
        np.hstack([np.eye(3), np.zeros((3, 1))]),
        cols + 0.5,
        rows + 0.5,
        depth[rows, cols],
    )
    with atomic_path(files["cloud"], keep_suffix=True) as tmp:
        write_points(tmp, xyz, pair.left_rgb[rows, cols])
    _write_png(files["preview"], disparity_preview(disp))
    if pair.rectified_here:
        files["rectified_left"] = out_dir / "rectified_left.png"
        files["rectified_right"] = out_dir / "rectified_right.png"
        _write_png(files["rectified_left"], pair.left_rgb)
        _write_png(files["rectified_right"], pair.right_rgb)
    return {k: str(v) for k, v in files.items()}


def run(
    left_path: Path,
    right_path: Path,
    out_dir: Path,
    opts: StereoOptions,
    depth_cfg: DepthConfig,
    rig: Rig | None = None,
    calib_path: Path | None = None,
) -> StereoResult:
    """Depth of the pair LEFT, RIGHT into ``out_dir`` (see the module's doc); exactly one of
    ``rig`` and ``calib_path``."""
    if (rig is None) == (calib_path is None):
        raise StereoInputError("give one of --rig FILE and --calib calib.txt")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise StereoInputError(f"OUT {out_dir} is a file, not a folder")
    t0 = time.perf_counter()
    if rig is not None:
        pair, _ = pair_from_rig(left_path, right_path, rig, opts)
    else:
        assert calib_path is not None
        pair = pair_from_calib(left_path, right_path, calib_path, opts)
    if opts.method == "patchmatch":
        disp, measured, figures = patchmatch_disparity(pair, depth_cfg)
        if not opts.fill:  # the measured pixels only: the depth filter fills along rows
            disp = np.where(measured, disp, np.nan).astype(np.float32)
    else:
        disp, measured, figures = window_disparity(pair, opts)
    if opts.fill:
        from mvs_cli.dense.filtering import two_view_median

        cfg = two_view_config(depth_cfg)
        t_wm = time.perf_counter()
        disp = two_view_median(disp, measured, pair.left_rgb, cfg.sigma_color, cfg.sigma_spatial_px)
        figures["median_filter_s"] = round(time.perf_counter() - t_wm, 2)
    files = write_outputs(out_dir, pair, disp, measured)
    seconds = time.perf_counter() - t0
    figures = {
        **figures,
        "size": [pair.shape[1], pair.shape[0]],
        "f_px": pair.f_px,
        "baseline": pair.baseline,
        "doffs_px": pair.doffs_px,
        "disparity_range": [pair.min_disparity, pair.min_disparity + pair.num_disparities],
        "rectified": pair.rectified_here,
        "options": dataclasses.asdict(opts),
        "files": files,
    }
    result = StereoResult(
        out_dir,
        opts.method,
        seconds,
        float(np.isfinite(disp).mean()),
        float(measured.mean()),
        figures,
    )
    atomic_write_text(out_dir / "stereo.json", json.dumps(result.to_dict(), indent=2) + "\n")
    log.info(
        "stereo: %s, %.0f %% of pixels with a disparity (%.0f %% measured), %.1f s",
        opts.method,
        100 * result.valid_fraction,
        100 * result.measured_fraction,
        seconds,
    )
    return result
