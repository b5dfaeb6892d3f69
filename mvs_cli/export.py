"""``mvs export WS FORMAT OUT``: a finished workspace's results in the layouts other tools open.

Every export writes one folder ``OUT``, built under a temporary name beside it and renamed
into place only when complete (a failed export leaves no half-written folder, and an existing
``OUT`` as it was). ``OUT`` must not overlap the workspace, and an ``OUT`` that is not empty is
replaced, with everything in it, only with ``force``. The inputs are checked before anything
is written. Layouts:

``colmap-text`` / ``colmap-bin`` (COLMAP text ``*.txt`` or binary ``*.bin`` files)::

    OUT/sparse/          the model of `mvs sfm` (original cameras, with their distortion);
                         image names are those of the image folder `mvs features` read
    OUT/dense/images/    the undistorted images                 } only when `mvs undistort`
    OUT/dense/sparse/    their PINHOLE model (same poses)       } has run

  ``OUT/dense`` is COLMAP's undistorted layout (``images/`` + ``sparse/``), which COLMAP's GUI,
  pycolmap and the Gaussian-splatting loaders open as it is.

``nerfstudio`` (nerfstudio's ``transforms.json`` data format)::

    OUT/transforms.json  per frame: file_path, fl_x, fl_y, cx, cy, w, h (px of the undistorted
                         image), camera_model OPENCV with k1 k2 p1 p2 = 0, transform_matrix
                         (camera to world, OpenGL camera axes: x right, y up, z back) and
                         colmap_im_id; top level: camera_model and ply_file_path
    OUT/images/          the undistorted images
    OUT/sparse_pc.ply    the sparse points (x y z, red green blue), splatfacto's initial cloud

  Poses and points stay in the workspace's world frame, as ``ns-process-data`` writes them
  with ``keep_original_world_coordinate``: no ``applied_transform`` is written, so nerfstudio
  exports (``ns-export``) come back in the frame of the mesh and the point clouds.

``ply``: ``OUT/fused.ply``, a copy of the fused surface points with colours and unit normals.

``obj`` / ``glb`` / ``mesh-ply``: ``OUT/mesh.obj`` / ``mesh.glb`` / ``mesh.ply``, the mesh of
`mvs mesh` with its vertex colours (OBJ: ``v x y z r g b``; glTF: ``COLOR_0``; the PLY is a
copy).

``textured``: ``OUT/textured.obj`` + ``textured.mtl`` + the atlas pages ``textured.png``
(``textured_1.png``, ... where the atlas has several) and ``OUT/textured.glb``, the model of
`mvs texture` (copies; the OBJ names the MTL and the MTL the PNGs by relative paths, so the
folder can be moved or zipped whole).
"""

from __future__ import annotations

import enum
import json
import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mvs_cli.atomic import atomic_dir
from mvs_cli.errors import DamagedFileError, ExportFormatError, ExportTargetError, MissingInputError

if TYPE_CHECKING:
    import numpy as np

    from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)

__all__ = ["FORMATS", "ExportFormat", "ExportResult", "export", "world_from_opengl_cam"]


class ExportFormat(enum.StrEnum):
    COLMAP_TEXT = "colmap-text"
    COLMAP_BIN = "colmap-bin"
    NERFSTUDIO = "nerfstudio"
    PLY = "ply"
    OBJ = "obj"
    GLB = "glb"
    MESH_PLY = "mesh-ply"
    TEXTURED = "textured"


FORMATS: tuple[str, ...] = tuple(f.value for f in ExportFormat)
"""The names ``mvs export`` takes, in the order of its help."""

COMMAND = "export"
TRANSFORMS_FILE = "transforms.json"
SPARSE_PLY_FILE = "sparse_pc.ply"  # the name ns-process-data gives it


@dataclass(frozen=True)
class ExportResult:
    """What an export wrote: every file (paths under ``out``, sorted) and its counts."""

    format: ExportFormat
    out: Path
    files: tuple[Path, ...]
    counts: dict[str, int] = field(default_factory=dict)
    wall_time_s: float = 0.0


Writer = Callable[[Path], dict[str, int]]
"""Writes an export into a folder (the temporary ``OUT``) and returns its counts."""


