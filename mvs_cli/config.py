"""Typed, frozen configuration of every stage, and its loading from presets, YAML and flags.

Every setting is declared once, as a field of a stage's section below: its default, a one-line
doc, its unit and its bounds (or set of values). From that one declaration come the checks
(every section is validated when it is made, relations between fields included), the
command-line options (``--<key>`` with dashes for underscores, see :mod:`mvs_cli.options`),
their help, and ``mvs config --docs``. ``None`` means "not set" (automatic, all cores, none).

Precedence, lowest first: the dataclass defaults below, a preset shipped inside the package
(``mvs_cli/presets``: ``fast``, ``default``, ``high``), a ``--config FILE``, then
command-line options. YAML files hold only overrides, grouped by stage section::

    features:
      max_image_size_px: 1600
    match:
      strategy: sequential

An unknown section or key, a value of the wrong type or out of its bounds is a
:class:`ConfigError` naming the key and the file (or option) it came from.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import importlib.resources
import json
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import yaml

from mvs_cli.errors import ConfigError, FieldError

PRESET_NAMES = ("fast", "default", "high")


@dataclass(frozen=True)
class Bounds:
    """The allowed values of a numeric setting (each end inclusive unless ``*_open``)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def contains(self, x: float) -> bool:
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return False
        return not (self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi))

    def describe(self) -> str:
        def num(v: float) -> str:
            return f"{v:g}" if isinstance(v, float) else str(v)

        if self.lo is not None and self.hi is not None:
            left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
            return f"in {left}{num(self.lo)}, {num(self.hi)}{right}"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {num(self.lo)}"
        if self.hi is not None:
            return f"{'<' if self.hi_open else '<='} {num(self.hi)}"
        return "any number"


def _f(
    default: Any,
    doc: str,
    unit: str = "",
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: tuple[str, ...] | None = None,
    hashed: bool = True,
) -> Any:
    """A setting: default, one-line doc, unit, and its bounds (``ge``/``gt``/``le``/``lt``) or
    ``choices`` (strings); enums and booleans need none. ``hashed=False``: the setting does not
    change the stage's own outputs (worker counts), so changing it does not make it out of
    date."""
    if isinstance(default, (list, dict)):
        raise TypeError("mutable defaults are not allowed")
    bounds = None
    if any(v is not None for v in (ge, gt, le, lt)):
        bounds = Bounds(
            lo=gt if gt is not None else ge,
            hi=lt if lt is not None else le,
            lo_open=gt is not None,
            hi_open=lt is not None,
        )
    meta = {"doc": doc, "unit": unit, "bounds": bounds, "choices": choices, "hashed": hashed}
    return field(default=default, metadata=meta)


class _Section:
    """Base of the stage sections: validates every field and relation when made."""

    SECTION: ClassVar[str] = ""

    def __post_init__(self) -> None:
        validate_section(self)

    def relations(self) -> list[tuple[bool, str, str]]:
        """(holds, key, rule) of the checks that involve more than one field."""
        return []


class Extractor(enum.StrEnum):
    PYCOLMAP = "pycolmap"
    OPENCV = "opencv"


class CameraMode(enum.StrEnum):
    AUTO = "auto"  # one camera per (image size, EXIF make/model/focal length)
    SINGLE = "single"  # one camera for every image (all must have one size)
    PER_IMAGE = "per_image"  # one camera per image


class MatchStrategy(enum.StrEnum):
    AUTO = "auto"  # exhaustive while cheaper, then sequential (numbered photos) or retrieval
    EXHAUSTIVE = "exhaustive"
    SEQUENTIAL = "sequential"
    RETRIEVAL = "retrieval"


class SfmEngine(enum.StrEnum):
    NATIVE = "native"  # ours
    PYCOLMAP = "pycolmap"  # COLMAP's incremental mapper (reference)
    GLOBAL = "global"  # COLMAP's global mapper, GLOMAP's method (reference)


class FuseEngine(enum.StrEnum):
    TSDF = "tsdf"  # ours: open3d's tensor voxel block grid, confidence-weighted
    COLMAP = "colmap"  # pycolmap.stereo_fusion of the same maps, compared with ours


class MeshFormat(enum.StrEnum):
    PLY = "ply"
    OBJ = "obj"
    GLB = "glb"


CAMERA_MODELS = (
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "OPENCV_FISHEYE",
    "FULL_OPENCV",
    "SIMPLE_RADIAL_FISHEYE",
    "RADIAL_FISHEYE",
    "THIN_PRISM_FISHEYE",
)

_THREADS = "None = all cores"


