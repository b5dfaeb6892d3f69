"""The workspace folder as a data set: every artifact's path, its typed loader and saver, the
manifest of stage records, and the resolved configuration.

Layout (see README.md)::

    WS/workspace.json        manifest: per stage its settings, fingerprints, outputs, counts
    WS/.lock                 the process running a command on it (Workspace.locked)
    WS/config.yaml           the resolved configuration of the last run (what a rerun uses)
    WS/logs/                 third-party logs (COLMAP's)
    WS/database.db           COLMAP database (tie points, matches, two-view geometries)
    WS/vocab_tree.bin        vocabulary tree of retrieval matching
    WS/sparse/<engine>/<k>/  COLMAP binary models, k = 0 the largest
    WS/dense/images/         undistorted images
    WS/dense/sparse/         their PINHOLE model
    WS/dense/stereo/         COLMAP's layout of our depth and normal maps (for its fusion)
    WS/depth/<image>.npz     per-view filtered depth map (mvs_cli.io.depthmap) + preview PNG
    WS/depth_raw/            unfiltered PatchMatch results (same schema)
    WS/fused/                TSDF volume (volume.npz, volume.json), fused.ply, colmap_fused.ply
    WS/mesh/mesh.ply         the mesh (+ mesh.obj, mesh.glb on request)

Stages never build paths or open files themselves: they ask the Workspace, which is the only
code that knows where an artifact lives and how it is stored.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import hashlib
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mvs_cli.atomic import (
    atomic_dir,
    atomic_path,
    atomic_write_text,
    free_bytes,
    storage_error,
)
from mvs_cli.errors import (
    DamagedFileError,
    MissingInputError,
    StorageError,
    VolumeFileError,
    WorkspaceBusyError,
    WorkspaceError,
)
from mvs_cli.io import depthmap
from mvs_cli.io.depthmap import DepthMap
from mvs_cli.records import StageRecord, record_from_json, record_to_json

log = logging.getLogger(__name__)

MANIFEST_VERSION = 3  # 3: records name their details type ("details_type")

__all__ = ["Workspace", "atomic_dir", "atomic_path", "atomic_write_text", "depth_map_files"]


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


def file_signature(paths: Iterable[Path], root: Path) -> list[tuple[str, int, int] | None]:
    """(path relative to ``root``, size, mtime) of each file; None for a missing one."""
    out: list[tuple[str, int, int] | None] = []
    for p in paths:
        try:
            st = Path(p).stat()
        except FileNotFoundError:
            out.append(None)
            continue
        out.append((Path(p).relative_to(root).as_posix(), st.st_size, st.st_mtime_ns))
    return out


class DenseFolder:
    """The folder ``WS/dense`` being built by ``mvs undistort`` (a temporary sibling that replaces
    it on success): where the undistorted images and their model go, laid out as the
    workspace's ``dense_images_dir`` and ``dense_sparse_dir``."""

    def __init__(self, root: Path, ws: Workspace):
        self.root = root
        self.images_dir = root / ws.dense_images_dir.relative_to(ws.dense_dir)
        self.sparse_dir = root / ws.dense_sparse_dir.relative_to(ws.dense_dir)

    def save_image(self, name: str, rgb: np.ndarray, jpeg_quality: int) -> None:
        """An undistorted image, in the format of its name's suffix (written with Pillow:
        OpenCV's PNG writer crashes in a process that loaded pycolmap, the two bundling
        different zlib builds)."""
        from PIL import Image

        path = self.images_dir / name
        path.parent.mkdir(parents=True, exist_ok=True)
        ext = path.suffix.lower()
        fmt = Image.registered_extensions().get(ext)
        if fmt is None:
            raise WorkspaceError(f"cannot write undistorted image {name}: unknown format {ext!r}")
        kwargs = {"quality": jpeg_quality} if ext in (".jpg", ".jpeg") else {}
        with atomic_path(path) as tmp:
            Image.fromarray(rgb).save(tmp, format=fmt, **kwargs)

    def save_model(self, rec: Any) -> None:
        self.sparse_dir.mkdir(parents=True, exist_ok=True)
        rec.write_binary(str(self.sparse_dir))


