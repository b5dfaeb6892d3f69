"""Write a sample scene to a folder: images, ground-truth cameras, depth maps and mesh.

Layout (later stages depend on it)::

    DIR/scene.json                 what was generated (name, parameters, seed, views, units)
    DIR/images/view_000.png ...    8-bit RGB
    DIR/gt/sparse/cameras.txt      COLMAP text model: one PINHOLE camera (id 1)
    DIR/gt/sparse/images.txt       cam_from_world poses (QW QX QY QZ TX TY TZ), no 2D points
    DIR/gt/sparse/points3D.txt     empty (header only)
    DIR/gt/depth/<image>.npz       key "depth": float32 (H, W) z-depth in world units, 0 = none
    DIR/gt/mesh.ply                all geometry as one triangle mesh, world frame

The scene is rendered into a temporary sibling folder and moved into place, so an interrupted
run leaves the previous output (if any) as it was. All output is byte-for-byte deterministic.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import shutil
import tempfile
import time
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from mvs_cli.errors import SampleSceneError
from mvs_cli.sample.scenes import SceneSpec, build_parts, camera_poses, get_scene, variant

logger = logging.getLogger(__name__)

GENERATOR = "mvs_cli.sample"
FORMAT_VERSION = 1
RENDERER_VERSION = 2  # bump when the rendered pixels change for the same parameters
SCENE_JSON = "scene.json"
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed timestamp inside .npz files (determinism)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SceneSummary:
    """What :func:`write_scene` produced.

    Attributes:
        name: Scene name.
        out_dir: The output folder.
        num_views: Number of images written.
        width_px, height_px: Image size in pixels.
        wall_time_s: Seconds spent (rendering and writing, or checking a reused output).
        reused: True when an identical previous output was found and left as it was.
    """

    name: str
    out_dir: Path
    num_views: int
    width_px: int
    height_px: int
    wall_time_s: float
    reused: bool = False


def scene_metadata(spec: SceneSpec) -> dict[str, Any]:
    """The content of scene.json for ``spec`` (JSON-serialisable, deterministic)."""
    rig = spec.rig
    K = rig.intrinsics()
    params = asdict(spec)
    for key in ("name", "description", "seed"):
        params.pop(key)
    return {
        "generator": GENERATOR,
        "format_version": FORMAT_VERSION,
        "renderer_version": RENDERER_VERSION,
        "name": spec.name,
        "description": spec.description,
        "seed": spec.seed,
        "num_views": rig.num_views,
        "width_px": rig.width_px,
        "height_px": rig.height_px,
        "camera": {
            "model": "PINHOLE",
            "fx": float(K[0, 0]),
            "fy": float(K[1, 1]),
            "cx": float(K[0, 2]),
            "cy": float(K[1, 2]),
        },
        "images": spec.image_names(),
        "world_units": (
            "arbitrary world units (think metres); world frame right-handed, z up, ground"
            " plane z = 0"
        ),
        "conventions": {
            "poses": "gt/sparse/images.txt holds cam_from_world: x_cam = R x_world + t",
            "camera_axes": "x right, y down, z forward (COLMAP)",
            "pixels": "COLMAP: centre of the top-left pixel at (0.5, 0.5)",
            "depth": "gt/depth/<image>.npz key 'depth': float32 z-depth along the optical axis"
            " at each pixel centre, world units; 0 = no surface (background)",
            "mesh": "gt/mesh.ply: all scene geometry, world frame, world units",
        },
        "parameters": _jsonable(params),
    }


def write_scene(
    name: str,
    out_dir: Path,
    force: bool = False,
    num_views: int | None = None,
    size_px: tuple[int, int] | None = None,
    layout: str | None = None,
) -> SceneSummary:
    """Render the sample scene ``name`` into ``out_dir`` (layout: see module docstring), from
    its own views or ``num_views`` of ``size_px`` (W, H) on ``layout`` ("ring" around it,
    "grid" above it: :func:`mvs_cli.sample.scenes.variant`).

    ``out_dir`` may be missing, empty, or a previous output of this generator. An identical
    previous output (same scene, same parameters, all files there) is reused as it is unless
    ``force``. Any other non-empty folder is refused unless ``force``; with ``force`` only
    ``images/``, ``gt/`` and ``scene.json`` in it are replaced.

    Raises:
        SampleSceneError: unknown scene name, unusable or foreign output folder.
    """
    t0 = time.perf_counter()
    spec = variant(get_scene(name), num_views, size_px, layout)
    out_dir = Path(out_dir)
    target = out_dir.absolute()
    meta = scene_metadata(spec)
    state = _inspect(target, meta)
    rig = spec.rig

    def summary(reused: bool) -> SceneSummary:
        return SceneSummary(
            name=spec.name,
            out_dir=out_dir,
            num_views=rig.num_views,
            width_px=rig.width_px,
            height_px=rig.height_px,
            wall_time_s=time.perf_counter() - t0,
            reused=reused,
        )

    if state == "foreign" and not force:
        raise SampleSceneError(
            f"output folder {out_dir} is not empty and holds no sample scene; "
            "choose another folder or use --force"
        )
    if state == "same" and not force:
        logger.debug("%s already holds the sample scene %r; nothing to do", out_dir, spec.name)
        return summary(reused=True)

    # A new folder is built beside its final place and renamed; an existing one is updated
    # from a temporary folder inside it (same file system, and only out_dir must be writable).
    tmp_parent = target.parent if state in ("missing", "empty") else target
    try:
        tmp_parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".mvs-sample-", suffix=".tmp", dir=tmp_parent))
    except OSError as exc:
        raise SampleSceneError(
            f"cannot create output folder {out_dir}: {exc.strerror or exc}"
        ) from None
    try:
        try:
            _render_into(spec, meta, tmp)
        except OSError as exc:
            raise SampleSceneError(
                f"cannot write the sample scene to {out_dir}: {exc.strerror or exc}"
            ) from None
        _install(tmp, target, out_dir, state)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    result = summary(reused=False)
    logger.debug(
        "wrote sample scene %r (%d views, %dx%d) to %s in %.1f s",
        spec.name,
        rig.num_views,
        rig.width_px,
        rig.height_px,
        out_dir,
        result.wall_time_s,
    )
    return result


# ---------------------------------------------------------------------- output folder


def _inspect(out_dir: Path, meta: dict[str, Any]) -> str:
    """Classify ``out_dir``: "missing", "empty", "same", "ours" (other scene) or "foreign"."""
    if not out_dir.exists():
        return "missing"
    if not out_dir.is_dir():
        raise SampleSceneError(f"output folder {out_dir} exists and is not a folder")
    try:
        entries = list(out_dir.iterdir())
    except OSError as exc:
        raise SampleSceneError(
            f"cannot read output folder {out_dir}: {exc.strerror or exc}"
        ) from None
    if not entries:
        return "empty"
    try:
        old = json.loads((out_dir / SCENE_JSON).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return "foreign"
    if not isinstance(old, dict) or old.get("generator") != GENERATOR:
        return "foreign"
    if old == json.loads(json.dumps(meta)) and all(
        p.is_file() for p in _expected_files(out_dir, meta)
    ):
        return "same"
    return "ours"


def _expected_files(out_dir: Path, meta: dict[str, Any]) -> list[Path]:
    names: list[str] = meta["images"]
    files = [out_dir / "images" / n for n in names]
    files += [out_dir / "gt" / "depth" / f"{n}.npz" for n in names]
    files += [out_dir / "gt" / "sparse" / f for f in ("cameras.txt", "images.txt", "points3D.txt")]
    files.append(out_dir / "gt" / "mesh.ply")
    return files


def _install(tmp: Path, out_dir: Path, shown: Path, state: str) -> None:
    """Move the finished scene in ``tmp`` to ``out_dir`` (``shown``: its name in messages)."""
    try:
        if state in ("missing", "empty"):
            if state == "empty":
                out_dir.rmdir()
            os.replace(tmp / "scene", out_dir)
            return
        # Replace our entries one by one; scene.json goes first and comes back last, so a
        # half-replaced folder never looks complete.
        trash = tmp / "old"
        trash.mkdir()
        with contextlib.suppress(FileNotFoundError):
            os.replace(out_dir / SCENE_JSON, trash / SCENE_JSON)
        for entry in ("images", "gt"):
            if (out_dir / entry).exists() or (out_dir / entry).is_symlink():
                os.replace(out_dir / entry, trash / entry)
            os.replace(tmp / "scene" / entry, out_dir / entry)
        os.replace(tmp / "scene" / SCENE_JSON, out_dir / SCENE_JSON)
    except OSError as exc:
        raise SampleSceneError(
            f"cannot write output folder {shown}: {exc.strerror or exc}"
        ) from None


# ---------------------------------------------------------------------- rendering


def _render_into(spec: SceneSpec, meta: dict[str, Any], tmp: Path) -> None:
    from mvs_cli.sample.render import SceneRenderer

    root = tmp / "scene"
    (root / "images").mkdir(parents=True)
    (root / "gt" / "depth").mkdir(parents=True)
    (root / "gt" / "sparse").mkdir(parents=True)
    renderer = SceneRenderer(spec)
    poses = camera_poses(spec)
    names = spec.image_names()
    for i, ((R, t), name) in enumerate(zip(poses, names, strict=True)):
        t_view = time.perf_counter()
        rgb, depth = renderer.render(R, t)
        _write_png(root / "images" / name, rgb)
        _write_npz(root / "gt" / "depth" / f"{name}.npz", depth=depth)
        logger.debug(
            "view %d/%d %s: %.2f s, %.0f%% surface",
            i + 1,
            len(names),
            name,
            time.perf_counter() - t_view,
            100.0 * float((depth > 0).mean()),
        )
    _write_colmap_text(root / "gt" / "sparse", spec, poses)
    _write_mesh(root / "gt" / "mesh.ply", spec)
    text = json.dumps(meta, indent=2, sort_keys=True) + "\n"
    (root / SCENE_JSON).write_text(text, encoding="utf-8")


def _write_png(path: Path, rgb: NDArray[np.uint8]) -> None:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise OSError(f"PNG encoding failed for {path}")
    path.write_bytes(buf.tobytes())


def _write_npz(path: Path, **arrays: NDArray[Any]) -> None:
    """Like ``np.savez_compressed`` but with fixed zip timestamps (identical bytes on rerun)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())


