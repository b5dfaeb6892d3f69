"""Typed, frozen configuration of every stage, and its loading from presets, YAML and flags.

Precedence, lowest first: the dataclass defaults below, a preset from ``configs/`` (``fast``,
``default``, ``high``), a ``--config FILE``, then command-line options. YAML files hold only
overrides, grouped by stage section::

    features:
      max_image_size_px: 1600
    match:
      strategy: sequential

An unknown section or key, or a value of the wrong type, is a :class:`ConfigError` naming the key
and the file it came from.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mvs_cli.errors import ConfigError

PRESETS_DIR = Path(__file__).resolve().parent.parent / "configs"
PRESET_NAMES = ("fast", "default", "high")


def _f(default: Any, doc: str) -> Any:
    """A dataclass field with a one-line doc (shown by ``mvs config``), unit included."""
    if isinstance(default, (list, dict)):
        raise TypeError("mutable defaults are not allowed")
    return field(default=default, metadata={"doc": doc})


class Extractor(enum.StrEnum):
    PYCOLMAP = "pycolmap"
    OPENCV = "opencv"


class CameraMode(enum.StrEnum):
    AUTO = "auto"  # one camera per (image size, EXIF make/model/focal length)
    SINGLE = "single"  # one camera for every image (all must have one size)
    PER_IMAGE = "per_image"  # one camera per image


class MatchStrategy(enum.StrEnum):
    EXHAUSTIVE = "exhaustive"
    SEQUENTIAL = "sequential"
    RETRIEVAL = "retrieval"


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


@dataclass(frozen=True, kw_only=True)
class FeaturesConfig:
    """Tie points: SIFT keypoints and descriptors, plus the camera intrinsics prior."""

    extractor: Extractor = _f(Extractor.PYCOLMAP, "SIFT implementation: pycolmap or opencv")
    max_image_size_px: int = _f(2000, "largest image side used for extraction, px (downscaled)")
    max_num_features: int = _f(8192, "most keypoints kept per image, count")
    root_sift: bool = _f(True, "RootSIFT descriptors (L1 normalise, square root) instead of L2")
    peak_threshold: float = _f(0.02 / 3, "SIFT DoG peak threshold, intensity in [0, 1] / octave")
    camera_model: str = _f("SIMPLE_RADIAL", "COLMAP camera model of the cameras created")
    camera_params: tuple[float, ...] | None = _f(
        None, "known intrinsics in the model's order, px of the original images (kept fixed)"
    )
    camera_mode: CameraMode = _f(CameraMode.AUTO, "auto (share by size+EXIF), single, per_image")
    default_focal_factor: float = _f(1.2, "focal length without EXIF, in units of the largest side")
    sensor_width_mm: float | None = _f(
        None, "sensor width for EXIF FocalLength without a 35 mm equivalent, mm"
    )
    max_image_pixels: int = _f(400_000_000, "larger images are skipped as unreadable, pixels")
    num_threads: int = _f(-1, "extraction worker processes, -1 = all cores")


@dataclass(frozen=True, kw_only=True)
class MatchConfig:
    """Descriptor matching and geometric verification (two-view geometries)."""

    strategy: MatchStrategy = _f(MatchStrategy.EXHAUSTIVE, "exhaustive, sequential or retrieval")
    max_ratio: float = _f(0.8, "Lowe's ratio test threshold, best / second-best distance")
    max_distance: float = _f(0.7, "largest descriptor distance of a match, angle in rad")
    cross_check: bool = _f(True, "keep only mutual nearest neighbours")
    max_num_matches: int = _f(32768, "most matches per image pair, count")
    guided_matching: bool = _f(False, "rematch guided by the verified epipolar geometry")
    sequential_overlap: int = _f(10, "sequential: match each image with this many next ones")
    sequential_quadratic_overlap: bool = _f(True, "sequential: also match images 2^k further on")
    sequential_loop_detection: bool = _f(False, "sequential: add retrieval-based loop closures")
    retrieval_num_images: int = _f(30, "retrieval: nearest images matched per image, count")
    retrieval_num_words: int = _f(4096, "retrieval: visual words of the vocabulary built, count")
    retrieval_max_train_descriptors: int = _f(
        300_000, "retrieval: descriptors sampled to build the vocabulary, count"
    )
    min_num_inliers: int = _f(15, "verified pairs need at least this many inliers, count")
    max_error_px: float = _f(4.0, "RANSAC inlier threshold of the two-view geometry, px")
    ransac_confidence: float = _f(0.999, "RANSAC confidence, probability")
    max_ransac_trials: int = _f(10000, "most RANSAC iterations per pair, count")
    seed: int = _f(0, "random seed of RANSAC and vocabulary building (deterministic runs)")
    num_threads: int = _f(-1, "matching threads, -1 = all cores")


class SfmEngine(enum.StrEnum):
    NATIVE = "native"
    PYCOLMAP = "pycolmap"


@dataclass(frozen=True, kw_only=True)
class SfmConfig:
    """Orientation: incremental structure from motion (camera poses, intrinsics, points)."""

    engine: SfmEngine = _f(SfmEngine.NATIVE, "native (ours) or pycolmap (the reference)")
    seed: int = _f(0, "random seed of every RANSAC (deterministic runs)")
    min_num_matches: int = _f(15, "pairs with fewer verified inliers are ignored, count")
    init_min_num_inliers: int = _f(100, "initial pair: least verified inliers, count")
    init_min_tri_angle_deg: float = _f(16.0, "initial pair: median triangulation angle, deg")
    init_max_pairs: int = _f(50, "initial pair: candidates tried before relaxing, count")
    init_min_num_points: int = _f(
        50, "initial pair: least points before and after adjustment (<= least inliers), count"
    )
    init_relax_steps: int = _f(
        4, "initial pair: threshold levels tried, the first as set, then relaxed, count"
    )
    init_relax_factor: float = _f(
        0.5, "initial pair: each relaxation scales least inliers and angle by this, ratio"
    )
    init_relax_min_num_inliers: int = _f(
        15, "initial pair: relaxing lowers the least inliers no further than this, count"
    )
    abs_pose_max_error_px: float = _f(12.0, "registration: RANSAC reprojection threshold, px")
    abs_pose_min_num_inliers: int = _f(30, "registration: least 2D-3D inliers, count")
    abs_pose_min_inlier_ratio: float = _f(0.25, "registration: least inlier fraction")
    abs_pose_ransac_min_inlier_ratio: float = _f(
        0.1, "registration: RANSAC's assumed least inlier fraction (bounds its trials)"
    )
    max_reg_trials: int = _f(2, "registration attempts per image between model growths, count")
    tri_min_angle_deg: float = _f(1.5, "triangulation: least angle between two rays, deg")
    tri_num_passes: int = _f(
        2, "triangulation: passes, each dropping rays above max_reproj_error_px, count"
    )
    max_reproj_error_px: float = _f(4.0, "observations above this reprojection error drop, px")
    local_ba_num_images: int = _f(6, "local bundle adjustment: neighbours of a new image, count")
    global_ba_ratio: float = _f(1.1, "global bundle adjustment when the model grew by this ratio")
    global_ba_first_images: int = _f(
        5, "global bundle adjustment after every registration up to this many images, count"
    )
    ba_max_iterations: int = _f(50, "final bundle adjustment: most solver iterations, count")
    ba_interim_max_iterations: int = _f(
        25, "local and intermediate bundle adjustments: most solver iterations, count"
    )
    intrinsics_min_images: int = _f(
        3, "refine intrinsics only in models of at least this many images, count"
    )
    ba_function_tolerance: float = _f(1e-6, "bundle adjustment: stop at this relative cost change")
    ba_interim_function_tolerance: float = _f(
        1e-4, "local and intermediate adjustments: stop at this relative cost change"
    )
    ba_interim_min_track_length: int = _f(
        3, "local and intermediate adjustments: points seen this many times or more, count"
    )
    ba_interim_track_min_images: int = _f(
        4, "interim adjustments: that track length from this many images on (all before), count"
    )
    ba_single_thread_max_residuals: int = _f(
        50_000, "bundle adjustment: problems below this many residuals use one thread, count"
    )
    ba_loss_scale_px: float = _f(1.0, "bundle adjustment: soft-L1 robust loss scale, px")
    refine_focal_length: bool = _f(True, "refine focal lengths (unless intrinsics were given)")
    refine_principal_point: bool = _f(False, "refine principal points")
    refine_extra_params: bool = _f(True, "refine distortion (unless intrinsics were given)")
    refine_given_intrinsics: bool = _f(False, "refine intrinsics given to `mvs features` too")
    min_model_size: int = _f(3, "smaller models are dropped, images")
    multiple_models: bool = _f(True, "reconstruct disconnected image groups as more models")
    num_threads: int = _f(-1, "solver threads, -1 = all cores")


@dataclass(frozen=True, kw_only=True)
class UndistortConfig:
    """Undistortion of the registered images into pinhole images for the dense stages."""

    max_image_size_px: int = _f(1000, "largest side of the undistorted images (and depth maps), px")
    min_scale: float = _f(0.2, "least scale of the undistorted image against the original")
    max_scale: float = _f(2.0, "largest scale of the undistorted image against the original")
    blank_pixels: float = _f(0.0, "fraction of blank (invalid) pixels allowed at the borders")
    jpeg_quality: int = _f(95, "quality of undistorted JPEG images, 1-100")


@dataclass(frozen=True, kw_only=True)
class DepthConfig:
    """Per-view depth maps: multi-view PatchMatch stereo with slanted planes, then filtering."""

    num_sources: int = _f(5, "source views per reference view, count")
    min_source_points: int = _f(10, "source views share at least this many sparse points, count")
    min_tri_angle_deg: float = _f(2.0, "source views: least triangulation angle of a point, deg")
    max_tri_angle_deg: float = _f(60.0, "source views: largest triangulation angle, deg")
    best_tri_angle_deg: float = _f(10.0, "source views: angles from here up count fully, deg")
    max_scale_ratio: float = _f(2.0, "source views: largest ratio of point depths in the two")
    depth_margin: float = _f(0.25, "depth range: sparse depths' 1-99 percentiles widened by this")
    seed_from_points: bool = _f(True, "start the pixels of sparse points from their depth")
    window_radius_px: int = _f(5, "matching window half size, px")
    window_step_px: int = _f(2, "matching window: every this many pixels, px")
    sigma_spatial_px: float = _f(5.0, "bilateral weights: spatial sigma, px")
    sigma_color: float = _f(0.2, "bilateral weights: intensity sigma, intensity in [0, 1]")
    top_k: int = _f(3, "cost: mean over the best this many source views, count")
    num_levels: int = _f(2, "coarse-to-fine pyramid levels (each halves the size), count")
    coarse_iterations: int = _f(3, "PatchMatch iterations at the coarsest level, count")
    fine_iterations: int = _f(1, "PatchMatch iterations at each finer level, count")
    coarse_refinements: int = _f(3, "random refinements per pixel and iteration, coarsest, count")
    fine_refinements: int = _f(2, "random refinements per pixel and iteration, finer, count")
    view_selection: bool = _f(True, "finer levels score on each pixel's best top_k sources only")
    depth_perturbation: float = _f(0.05, "refinement: relative depth perturbation, halved each it.")
    normal_perturbation: float = _f(0.3, "refinement: normal perturbation, halved each iteration")
    max_cost: float = _f(0.8, "filter: largest matching cost (1 - NCC) kept")
    min_consistent_views: int = _f(2, "filter: least source views agreeing geometrically, count")
    geom_max_error_px: float = _f(1.0, "filter: largest forward-backward reprojection error, px")
    geom_max_rel_depth: float = _f(0.01, "filter: largest relative depth disagreement")
    min_region_px: int = _f(50, "filter: smaller connected depth regions are removed, px")
    region_max_rel_step: float = _f(0.02, "filter: neighbours in one region differ less, relative")
    fill_holes: bool = _f(
        False, "fill rejected pixels along rows with the farther neighbour (stereo pairs)"
    )
    seed: int = _f(0, "random seed of PatchMatch (deterministic runs)")
    num_workers: int = _f(-1, "views computed at once (processes), -1 = all cores")


class FuseEngine(enum.StrEnum):
    TSDF = "tsdf"  # ours: open3d's tensor voxel block grid, confidence-weighted
    COLMAP = "colmap"  # pycolmap.stereo_fusion of the same maps, compared with ours


class MeshFormat(enum.StrEnum):
    PLY = "ply"
    OBJ = "obj"
    GLB = "glb"


@dataclass(frozen=True, kw_only=True)
class FuseConfig:
    """Fusion of the depth maps into a truncated signed distance volume (TSDF)."""

    voxel_size: float = _f(0.0, "voxel edge, model units; 0 = automatic (voxel_factor_px)")
    voxel_factor_px: float = _f(1.5, "automatic voxel: this many pixel footprints at median depth")
    trunc_voxels: float = _f(4.0, "truncation distance of the signed distance, voxels")
    block_resolution: int = _f(8, "voxels along each edge of a hashed block, count")
    bbox: tuple[float, ...] = _f(
        (), "region 'xmin,ymin,zmin,xmax,ymax,zmax', model units; empty = from the sparse points"
    )
    bbox_percentile: float = _f(1.0, "automatic region: sparse points' p..100-p percentiles, %")
    bbox_margin: float = _f(0.5, "automatic region: widened by this fraction of its extent")
    min_confidence: float = _f(0.0, "depths of lower confidence are not integrated, 0..1")
    max_memory_mb: float = _f(4096.0, "refuse volumes whose estimated peak memory exceeds this, MB")
    chunk_voxels: int = _f(4_000_000, "voxels updated at once per view (bounds temporaries), count")
    point_min_weight: float = _f(1.0, "fused.ply: voxels of less total confidence weight left out")
    engine: FuseEngine = _f(FuseEngine.TSDF, "tsdf (ours) or colmap (pycolmap's fusion, compared)")


@dataclass(frozen=True, kw_only=True)
class MeshConfig:
    """Marching cubes on the fused volume, cleanup and export."""

    min_weight: float = _f(0.25, "marching cubes: voxels of less total confidence weight skipped")
    min_component_fraction: float = _f(
        0.005, "cleanup: drop components with fewer faces than this fraction of the largest's"
    )
    smooth_iterations: int = _f(0, "Taubin smoothing iterations, 0 = none")
    target_faces: int = _f(0, "quadric decimation to this many faces, 0 = none")
    formats: tuple[MeshFormat, ...] = _f((MeshFormat.PLY,), "files written: ply (always), obj, glb")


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


SECTIONS: dict[str, type] = typing.get_type_hints(PipelineConfig)


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """Check and convert ``value`` to the type ``hint``; raise ConfigError naming ``where``."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        return _coerce(value, args[0], where)
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.replace(" ", "").split(",") if v]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list of numbers, got {value!r}")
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


