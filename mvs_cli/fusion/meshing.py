"""From a fused volume's marching-cubes surface to a clean, exportable mesh (trimesh).

Cleanup, in order: duplicate vertices merged, holes of three or four edges (marching-cubes
slivers at block seams) filled, connected components with fewer faces than
``min_component_fraction`` of the largest's dropped, optional Taubin smoothing (volume
preserving), optional quadric decimation (open3d) to a target face count, after which
degenerate and repeated faces and small components are dropped again. Then, just before export
(:func:`split_nonmanifold_vertices`), every non-manifold vertex (faces meeting there in two or
more fans that share no edge at it: block seams, dropped slivers, decimation) is split into one
vertex per fan, as texturing tools assume: OpenMVS's TextureMesh aborts with
``std::out_of_range`` on such a vertex when its fans land in different texture patches.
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


def vertex_fans(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The fans of a mesh's vertices: the corners ``3 f + k`` (vertex ``faces[f, k]``) of one
    vertex are in one fan when their faces are joined, around that vertex, by edges they
    share; a manifold vertex has one fan. Returns (fan of every corner, vertex of every fan),
    the fans numbered in the order of their vertices."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    corner_vertex = np.asarray(faces, dtype=np.int64).ravel()
    n = len(corner_vertex)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    # the three edges of every face as corner pairs (corner k to corner k + 1)
    c0 = np.arange(n)
    c1 = c0 - c0 % 3 + (c0 % 3 + 1) % 3
    a, b = corner_vertex, corner_vertex[c1]
    flip = a > b  # c_lo, c_hi: the edge's corners at its lower and its higher vertex
    c_lo, c_hi = np.where(flip, c1, c0), np.where(flip, c0, c1)
    key = np.minimum(a, b) * (corner_vertex.max() + 1) + np.maximum(a, b)
    order = np.argsort(key)
    same = key[order][1:] == key[order][:-1]
    e0, e1 = order[:-1][same], order[1:][same]  # an edge of two faces
    graph = coo_matrix(
        (np.ones(2 * len(e0), np.int8), (np.r_[c_lo[e0], c_hi[e0]], np.r_[c_lo[e1], c_hi[e1]])),
        shape=(n, n),
    )
    labels = connected_components(graph, directed=False)[1]
    corner_key = corner_vertex * n + labels
    order = np.argsort(corner_key)
    sorted_key = corner_key[order]
    first = np.r_[True, sorted_key[1:] != sorted_key[:-1]]
    fan_of_corner = np.empty(n, np.int64)
    fan_of_corner[order] = np.cumsum(first) - 1
    return fan_of_corner, sorted_key[first] // n


def split_nonmanifold_vertices(mesh):
    """Give every fan of a non-manifold vertex but its first a vertex of its own (position and
    colour copied), so that no vertex joins faces that share no edge there; returns (mesh,
    vertices split)."""
    import trimesh

    fan_of_corner, fan_vertex = vertex_fans(mesh.faces)
    keep = np.r_[True, fan_vertex[1:] != fan_vertex[:-1]]  # a vertex's first fan keeps it
    if keep.all():
        return mesh, 0
    extra = fan_vertex[~keep]
    new_index = fan_vertex.copy()
    new_index[~keep] = len(mesh.vertices) + np.arange(len(extra))
    vertices = np.asarray(mesh.vertices)
    colours = np.asarray(mesh.visual.vertex_colors)
    split = trimesh.Trimesh(
        np.concatenate([vertices, vertices[extra]]),
        new_index[fan_of_corner].reshape(-1, 3),
        vertex_colors=np.concatenate([colours, colours[extra]]),
        process=False,
    )
    return split, len(np.unique(extra))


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
    fill_holes: bool = True,
):
    """The cleanup of the module docstring; returns (mesh, components dropped). ``fill_holes``
    False: a mesh already cleaned once (the texture stage's decimation) skips that step."""
    import trimesh

    if fill_holes:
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


def load_mesh_parts(path: Path, what: str = "mesh") -> list:
    """The meshes of a file trimesh reads, each as it is placed in the file's scene (one for
    most files; one per material of a multi-material OBJ or glTF), in the models' z-up frame;
    MeshReadError naming the file where it cannot be read."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshReadError(f"{what} {path} does not exist")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as e:  # trimesh raises many types on bad files
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise MeshReadError(f"cannot read {what} {path}: {first}") from None
    parts = loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]
    parts = [p for p in parts if isinstance(p, trimesh.Trimesh) and len(p.faces)]
    if not parts:
        raise MeshReadError(f"{what} {path} holds no triangles")
    if path.suffix.lower() in GLTF_SUFFIXES:  # back to the models' z-up frame
        for p in parts:
            p.apply_transform(np.linalg.inv(GLTF_FROM_MODEL))
    return parts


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