def export(ws: Workspace, fmt: str, out: Path, force: bool = False) -> ExportResult:
    """Export the workspace's results as ``fmt`` (one of :data:`FORMATS`) into the folder
    ``out`` (see the module's docstring for each layout); ``force``: replace a non-empty
    ``out`` and everything in it."""
    t0 = time.perf_counter()
    kind = parse_format(fmt)
    out = Path(out)
    _check_target(ws, out, force)
    write = _PREPARE[kind](ws, kind)  # reads and checks the inputs: nothing written yet
    with atomic_dir(out) as tmp:
        counts = write(tmp)
        files = tuple(sorted(out / p.relative_to(tmp) for p in tmp.rglob("*") if p.is_file()))
    wall = time.perf_counter() - t0
    log.debug("export: %s of %s in %s (%d files, %.1f s)", kind, ws.root, out, len(files), wall)
    return ExportResult(kind, out, files, counts, wall)


def parse_format(fmt: str) -> ExportFormat:
    try:
        return ExportFormat(fmt)
    except ValueError:
        raise ExportFormatError(
            f"unknown export format {fmt!r}: choose one of {', '.join(FORMATS)}"
        ) from None


def _check_target(ws: Workspace, out: Path, force: bool) -> None:
    """ExportTargetError unless ``out`` is a new folder, an empty one, or (``force``) a
    folder to replace; never the workspace, a folder in it, or one that holds it."""
    target, root = out.resolve(), ws.root.resolve()
    if target == root or target.is_relative_to(root) or root.is_relative_to(target):
        raise ExportTargetError(
            f"export folder {out} overlaps the workspace {ws.root}: choose a folder outside it"
        )
    if out.exists() and not out.is_dir():
        raise ExportTargetError(f"export folder {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise ExportTargetError(
            f"export folder {out} exists and is not empty: choose a new folder, or use "
            "--force to replace it and everything in it"
        )


# ---- inputs shared by several formats ----------------------------------------------------------
def _undistorted(ws: Workspace) -> tuple[Any, dict[str, Path]]:
    """(the PINHOLE model of ``WS/dense/sparse``, the undistorted image of each of its
    registered images by name); MissingInputError naming `mvs undistort` otherwise."""
    ws.require("undistort", COMMAND, "undistorted images", f"mvs undistort {ws.root}")
    model = ws.load_dense_model(COMMAND)
    images: dict[str, Path] = {}
    for image in sorted(model.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            continue
        camera = model.cameras[image.camera_id]
        if camera.model.name != "PINHOLE":
            raise DamagedFileError(
                ws.dense_sparse_dir,
                f"holds a {camera.model.name} camera for {image.name} (expected PINHOLE)",
                f"mvs undistort {ws.root} --force",
            )
        path = ws.undistorted_image_path(image.name)
        if not path.is_file():
            raise MissingInputError(
                f"undistorted image {path} is missing: rerun `mvs undistort {ws.root}`"
            )
        images[image.name] = path
    return model, images


def _copy_images(images: dict[str, Path], folder: Path) -> None:
    for name, source in images.items():
        target = folder / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)


def _write_model(model: Any, folder: Path, binary: bool) -> None:
    folder.mkdir(parents=True)
    if binary:
        model.write_binary(str(folder))
    else:
        model.write_text(str(folder))


def _points(model: Any) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float64 positions and (N, 3) uint8 colours of a model's points, by point id."""
    import numpy as np

    points = [model.points3D[i] for i in sorted(model.points3D)]
    xyz = np.array([p.xyz for p in points], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in points], dtype=np.uint8).reshape(-1, 3)
    return xyz, rgb


# ---- COLMAP ----------------------------------------------------------------------------------
def _colmap(ws: Workspace, kind: ExportFormat) -> Writer:
    _, model = ws.load_sfm_model(COMMAND)
    dense = _undistorted(ws) if ws.record("undistort") is not None else None
    binary = kind is ExportFormat.COLMAP_BIN

    def write(root: Path) -> dict[str, int]:
        _write_model(model, root / "sparse", binary)
        counts = {"images": model.num_reg_images(), "points": model.num_points3D()}
        if dense is not None:
            dense_model, images = dense
            _write_model(dense_model, root / "dense" / "sparse", binary)
            _copy_images(images, root / "dense" / "images")
            counts["dense_images"] = len(images)
        return counts

    return write


