"""The workspace folder: every artifact path, the manifest, and atomic writes.

Layout (see README.md)::

    WS/workspace.json        manifest: per stage config, hashes, outputs, wall time, counts
    WS/config.yaml           the resolved configuration, one section per stage
    WS/logs/                 third-party logs (COLMAP's)
    WS/database.db           COLMAP database
    WS/sparse/<engine>/<k>/  COLMAP binary models
    WS/dense/images/         undistorted images
    WS/dense/sparse/         their PINHOLE model
    WS/dense/stereo/         COLMAP's layout of our depth and normal maps (for its fusion)
    WS/depth/<image>.npz     per-view depth, normal, confidence, camera (+ preview PNG)
    WS/depth_raw/            unfiltered PatchMatch results
    WS/fused/                TSDF volume (volume.npz, volume.json), fused.ply, colmap_fused.ply
    WS/mesh/mesh.ply         the mesh (+ mesh.obj, mesh.glb on request)
    WS/report/               report.json and index.html

Stages never build paths themselves: they ask the Workspace.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mvs_cli.errors import MissingInputError, WorkspaceError

MANIFEST_VERSION = 1


@dataclass
class StageRecord:
    """What a finished stage reports to the manifest."""

    stage: str
    config: dict[str, Any]
    config_hash: str
    input_hash: str
    outputs: list[str]
    wall_time_s: float
    counts: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    status: str = "done"

    @property
    def fingerprint(self) -> str:
        return f"{self.input_hash}:{self.config_hash}"


@contextlib.contextmanager
def atomic_path(path: Path, keep_suffix: bool = False) -> Iterator[Path]:
    """Yield a temporary sibling of ``path``; rename it onto ``path`` only on success.

    The temporary file is removed when the block raises, so an interrupted write leaves no
    half-written artifact and the previous ``path`` (if any) untouched. ``keep_suffix``: the
    temporary name ends as ``path`` does (for writers that choose the format by suffix).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix if keep_suffix else ".tmp"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield a temporary sibling folder of ``path``; it replaces ``path`` (and all it held)
    only on success, so a failed rebuild leaves the previous folder as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        yield tmp
        old = path.parent / f".{path.name}.old"
        if old.exists():
            shutil.rmtree(old)
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def atomic_write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def depth_map_files(depth_dir: Path) -> dict[str, Path]:
    """The depth maps ``<image name>.npz`` below ``depth_dir``, by image name (names may hold
    sub-folders, e.g. ``a/b.jpg`` is ``depth_dir/a/b.jpg.npz``), sorted by name."""
    depth_dir = Path(depth_dir)
    if not depth_dir.is_dir():
        return {}
    files = {
        p.relative_to(depth_dir).as_posix()[: -len(".npz")]: p for p in depth_dir.rglob("*.npz")
    }
    return dict(sorted(files.items()))


class Workspace:
    """Owns every path of a workspace folder, its manifest and its resolved configuration."""

    def __init__(self, root: Path | str):
        self.root = Path(root)

    # ---- paths -------------------------------------------------------------------------
    @property
    def manifest_path(self) -> Path:
        return self.root / "workspace.json"

    @property
    def config_path(self) -> Path:
        return self.root / "config.yaml"

    @property
    def logs_dir(self) -> Path:
        return self.root / "logs"

    @property
    def database_path(self) -> Path:
        return self.root / "database.db"

    @property
    def vocab_tree_path(self) -> Path:
        """Vocabulary tree built from this workspace's own descriptors (retrieval matching)."""
        return self.root / "vocab_tree.bin"

    def sparse_dir(self, engine: str, k: int = 0) -> Path:
        return self.root / "sparse" / engine / str(k)

    @property
    def dense_dir(self) -> Path:
        return self.root / "dense"

    @property
    def dense_images_dir(self) -> Path:
        """Undistorted images, named as the originals."""
        return self.dense_dir / "images"

    @property
    def dense_sparse_dir(self) -> Path:
        """The PINHOLE model of the undistorted images (COLMAP binary)."""
        return self.dense_dir / "sparse"

    @property
    def stereo_dir(self) -> Path:
        """COLMAP's dense layout: depth_maps/, normal_maps/, fusion.cfg, patch-match.cfg."""
        return self.dense_dir / "stereo"

    def colmap_depth_path(self, image_name: str) -> Path:
        return self.stereo_dir / "depth_maps" / f"{image_name}.geometric.bin"

    def colmap_normal_path(self, image_name: str) -> Path:
        return self.stereo_dir / "normal_maps" / f"{image_name}.geometric.bin"

    @property
    def depth_dir(self) -> Path:
        return self.root / "depth"

    def depth_path(self, image_name: str) -> Path:
        """The filtered depth, normal and confidence maps of a view, with its camera."""
        return self.depth_dir / f"{image_name}.npz"

    def depth_preview_path(self, image_name: str) -> Path:
        return self.depth_dir / f"{image_name}.png"

    def depth_raw_path(self, image_name: str) -> Path:
        """The unfiltered PatchMatch result of a view (kept so filtering can be redone); in
        a folder of its own, since image names may hold sub-folders of any name."""
        return self.root / "depth_raw" / f"{image_name}.npz"

    def depth_maps(self) -> dict[str, Path]:
        """Every filtered depth map of the workspace, by image name."""
        return depth_map_files(self.depth_dir)

    @property
    def fused_dir(self) -> Path:
        """The TSDF volume (volume.npz + volume.json) and the fused point clouds."""
        return self.root / "fused"

    @property
    def fused_cloud_path(self) -> Path:
        """Surface points of our TSDF volume, coloured (PLY)."""
        return self.fused_dir / "fused.ply"

    @property
    def colmap_fused_path(self) -> Path:
        """pycolmap.stereo_fusion of the same depth maps (``mvs fuse --engine colmap``)."""
        return self.fused_dir / "colmap_fused.ply"

    @property
    def mesh_dir(self) -> Path:
        return self.root / "mesh"

    @property
    def mesh_path(self) -> Path:
        return self.mesh_dir / "mesh.ply"

    def mesh_export_path(self, fmt: str) -> Path:
        """``WS/mesh/mesh.<fmt>`` (ply, obj, glb)."""
        return self.mesh_dir / f"mesh.{fmt}"

    @property
    def report_dir(self) -> Path:
        return self.root / "report"

    def log_path(self, stage: str) -> Path:
        return self.logs_dir / f"{stage}.log"

    # ---- checks --------------------------------------------------------------------------
    def ensure_writable(self) -> None:
        """Create the folder if needed and prove that files can be written there.

        Raises WorkspaceError naming the folder otherwise.
        """
        if self.root.exists() and not self.root.is_dir():
            raise WorkspaceError(f"workspace {self.root} exists and is not a folder")
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            self.logs_dir.mkdir(exist_ok=True)
            fd, probe = tempfile.mkstemp(prefix=".write-test.", dir=self.root)
            os.close(fd)
            os.unlink(probe)
        except OSError as e:
            reason = e.strerror or str(e)
            if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
                reason = "permission denied" if e.errno != errno.EROFS else "read-only file system"
            raise WorkspaceError(f"workspace {self.root} is not writable: {reason}") from None

    def require_database(self, for_command: str) -> Path:
        if not self.database_path.is_file() or self.stage_record("features") is None:
            raise MissingInputError(
                f"no feature database in {self.root}: run `mvs features IMAGES {self.root}` "
                f"before `mvs {for_command}`"
            )
        return self.database_path

    # ---- manifest --------------------------------------------------------------------------
    def load_manifest(self) -> dict[str, Any]:
        if not self.manifest_path.is_file():
            return {"version": MANIFEST_VERSION, "stages": {}}
        try:
            data = json.loads(self.manifest_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise WorkspaceError(f"{self.manifest_path} is unreadable: {e}") from None
        data.setdefault("stages", {})
        return data

    def stage_record(self, stage: str) -> dict[str, Any] | None:
        rec = self.load_manifest()["stages"].get(stage)
        if rec is None or rec.get("status") != "done":
            return None
        return rec

    def fingerprint(self, stage: str) -> str | None:
        rec = self.stage_record(stage)
        return None if rec is None else f"{rec['input_hash']}:{rec['config_hash']}"

    def is_up_to_date(self, stage: str, input_hash: str, config_hash: str) -> bool:
        """True when the stage last finished with these very inputs and settings, and its
        outputs are all still there."""
        rec = self.stage_record(stage)
        if rec is None:
            return False
        if rec.get("input_hash") != input_hash or rec.get("config_hash") != config_hash:
            return False
        return all((self.root / p).exists() for p in rec.get("outputs", []))

    def write_manifest(self, data: dict[str, Any]) -> None:
        atomic_write_text(self.manifest_path, json.dumps(data, indent=2, sort_keys=False) + "\n")

    def record_stage(self, record: StageRecord) -> None:
        data = self.load_manifest()
        entry = {
            "status": record.status,
            "config": record.config,
            "config_hash": record.config_hash,
            "input_hash": record.input_hash,
            "outputs": record.outputs,
            "wall_time_s": round(record.wall_time_s, 3),
            "counts": record.counts,
            "finished_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            **record.extra,
        }
        data["stages"][record.stage] = entry
        self.write_manifest(data)
        self.save_config_section(record.stage, record.config)

    def invalidate(self, *stages: str) -> None:
        """Forget stages whose inputs were just replaced (their outputs are now stale)."""
        data = self.load_manifest()
        changed = False
        for s in stages:
            if data["stages"].pop(s, None) is not None:
                changed = True
        if changed:
            self.write_manifest(data)

    def save_config_section(self, section: str, values: dict[str, Any]) -> None:
        cfg: dict[str, Any] = {}
        if self.config_path.is_file():
            with contextlib.suppress(yaml.YAMLError, OSError):
                cfg = yaml.safe_load(self.config_path.read_text()) or {}
        cfg[section] = values
        atomic_write_text(self.config_path, yaml.safe_dump(cfg, sort_keys=False))

    # ---- database copies ------------------------------------------------------------------
    @contextlib.contextmanager
    def updating_database(self) -> Iterator[Path]:
        """Yield a working copy of the database; it replaces the database only on success."""
        with atomic_path(self.database_path) as tmp:
            shutil.copyfile(self.database_path, tmp)
            yield tmp