@dataclass(frozen=True, kw_only=True)
class FeaturesConfig(_Section):
    """Tie points: SIFT keypoints and descriptors, plus the camera intrinsics prior."""

    SECTION: ClassVar[str] = "features"

    extractor: Extractor = _f(Extractor.PYCOLMAP, "SIFT implementation: pycolmap or opencv")
    max_image_size_px: int = _f(
        2000, "largest image side used for extraction (downscaled)", "px", ge=64
    )
    max_num_features: int = _f(
        8192,
        "most keypoint locations kept per image (pycolmap's SIFT gives a location a second "
        "orientation where two are strong: up to twice as many keypoints; opencv counts "
        "keypoints)",
        "count",
        ge=16,
    )
    root_sift: bool = _f(True, "RootSIFT descriptors (L1 normalise, square root) instead of L2")
    peak_threshold: float = _f(
        0.02 / 3, "SIFT DoG peak threshold per octave", "intensity in [0, 1]", gt=0, lt=1
    )
    camera_model: str = _f(
        "SIMPLE_RADIAL", "COLMAP camera model of the cameras created", choices=CAMERA_MODELS
    )
    camera_params: tuple[float, ...] | None = _f(
        None, "known intrinsics in the model's order, of the original images (kept fixed)", "px"
    )
    camera: str | None = _f(
        None,
        "camera file of `mvs calibrate` (JSON): its model and parameters for every image (scaled "
        "for images resized with the same aspect ratio)",
        "path",
    )
    camera_fixed: bool = _f(
        True, "keep --camera / --camera-params fixed; off: a prior that orientation refines"
    )
    camera_mode: CameraMode = _f(CameraMode.AUTO, "auto (share by size+EXIF), single, per_image")
    default_focal_factor: float = _f(
        1.2, "focal length without EXIF, in units of the largest side", "ratio", gt=0
    )
    sensor_width_mm: float | None = _f(
        None, "sensor width for EXIF FocalLength without a 35 mm equivalent", "mm", gt=0
    )
    max_image_pixels: int = _f(
        178_956_970,
        "larger images are skipped with a message (decompression-bomb guard, Pillow's limit)",
        "pixels",
        ge=1,
    )
    num_threads: int | None = _f(
        None, f"extraction worker processes, {_THREADS}", "count", ge=1, hashed=False
    )


@dataclass(frozen=True, kw_only=True)
class MatchConfig(_Section):
    """Descriptor matching and geometric verification (two-view geometries)."""

    SECTION: ClassVar[str] = "match"

    strategy: MatchStrategy = _f(
        MatchStrategy.AUTO,
        "auto (every pair up to 56 photos, where it is cheaper; beyond, sequential with loop "
        "closures where the photos' names or EXIF times form a sequence, else retrieval), "
        "exhaustive, sequential or retrieval",
    )
    max_ratio: float = _f(
        0.8, "Lowe's ratio test: best / second-best distance", "ratio", gt=0, le=1
    )
    max_distance: float = _f(0.7, "largest descriptor distance of a match", "rad", gt=0)
    cross_check: bool = _f(True, "keep only mutual nearest neighbours")
    max_num_matches: int = _f(32768, "most matches per image pair", "count", ge=16)
    guided_matching: bool = _f(False, "rematch guided by the verified epipolar geometry")
    sequential_overlap: int = _f(
        10, "sequential: match each image with this many next ones", "count", ge=1
    )
    sequential_quadratic_overlap: bool = _f(True, "sequential: also match images 2^k further on")
    sequential_loop_detection: bool = _f(False, "sequential: add retrieval-based loop closures")
    retrieval_num_images: int = _f(30, "retrieval: nearest images matched per image", "count", ge=1)
    retrieval_num_words: int = _f(
        4096,
        "retrieval: most visual words of the vocabulary built (10 per photo up to this)",
        "count",
        ge=16,
    )
    retrieval_max_train_descriptors: int = _f(
        300_000,
        "retrieval: most descriptors sampled to build the vocabulary (40 per word up to this)",
        "count",
        ge=1000,
    )
    min_num_inliers: int = _f(15, "verified pairs need at least this many inliers", "count", ge=5)
    max_error_px: float = _f(4.0, "RANSAC inlier threshold of the two-view geometry", "px", gt=0)
    ransac_confidence: float = _f(0.999, "RANSAC confidence", "probability", gt=0, lt=1)
    max_ransac_trials: int = _f(10000, "most RANSAC iterations per pair", "count", ge=1)
    seed: int = _f(0, "random seed of RANSAC and vocabulary building (deterministic runs)", ge=0)
    num_threads: int | None = _f(None, f"matching threads, {_THREADS}", "count", ge=1, hashed=False)


