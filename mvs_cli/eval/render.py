"""Photometric check of a mesh, needing no ground truth: ``mvs render-eval WS [--mesh FILE]``.

The mesh (vertex-coloured, or textured through UVs: anything trimesh reads) is rendered into
every registered photo of the workspace's largest model, through that photo's own camera
(intrinsics and lens distortion: the ray of pixel ``(x, y)`` is ``camera.cam_from_img``, COLMAP's
pixel centres at ``+0.5``) and pose, by CPU ray casting (open3d's ``RaycastingScene``: the first
surface a ray hits is the one seen). The colour at a hit is the barycentric interpolation of the
vertex colours, or the texture sampled bilinearly at the interpolated UV.

Per view: the share of the photo's pixels the mesh covers, and the PSNR of the render against the
photo over those pixels (8-bit RGB, all three channels):
``PSNR = 10 log10(255^2 / MSE)``. The mean over views pools every covered pixel of every view (one
MSE), so a view the mesh barely covers weighs little. The photos are read as ``mvs features`` read
them (EXIF orientation applied), at full size or downscaled to ``max_size_px`` (the rays then go
through the full-size pixel positions of the downscaled pixels' centres).
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mvs_cli.errors import MissingInputError
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)

RAYS_PER_BATCH = 1 << 20  # rays cast at once: bounds the memory of a 12 MP view (about 60 MB)
FORMAT = 1  # of render.json


@dataclass(frozen=True)
class SurfaceColours:
    """What colour a mesh has at a point of a face: per-vertex colours ``vertex_rgb`` (V, 3),
    or per-vertex texture coordinates ``uv`` (V, 2; v up, as in OBJ and glTF through trimesh)
    into ``texture`` (H, W, 3), or into one of ``textures`` (a textured model of several atlas
    pages) by ``face_texture`` (F,); all float, 0-255. None of them: a neutral grey."""

    vertex_rgb: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    textures: tuple[np.ndarray, ...] = ()
    face_texture: np.ndarray | None = None

    def at(self, faces: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """(n, 3) colours at the points ``bary`` (n, 2; Embree's (u, v): p = (1 - u - v) p0 +
        u p1 + v p2) of the faces ``tri`` (n,)."""
        w = np.column_stack([1.0 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]])
        corners = faces[tri]  # (n, 3) vertex indices
        if self.uv is not None and self.textures and self.face_texture is not None:
            uv = np.einsum("nk,nkc->nc", w, self.uv[corners])
            out = np.empty((len(tri), 3))
            page = self.face_texture[tri]
            for k, texture in enumerate(self.textures):
                on = page == k
                out[on] = sample_bilinear(texture, uv[on])
            return out
        if self.uv is not None and self.texture is not None:
            uv = np.einsum("nk,nkc->nc", w, self.uv[corners])
            return sample_bilinear(self.texture, uv)
        if self.vertex_rgb is not None:
            return np.einsum("nk,nkc->nc", w, self.vertex_rgb[corners])
        return np.full((len(tri), 3), 128.0)


def sample_bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``texture`` (H, W, C) at texture coordinates ``uv`` (n, 2): u to the right, v up, (0, 0)
    the bottom-left corner of the image and (1, 1) the top-right; clamped at the border."""
    h, w = texture.shape[:2]
    x = np.clip(uv[:, 0] * w - 0.5, 0.0, w - 1.0)
    y = np.clip((1.0 - uv[:, 1]) * h - 0.5, 0.0, h - 1.0)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    t = texture.astype(np.float64, copy=False)
    top = t[y0, x0] * (1 - fx) + t[y0, x1] * fx
    bottom = t[y1, x0] * (1 - fx) + t[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray, SurfaceColours]:
    """(vertices (V, 3), faces (F, 3), colours) of the mesh file ``path`` (PLY, OBJ with its
    MTL and textures, GLB, ...); MeshReadError naming the file where it cannot be read."""
    from mvs_cli.fusion.meshing import load_mesh, load_mesh_parts

    parts = load_mesh_parts(Path(path))  # a glTF file comes back in the models' z-up frame
    if len(parts) > 1 and all(_image_of(p.visual) is not None for p in parts):
        return _pages(parts)  # a textured model of several atlas pages: each its own texture
    # one part: that mesh, not read a second time; several of other kinds: concatenated
    mesh = parts[0] if len(parts) == 1 else load_mesh(Path(path))
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    visual = mesh.visual
    image = _image_of(visual)
    if image is not None:
        texture = np.asarray(image.convert("RGB"), np.float64)
        return vertices, faces, SurfaceColours(uv=np.asarray(visual.uv), texture=texture)
    if getattr(visual, "kind", None) == "vertex":
        rgb = np.asarray(visual.vertex_colors, np.float64)[:, :3]
        return vertices, faces, SurfaceColours(vertex_rgb=rgb)
    log.warning("%s has no colours: it is rendered grey", path)
    return vertices, faces, SurfaceColours()