# ---- nerfstudio --------------------------------------------------------------------------------
def world_from_opengl_cam(cam_from_world: np.ndarray) -> np.ndarray:
    """The (4, 4) camera-to-world transform of nerfstudio's ``transform_matrix`` from a
    COLMAP (3, 4) ``cam_from_world``: inverted, and the camera's y and z axes flipped
    (OpenCV's x right, y down, z forward to OpenGL's x right, y up, z back)."""
    import numpy as np

    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    if cam_from_world.shape != (3, 4):
        raise ValueError(f"{cam_from_world.shape=} but expected (3, 4).")
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = R.T
    world_from_cam[:3, 3] = -R.T @ t
    world_from_cam[:3, 1:3] *= -1
    return world_from_cam


def _nerfstudio(ws: Workspace, kind: ExportFormat) -> Writer:
    model, images = _undistorted(ws)
    by_name = {im.name: im for im in model.images.values() if im.name in images}

    def write(root: Path) -> dict[str, int]:
        from mvs_cli.io import ply

        frames = []
        for name in images:
            image = by_name[name]
            camera = model.cameras[image.camera_id]
            fx, fy, cx, cy = (float(v) for v in camera.params)
            pose = world_from_opengl_cam(image.cam_from_world().matrix())
            frames.append(
                {
                    "file_path": f"images/{name}",
                    "fl_x": fx,
                    "fl_y": fy,
                    "cx": cx,
                    "cy": cy,
                    "w": int(camera.width),
                    "h": int(camera.height),
                    "camera_model": "OPENCV",
                    "k1": 0.0,
                    "k2": 0.0,
                    "p1": 0.0,
                    "p2": 0.0,
                    "transform_matrix": pose.tolist(),
                    "colmap_im_id": int(image.image_id),
                }
            )
        _copy_images(images, root / "images")
        xyz, rgb = _points(model)
        ply.write_points(root / SPARSE_PLY_FILE, xyz, rgb)
        meta = {"camera_model": "OPENCV", "frames": frames, "ply_file_path": SPARSE_PLY_FILE}
        (root / TRANSFORMS_FILE).write_text(json.dumps(meta, indent=4) + "\n")
        return {"frames": len(frames), "points": len(xyz)}

    return write


# ---- point cloud and mesh ------------------------------------------------------------------------
def _fused_points(ws: Workspace, kind: ExportFormat) -> Writer:
    ws.require("fuse", COMMAND, "fused point cloud", f"mvs fuse {ws.root}")
    header = ws.fused_cloud_header(COMMAND)
    if not header.has_normals:
        raise DamagedFileError(
            ws.fused_cloud_path,
            "has no normals (it was fused by an earlier mvs)",
            f"mvs fuse {ws.root} --force",
        )

    def write(root: Path) -> dict[str, int]:
        shutil.copyfile(ws.fused_cloud_path, root / "fused.ply")
        return {"points": header.num_vertices}

    return write


def _mesh(ws: Workspace, kind: ExportFormat) -> Writer:
    from mvs_cli.fusion.meshing import export_mesh

    ws.require("mesh", COMMAND, "mesh", f"mvs mesh {ws.root}")
    mesh = ws.load_mesh(COMMAND)

    def write(root: Path) -> dict[str, int]:
        if kind is ExportFormat.MESH_PLY:
            shutil.copyfile(ws.mesh_path, root / "mesh.ply")
        else:
            export_mesh(mesh, root / f"mesh.{kind.value}")
        return {"vertices": len(mesh.vertices), "faces": len(mesh.faces)}

    return write


def _textured(ws: Workspace, kind: ExportFormat) -> Writer:
    rec = ws.require("texture", COMMAND, "textured model", f"mvs texture {ws.root}")
    if not ws.outputs_intact(rec):
        raise MissingInputError(
            f"the textured model in {ws.root} changed since `mvs texture` made it: run "
            f"`mvs texture {ws.root} --force` before `mvs export`"
        )

    def write(root: Path) -> dict[str, int]:
        for name in rec.outputs:  # the OBJ, MTL, every atlas page, the GLB
            shutil.copyfile(ws.root / name, root / Path(name).name)
        return {k: int(rec.counts[k]) for k in ("faces", "charts") if k in rec.counts}

    return write


_PREPARE: dict[ExportFormat, Callable[[Workspace, ExportFormat], Writer]] = {
    ExportFormat.COLMAP_TEXT: _colmap,
    ExportFormat.COLMAP_BIN: _colmap,
    ExportFormat.NERFSTUDIO: _nerfstudio,
    ExportFormat.PLY: _fused_points,
    ExportFormat.OBJ: _mesh,
    ExportFormat.GLB: _mesh,
    ExportFormat.MESH_PLY: _mesh,
    ExportFormat.TEXTURED: _textured,
}
