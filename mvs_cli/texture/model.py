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
    """The textured mesh: one atlas page or several, each face on one (``face_page``)."""

    vertices: np.ndarray  # (W, 3): one per atlas vertex
    faces: np.ndarray  # (F, 3)
    uv: np.ndarray  # (W, 2), v up (OBJ, glTF), in the page of the vertex's faces
    pages: list[np.ndarray]  # (H, W, 3) uint8 per page, row 0 at the top
    face_page: np.ndarray  # (F,) int
    counts: dict[str, Any] = field(default_factory=dict)

    @property
    def atlas_rgb(self) -> np.ndarray:
        """The first page (the only one for most meshes)."""
        return self.pages[0]

    def material_name(self, k: int) -> str:
        return MATERIAL if k == 0 else f"{MATERIAL}_{k}"

    def obj_text(self, mtl_name: str) -> str:
        """The OBJ: ``mtllib mtl_name``, the vertices and texture coordinates (one per atlas
        vertex, so ``f a/a b/b c/c``), and the faces grouped by page under ``usemtl``."""
        lines = [f"# mvs textured model: {len(self.faces)} faces, {len(self.pages)} page(s)",
                 f"mtllib {mtl_name}"]  # fmt: skip
        body = [
            _rows("v", self.vertices, "%.7g"),
            _rows("vt", self.uv, "%.7g"),
        ]
        for k in range(len(self.pages)):
            f = self.faces[self.face_page == k] + 1
            body.append(f"usemtl {self.material_name(k)}\n")
            body.append(_rows("f", np.repeat(f, 2, axis=1), "%d", "/", " "))
        return "\n".join(lines) + "\n" + "".join(body)

    def mtl_text(self, png_names: list[str]) -> str:
        """The MTL: one material per page, its diffuse map the page's PNG (a relative name)."""
        blocks = [
            f"newmtl {self.material_name(k)}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\n"
            f"map_Kd {name}\n"
            for k, name in enumerate(png_names)
        ]
        return "\n".join(blocks)

    def page_meshes(self) -> list[Any]:
        """One trimesh mesh per page, with its page as the material's image (for glTF)."""
        import trimesh
        from PIL import Image

        out = []
        for k, image in enumerate(self.pages):
            on = self.faces[self.face_page == k]
            used, local = np.unique(on, return_inverse=True)
            material = trimesh.visual.material.SimpleMaterial(
                image=Image.fromarray(image), diffuse=(255, 255, 255, 255),
                ambient=(255, 255, 255, 255), specular=(0, 0, 0, 255),
                name=self.material_name(k),
            )  # fmt: skip
            out.append(
                trimesh.Trimesh(
                    self.vertices[used],
                    local.reshape(-1, 3),
                    visual=trimesh.visual.TextureVisuals(uv=self.uv[used], material=material),
                    process=False,
                )  # fmt: skip
            )
        return out


def _rows(tag: str, values: np.ndarray, fmt: str, inner: str = " ", sep: str = " ") -> str:
    """Lines ``tag a b c`` of the rows of ``values`` (pairs joined by ``inner`` when given as
    (n, 2k): OBJ's ``f 1/1 2/2 3/3``)."""
    import io

    if len(values) == 0:
        return ""
    cols = values.shape[1]
    if inner != " ":
        row = sep.join(inner.join([fmt, fmt]) for _ in range(cols // 2))
    else:
        row = " ".join([fmt] * cols)
    buf = io.StringIO()
    np.savetxt(buf, values, fmt=f"{tag} {row}")
    return buf.getvalue()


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
    atlas = unwrap(vertices, faces, cfg.atlas_size_px, cfg.padding_px, density, cfg.atlas_max_pages)
    times["unwrap_s"] = time.perf_counter() - t
    sizes = " + ".join(f"{w} x {h}" for w, h in (atlas.size_of(k) for k in range(atlas.pages)))
    log.info(
        "texture: %d faces unwrapped into %d charts, atlas %s px (%.1f s)",
        len(faces), atlas.charts, sizes, times["unwrap_s"],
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
    pages, texels = [], 0
    for k in range(atlas.pages):  # a page at a time: one page's texel arrays in memory
        face_of, bary = rasterise(atlas, k)
        baked = bake(
            face_of, bary, vertices, faces, vertex_rgb, labels, views, load_photo,
            corrections, cfg.padding_px,
        )  # fmt: skip
        del face_of, bary
        pages.append(baked.rgb)
        texels += baked.texels
    times["bake_s"] = time.perf_counter() - t
    seen = labels >= 0
    patches = _patches(faces, labels)
    counts: dict[str, Any] = {
        "faces": int(len(faces)),
        "atlas_px": " + ".join(
            f"{w}x{h}" for w, h in (atlas.size_of(k) for k in range(atlas.pages))
        ),
        "atlas_pages": atlas.pages,
        "texels_per_unit": round(atlas.texels_per_unit, 3),
        "photo_texels_per_unit": round(density, 3),
        "charts": atlas.charts,
        "views_used": int(len(np.unique(labels[seen]))),
        "faces_unseen": int((~seen).sum()),
        "patches": patches,
        "views_rejected": dropped,
        "texels": texels,
        **{k: round(v, 2) for k, v in times.items()},
    }
    page = np.zeros(len(faces), np.int64) if atlas.page is None else atlas.page
    return TexturedMesh(
        vertices[atlas.vertex_of], atlas.faces, obj_uv(atlas.uv), pages, page, counts
    )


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