def _image_of(visual: Any) -> Any:
    """The texture image (PIL) of a trimesh visual with texture coordinates, else None."""
    if getattr(visual, "kind", None) != "texture" or getattr(visual, "uv", None) is None:
        return None
    image = getattr(visual.material, "image", None)
    if image is None:  # a PBR material (glTF) keeps it as its base colour texture
        image = getattr(visual.material, "baseColorTexture", None)
    return image


def _pages(parts: list[Any]) -> tuple[np.ndarray, np.ndarray, SurfaceColours]:
    """One mesh of the textured parts (one per atlas page), each face keeping its page."""
    vertices, faces, uv, page, textures = [], [], [], [], []
    offset = 0
    for k, part in enumerate(parts):
        vertices.append(np.asarray(part.vertices, np.float64))
        faces.append(np.asarray(part.faces, np.int64) + offset)
        uv.append(np.asarray(part.visual.uv, np.float64))
        page.append(np.full(len(part.faces), k))
        textures.append(np.asarray(_image_of(part.visual).convert("RGB"), np.float64))
        offset += len(part.vertices)
    colours = SurfaceColours(
        uv=np.concatenate(uv), textures=tuple(textures), face_texture=np.concatenate(page)
    )
    return np.concatenate(vertices), np.concatenate(faces), colours


class MeshRenderer:
    """Renders one mesh into cameras (build once, then :meth:`render` per view)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, colours: SurfaceColours):
        from mvs_cli.o3d import open3d

        o3d = open3d()
        self._o3d = o3d
        self.faces = np.asarray(faces, np.int64)
        self.colours = colours
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.asarray(vertices, np.float32)),
            o3d.core.Tensor(self.faces.astype(np.uint32)),
        )

    def render(
        self, camera: Any, cam_from_world: np.ndarray, size_px: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) float 0-255, covered (H, W) bool) of the image of ``size_px`` (W, H)
        seen by the pycolmap ``camera`` (its own size may differ: the image is then a scaled
        copy of it) at ``cam_from_world`` (3, 4)."""
        w, h = size_px
        sx, sy = camera.width / w, camera.height / h
        R, t = cam_from_world[:, :3], cam_from_world[:, 3]
        centre = (-R.T @ t).astype(np.float32)
        rgb = np.zeros((h * w, 3), np.float64)
        covered = np.zeros(h * w, bool)
        rows_per_batch = max(1, RAYS_PER_BATCH // w)
        xs = (np.arange(w) + 0.5) * sx
        for r0 in range(0, h, rows_per_batch):
            r1 = min(h, r0 + rows_per_batch)
            ys = (np.arange(r0, r1) + 0.5) * sy
            gx, gy = np.meshgrid(xs, ys)
            xy = np.column_stack([gx.ravel(), gy.ravel()])
            normalised = np.asarray(camera.cam_from_img(xy), np.float64)
            dirs = np.column_stack([normalised, np.ones(len(xy))]) @ R  # R^T d, row-wise
            rays = np.empty((len(xy), 6), np.float32)
            rays[:, :3] = centre
            rays[:, 3:] = dirs
            hits = self.scene.cast_rays(self._o3d.core.Tensor(rays))
            t_hit = hits["t_hit"].numpy()
            hit = np.isfinite(t_hit) & np.all(np.isfinite(normalised), axis=1)
            tri = hits["primitive_ids"].numpy()[hit].astype(np.int64)
            bary = hits["primitive_uvs"].numpy()[hit].astype(np.float64)
            at = np.arange(r0 * w, r1 * w)[hit]
            rgb[at] = self.colours.at(self.faces, tri, bary)
            covered[at] = True
        return rgb.reshape(h, w, 3), covered.reshape(h, w)


def psnr_from_sse(sse: float, values: float) -> float:
    """PSNR (dB, peak 255) of a sum of squared errors over ``values`` samples; nan for no
    sample, inf for no error."""
    if values == 0:
        return float("nan")
    return float("inf") if sse == 0 else 10.0 * np.log10(255.0**2 * values / sse)


def squared_error(render: np.ndarray, photo: np.ndarray, mask: np.ndarray) -> tuple[float, int]:
    """(sum of squared errors, number of samples) of ``render`` against ``photo`` over the
    pixels of ``mask``, all channels."""
    diff = render[mask] - photo[mask].astype(np.float64)
    return float(np.sum(diff**2)), int(diff.size)


def psnr_db(render: np.ndarray, photo: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB, peak 255) of ``render`` against ``photo`` over the pixels of ``mask``, all
    channels; nan where the mask is empty, inf where they agree exactly."""
    return psnr_from_sse(*squared_error(render, photo, mask))


@dataclass(frozen=True)
class ViewRender:
    """One photo: the mesh's PSNR over the pixels it covers, the share it covers."""

    name: str
    width_px: int
    height_px: int
    covered_fraction: float
    psnr_db: float
    sse: float  # the sum of squared errors over the covered pixels and channels (for the mean)


@dataclass(frozen=True)
class RenderScores:
    """``mvs render-eval``'s result: per view, and pooled over every covered pixel."""

    mesh: str
    mesh_sha256: str
    views: list[ViewRender] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def mean_psnr_db(self) -> float:
        values = sum(round(v.covered_fraction * v.width_px * v.height_px) * 3 for v in self.views)
        return psnr_from_sse(sum(v.sse for v in self.views), values)

    @property
    def mean_covered_fraction(self) -> float:
        return float(np.mean([v.covered_fraction for v in self.views])) if self.views else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "mesh": self.mesh,
            "mesh_sha256": self.mesh_sha256,
            "mean_psnr_db": _finite(self.mean_psnr_db),
            "mean_covered_fraction": round(self.mean_covered_fraction, 4),
            "seconds": round(self.seconds, 2),
            "views": [
                {**asdict(v), "psnr_db": _finite(v.psnr_db), "sse": float(v.sse)}
                for v in self.views
            ],
        }