@dataclass(frozen=True, kw_only=True)
class SfmConfig(_Section):
    """Orientation: incremental structure from motion (camera poses, intrinsics, points)."""

    SECTION: ClassVar[str] = "sfm"

    engine: SfmEngine = _f(
        SfmEngine.NATIVE,
        "native (ours); pycolmap (COLMAP's incremental mapper) or global (its global mapper): "
        "the references",
    )
    seed: int = _f(0, "random seed of every RANSAC (deterministic runs)", ge=0)
    min_num_matches: int = _f(15, "pairs with fewer verified inliers are ignored", "count", ge=5)
    init_min_num_inliers: int = _f(100, "initial pair: least verified inliers", "count", ge=10)
    init_min_tri_angle_deg: float = _f(
        16.0, "initial pair: median triangulation angle", "deg", gt=0, lt=90
    )
    init_max_pairs: int = _f(50, "initial pair: candidates tried before relaxing", "count", ge=1)
    init_min_num_points: int = _f(
        50,
        "initial pair: least points before and after adjustment (<= least inliers)",
        "count",
        ge=1,
    )
    init_relax_steps: int = _f(
        4, "initial pair: threshold levels tried, the first as set, then relaxed", "count", ge=1
    )
    init_relax_factor: float = _f(
        0.5,
        "initial pair: each relaxation scales least inliers and angle by this",
        "ratio",
        gt=0,
        le=1,
    )
    init_relax_min_num_inliers: int = _f(
        15, "initial pair: relaxing lowers the least inliers no further than this", "count", ge=5
    )
    abs_pose_max_error_px: float = _f(
        12.0, "registration: RANSAC reprojection threshold", "px", gt=0
    )
    abs_pose_min_num_inliers: int = _f(30, "registration: least 2D-3D inliers", "count", ge=4)
    abs_pose_min_inlier_ratio: float = _f(
        0.25, "registration: least inlier fraction", "fraction", gt=0, le=1
    )
    abs_pose_ransac_min_inlier_ratio: float = _f(
        0.1,
        "registration: RANSAC's assumed least inlier fraction (bounds its trials)",
        "fraction",
        gt=0,
        le=1,
    )
    max_reg_trials: int = _f(
        2, "registration attempts per image between model growths", "count", ge=1
    )
    tri_min_angle_deg: float = _f(
        1.5, "triangulation: least angle between two rays", "deg", ge=0, lt=90
    )
    known_min_points: int = _f(
        20,
        "--known-poses: an image with fewer points has its tracks triangulated again down to "
        "the angle of known_min_parallax_px",
        "count",
        ge=0,
    )
    known_min_parallax_px: float = _f(
        2.0,
        "--known-poses: least parallax of those points (an angle of this over the focal length)",
        "px",
        gt=0,
    )
    tri_num_passes: int = _f(
        2, "triangulation: passes, each dropping rays above max_reproj_error_px", "count", ge=1
    )
    max_reproj_error_px: float = _f(
        4.0, "observations above this reprojection error drop", "px", gt=0
    )
    local_ba_num_images: int = _f(
        6, "local bundle adjustment: neighbours of a new image", "count", ge=1
    )
    global_ba_ratio: float = _f(
        1.1, "global bundle adjustment when the model grew by this ratio", "ratio", gt=1
    )
    global_ba_first_images: int = _f(
        5,
        "global bundle adjustment after every registration up to this many images",
        "count",
        ge=0,
    )
    ba_max_iterations: int = _f(
        50, "final bundle adjustment: most solver iterations", "count", ge=1
    )
    ba_interim_max_iterations: int = _f(
        25, "local and intermediate bundle adjustments: most solver iterations", "count", ge=1
    )
    intrinsics_min_images: int = _f(
        3, "refine intrinsics only in models of at least this many images", "count", ge=2
    )
    ba_function_tolerance: float = _f(
        1e-6, "bundle adjustment: stop at this relative cost change", "ratio", gt=0, lt=1
    )
    ba_interim_function_tolerance: float = _f(
        1e-4,
        "local and intermediate adjustments, and those of points alone (cameras fixed): "
        "stop at this relative cost change",
        "ratio",
        gt=0,
        lt=1,
    )
    ba_interim_min_track_length: int = _f(
        3,
        "local and intermediate adjustments: points seen this many times or more",
        "count",
        ge=2,
    )
    ba_interim_track_min_images: int = _f(
        4,
        "interim adjustments: that track length from this many images on (all before)",
        "count",
        ge=2,
    )
    ba_single_thread_max_residuals: int = _f(
        50_000,
        "bundle adjustment: problems below this many residuals use one thread",
        "count",
        ge=0,
        hashed=False,
    )
    reg_relaxed_min_num_inliers: int = _f(
        15,
        "registration retry of the images left out: least 2D-3D inliers (0: no retry); the "
        "pose must then agree with the image's verified pairs",
        "count",
        ge=0,
    )
    reg_relaxed_min_inlier_ratio: float = _f(
        0.5, "registration retry: least inlier fraction", "fraction", gt=0, le=1
    )
    reg_relaxed_max_rotation_deg: float = _f(
        2.0,
        "registration retry: largest difference between the pose's rotation to a registered "
        "neighbour and the pair's two-view rotation (its three best pairs)",
        "deg",
        gt=0,
    )
    ba_loss_scale_px: float = _f(1.0, "bundle adjustment: soft-L1 robust loss scale", "px", gt=0)
    refine_focal_length: bool = _f(True, "refine focal lengths (unless intrinsics were given)")
    refine_principal_point: bool = _f(False, "refine principal points")
    refine_principal_point_last: bool = _f(
        False, "refine principal points in each model's last adjustment only"
    )
    principal_point_max_std_rel: float = _f(
        0.01,
        "each model's last adjustment also refines a self-calibrated camera's principal point "
        "where the model determines it this well: the standard deviation along its worst "
        "direction (from the adjustment's covariance, scaled by the reprojection error), as a "
        "fraction of the image's larger side (0: never)",
        "fraction",
        ge=0,
        lt=1,
    )
    refine_extra_params: bool = _f(True, "refine distortion (unless intrinsics were given)")
    refine_given_intrinsics: bool = _f(False, "refine intrinsics given to `mvs features` too")
    min_model_size: int = _f(3, "smaller models are dropped", "images", ge=2)
    multiple_models: bool = _f(True, "reconstruct disconnected image groups as more models")
    merge_models: bool = _f(
        True,
        "a later model may register an earlier one's images and is merged into it when they "
        "agree (a similarity from shared images and points, then a joint adjustment)",
    )
    merge_min_common: int = _f(
        10, "merge: least inlier shared points and image centres (one an image)", "count", ge=3
    )
    merge_max_rel_error: float = _f(
        0.05,
        "merge: a shared point's largest error after the similarity, as a fraction of its "
        "distance to the nearest camera",
        "fraction",
        gt=0,
        lt=1,
    )
    merge_max_rotation_deg: float = _f(
        2.0, "merge: largest disagreement of a shared image's orientation", "deg", gt=0
    )
    merge_max_shared_images: int = _f(
        3, "merge: a later model stops growing once it shares this many images", "count", ge=1
    )
    upright: bool = _f(
        True,
        "rotate each model so that z is up: gravity from the mean of the cameras' up vectors, "
        "or, where they agree on none, the normal of the points' dominant plane (a known-pose "
        "run keeps the given frame)",
    )
    num_threads: int | None = _f(
        1,
        "solver threads: 1 gives the same model on every run; more is faster on large models "
        f"but the last digits differ from run to run; {_THREADS}",
        "count",
        ge=1,
        hashed=False,
    )


@dataclass(frozen=True, kw_only=True)
class UndistortConfig(_Section):
    """Undistortion of the registered images into pinhole images for the dense stages."""

    SECTION: ClassVar[str] = "undistort"

    max_image_size_px: int = _f(
        1000, "largest side of the undistorted images (and depth maps)", "px", ge=32
    )
    min_scale: float = _f(
        0.2, "least scale of the undistorted image against the original", "ratio", gt=0
    )
    max_scale: float = _f(
        2.0, "largest scale of the undistorted image against the original", "ratio", gt=0
    )
    blank_pixels: float = _f(
        0.0, "blank (invalid) pixels allowed at the borders", "fraction", ge=0, le=1
    )
    jpeg_quality: int = _f(95, "quality of undistorted JPEG images", "1-100", ge=1, le=100)

    def relations(self) -> list[tuple[bool, str, str]]:
        return [(self.min_scale <= self.max_scale, "min_scale", "<= max_scale")]


@dataclass(frozen=True, kw_only=True)
class DepthConfig(_Section):
    """Per-view depth maps: multi-view PatchMatch stereo with slanted planes, then filtering."""

    SECTION: ClassVar[str] = "depth"

    num_sources: int = _f(8, "source views per reference view", "count", ge=1, le=16)
    min_source_points: int = _f(
        10, "source views share at least this many sparse points", "count", ge=1
    )
    min_tri_angle_deg: float = _f(
        2.0, "source views: least triangulation angle of a point", "deg", ge=0, lt=180
    )
    max_tri_angle_deg: float = _f(
        60.0, "source views: largest triangulation angle", "deg", gt=0, le=180
    )
    best_tri_angle_deg: float = _f(
        10.0, "source views: angles from here up count fully", "deg", gt=0, le=180
    )
    max_scale_ratio: float = _f(
        2.0, "source views: largest ratio of point depths in the two", "ratio", ge=1
    )
    min_parallax_px: float = _f(
        1.0,
        "a view with no source at min_tri_angle_deg or more takes sources whose points move "
        "at least this much between the two (narrow baselines)",
        "px",
        gt=0,
        le=1000,
    )
    num_check_views: int = _f(
        16,
        "filter: views whose raw maps each pixel is checked against (the sources first, then "
        "the next best by the same score)",
        "count",
        ge=1,
        le=64,
    )
    depth_margin: float = _f(
        0.25,
        "random start: the sparse depths' 1-99 percentiles widened by this (the search spans "
        "the frusta's overlap)",
        "fraction",
        ge=0,
    )
    seed_from_points: bool = _f(True, "start the pixels of sparse points from their depth")
    window_radius_px: int = _f(5, "matching window half size", "px", ge=1, le=32)
    window_step_px: int = _f(2, "matching window: every this many pixels", "px", ge=1)
    sigma_spatial_px: float = _f(5.0, "bilateral weights: spatial sigma", "px", gt=0)
    sigma_color: float = _f(0.2, "bilateral weights: intensity sigma", "intensity in [0, 1]", gt=0)
    top_k: int = _f(2, "cost: mean over the best this many source views", "count", ge=1)
    num_levels: int | None = _f(
        None,
        "coarse-to-fine pyramid levels (each halves the size); None = as many as halve the "
        "largest side to coarse_max_size_px or less",
        "count",
        ge=1,
        le=5,
    )
    coarse_max_size_px: int = _f(
        500, "automatic pyramid: largest side of the coarsest level at most", "px", ge=32
    )
    coarse_iterations: int = _f(3, "PatchMatch iterations at the coarsest level", "count", ge=1)
    fine_iterations: int = _f(1, "PatchMatch iterations at each finer level", "count", ge=0)
    coarse_refinements: int = _f(
        3, "random refinements per pixel and iteration, coarsest level", "count", ge=0, le=4
    )
    fine_refinements: int = _f(
        2, "random refinements per pixel and iteration, finer levels", "count", ge=0, le=4
    )
    view_selection: bool = _f(True, "finer levels score on each pixel's best top_k sources only")
    depth_perturbation: float = _f(
        0.05, "refinement: depth perturbation, halved each iteration", "fraction", gt=0, lt=1
    )
    normal_perturbation: float = _f(
        0.3, "refinement: normal perturbation, halved each iteration", "rad", gt=0, le=3.2
    )
    max_cost: float = _f(0.8, "filter: largest matching cost (1 - NCC) kept", "cost", gt=0, le=2)
    min_consistent_views: int = _f(
        2, "filter: least source views agreeing geometrically", "count", ge=0
    )
    geom_max_error_px: float = _f(
        1.0, "filter: largest forward-backward reprojection error", "px", gt=0
    )
    geom_max_rel_depth: float = _f(
        0.01, "filter: largest relative depth disagreement", "fraction", gt=0
    )
    min_region_px: int = _f(50, "filter: smaller connected depth regions are removed", "px", ge=0)
    region_max_rel_step: float = _f(
        0.02, "filter: neighbours in one region differ less than this", "fraction", gt=0
    )
    fill_holes: bool = _f(
        False, "fill rejected pixels along rows with the farther neighbour (stereo pairs)"
    )
    fill_from_views: bool = _f(
        True,
        "filter: a rejected pixel takes the nearest surface that min_consistent_views other "
        "views' maps agree on there, when its own image matches it (cost <= max_cost)",
    )
    fill_gap_px: int = _f(
        15,
        "filter: gaps of at most this many pixels along a row or column are closed by "
        "interpolation where their two ends lie on one surface (0 = off; chosen on yard)",
        "px",
        ge=0,
        le=64,
    )
    fill_gap_max_rel_step: float = _f(
        0.025,
        "filter: a gap's two ends lie on one surface when their depths differ by at most this",
        "fraction",
        gt=0,
        le=1,
    )
    fill_gap_step_clearance_px: float = _f(
        8.0,
        "filter: pixels closed by the gap filling that lie within this distance of a depth step "
        "(measured neighbours whose log depths differ by more than fill_gap_max_rel_step) stay "
        "empty: the depths next to an occluding edge are the least reliable (0 = off; chosen "
        "on yard: within 1 % 0.962 -> 0.958, accuracy 0.9919 -> 0.9929, 0.9934 with no "
        "filling)",
        "px",
        ge=0,
        le=64,
    )
    init_wide_fraction: float = _f(
        0.25,
        "random start: pixels drawing their depth from the whole search range (the frusta's "
        "overlap) instead of the sparse points' range",
        "fraction",
        ge=0,
        le=1,
    )
    widen_piled_bounds: bool = _f(
        False,
        "where the depths pile up against a bound of the search after the coarsest level, "
        "widen it (the far one 4x, the near one 0.5x) and run that level again; off: the "
        "bounds are the frusta's overlap, past which no source sees a point with measurable "
        "parallax, and on a narrow baseline widening them sent the far half of every view "
        "out of reach (within 2 % 0.54 -> 0.96 on the narrow sample without it)",
    )
    seed: int = _f(0, "random seed of PatchMatch (deterministic runs)", ge=0)
    num_workers: int | None = _f(
        None, f"views computed at once (processes), {_THREADS}", "count", ge=1, hashed=False
    )

    def relations(self) -> list[tuple[bool, str, str]]:
        return [
            (self.window_step_px <= self.window_radius_px, "window_step_px", "<= window_radius_px"),
            (
                self.min_tri_angle_deg < self.max_tri_angle_deg,
                "min_tri_angle_deg",
                "< max_tri_angle_deg",
            ),
        ]


