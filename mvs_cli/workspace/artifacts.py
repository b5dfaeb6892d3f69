"""The workspace folder as a data set: every artifact's path, its typed loader and saver;
with its manifest and configuration (:mod:`~mvs_cli.workspace.manifest`) and its lock
(:mod:`~mvs_cli.workspace.lock`).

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
    WS/mesh/textured.*       `mvs texture`: .obj + .mtl + .png (the atlas), .glb (embedded)
    WS/render_eval.json      `mvs render-eval`: the mesh rendered into the photos, per view

Stages never build paths or open files themselves: they ask the Workspace, which is the only
code that knows where an artifact lives and how it is stored.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from mvs_cli.atomic import (
    atomic_dir,
    atomic_path,
    atomic_write_text,
    free_bytes,
)
from mvs_cli.errors import (
    DamagedFileError,
    MissingInputError,
    StorageError,
    VolumeFileError,
    WorkspaceError,
)
from mvs_cli.io import depthmap
from mvs_cli.io.depthmap import DepthMap
from mvs_cli.workspace.lock import WorkspaceLock
from mvs_cli.workspace.manifest import Manifest, file_signature

log = logging.getLogger(__name__)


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


class Workspace(Manifest, WorkspaceLock):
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

    def textured_path(self, suffix: str) -> Path:
        """``WS/mesh/textured.<suffix>``: obj, mtl, png (the atlas's first page) or glb."""
        return self.mesh_dir / f"textured.{suffix}"

    def textured_page_path(self, k: int) -> Path:
        """The atlas's page ``k``: ``textured.png``, then ``textured_1.png``, ..."""
        return self.textured_path("png") if k == 0 else self.mesh_dir / f"textured_{k}.png"

    def textured_paths(self, pages: int = 1) -> list[Path]:
        """Every file of the textured model of ``pages`` atlas pages: the OBJ, MTL, the pages'
        PNGs and the GLB."""
        pngs = [self.textured_page_path(k) for k in range(pages)]
        return [self.textured_path("obj"), self.textured_path("mtl"), *pngs,
                self.textured_path("glb")]  # fmt: skip

    def save_textured(self, mesh: Any) -> list[Path]:
        """Write the textured model (:class:`mvs_cli.texture.model.TexturedMesh`):
        ``textured.obj`` naming ``textured.mtl`` naming the atlas pages ``textured.png``,
        ``textured_1.png``, ... (relative names, beside it), and ``textured.glb`` with the
        pages embedded, in glTF's y-up frame. Each file is written whole or not at all; pages
        of an earlier, larger atlas are removed. Returns the files."""
        import io

        import trimesh
        from PIL import Image

        from mvs_cli.fusion.meshing import GLTF_FROM_MODEL

        files = self.textured_paths(len(mesh.pages))
        obj, mtl, pngs, glb = files[0], files[1], files[2:-1], files[-1]
        for path, image in zip(pngs, mesh.pages, strict=True):
            buf = io.BytesIO()
            Image.fromarray(image).save(buf, format="PNG", compress_level=6)
            with atomic_path(path) as tmp:
                tmp.write_bytes(buf.getvalue())
        atomic_write_text(mtl, mesh.mtl_text([p.name for p in pngs]))
        atomic_write_text(obj, mesh.obj_text(mtl.name))
        scene = trimesh.Scene()
        for k, part in enumerate(mesh.page_meshes()):
            part.apply_transform(GLTF_FROM_MODEL)
            scene.add_geometry(part, geom_name=mesh.material_name(k))
        with atomic_path(glb) as tmp:
            tmp.write_bytes(scene.export(file_type="glb"))
        k = len(pngs)
        while self.textured_page_path(k).exists():  # an earlier atlas had more pages
            self.textured_page_path(k).unlink()
            k += 1
        return files

    @property
    def render_scores_path(self) -> Path:
        """`mvs render-eval`: the mesh rendered into the photos, PSNR and coverage per view."""
        return self.root / "render_eval.json"

    def save_render_scores(self, scores: dict[str, Any]) -> Path:
        """Keep `mvs render-eval`'s result (JSON) for the report."""
        atomic_write_text(self.render_scores_path, json.dumps(scores, indent=1) + "\n")
        return self.render_scores_path

    def render_scores(self) -> dict[str, Any] | None:
        """The last `mvs render-eval`'s result, or None (none, or unreadable)."""
        try:
            data = json.loads(self.render_scores_path.read_text())
        except (OSError, ValueError):
            return None
        return data if isinstance(data, dict) and isinstance(data.get("views"), list) else None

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
        """The TSDF volume, or one chunk of it (``fusion.volume.TsdfVolume``); returns its
        files."""
        self.fused_dir.mkdir(parents=True, exist_ok=True)
        return volume.save(self.fused_dir)

    def remove_volume_chunks(self) -> None:
        """Before a fusion: the chunks an earlier one left (``volume_<k>.npz`` / ``.json``)."""
        for path in self.volume_files():
            if path.name.startswith("volume_"):
                path.unlink()

    def volume_files(self) -> list[Path]:
        """The files of the volume and its chunks, as they are on disk (sorted)."""
        if not self.fused_dir.is_dir():
            return []
        return sorted(p for p in self.fused_dir.glob("volume*") if p.suffix in (".npz", ".json"))

    def volume_signature(self) -> list[Any]:
        from mvs_cli.fusion.volume import SPEC_FILE, VOLUME_FILE

        files = {self.fused_dir / VOLUME_FILE, self.fused_dir / SPEC_FILE, *self.volume_files()}
        return file_signature(sorted(files), self.root)

    def load_volume(self, chunk: int = 0) -> Any:
        """The volume, or its chunk ``chunk`` (the first says how many there are:
        ``spec.chunks``)."""
        from mvs_cli.fusion.volume import TsdfVolume

        try:
            return TsdfVolume.load(self.fused_dir, chunk)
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