def _finite(x: float) -> float | None:
    return round(float(x), 3) if np.isfinite(x) else None


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def render_eval(
    ws: Workspace, mesh_path: Path | None = None, max_size_px: int | None = None
) -> RenderScores:
    """Render the mesh (``mesh_path``, by default ``WS/mesh/mesh.ply``) into every registered
    photo of ``ws``'s largest model and score it (see the module docstring)."""
    from mvs_cli.images import load_image, processing_size
    from mvs_cli.sfm.geometry import from_rigid
    from mvs_cli.stages.common import image_infos

    t0 = time.perf_counter()
    path = Path(mesh_path) if mesh_path is not None else ws.mesh_path
    if not path.is_file():
        how = "give --mesh FILE" if mesh_path is not None else f"run `mvs mesh {ws.root}` first"
        raise MissingInputError(f"no mesh {path}: {how}")
    _, rec = ws.load_sfm_model("render-eval")
    infos = image_infos(ws)
    if not infos:
        raise MissingInputError(
            f"the photos of {ws.root} are not where `mvs features` read them: "
            "`mvs render-eval` compares the mesh with them"
        )
    vertices, faces, colours = read_mesh(path)
    renderer = MeshRenderer(vertices, faces, colours)
    views = []
    for image_id in sorted(rec.reg_image_ids(), key=lambda i: rec.images[i].name):
        image = rec.images[image_id]
        info = infos.get(image.name)
        if info is None:
            log.warning("render-eval: %s is not in the image folder any more: left out", image.name)
            continue
        camera = rec.cameras[image.camera_id]
        size = (
            (camera.width, camera.height)
            if max_size_px is None
            else processing_size(camera.width, camera.height, max_size_px)
        )
        photo = load_image(info, max_size_px, gray=False)
        if photo.shape[1::-1] != tuple(size):
            photo = _resized(photo, size)
        render, covered = renderer.render(camera, from_rigid(image.cam_from_world()), size)
        sse, values = squared_error(render, photo, covered)
        views.append(
            ViewRender(
                image.name, size[0], size[1], float(covered.mean()),
                psnr_from_sse(sse, values), sse,
            )
        )  # fmt: skip
        log.info(
            "render-eval: %s %.2f dB over %.1f %% of its pixels",
            image.name, views[-1].psnr_db, 100 * views[-1].covered_fraction,
        )  # fmt: skip
    return RenderScores(str(path), file_sha256(path), views, seconds=time.perf_counter() - t0)


def _resized(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)


def format_scores(scores: RenderScores) -> str:
    """The table ``mvs render-eval`` prints: a row per view and the pooled mean."""
    rows = [f"{'view':<32} {'PSNR dB':>8} {'covered':>8}"]
    for v in scores.views:
        psnr = f"{v.psnr_db:8.2f}" if np.isfinite(v.psnr_db) else f"{'-':>8}"
        rows.append(f"{v.name:<32} {psnr} {100 * v.covered_fraction:7.1f}%")
    mean = scores.mean_psnr_db
    shown = f"{mean:8.2f}" if np.isfinite(mean) else f"{'-':>8}"
    rows.append(f"{'mean':<32} {shown} {100 * scores.mean_covered_fraction:7.1f}%")
    return "\n".join(rows)