def _apply(cfg: PipelineConfig, overrides: dict[str, Any], source: str) -> PipelineConfig:
    if not isinstance(overrides, dict):
        raise ConfigError(f"{source}: expected a mapping of stage sections, got {overrides!r}")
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
        current = getattr(cfg, section)
        changes = {}
        for key, value in values.items():
            if key not in hints:
                raise ConfigError(f"{source}: unknown key {section}.{key}")
            changes[key] = _coerce(value, hints[key], f"{source}: {section}.{key}")
        sections[section] = dataclasses.replace(current, **changes)
    cfg = dataclasses.replace(cfg, **sections)
    _validate(cfg, source)
    return cfg


def _bbox_ok(bbox: tuple[float, ...]) -> bool:
    if not bbox:
        return True
    return (
        len(bbox) == 6
        and all(math.isfinite(v) for v in bbox)
        and all(bbox[i] < bbox[i + 3] for i in range(3))
    )


def _validate(cfg: PipelineConfig, source: str) -> None:
    f, m, u, d = cfg.features, cfg.match, cfg.undistort, cfg.depth
    fu, me = cfg.fuse, cfg.mesh
    s = cfg.sfm
    checks = [
        (f.max_image_size_px >= 64, "features.max_image_size_px", f.max_image_size_px, ">= 64"),
        (f.max_num_features >= 16, "features.max_num_features", f.max_num_features, ">= 16"),
        (
            f.camera_model in CAMERA_MODELS,
            "features.camera_model",
            f.camera_model,
            "one of " + ", ".join(CAMERA_MODELS),
        ),
        (
            f.default_focal_factor > 0,
            "features.default_focal_factor",
            f.default_focal_factor,
            "> 0",
        ),
        (
            f.sensor_width_mm is None or f.sensor_width_mm > 0,
            "features.sensor_width_mm",
            f.sensor_width_mm,
            "> 0",
        ),
        (f.peak_threshold > 0, "features.peak_threshold", f.peak_threshold, "> 0"),
        (0 < m.max_ratio <= 1, "match.max_ratio", m.max_ratio, "in (0, 1]"),
        (m.max_distance > 0, "match.max_distance", m.max_distance, "> 0"),
        (m.sequential_overlap >= 1, "match.sequential_overlap", m.sequential_overlap, ">= 1"),
        (m.retrieval_num_images >= 1, "match.retrieval_num_images", m.retrieval_num_images, ">= 1"),
        (m.retrieval_num_words >= 16, "match.retrieval_num_words", m.retrieval_num_words, ">= 16"),
        (m.min_num_inliers >= 5, "match.min_num_inliers", m.min_num_inliers, ">= 5"),
        (m.max_error_px > 0, "match.max_error_px", m.max_error_px, "> 0"),
        (0 < m.ransac_confidence < 1, "match.ransac_confidence", m.ransac_confidence, "in (0, 1)"),
        (s.init_min_num_points >= 1, "sfm.init_min_num_points", s.init_min_num_points, ">= 1"),
        (s.init_relax_steps >= 1, "sfm.init_relax_steps", s.init_relax_steps, ">= 1"),
        (0 < s.init_relax_factor <= 1, "sfm.init_relax_factor", s.init_relax_factor, "in (0, 1]"),
        (
            s.init_relax_min_num_inliers >= 5,
            "sfm.init_relax_min_num_inliers",
            s.init_relax_min_num_inliers,
            ">= 5",
        ),
        (
            0 < s.abs_pose_ransac_min_inlier_ratio <= 1,
            "sfm.abs_pose_ransac_min_inlier_ratio",
            s.abs_pose_ransac_min_inlier_ratio,
            "in (0, 1]",
        ),
        (s.tri_num_passes >= 1, "sfm.tri_num_passes", s.tri_num_passes, ">= 1"),
        (
            s.global_ba_first_images >= 0,
            "sfm.global_ba_first_images",
            s.global_ba_first_images,
            ">= 0",
        ),
        (
            s.ba_interim_min_track_length >= 2,
            "sfm.ba_interim_min_track_length",
            s.ba_interim_min_track_length,
            ">= 2",
        ),
        (
            s.ba_interim_track_min_images >= 2,
            "sfm.ba_interim_track_min_images",
            s.ba_interim_track_min_images,
            ">= 2",
        ),
        (
            s.ba_single_thread_max_residuals >= 0,
            "sfm.ba_single_thread_max_residuals",
            s.ba_single_thread_max_residuals,
            ">= 0",
        ),
        (u.max_image_size_px >= 32, "undistort.max_image_size_px", u.max_image_size_px, ">= 32"),
        (1 <= u.jpeg_quality <= 100, "undistort.jpeg_quality", u.jpeg_quality, "in 1-100"),
        (1 <= d.num_sources <= 16, "depth.num_sources", d.num_sources, "in 1-16"),
        (d.top_k >= 1, "depth.top_k", d.top_k, ">= 1"),
        (d.window_radius_px >= 1, "depth.window_radius_px", d.window_radius_px, ">= 1"),
        (
            1 <= d.window_step_px <= d.window_radius_px,
            "depth.window_step_px",
            d.window_step_px,
            "in 1-window_radius_px",
        ),
        (1 <= d.num_levels <= 5, "depth.num_levels", d.num_levels, "in 1-5"),
        (d.coarse_iterations >= 1, "depth.coarse_iterations", d.coarse_iterations, ">= 1"),
        (d.fine_iterations >= 0, "depth.fine_iterations", d.fine_iterations, ">= 0"),
        (0 <= d.coarse_refinements <= 4, "depth.coarse_refinements", d.coarse_refinements, "0-4"),
        (0 <= d.fine_refinements <= 4, "depth.fine_refinements", d.fine_refinements, "0-4"),
        (0 < d.max_cost <= 2, "depth.max_cost", d.max_cost, "in (0, 2]"),
        (d.min_consistent_views >= 0, "depth.min_consistent_views", d.min_consistent_views, ">= 0"),
        (d.geom_max_error_px > 0, "depth.geom_max_error_px", d.geom_max_error_px, "> 0"),
        (d.geom_max_rel_depth > 0, "depth.geom_max_rel_depth", d.geom_max_rel_depth, "> 0"),
        (d.depth_margin >= 0, "depth.depth_margin", d.depth_margin, ">= 0"),
        (
            0 <= d.min_tri_angle_deg < d.max_tri_angle_deg,
            "depth.min_tri_angle_deg",
            d.min_tri_angle_deg,
            "in [0, max_tri_angle_deg)",
        ),
        (fu.voxel_size >= 0, "fuse.voxel_size", fu.voxel_size, ">= 0 (0 = automatic)"),
        (fu.voxel_factor_px > 0, "fuse.voxel_factor_px", fu.voxel_factor_px, "> 0"),
        (fu.trunc_voxels >= 1, "fuse.trunc_voxels", fu.trunc_voxels, ">= 1"),
        (
            fu.block_resolution in (4, 8, 16, 32),
            "fuse.block_resolution",
            fu.block_resolution,
            "one of 4, 8, 16, 32",
        ),
        (
            _bbox_ok(fu.bbox),
            "fuse.bbox",
            fu.bbox,
            "6 numbers xmin,ymin,zmin,xmax,ymax,zmax, min<max",
        ),
        (0 <= fu.bbox_percentile < 50, "fuse.bbox_percentile", fu.bbox_percentile, "in [0, 50)"),
        (fu.bbox_margin >= 0, "fuse.bbox_margin", fu.bbox_margin, ">= 0"),
        (0 <= fu.min_confidence < 1, "fuse.min_confidence", fu.min_confidence, "in [0, 1)"),
        (fu.max_memory_mb > 0, "fuse.max_memory_mb", fu.max_memory_mb, "> 0"),
        (fu.chunk_voxels >= 4096, "fuse.chunk_voxels", fu.chunk_voxels, ">= 4096"),
        (fu.point_min_weight >= 0, "fuse.point_min_weight", fu.point_min_weight, ">= 0"),
        (me.min_weight >= 0, "mesh.min_weight", me.min_weight, ">= 0"),
        (
            0 <= me.min_component_fraction <= 1,
            "mesh.min_component_fraction",
            me.min_component_fraction,
            "in [0, 1]",
        ),
        (me.smooth_iterations >= 0, "mesh.smooth_iterations", me.smooth_iterations, ">= 0"),
        (
            me.target_faces == 0 or me.target_faces >= 4,
            "mesh.target_faces",
            me.target_faces,
            "0 (none) or >= 4",
        ),
    ]
    for ok, key, value, rule in checks:
        if not ok:
            raise ConfigError(f"{source}: {key} = {value!r} must be {rule}")


def _read_yaml(path: Path, label: str) -> dict[str, Any]:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{label}: file not found: {path}") from None
    except OSError as e:
        raise ConfigError(f"{label}: cannot read {path}: {e.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{label}: {path} is not valid YAML: {e}".splitlines()[0]) from None
    return data or {}


def preset_path(name: str) -> Path:
    if name not in PRESET_NAMES:
        raise ConfigError(f"--preset: unknown preset {name!r} (known: {', '.join(PRESET_NAMES)})")
    return PRESETS_DIR / f"{name}.yaml"


def load_config(
    preset: str | None = "default",
    config_file: Path | None = None,
    overrides: dict[str, dict[str, Any]] | None = None,
) -> PipelineConfig:
    """Resolve the configuration: defaults < preset < ``config_file`` < ``overrides`` (flags).

    ``overrides`` maps section -> key -> value; None values are ignored (flag not given).
    """
    cfg = PipelineConfig()
    if preset is not None:
        path = preset_path(preset)
        cfg = _apply(cfg, _read_yaml(path, "--preset"), str(path))
    if config_file is not None:
        cfg = _apply(cfg, _read_yaml(Path(config_file), "--config"), str(config_file))
    if overrides:
        given = {s: {k: v for k, v in kv.items() if v is not None} for s, kv in overrides.items()}
        cfg = _apply(cfg, {s: kv for s, kv in given.items() if kv}, "command-line option")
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


def config_hash(section: Any) -> str:
    """A stable hash of a config section's values."""
    blob = json.dumps(to_plain(section), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def describe(section_cls: type) -> list[tuple[str, Any, str]]:
    """(key, default, doc) of every field of a section class, for help output."""
    return [
        (f.name, to_plain(f.default), f.metadata.get("doc", ""))
        for f in dataclasses.fields(section_cls)
    ]
