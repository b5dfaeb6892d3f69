"""From a fused volume's marching-cubes surface to a clean, exportable mesh (trimesh).

Cleanup, in order: duplicate vertices merged, holes of three or four edges (marching-cubes
slivers at block seams) filled, connected components with fewer faces than
``min_component_fraction`` of the largest's dropped, optional Taubin smoothing (volume
preserving), optional quadric decimation (open3d) to a target face count, after which
degenerate and repeated faces and small components are dropped again.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvs_cli.errors import MeshReadError
from mvs_cli.o3d import open3d


@dataclass(frozen=True)
class MeshStats:
    vertices: int
    faces: int
    components: int
    watertight: bool
    dropped_components: int = 0


def face_components(mesh) -> np.ndarray:
    """Connected-component label of every face (faces sharing an edge are connected)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(mesh.faces)
    adj = mesh.face_adjacency
    if n == 0:
        return np.zeros(0, np.int64)
    graph = coo_matrix((np.ones(len(adj)), (adj[:, 0], adj[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def build_mesh(vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray):
    """A trimesh of (V, 3) vertices, (F, 3) faces, (V, 3) uint8 colours, duplicates merged
    and degenerate faces dropped."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, vertex_colors=colours, process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    return mesh


def drop_small_components(mesh, min_fraction: float) -> int:
    """Remove components with fewer faces than ``min_fraction`` of the largest's; returns
    how many were removed."""
    if len(mesh.faces) == 0 or min_fraction <= 0:
        return 0
    labels = face_components(mesh)
    sizes = np.bincount(labels)
    keep_label = sizes >= min_fraction * sizes.max()
    mesh.update_faces(keep_label[labels])
    mesh.remove_unreferenced_vertices()
    return int((~keep_label).sum())


def decimate(mesh, target_faces: int | None):
    """Quadric decimation (open3d) to about ``target_faces`` faces, colours kept."""
    import trimesh

    if target_faces is None or len(mesh.faces) <= target_faces:
        return mesh
    o3d = open3d()
    legacy = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, dtype=np.int32)),
    )
    rgb = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.float64) / 255.0
    legacy.vertex_colors = o3d.utility.Vector3dVector(rgb)
    out = legacy.simplify_quadric_decimation(int(target_faces))
    colours = np.clip(np.round(np.asarray(out.vertex_colors) * 255), 0, 255).astype(np.uint8)
    return trimesh.Trimesh(
        np.asarray(out.vertices), np.asarray(out.triangles), vertex_colors=colours, process=True
    )


def clean_mesh(
    mesh,
    min_component_fraction: float,
    smooth_iterations: int = 0,
    target_faces: int | None = None,
):
    """The cleanup of the module docstring; returns (mesh, components dropped)."""
    import trimesh

    trimesh.repair.fill_holes(mesh)
    dropped = drop_small_components(mesh, min_component_fraction)
    if smooth_iterations > 0 and len(mesh.faces):
        trimesh.smoothing.filter_taubin(mesh, iterations=int(smooth_iterations))
    if target_faces is not None and len(mesh.faces) > target_faces:
        # decimation collapses edges into slivers, lone triangles and faces touching the mesh
        # at a vertex only: the same cleanup again
        mesh = decimate(mesh, target_faces)
        mesh.update_faces(mesh.nondegenerate_faces())
        mesh.update_faces(mesh.unique_faces())
        mesh.remove_unreferenced_vertices()
        dropped += drop_small_components(mesh, min_component_fraction)
    return mesh, dropped


def mesh_stats(mesh, dropped: int = 0) -> MeshStats:
    comps = int(face_components(mesh).max() + 1) if len(mesh.faces) else 0
    return MeshStats(len(mesh.vertices), len(mesh.faces), comps, bool(mesh.is_watertight), dropped)


GLTF_FROM_MODEL = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])
"""glTF's frame from the model's: glTF puts +y up, the models are z up (``mvs sfm``'s upright
models, the sample scenes): (x, y, z) -> (x, z, -y)."""

GLTF_SUFFIXES = (".glb", ".gltf")


def export_mesh(mesh, path: Path) -> None:
    """Write ``mesh`` (format from the suffix: .ply binary, .obj, .glb) atomically; a glTF
    file gets glTF's y-up frame (:data:`GLTF_FROM_MODEL`)."""
    from mvs_cli.atomic import atomic_path

    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    with atomic_path(path, keep_suffix=True) as tmp:
        if fmt == "obj":
            tmp.write_text(mesh.export(file_type="obj", include_color=True, include_normals=False))
        elif path.suffix.lower() in GLTF_SUFFIXES:
            turned = mesh.copy()
            turned.apply_transform(GLTF_FROM_MODEL)
            turned.export(tmp, file_type=fmt)
        else:
            mesh.export(tmp, file_type=fmt)


def load_mesh(path: Path, what: str = "mesh"):
    """A triangle mesh from a file trimesh reads (scenes are concatenated); MeshReadError
    naming the file otherwise."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshReadError(f"{what} {path} does not exist")
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types on bad files
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise MeshReadError(f"cannot read {what} {path}: {first}") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshReadError(f"{what} {path} holds no triangles")
    if path.suffix.lower() in GLTF_SUFFIXES:  # back to the models' z-up frame
        loaded.apply_transform(np.linalg.inv(GLTF_FROM_MODEL))
    return loaded