SPARSE_SOURCE_FILE = "made_from.json"


class SparseFolder:
    """The folder ``WS/sparse/<engine>`` being built by ``mvs sfm`` (replaced on success)."""

    def __init__(self, root: Path):
        self.root = root

    def save_model(self, k: int, rec: Any) -> None:
        out = self.root / str(k)
        out.mkdir()
        rec.write_binary(str(out))

    def save_source(self, source: dict[str, str]) -> None:
        """``made_from.json``: the runs (features, match) whose database the models come from."""
        (self.root / SPARSE_SOURCE_FILE).write_text(json.dumps(source, sort_keys=True))

    def scratch(self, name: str) -> Path:
        """A folder for a library that writes its own files (removed with the build)."""
        path = self.root / name
        path.mkdir()
        return path


class Workspace:
    """Owns every path of a workspace folder, how each artifact is read and written, its
    manifest and its resolved configuration."""

    def __init__(self, root: Path | str):
        self.root = Path(root)
        self._digests: dict[tuple[str, int, int, int], str | None] = {}

    def __repr__(self) -> str:
        return f"Workspace({str(self.root)!r})"

    def __reduce__(self):  # sent to worker processes
        return (type(self), (str(self.root.absolute()),))  # workers may have another cwd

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

    def log_path(self, stage: str) -> Path:
        return self.logs_dir / f"{stage}.log"

    @property
    def mvs_log_path(self) -> Path:
        """mvs's own log lines (info and up, with times), appended by every stage command."""
        return self.logs_dir / "mvs.log"

    @property
    def database_path(self) -> Path:
        """The COLMAP database; pycolmap's matchers and mapper take its path."""
        return self.root / "database.db"

    @property
    def vocab_tree_path(self) -> Path:
        """Vocabulary tree built from this workspace's own descriptors (retrieval matching)."""
        return self.root / "vocab_tree.bin"

    def sparse_dir(self, engine: str, k: int = 0) -> Path:
        return self.root / "sparse" / engine / str(k)

    def sparse_engines(self) -> list[str]:
        """The engines with a folder in ``WS/sparse``."""
        root = self.root / "sparse"
        return sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []

    def sparse_source(self, engine: str) -> dict[str, str] | None:
        """What ``WS/sparse/<engine>`` was made from (:meth:`SparseFolder.save_source`)."""
        try:
            data = json.loads((self.root / "sparse" / engine / SPARSE_SOURCE_FILE).read_text())
        except (OSError, ValueError):
            return None
        return data if isinstance(data, dict) else None

    def remove_sparse(self, engine: str) -> None:
        shutil.rmtree(self.root / "sparse" / engine, ignore_errors=True)

    @property
    def dense_dir(self) -> Path:
        """The undistorted data set, in COLMAP's dense layout (pycolmap's fusion reads it)."""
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
    def colmap_fusion_config_path(self) -> Path:
        return self.stereo_dir / "fusion.cfg"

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

    @property
    def fused_dir(self) -> Path:
        """The TSDF volume (volume.npz + volume.json) and the fused point clouds."""
        return self.root / "fused"

    @property
    def fused_cloud_path(self) -> Path:
        """Surface points of our TSDF volume with colours and unit normals (binary PLY)."""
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
    def batch_scores_path(self) -> Path:
        """`mvs batch`: the scene's metrics, with what they were computed from."""
        return self.root / "scores.json"

    @property
    def report_dir(self) -> Path:
        """``mvs report``: index.html (the page) and report.json (its numbers)."""
        return self.root / "report"

    @property
    def report_index_path(self) -> Path:
        return self.report_dir / "index.html"

    @property
    def report_json_path(self) -> Path:
        return self.report_dir / "report.json"

    def relative(self, path: Path) -> str:
        """``path`` relative to the workspace (as recorded in the manifest)."""
        return Path(path).relative_to(self.root).as_posix()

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

    def require(self, stage: str, for_command: str, what: str, how: str) -> StageRecord:
        """The record of ``stage``, or a MissingInputError: "no ``what`` in WS: run ``how``
        before ``mvs for_command``"."""
        rec = self.record(stage)
        if rec is None:
            raise MissingInputError(
                f"no {what} in {self.root}: run `{how}` before `mvs {for_command}`"
            )
        return rec

    # ---- one writer at a time ------------------------------------------------------------------
    @property
    def lock_path(self) -> Path:
        return self.root / ".lock"

    @contextlib.contextmanager
    def locked(self, command: str, create: bool = False) -> Iterator[None]:
        """Hold the workspace's lock while ``command`` runs: an exclusive ``flock`` of
        ``WS/.lock``, which names the holder (process id, host, command). The system releases
        it when the holder dies; a name left in the file by a dead holder is taken over with a
        warning. A second process gets a WorkspaceBusyError naming the holder. ``create``:
        make the folder first (commands that start a workspace); otherwise a folder that does
        not exist is not locked (the command fails on its missing inputs)."""
        import fcntl
        import logging
        import socket

        if create:
            self.ensure_writable()
        elif not self.root.is_dir():
            yield
            return
        try:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as e:
            raise WorkspaceError(f"cannot lock {self.root}: {e.strerror or e}") from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"
                raise WorkspaceBusyError(
                    f"workspace {self.root} is in use by {holder}; wait for it to finish "
                    "(or use another workspace)"
                ) from None
            previous = os.pread(fd, 4096, 0).decode(errors="replace").strip()
            if previous:
                logging.getLogger(__name__).warning(
                    "taking over the lock of %s in %s: that process is no longer running",
                    previous,
                    self.root,
                )
            me = f"process {os.getpid()} on {socket.gethostname()} (mvs {command})"
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, me.encode(), 0)
            except OSError as e:  # a full disk: nothing else could be written either
                raise (storage_error(e, self.lock_path) or e) from None
            self._remove_stale_temporaries()
            try:
                yield
            finally:
                os.ftruncate(fd, 0)
        finally:
            os.close(fd)  # releases the flock

    def _remove_stale_temporaries(self) -> None:
        """Temporary files and folders of writes that never finished (a process killed with
        -9, a power cut): with the lock held nobody else is writing them."""
        import re
        import shutil

        pattern = re.compile(r"^\..+\.([a-z0-9_]{8}(\.[A-Za-z0-9]+)?(-wal|-shm|-journal)?|old)$")
        for path in sorted(self.root.rglob(".*"), reverse=True):
            if path == self.lock_path or not pattern.match(path.name):
                continue
            log.warning("removing %s, left by an interrupted write", self.relative(path))
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)

    # ---- manifest --------------------------------------------------------------------------
    def load_manifest(self) -> dict[str, Any]:
        if not self.manifest_path.is_file():
            return {"version": MANIFEST_VERSION, "stages": {}}
        try:
            data = json.loads(self.manifest_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DamagedFileError(
                self.manifest_path, f"is unreadable ({e})", f"mvs run IMAGES {self.root}"
            ) from None
        if not isinstance(data, dict) or not isinstance(data.get("stages", {}), dict):
            raise DamagedFileError(
                self.manifest_path, "is not a manifest", f"mvs run IMAGES {self.root}"
            )
        data.setdefault("stages", {})
        return data

    def recover_manifest(self) -> None:
        """Set a damaged manifest aside (``workspace.json.damaged``) with a warning, so that
        the stages run again instead of failing on it: what `mvs run` does."""
        try:
            self.load_manifest()
        except DamagedFileError as e:
            aside = self.manifest_path.with_name(self.manifest_path.name + ".damaged")
            os.replace(self.manifest_path, aside)
            log.warning(
                "%s %s: set aside as %s; every stage runs again", e.path, e.problem, aside.name
            )

    def record(self, stage: str) -> StageRecord | None:
        """The typed record of a finished stage, or None."""
        entry = self.load_manifest()["stages"].get(stage)
        if not isinstance(entry, dict) or entry.get("status") != "done":
            return None
        return record_from_json(stage, entry)

    def details(self, stage: str) -> Any:
        """The typed details of a finished stage's record, or None."""
        rec = self.record(stage)
        return None if rec is None else rec.details

    def outputs_present(self, rec: StageRecord) -> bool:
        return all((self.root / p).exists() for p in rec.outputs)

    def output_signature(self, outputs: Iterable[str]) -> str:
        """Size and modification time of every file of ``outputs`` (paths relative to the
        workspace; folders with all the files below them), hashed: a deleted, truncated or
        replaced output changes it."""
        files: list[Path] = []
        for rel in outputs:
            path = self.root / rel
            if path.is_dir():
                files.extend(sorted(p for p in path.rglob("*") if p.is_file()))
            else:
                files.append(path)
        # SQLite databases change (bytes and time) whenever pycolmap opens them, even to read:
        # for them what they hold
        dbs = [p for p in files if p.suffix == ".db"]
        sig = [
            file_signature([p for p in files if p.suffix != ".db"], self.root),
            [(self.relative(p), self._database_digest(p)) for p in dbs],
        ]
        return hashlib.sha256(repr(sig).encode()).hexdigest()[:16]

    def _database_digest(self, path: Path) -> str | None:
        """:func:`database.database_digest`, kept while the file's size and time stay."""
        from mvs_cli.io.database import database_digest

        try:
            st = path.stat()
        except OSError:
            return None
        key = (str(path), st.st_ino, st.st_size, st.st_mtime_ns)
        if key not in self._digests:
            self._digests[key] = database_digest(path)
        return self._digests[key]

    def outputs_intact(self, rec: StageRecord) -> bool:
        """The record's outputs are all there, as the stage left them."""
        return self.outputs_present(rec) and (
            rec.output_signature == self.output_signature(rec.outputs)
        )

    def refresh_shared_outputs(self, stage: str) -> None:
        """Other stages' records that list an output ``stage`` just rewrote (the database
        `mvs features` makes and `mvs match` adds to) take its new signature."""
        rec = self.record(stage)
        if rec is None:
            return
        data = self.load_manifest()
        changed = False
        for name, entry in data["stages"].items():
            other = record_from_json(name, entry) if name != stage else None
            if other is None or not set(other.outputs) & set(rec.outputs):
                continue
            entry["output_signature"] = self.output_signature(other.outputs)
            changed = True
        if changed:
            self.write_manifest(data)

    def write_manifest(self, data: dict[str, Any]) -> None:
        data["version"] = MANIFEST_VERSION
        atomic_write_text(self.manifest_path, json.dumps(data, indent=2, sort_keys=False) + "\n")

    def save_record(self, record: StageRecord, section: str | None = None) -> None:
        """Record a finished stage (and, given its config ``section``, its settings in
        ``WS/config.yaml``)."""
        if not record.finished_at:
            now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            record = replace(record, finished_at=now)
        data = self.load_manifest()
        data["stages"][record.stage] = record_to_json(record)
        self.write_manifest(data)
        if record.config and section is not None:
            self.save_config_section(section, record.config)

    def update_details(self, stage: str, **changes: Any) -> None:
        """Change fields of a finished stage's details (``mvs sfm --check`` adds its result)."""
        rec = self.record(stage)
        if rec is None:
            raise MissingInputError(f"no {stage} record in {self.root} to update")
        self.save_record(replace(rec, details=replace(rec.details, **changes)))

    def forget_readers(self, stage: str) -> None:
        """Forget the records that name ``stage`` among their inputs, and those that name
        them, and so on: ``stage`` just ran again, so what they were made from is gone."""
        data = self.load_manifest()
        gone = {stage}
        changed = True
        while changed:
            changed = False
            for name, entry in list(data["stages"].items()):
                inputs = entry.get("inputs") if isinstance(entry, dict) else None
                if name not in gone and isinstance(inputs, dict) and gone & set(inputs):
                    gone.add(name)
                    changed = True
        self.invalidate(*(gone - {stage}))

    def invalidate(self, *stages: str) -> None:
        """Forget stages whose inputs were just replaced (their outputs are now stale)."""
        data = self.load_manifest()
        changed = False
        for s in stages:
            if data["stages"].pop(s, None) is not None:
                changed = True
        if changed:
            self.write_manifest(data)

    def preset(self) -> str | None:
        """The preset the workspace's settings started from (None: not recorded)."""
        value = self.load_manifest().get("preset")
        return value if isinstance(value, str) else None

    def save_preset(self, name: str) -> None:
        data = self.load_manifest()
        if data.get("preset") != name:
            data["preset"] = name
            self.write_manifest(data)

    def save_settings(self, plain: dict[str, Any]) -> None:
        """The whole resolved configuration (``config.to_plain``) as ``WS/config.yaml``: what a
        rerun without options uses."""
        atomic_write_text(self.config_path, yaml.safe_dump(plain, sort_keys=False))

    def save_config_section(self, section: str, values: dict[str, Any]) -> None:
        """The settings of one config section into ``WS/config.yaml``, the others kept."""
        cfg: dict[str, Any] = {}
        if self.config_path.is_file():
            with contextlib.suppress(yaml.YAMLError, OSError):
                cfg = yaml.safe_load(self.config_path.read_text()) or {}
        if not isinstance(cfg, dict):
            cfg = {}
        cfg[section] = values
        atomic_write_text(self.config_path, yaml.safe_dump(cfg, sort_keys=False))

    # ---- database --------------------------------------------------------------------------
    @contextlib.contextmanager
    def new_database(self) -> Iterator[Path]:
        """Yield the path of an empty database to build; it replaces the database on success."""
        with atomic_path(self.database_path) as tmp:
            tmp.unlink()  # pycolmap creates the file itself
            yield tmp
            self._settle_database(tmp)

    @contextlib.contextmanager
    def updating_database(self) -> Iterator[Path]:
        """Yield a working copy of the database; it replaces the database only on success."""
        import shutil

        with atomic_path(self.database_path) as tmp:
            shutil.copyfile(self.database_path, tmp)
            yield tmp
            self._settle_database(tmp)

    def _settle_database(self, tmp: Path) -> None:
        """Fold SQLite's write-ahead log into a database built under a temporary name, before it
        is renamed (the log keeps that name: left unfolded, the renamed file lacks rows). A
        full disk is a StorageError naming the database."""
        import sqlite3

        if not Path(f"{tmp}-wal").exists():
            return
        try:
            con = sqlite3.connect(tmp)
            try:
                busy = con.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()[0]
                con.execute("PRAGMA journal_mode=DELETE").fetchone()
            finally:
                con.close()
        except sqlite3.OperationalError as e:
            full = "full" in str(e)
            reason = "no space left on the device" if full else "SQLite cannot finish it"
            raise StorageError(
                self.database_path, f"{reason} (SQLite: {e})", free_bytes(tmp)
            ) from None
        if busy or Path(f"{tmp}-wal").exists():
            raise StorageError(
                self.database_path, "SQLite cannot finish it (its log is still open)"
            )

    @contextlib.contextmanager
    def new_vocab_tree(self) -> Iterator[Path]:
        with atomic_path(self.vocab_tree_path) as tmp:
            yield tmp

    # ---- sparse models ---------------------------------------------------------------------
    @contextlib.contextmanager
    def replacing_sparse(self, engine: str) -> Iterator[SparseFolder]:
        """The models of ``engine`` built in a temporary folder that replaces
        ``WS/sparse/<engine>`` (and every model in it) only on success."""
        with atomic_dir(self.sparse_dir(engine, 0).parent) as tmp:
            yield SparseFolder(tmp)

    @staticmethod
    def _read_model(folder: Path, remade_by: str) -> Any:
        """A COLMAP model of the workspace (pycolmap.Reconstruction); DamagedFileError naming
        the folder and the command that writes it again when it cannot be used."""
        from mvs_cli.errors import ModelFileError
        from mvs_cli.io.colmap_model import load_model

        try:
            return load_model(folder)
        except ModelFileError as e:
            raise DamagedFileError(folder, f"is unusable ({e})", remade_by) from None

    def load_sparse_model(self, engine: str, k: int = 0) -> Any:
        """Model ``k`` of ``engine`` (a pycolmap.Reconstruction)."""
        return self._read_model(self.sparse_dir(engine, k), f"mvs sfm {self.root} --force")

    def sfm_model_dir(self, for_command: str) -> Path:
        """The largest model of the last ``mvs sfm`` run, or a MissingInputError naming the fix."""
        rec = self.record("sfm")
        model = None if rec is None else self.sparse_dir(rec.details.engine, 0)
        if model is None or not (model / "images.bin").is_file():
            raise MissingInputError(
                f"no oriented model in {self.root}: run `mvs sfm {self.root}` before "
                f"`mvs {for_command}`"
            )
        return model

    def load_sfm_model(self, for_command: str) -> tuple[Path, Any]:
        """(folder, pycolmap.Reconstruction) of the largest model of the last ``mvs sfm``."""
        folder = self.sfm_model_dir(for_command)
        return folder, self._read_model(folder, f"mvs sfm {self.root} --force")

    def model_signature(self, folder: Path) -> list[Any]:
        return file_signature(sorted(Path(folder).glob("*.bin")), self.root)

    # ---- undistorted images and their model --------------------------------------------------
    @contextlib.contextmanager
    def replacing_dense(self) -> Iterator[DenseFolder]:
        """``WS/dense`` built in a temporary folder that replaces it (and the stereo layout in
        it) only on success: the depth maps of old images do not belong to new ones."""
        with atomic_dir(self.dense_dir) as tmp:
            yield DenseFolder(tmp, self)

    def load_dense_model(self, for_command: str) -> Any:
        """The PINHOLE model of the undistorted images (pycolmap.Reconstruction)."""
        if not self.dense_sparse_dir.is_dir():
            raise MissingInputError(
                f"no undistorted images in {self.root}: run `mvs undistort {self.root}` before "
                f"`mvs {for_command}`"
            )
        return self._read_model(self.dense_sparse_dir, f"mvs undistort {self.root} --force")

    def dense_sparse_points(self) -> np.ndarray | None:
        """(N, 3) points of the undistorted model, None when there is no model."""
        if not (self.dense_sparse_dir / "points3D.bin").is_file():
            return None
        rec = self.load_dense_model("fuse")
        # pycolmap exposes points one by one; this copies their coordinates out once.
        return np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)

    def undistorted_image_path(self, name: str) -> Path:
        return self.dense_images_dir / name

    def undistorted_image_digest(self, name: str) -> str:
        """Hash of an undistorted image's bytes (its content, not its file time: copies of a
        workspace and reruns of `mvs undistort` that write the same pixels keep their maps)."""
        path = self.undistorted_image_path(name)
        try:
            return hashlib.sha1(path.read_bytes()).hexdigest()
        except FileNotFoundError:
            raise MissingInputError(
                f"undistorted image {path} is missing: rerun `mvs undistort {self.root}`"
            ) from None

    def save_undistorted_copy(self, source: Path, name: str) -> None:
        """An image that needs no undistortion (a ground truth's pinhole image), copied in."""
        import shutil

        with atomic_path(self.undistorted_image_path(name)) as tmp:
            shutil.copyfile(source, tmp)

    def load_undistorted_gray(self, name: str) -> np.ndarray:
        """An undistorted image as float32 gray in [0, 1]."""
        import cv2

        path = self.undistorted_image_path(name)
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise MissingInputError(
                f"cannot read undistorted image {path}: rerun `mvs undistort {self.root}`"
            )
        return img.astype(np.float32) / 255.0

    def load_undistorted_rgb(self, name: str, shape: tuple[int, int]) -> np.ndarray | None:
        """An undistorted image as RGB uint8 of ``shape`` (H, W), resized when it differs;
        None when it is missing."""
        from PIL import Image

        path = self.undistorted_image_path(name)
        if not path.is_file():
            return None
        with Image.open(path) as im:
            rgb = im.convert("RGB")
            if rgb.size != (shape[1], shape[0]):
                rgb = rgb.resize((shape[1], shape[0]), Image.BILINEAR)
            return np.asarray(rgb)

    # ---- depth maps ---------------------------------------------------------------------
    def _depth_file(self, name: str, raw: bool) -> Path:
        return self.depth_raw_path(name) if raw else self.depth_path(name)

    def depth_maps(self, names: Iterable[str] | None = None) -> dict[str, Path]:
        """The filtered depth maps of the workspace by image name (those of ``names`` only,
        when given)."""
        files = depth_map_files(self.depth_dir)
        if names is not None:
            wanted = set(names)
            files = {n: p for n, p in files.items() if n in wanted}
        return files

    def load_depth_map(
        self, name: str, raw: bool = False, maps: tuple[str, ...] = depthmap.MAPS
    ) -> DepthMap:
        """A view's depth map with the optional ``maps`` asked for (normal, confidence, cost);
        DamagedFileError naming the file when it is missing or bad."""
        return depthmap.load_npz(self._depth_file(name, raw), f"mvs depth {self.root}", name, maps)

    def depth_fingerprint(self, name: str, raw: bool = False) -> str | None:
        """The fingerprint stored in a view's depth map; None when the file is missing or any
        of its arrays is damaged."""
        return depthmap.read_fingerprint(self._depth_file(name, raw), verify=True)

    def save_depth_map(self, dm: DepthMap, raw: bool = False) -> None:
        """Raw maps are stored uncompressed: written once, read by every view they serve."""
        with atomic_path(self._depth_file(dm.name, raw)) as tmp:
            depthmap.save_npz(tmp, dm, compress=not raw)

    def save_depth_preview(self, name: str, rgb: np.ndarray) -> None:
        from PIL import Image

        with atomic_path(self.depth_preview_path(name)) as tmp:
            Image.fromarray(rgb).save(tmp, format="PNG")

    def save_colmap_depth(self, name: str, depth: np.ndarray, normal: np.ndarray) -> None:
        """A view's maps in COLMAP's layout (``WS/dense/stereo``), for pycolmap's fusion."""
        from mvs_cli.dense.colmap_io import write_colmap_array

        write_colmap_array(self.colmap_depth_path(name), depth)
        write_colmap_array(self.colmap_normal_path(name), normal)

    def depth_view_files(self, name: str) -> list[Path]:
        """Every file the depth stage writes for a view: its map, preview and COLMAP layout."""
        return [
            self.depth_path(name),
            self.depth_preview_path(name),
            self.colmap_depth_path(name),
            self.colmap_normal_path(name),
        ]

    def raw_depth_maps(self) -> dict[str, Path]:
        """The unfiltered PatchMatch results of the workspace by image name."""
        return depth_map_files(self.root / "depth_raw")

    def remove_raw_depth(self, name: str) -> None:
        self.depth_raw_path(name).unlink(missing_ok=True)

    def remove_stale_meshes(self, written: Iterable[Path]) -> list[Path]:
        """The mesh files (``WS/mesh/mesh.<ply|obj|glb>``) this run of the mesh stage did not
        write: removed; returns them."""
        keep = {Path(p).name for p in written}
        stale = [
            p
            for p in (self.mesh_export_path(f) for f in ("ply", "obj", "glb"))
            if p.name not in keep and p.is_file()
        ]
        for p in stale:
            p.unlink(missing_ok=True)
        return stale

    def depth_view_complete(self, name: str) -> bool:
        return all(p.is_file() for p in self.depth_view_files(name))

    def remove_depth_view(self, name: str) -> None:
        """Every depth file of a view that is no view any more."""
        for path in self.depth_view_files(name):
            path.unlink(missing_ok=True)

    def save_colmap_stereo_configs(self, sources: dict[str, list[str]]) -> None:
        """fusion.cfg (the views to fuse) and patch-match.cfg (their sources), as COLMAP's."""
        self.stereo_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.colmap_fusion_config_path, "".join(f"{n}\n" for n in sources))
        atomic_write_text(
            self.stereo_dir / "patch-match.cfg",
            "".join(f"{n}\n{', '.join(s)}\n" for n, s in sources.items()),
        )

    def depth_signature(self, names: Iterable[str]) -> list[Any]:
        """Size and time of each view's depth map and undistorted image, and of the model's
        points: what fusion reads."""
        names = list(names)
        return [
            file_signature([self.depth_path(n) for n in names], self.root),
            [
                s
                for s in file_signature([self.undistorted_image_path(n) for n in names], self.root)
                if s
            ],
            file_signature([self.dense_sparse_dir / "points3D.bin"], self.root)[0],
        ]

    # ---- fusion and mesh ---------------------------------------------------------------------
    def save_volume(self, volume: Any) -> list[Path]:
        """The TSDF volume (``fusion.volume.TsdfVolume``); returns its files."""
        self.fused_dir.mkdir(parents=True, exist_ok=True)
        volume.save(self.fused_dir)
        from mvs_cli.fusion.volume import SPEC_FILE, VOLUME_FILE

        return [self.fused_dir / VOLUME_FILE, self.fused_dir / SPEC_FILE]

    def volume_signature(self) -> list[Any]:
        from mvs_cli.fusion.volume import SPEC_FILE, VOLUME_FILE

        return file_signature([self.fused_dir / VOLUME_FILE, self.fused_dir / SPEC_FILE], self.root)

    def load_volume(self) -> Any:
        from mvs_cli.fusion.volume import TsdfVolume

        try:
            return TsdfVolume.load(self.fused_dir)
        except VolumeFileError as e:
            raise DamagedFileError(
                self.fused_dir, f"holds no usable volume ({e})", f"mvs fuse {self.root} --force"
            ) from None

    @contextlib.contextmanager
    def new_colmap_fused(self) -> Iterator[Path]:
        """A temporary path for pycolmap's fused cloud; it becomes ``colmap_fused.ply``."""
        with atomic_path(self.colmap_fused_path, keep_suffix=True) as tmp:
            yield tmp

    def load_points(self, path: Path) -> np.ndarray:
        """(N, 3) vertices of a point cloud of the workspace (PLY)."""
        import trimesh

        cloud = trimesh.load(path, process=False)
        return np.asarray(getattr(cloud, "vertices", np.zeros((0, 3))), dtype=np.float64)

    def save_mesh(self, mesh: Any, fmt: str) -> Path:
        """``WS/mesh/mesh.<fmt>`` (a trimesh mesh; ply, obj or glb)."""
        from mvs_cli.fusion.meshing import export_mesh

        path = self.mesh_export_path(fmt)
        export_mesh(mesh, path)
        return path

    # ---- oriented fused points, and reading artifacts back for `mvs export` -------------------
    # Added with mvs_cli/export.py (and used by the fuse stage for fused.ply); kept apart from
    # the sections above.
    def save_fused_cloud(self, xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray) -> Path:
        """``fused.ply``: the surface points of the volume, (N, 3) positions, (N, 3) uint8
        colours and (N, 3) unit normals (the TSDF's gradient: pointing to free space, towards
        the cameras), as binary PLY (:mod:`mvs_cli.io.ply`)."""
        from mvs_cli.io import ply

        with atomic_path(self.fused_cloud_path, keep_suffix=True) as tmp:
            ply.write_points(tmp, xyz, rgb, normals)
        return self.fused_cloud_path

    def fused_cloud_header(self, for_command: str) -> Any:
        """The header of ``fused.ply`` (:class:`mvs_cli.io.ply.PlyHeader`: point count, properties);
        MissingInputError when there is none, DamagedFileError when it is not a PLY."""
        from mvs_cli.io import ply

        path = self.fused_cloud_path
        if not path.is_file():
            raise MissingInputError(
                f"no fused point cloud in {self.root} ({path} is missing): run "
                f"`mvs fuse {self.root} --force` before `mvs {for_command}`"
            )
        try:
            return ply.read_header(path)
        except (OSError, ValueError) as e:
            raise DamagedFileError(
                path, f"is unreadable ({e})", f"mvs fuse {self.root} --force"
            ) from None

    def load_mesh(self, for_command: str) -> Any:
        """``mesh.ply`` as a trimesh mesh with its vertex colours; MissingInputError when it
        is missing, DamagedFileError when it cannot be read."""
        from mvs_cli.errors import MeshReadError
        from mvs_cli.fusion.meshing import load_mesh

        if not self.mesh_path.is_file():
            raise MissingInputError(
                f"no mesh in {self.root} ({self.mesh_path} is missing): run "
                f"`mvs mesh {self.root} --force` before `mvs {for_command}`"
            )
        try:
            return load_mesh(self.mesh_path)
        except MeshReadError as e:
            raise DamagedFileError(
                self.mesh_path, f"is unusable ({e})", f"mvs mesh {self.root} --force"
            ) from None