def _bbox_ok(bbox: tuple[float, ...]) -> bool:
    return (
        len(bbox) == 6
        and all(math.isfinite(v) for v in bbox)
        and all(bbox[i] < bbox[i + 3] for i in range(3))
    )


@dataclass(frozen=True, kw_only=True)
class FuseConfig(_Section):
    """Fusion of the depth maps into a truncated signed distance volume (TSDF)."""

    SECTION: ClassVar[str] = "fuse"

    voxel_size: float | None = _f(
        None, "voxel edge; None = automatic (voxel_factor_px)", "model units", gt=0
    )
    voxel_factor_px: float = _f(
        1.5, "automatic voxel: this many pixel footprints at the median depth", "px", gt=0
    )
    trunc_voxels: float = _f(
        4.0, "truncation distance of the signed distance", "voxels", ge=1, le=64
    )
    block_resolution: int = _f(
        8, "voxels along each edge of a hashed block (4, 8, 16 or 32)", "count", ge=4, le=32
    )
    bbox: tuple[float, ...] | None = _f(
        None,
        "region 'xmin,ymin,zmin,xmax,ymax,zmax'; None = from the sparse points",
        "model units",
    )
    bbox_percentile: float = _f(
        1.0, "automatic region: the sparse points' p..100-p percentiles", "%", ge=0, lt=50
    )
    bbox_margin: float = _f(
        0.5, "automatic region: widened by this fraction of its extent", "fraction", ge=0
    )
    min_confidence: float = _f(
        0.0, "depths of lower confidence are not integrated", "confidence in [0, 1]", ge=0, lt=1
    )
    max_memory_mb: float = _f(
        4096.0,
        "a volume whose estimated peak memory exceeds this (or 80 % of the memory available) "
        "is fused and meshed in chunks that each fit it",
        "MB",
        gt=0,
        le=1e9,
    )
    max_volume_mb: float = _f(
        65536.0,
        "refuse volumes larger than this in all (the chunks are kept on disk), with a voxel "
        "size that fits",
        "MB",
        gt=0,
        le=1e9,
    )
    chunk_voxels: int = _f(
        4_000_000, "voxels updated at once per view (bounds temporaries)", "count", ge=4096
    )
    point_min_weight: float = _f(
        1.0, "fused.ply: voxels of less total confidence weight left out", "weight", ge=0
    )
    engine: FuseEngine = _f(
        FuseEngine.TSDF,
        "tsdf (ours) or colmap (also pycolmap's fusion, compared)",
        hashed=False,  # our volume is the same either way; colmap adds a stage of its own
    )

    def relations(self) -> list[tuple[bool, str, str]]:
        return [
            (self.block_resolution in (4, 8, 16, 32), "block_resolution", "one of 4, 8, 16, 32"),
            (
                self.bbox is None or _bbox_ok(self.bbox),
                "bbox",
                "6 numbers xmin,ymin,zmin,xmax,ymax,zmax, min<max",
            ),
        ]