def _quat_wxyz(R: FloatArray) -> FloatArray:
    """Unit quaternion ``(w, x, y, z)`` of the rotation matrix ``R``, with ``w >= 0``."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return -q if q[0] < 0 else q


def _write_colmap_text(
    folder: Path, spec: SceneSpec, poses: list[tuple[FloatArray, FloatArray]]
) -> None:
    """COLMAP text model: one PINHOLE camera (id 1), images with ``cam_from_world``, no points."""
    rig = spec.rig
    K = rig.intrinsics()
    cams = (
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        "# Number of cameras: 1\n"
        f"1 PINHOLE {rig.width_px} {rig.height_px} "
        f"{_num(K[0, 0])} {_num(K[1, 1])} {_num(K[0, 2])} {_num(K[1, 2])}\n"
    )
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(poses)}, mean observations per image: 0",
    ]
    for image_id, ((R, t), name) in enumerate(zip(poses, spec.image_names(), strict=True), 1):
        q = _quat_wxyz(R)
        vals = " ".join(_num(v) for v in (*q, *t))
        lines.append(f"{image_id} {vals} 1 {name}")
        lines.append("")
    points = (
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 0, mean track length: 0\n"
    )
    (folder / "cameras.txt").write_text(cams, encoding="utf-8")
    (folder / "images.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    (folder / "points3D.txt").write_text(points, encoding="utf-8")


def _write_mesh(path: Path, spec: SceneSpec) -> None:
    """All parts as one triangle mesh (world frame, world units), binary PLY via trimesh."""
    import trimesh

    parts = build_parts(spec)
    vertices, faces, offset = [], [], 0
    for part in parts:
        vertices.append(part.vertices)
        faces.append(part.triangles + offset)
        offset += part.vertices.shape[0]
    mesh = trimesh.Trimesh(
        vertices=np.concatenate(vertices), faces=np.concatenate(faces), process=False
    )
    data = mesh.export(file_type="ply")
    path.write_bytes(data if isinstance(data, bytes) else data.encode())


def _num(x: float) -> str:
    """Shortest repr that reads back to the same float64."""
    return repr(float(x))


def _jsonable(obj: Any) -> Any:
    """Tuples to lists, numpy scalars to Python numbers (for json.dumps)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj
