"""The textured model, from a mesh and the registered photos: decimate, unwrap, choose a view per
face, level the seams, bake (:mod:`~mvs_cli.texture.atlas`, :mod:`~mvs_cli.texture.views`,
:mod:`~mvs_cli.texture.bake`), and the files: an OBJ with its MTL and PNG atlas, and a binary
glTF with the atlas embedded (glTF's y-up frame)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mvs_cli.texture.atlas import obj_uv, rasterise, unwrap
from mvs_cli.texture.bake import bake
from mvs_cli.texture.views import (
    Corrections,
    PhotoView,
    choose_views,
    consistent,
    face_candidates,
    seam_corrections,
)

log = logging.getLogger(__name__)

MATERIAL = "textured"  # the material's name, and so the atlas PNG's (``textured.png``)


@dataclass(frozen=True)
class TexturedMesh:
    vertices: np.ndarray  # (W, 3): one per atlas vertex
    faces: np.ndarray  # (F, 3)
    uv: np.ndarray  # (W, 2), v up (OBJ, glTF)
    atlas_rgb: np.ndarray  # (H, W, 3) uint8, row 0 at the top
    counts: dict[str, Any] = field(default_factory=dict)

    def trimesh(self) -> Any:
        import trimesh
        from PIL import Image

        material = trimesh.visual.material.SimpleMaterial(
            image=Image.fromarray(self.atlas_rgb),
            diffuse=(255, 255, 255, 255),
            ambient=(255, 255, 255, 255),
            specular=(0, 0, 0, 255),
            name=MATERIAL,
        )
        return trimesh.Trimesh(
            self.vertices, self.faces,
            visual=trimesh.visual.TextureVisuals(uv=self.uv, material=material), process=False,
        )  # fmt: skip


def decimated(mesh: Any, target_faces: int | None) -> Any:
    """``mesh`` (trimesh, vertex colours) decimated to about ``target_faces`` (None: as it is),
    cleaned again and its non-manifold vertices split (:mod:`mvs_cli.fusion.meshing`)."""
    from mvs_cli.fusion.meshing import clean_mesh, split_nonmanifold_vertices

    if target_faces is not None and len(mesh.faces) > target_faces:
        mesh, _ = clean_mesh(mesh, 0.0, 0, target_faces, fill_holes=False)  # mvs mesh filled them
    mesh, _ = split_nonmanifold_vertices(mesh)
    return mesh


def texture(
    vertices: np.ndarray,
    faces: np.ndarray,
    vertex_rgb: np.ndarray | None,
    views: list[PhotoView],
    load_photo: Callable[[int], np.ndarray],
    cfg: Any,
) -> TexturedMesh:
    """The textured mesh of ``vertices`` (V, 3), ``faces`` (F, 3) seen by ``views``, with the
    settings ``cfg`` (:class:`mvs_cli.config.TextureConfig`)."""
    from mvs_cli.o3d import open3d

    o3d = open3d()
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    times: dict[str, float] = {}
    t = time.perf_counter()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    cands = face_candidates(vertices, faces, views, cfg.max_view_angle_deg, scene)
    keep = consistent(cands, len(faces), cfg.outlier_rgb)
    dropped = int((~keep).sum())
    out = cands.select(~keep)  # the corners of those faces: their colour there is suspect
    suspect = np.column_stack([faces[out.face].ravel(), np.repeat(out.view, 3)])
    cands = cands.select(keep)
    labels = choose_views(cands, faces, cfg.smoothness)
    times["views_s"] = time.perf_counter() - t
    t = time.perf_counter()
    density = texel_density(vertices, faces, cands)
    atlas = unwrap(vertices, faces, cfg.atlas_size_px, cfg.padding_px, density)
    times["unwrap_s"] = time.perf_counter() - t
    log.info(
        "texture: %d faces unwrapped into %d charts, atlas %d x %d px (%.1f s)",
        len(faces), atlas.charts, atlas.width_px, atlas.height_px, times["unwrap_s"],
    )  # fmt: skip
    t = time.perf_counter()
    corrections = (
        seam_corrections(
            vertices,
            faces,
            labels,
            views,
            2 * cfg.outlier_rgb if cfg.outlier_rgb > 0 else None,
            suspect,
        )  # fmt: skip
        if cfg.level_seams
        else Corrections(np.zeros((0, 3), np.float32), np.full((len(faces), 3), -1))
    )
    times["level_s"] = time.perf_counter() - t
    t = time.perf_counter()
    face_of, bary = rasterise(atlas)
    baked = bake(
        atlas, face_of, bary, vertices, faces, vertex_rgb, labels, views, load_photo,
        corrections, cfg.padding_px,
    )  # fmt: skip
    del face_of, bary
    times["bake_s"] = time.perf_counter() - t
    seen = labels >= 0
    patches = _patches(faces, labels)
    counts: dict[str, Any] = {
        "faces": int(len(faces)),
        "atlas_px": f"{atlas.width_px}x{atlas.height_px}",
        "charts": atlas.charts,
        "views_used": int(len(np.unique(labels[seen]))),
        "faces_unseen": int((~seen).sum()),
        "patches": patches,
        "views_rejected": dropped,
        "texels": baked.texels,
        **{k: round(v, 2) for k, v in times.items()},
    }
    return TexturedMesh(vertices[atlas.vertex_of], atlas.faces, obj_uv(atlas.uv), baked.rgb, counts)


def texel_density(vertices: np.ndarray, faces: np.ndarray, cands: Any) -> float:
    """Texels per model unit that hold the surface at the resolution of its best photos: the
    square root of the pixels the faces have in the photos that see them largest over their
    area (0 when no photo sees any)."""
    best = np.zeros(len(faces))
    np.maximum.at(best, cands.face, cands.score)
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    seen = best > 0
    if not seen.any() or area[seen].sum() <= 0:
        return 0.0
    return float(np.sqrt(best[seen].sum() / area[seen].sum()))


def _patches(faces: np.ndarray, labels: np.ndarray) -> int:
    """Connected groups of faces that took the same view (edge-connected)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from mvs_cli.texture.views import edge_neighbours

    nbr = edge_neighbours(faces)
    f = np.repeat(np.arange(len(faces)), 3)
    g = nbr.ravel()
    same = (g >= 0) & (labels[f] == labels[np.maximum(g, 0)]) & (labels[f] >= 0)
    graph = coo_matrix((np.ones(same.sum()), (f[same], g[same])), shape=(len(faces),) * 2)
    n, comp = connected_components(graph, directed=False)
    return int(len(np.unique(comp[labels >= 0])))