@dataclass(frozen=True, kw_only=True)
class MeshConfig(_Section):
    """Marching cubes on the fused volume, cleanup and export."""

    SECTION: ClassVar[str] = "mesh"

    min_weight: float = _f(
        0.25, "marching cubes: voxels of less total confidence weight skipped", "weight", ge=0
    )
    min_component_fraction: float = _f(
        0.005,
        "cleanup: drop components with fewer faces than this fraction of the largest's",
        "fraction",
        ge=0,
        le=1,
    )
    smooth_iterations: int = _f(0, "Taubin smoothing iterations (0: none)", "count", ge=0, le=1000)
    target_faces: int | None = _f(
        None, "quadric decimation to this many faces; None = no decimation", "count", ge=4
    )
    formats: tuple[MeshFormat, ...] = _f((MeshFormat.PLY,), "files written: ply (always), obj, glb")


@dataclass(frozen=True, kw_only=True)
class TextureConfig(_Section):
    """The textured model: the mesh decimated, unwrapped into a UV atlas (xatlas), one photo
    chosen per face, colours levelled across seams, baked from the original photos."""

    SECTION: ClassVar[str] = "texture"

    target_faces: int | None = _f(
        100_000,
        "faces of the textured mesh (quadric decimation of WS/mesh/mesh.ply, which is kept); "
        "None = every face",
        "count",
        ge=4,
    )
    atlas_size_px: int = _f(
        4096,
        "largest edge of an atlas page (a PNG); the texels are one per pixel of the photos "
        "that see the faces largest, on as many pages as that needs",
        "px",
        ge=64, le=16384,
    )  # fmt: skip
    atlas_max_pages: int = _f(
        4,
        "most atlas pages; a surface that needs more at the photos' resolution is given fewer "
        "texels (4 pages of 4096 px hold as many as OpenMVS's one 8192 px texture)",
        "count",
        ge=1, le=64,
    )  # fmt: skip
    padding_px: int = _f(
        4, "texels between charts, filled with the nearest chart's colour", "px", ge=0, le=64
    )
    photo_max_size_px: int | None = _f(
        None, "photos read at most this size for baking; None = full resolution", "px", ge=64
    )
    check_max_size_px: int = _f(
        800,
        "photos' size for the consistency and seam colours (blurred, downscaled copies)",
        "px",
        ge=64,
    )
    max_view_angle_deg: float = _f(
        75.0, "a view that sees a face more obliquely than this is not used for it", "deg",
        gt=0, lt=90,
    )  # fmt: skip
    outlier_rgb: float = _f(
        60.0,
        "photo consistency: a view whose colour of a face is farther than this from the mode "
        "of its views' colours is not used for it (when 3 or more views see it; 0: no check; "
        "60 is a shift of 35 grey levels in each channel, more than exposure differs by)",
        "8-bit RGB distance",
        ge=0,
    )
    smoothness: float = _f(
        0.5,
        "view choice: cost of a face's neighbour taking another view, against the data term "
        "in [0, 1] (larger: fewer, larger patches)",
        "weight",
        ge=0,
    )
    level_seams: bool = _f(True, "global colour levelling across seams (Waechter et al. 2014)")


