"""What each stage records in the manifest (``WS/workspace.json``), typed.

A :class:`StageRecord` holds what every stage records (settings, fingerprints, outputs, wall
time, counts) and ``details``, the stage's own typed record (:class:`FeaturesRecord`, ...),
which later stages read instead of untyped dictionaries. The JSON form keeps the details under
``"details"``; :func:`record_from_json` also reads the flat layout of manifest version 1.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


class Details:
    """The base of every stage's typed details. A record names its details' class (by its
    name, so that moving the class to another module keeps old workspaces readable); a new
    stage's details class derives from this one, in this module."""


@dataclass(frozen=True)
class CameraRecord:
    """A camera `mvs features` wrote (intrinsics in px of the original images)."""

    camera_id: int
    model: str
    width_px: int
    height_px: int
    params: list[float]
    focal_source: str
    params_fixed: bool
    num_images: int


@dataclass(frozen=True)
class FeaturesRecord(Details):
    image_dir: str  # absolute path of the image folder read
    intrinsics_fixed: bool
    cameras: list[CameraRecord]
    skipped_files: list[str]
    keypoints_per_image: dict[str, int]
    image_geometry: dict[str, list[int]]  # name -> [width_px, height_px, EXIF orientation]

    def fixed_camera_ids(self) -> set[int]:
        return {c.camera_id for c in self.cameras if c.params_fixed}


@dataclass(frozen=True)
class MatchRecord(Details):
    strategy: str
    unmatched_images: list[str]
    vocab_words: int | None = None
    vocab_train_descriptors: int | None = None


@dataclass(frozen=True)
class SfmRecord(Details):
    engine: str
    models: list[dict[str, Any]]  # per model (largest first): registered images, points, ...
    known_poses: str | None = None
    known_poses_missing: list[str] = field(default_factory=list)
    check: dict[str, Any] | None = None  # `mvs sfm --check`: the other engines compared


@dataclass(frozen=True)
class UndistortRecord(Details):
    model: str  # the sparse model undistorted, relative to the workspace


@dataclass(frozen=True)
class DepthRecord(Details):
    skipped_views: dict[str, str]
    sources: dict[str, list[str]]
    depth_ranges: dict[str, list[float]]
    max_pixels: int


@dataclass(frozen=True)
class FuseRecord(Details):
    region: dict[str, Any]  # lo, hi (model units), source
    voxel_source: str


@dataclass(frozen=True)
class NoDetails(Details):
    """A stage that records nothing beyond the common fields."""


_DETAILS_BEFORE_V3: dict[str, type] = {
    "features": FeaturesRecord,
    "match": MatchRecord,
    "sfm": SfmRecord,
    "undistort": UndistortRecord,
    "depth": DepthRecord,
    "fuse": FuseRecord,
}
"""Manifests before version 3 do not name their details' type: these stages' types then (a
frozen list, for reading old workspaces; a stage's type is declared by its ``Stage``)."""


def _details_classes() -> dict[str, type]:
    out: dict[str, type] = {}
    todo = [Details]
    while todo:
        cls = todo.pop()
        out[cls.__name__] = cls
        todo.extend(cls.__subclasses__())
    return out


def _details_type(stage: str, name: Any) -> type | None:
    """The details class a record names (None: no such class), or, in an older manifest that
    names none, the one ``stage`` had then."""
    if name is None:
        return _DETAILS_BEFORE_V3.get(stage, NoDetails)
    cls = _details_classes().get(str(name))
    return cls if cls is not None and dataclasses.is_dataclass(cls) else None


COMMON = (
    "status",
    "config",
    "config_hash",
    "input_hash",
    "outputs",
    "wall_time_s",
    "counts",
    "finished_at",
    "output_signature",
    "peak_memory_mb",
    "inputs",
    "details_type",
)


@dataclass(frozen=True)
class StageRecord:
    """What a finished stage reports to the manifest."""

    stage: str
    config: dict[str, Any]
    config_hash: str
    input_hash: str
    outputs: list[str]  # relative to the workspace
    wall_time_s: float
    counts: dict[str, Any] = field(default_factory=dict)
    details: Any = field(default_factory=NoDetails)
    status: str = "done"
    finished_at: str = ""
    output_signature: str = ""  # sizes and times of the outputs (Workspace.output_signature)
    peak_memory_mb: float = 0.0  # resident, MiB (mvs_cli.memory)
    # what input_hash was made of: upstream stage -> its run id, "files" -> the hash of what
    # the stage's prepare returned (image files, volume, ...); `mvs info` names what changed
    inputs: dict[str, str] = field(default_factory=dict)

    @property
    def run_id(self) -> str:
        """Identifies what this run was made from: later stages hash it as their input."""
        return f"{self.input_hash}:{self.config_hash}"


def _details_from(cls: type, data: dict[str, Any]) -> Any:
    names = {f.name for f in dataclasses.fields(cls)}
    values = {k: v for k, v in data.items() if k in names}
    if cls is FeaturesRecord:
        values["cameras"] = [CameraRecord(**c) for c in values.get("cameras", [])]
    return cls(**values)


def record_to_json(rec: StageRecord) -> dict[str, Any]:
    return {
        "status": rec.status,
        "config": rec.config,
        "config_hash": rec.config_hash,
        "input_hash": rec.input_hash,
        "outputs": rec.outputs,
        "wall_time_s": round(rec.wall_time_s, 3),
        "counts": rec.counts,
        "finished_at": rec.finished_at,
        "output_signature": rec.output_signature,
        "peak_memory_mb": rec.peak_memory_mb,
        "inputs": rec.inputs,
        "details_type": type(rec.details).__name__,
        "details": dataclasses.asdict(rec.details),
    }


def record_from_json(stage: str, entry: dict[str, Any]) -> StageRecord | None:
    """The record of ``stage``; None when it cannot be read as one (the stage then counts as
    not done)."""
    cls = _details_type(stage, entry.get("details_type"))
    if cls is None:
        return None
    details = entry.get("details")
    if details is None:  # manifest version 1: the details beside the common fields
        details = {k: v for k, v in entry.items() if k not in COMMON}
    try:
        return StageRecord(
            stage=stage,
            config=dict(entry.get("config", {})),
            config_hash=str(entry["config_hash"]),
            input_hash=str(entry["input_hash"]),
            outputs=[str(p) for p in entry.get("outputs", [])],
            wall_time_s=float(entry.get("wall_time_s", 0.0)),
            counts=dict(entry.get("counts", {})),
            details=_details_from(cls, details),
            status=str(entry.get("status", "done")),
            finished_at=str(entry.get("finished_at", "")),
            output_signature=str(entry.get("output_signature", "")),
            peak_memory_mb=float(entry.get("peak_memory_mb", 0.0)),
            inputs={str(k): str(v) for k, v in dict(entry.get("inputs", {})).items()},
        )
    except (KeyError, TypeError, ValueError):
        return None