@dataclass(frozen=True, kw_only=True)
class PipelineConfig:
    """Every stage's configuration, one section per stage."""

    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    sfm: SfmConfig = field(default_factory=SfmConfig)
    undistort: UndistortConfig = field(default_factory=UndistortConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    fuse: FuseConfig = field(default_factory=FuseConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)
    texture: TextureConfig = field(default_factory=TextureConfig)


SECTIONS: dict[str, type] = typing.get_type_hints(PipelineConfig)


# ---- the declaration, read back --------------------------------------------------------------
@dataclass(frozen=True)
class Setting:
    """One declared setting of a section, as the options, the checks and the docs see it."""

    section: str
    key: str
    hint: Any  # the field's type
    default: Any
    doc: str
    unit: str
    bounds: Bounds | None
    choices: tuple[str, ...] | None
    hashed: bool

    @property
    def optional(self) -> bool:
        return _is_optional(self.hint)

    @property
    def base(self) -> Any:
        """The type without ``| None``."""
        return _strip_optional(self.hint)

    @property
    def rule(self) -> str:
        """The allowed values, in words."""
        base = self.base
        if isinstance(base, type) and issubclass(base, enum.Enum):
            return "one of " + ", ".join(m.value for m in base)
        if typing.get_origin(base) is tuple:
            (item,) = {a for a in typing.get_args(base) if a is not Ellipsis}
            if isinstance(item, type) and issubclass(item, enum.Enum):
                return "a list of " + ", ".join(m.value for m in item)
            return "a list of numbers"
        if base is bool:
            return "true or false"
        if self.choices:
            return "one of " + ", ".join(self.choices)
        if self.bounds is not None:
            return self.bounds.describe()
        return "any value"


def _is_optional(hint: Any) -> bool:
    return typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in (
        typing.get_args(hint)
    )


def _strip_optional(hint: Any) -> Any:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return args[0]
    return hint


def settings_of(section_cls: type) -> list[Setting]:
    """The declared settings of a section class, in declaration order."""
    hints = typing.get_type_hints(section_cls)
    out = []
    for f in dataclasses.fields(section_cls):
        m = f.metadata
        out.append(
            Setting(
                section_cls.SECTION,
                f.name,
                hints[f.name],
                f.default,
                m.get("doc", ""),
                m.get("unit", ""),
                m.get("bounds"),
                m.get("choices"),
                m.get("hashed", True),
            )
        )
    return out


def _check_value(s: Setting, value: Any) -> str | None:
    """The rule ``value`` breaks, or None."""
    if value is None:
        return None if s.optional else "set"
    base = s.base
    if base is float or base is int:
        if isinstance(value, float) and not math.isfinite(value):
            return f"finite and {s.bounds.describe()}" if s.bounds else "finite"
        if s.bounds is not None and not s.bounds.contains(value):
            return s.bounds.describe()
    if typing.get_origin(base) is tuple and any(
        isinstance(v, float) and not math.isfinite(v) for v in value
    ):
        return "a list of finite numbers"
    if s.choices is not None and value not in s.choices:
        return "one of " + ", ".join(s.choices)
    return None


def validate_section(section: Any) -> None:
    """Raise :class:`FieldError` for the first setting (or relation) ``section`` breaks."""
    name = type(section).SECTION
    for s in settings_of(type(section)):
        value = getattr(section, s.key)
        broken = _check_value(s, value)
        if broken is not None:
            raise FieldError(name, s.key, value, broken)
    for ok, key, rule in section.relations():
        if not ok:
            raise FieldError(name, key, getattr(section, key), rule)


# ---- loading ---------------------------------------------------------------------------------
def _coerce(value: Any, hint: Any, where: str) -> Any:
    """Check and convert ``value`` to the type ``hint``; raise ConfigError naming ``where``."""
    if _is_optional(hint):
        if value is None:
            return None
        return _coerce(value, _strip_optional(hint), where)
    if value is None:
        raise ConfigError(f"{where}: a value is required (null is not allowed here)")
    origin = typing.get_origin(hint)
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.replace(" ", "").split(",") if v]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (item,) = {a for a in typing.get_args(hint) if a is not Ellipsis}
        return tuple(_coerce(v, item, where) for v in value)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(value)
        except ValueError:
            choices = ", ".join(m.value for m in hint)
            raise ConfigError(f"{where}: {value!r} is not one of {choices}") from None
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {hint!r} at {where}")


Labels = Mapping[tuple[str, str], str]


def _apply(
    cfg: PipelineConfig, overrides: Any, source: str, labels: Labels | None = None
) -> PipelineConfig:
    """``cfg`` with ``overrides`` (section -> key -> value) applied and checked. Errors name
    ``source`` and the key, or the ``labels`` of a (section, key) (the option that set it)."""
    if not isinstance(overrides, dict):
        got = repr(overrides)
        got = got if len(got) <= 60 else got[:57] + "..."
        raise ConfigError(f"{source}: expected a mapping of stage sections, got {got}")
    labels = labels or {}

    def where(section: str, key: str) -> str:
        return labels.get((section, key)) or f"{source}: {section}.{key}"

    sections = {}
    for section, values in overrides.items():
        if section not in SECTIONS:
            known = ", ".join(SECTIONS)
            raise ConfigError(f"{source}: unknown section {section!r} (known: {known})")
        if values is None:
            continue
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: section {section!r} must be a mapping")
        cls = SECTIONS[section]
        hints = typing.get_type_hints(cls)
        changes = {}
        for key, value in values.items():
            if key not in hints or key == "SECTION":
                raise ConfigError(f"{source}: unknown key {section}.{key}{_suggest(section, key)}")
            changes[key] = _coerce(value, hints[key], where(section, key))
        try:
            sections[section] = dataclasses.replace(getattr(cfg, section), **changes)
        except FieldError as e:
            label = labels.get((e.section, e.key))
            raise ConfigError(e.labelled(label) if label else f"{source}: {e}") from None
    return dataclasses.replace(cfg, **sections)


def _read_yaml_text(text: str, label: str, path: Any) -> dict[str, Any]:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{label}: {path} is not valid YAML: {e}".splitlines()[0]) from None
    return data or {}


def _read_yaml(path: Path, label: str) -> dict[str, Any]:
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise ConfigError(f"{label}: file not found: {path}") from None
    except OSError as e:
        raise ConfigError(f"{label}: cannot read {path}: {e.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{label}: {path} is not a text file") from None
    return _read_yaml_text(text, label, path)


def preset_text(name: str) -> str:
    """The YAML of a preset shipped inside the package (``mvs_cli/presets/<name>.yaml``)."""
    if name not in PRESET_NAMES:
        raise ConfigError(f"--preset: unknown preset {name!r} (known: {', '.join(PRESET_NAMES)})")
    resource = importlib.resources.files("mvs_cli.presets") / f"{name}.yaml"
    try:
        return resource.read_text()
    except OSError as e:  # a broken installation, not a user's mistake
        raise RuntimeError(f"preset {name} is missing from the installed package: {e}") from e


def load_config(
    preset: str | None = "default",
    config_file: Path | None = None,
    overrides: dict[str, dict[str, Any]] | None = None,
    labels: Labels | None = None,
    workspace_config: Path | None = None,
) -> PipelineConfig:
    """Resolve the configuration: defaults < preset < ``config_file`` < ``overrides`` (flags).

    ``overrides`` maps section -> key -> value; None values are ignored (flag not given).
    ``labels`` name the option each (section, key) of ``overrides`` came from, for messages.
    ``workspace_config``: a workspace's ``config.yaml`` (the settings its stages last ran
    with). When it exists and no ``preset`` is given, it takes the preset's place, so that a
    rerun without options keeps the workspace's settings; otherwise no preset means
    ``default``.
    """
    cfg = PipelineConfig()
    if preset is None and workspace_config is not None and Path(workspace_config).is_file():
        path = Path(workspace_config)
        try:
            cfg = _apply(
                cfg,
                _read_yaml(path, "workspace settings"),
                f"{path} (the workspace's settings; a --preset replaces them)",
            )
        except ConfigError as e:
            raise ConfigError(
                f"{e}; fix or delete it, or give --preset to start from a preset"
            ) from None
    else:
        name = preset or "default"
        cfg = _apply(cfg, _read_yaml_text(preset_text(name), "--preset", name), name)
    if config_file is not None:
        cfg = _apply(cfg, _read_yaml(Path(config_file), "--config"), str(config_file))
    if overrides:
        given = {s: {k: v for k, v in kv.items() if v is not None} for s, kv in overrides.items()}
        cfg = _apply(cfg, {s: kv for s, kv in given.items() if kv}, "command line", labels)
    return cfg


def to_plain(obj: Any) -> Any:
    """A config (or section) as plain YAML/JSON-able data."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, tuple):
        return [to_plain(v) for v in obj]
    return obj


def _suggest(section: str, key: str) -> str:
    """`` (did you mean SECTION.KEY?)`` for the nearest known key: in the section, or the
    same key in another section; empty when nothing is near."""
    import difflib

    own = [s.key for s in settings_of(SECTIONS[section])]
    near = difflib.get_close_matches(str(key), own, n=1, cutoff=0.6)
    if near:
        return f" (did you mean {section}.{near[0]}?)"
    elsewhere = [name for name, cls in SECTIONS.items() if key in {s.key for s in settings_of(cls)}]
    return f" (did you mean {elsewhere[0]}.{key}?)" if elsewhere else ""


def config_hash(section: Any) -> str:
    """A stable hash of the settings of a section that change its outputs."""
    plain = to_plain(section)
    if isinstance(section, _Section):
        plain = {s.key: plain[s.key] for s in settings_of(type(section)) if s.hashed}
    blob = json.dumps(plain, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def pick(target_cls: type, section: Any, **renamed: str) -> Any:
    """An instance of the dataclass ``target_cls`` whose fields are taken from ``section``'s
    fields of the same name (``renamed``: target field = section field of another name). The
    one adapter from a config section to an algorithm's own settings."""
    names = {f.name for f in dataclasses.fields(target_cls)}
    values = {
        n: getattr(section, renamed.get(n, n)) for n in names if hasattr(section, renamed.get(n, n))
    }
    missing = names - set(values)
    required = {
        f.name
        for f in dataclasses.fields(target_cls)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    }
    if missing & required:
        raise TypeError(f"{target_cls.__name__}: no setting for {sorted(missing & required)}")
    return target_cls(**values)
