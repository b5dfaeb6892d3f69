"""The UV atlas: charts unwrapped and packed by xatlas, and the atlas's texels rasterised.

xatlas (the ``xatlas`` package, a binding of Jonathan Young's library) cuts the mesh (in spatial
blocks, :data:`BLOCK_FACES`) into charts, flattens each and packs them into atlas *pages* of at
most ``atlas_size_px`` on a side: one page where the charts fit in one at the photos' texel
density, else as many as they need, up to ``max_pages``, beyond which the density is lowered
(:func:`unwrap`). It holds the GIL for its whole run (seconds to minutes), so it runs in a child
process that the parent waits on in short steps: Ctrl-C stops the stage (and kills the child)
within a fraction of a second.

Conventions: ``uv`` is in [0, 1], ``u`` to the right and ``v`` *down* the atlas image (row
``v * height``), as the rasteriser uses them; :func:`obj_uv` turns them into OBJ's and glTF's
v-up coordinates (trimesh's).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numba as nb
import numpy as np

from mvs_cli.errors import AtlasError

log = logging.getLogger(__name__)

UNWRAP_TRIES = 4
POLL_S = 0.2  # how often the parent looks up from waiting for the child
PAGE_FILL = 0.5
"""The share of a page's texels that xatlas's charts are taken to fill (padding and packing
gaps), for the number of pages the surface needs at a density before unwrapping (measured: 0.55
to 0.65 on the bench-texture meshes; a lower guess only makes the estimate safe)."""
BLOCK_FACES = 5000
"""The mesh goes to xatlas in spatial blocks of at most this many faces (:func:`blocks`), packed
into one atlas: xatlas's chart growing is much faster on small meshes (50k faces: 25 s whole,
a few seconds in blocks), and it crashed (SIGSEGV) on some large smooth ones whole (an
82k-face sphere) and not in blocks. A block's edges are chart edges."""


@dataclass(frozen=True)
class Atlas:
    """The unwrapped mesh: ``vertex_of`` (W,) the mesh vertex of every atlas vertex (a mesh
    vertex on a chart seam has one per chart), ``faces`` (F, 3) the mesh's faces in atlas
    vertices (same order as the mesh's faces), ``uv`` (W, 2) in [0, 1] (v down), and the
    atlas image's size."""

    vertex_of: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    width_px: int
    height_px: int
    charts: int
    page: np.ndarray | None = None  # (F,) the page of each face; None: one page
    page_sizes: tuple[tuple[int, int], ...] = ()  # (width, height) per page; () for one page
    texels_per_unit: float = 0.0

    @property
    def pages(self) -> int:
        return max(1, len(self.page_sizes))

    def size_of(self, k: int) -> tuple[int, int]:
        """(width, height) of page ``k``."""
        return self.page_sizes[k] if self.page_sizes else (self.width_px, self.height_px)

    def faces_on(self, k: int) -> np.ndarray:
        """The faces on page ``k`` (indices into :attr:`faces`)."""
        if self.page is None:
            return np.arange(len(self.faces))
        return np.nonzero(self.page == k)[0]


def blocks(centres: np.ndarray, max_faces: int, max_extent: float = np.inf) -> np.ndarray:
    """A block number for every face (by its centre, ``centres`` (F, 3)): halved along the
    longest side of the block's bounding box at the median until no block has more than
    ``max_faces`` faces or a side longer than ``max_extent`` (but a block of one face).
    Vectorised over the blocks of each level."""
    block = np.zeros(len(centres), np.int64)
    while True:
        counts = np.bincount(block)
        order = np.argsort(block, kind="stable")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        c = centres[order]
        extent = np.maximum.reduceat(c, starts) - np.minimum.reduceat(c, starts)  # (B, 3)
        big = np.nonzero((counts > max_faces) | ((extent.max(axis=1) > max_extent) & (counts > 1)))[
            0
        ]
        if len(big) == 0:
            return np.unique(block, return_inverse=True)[1]
        n = int(block.max()) + 1
        for b in big:  # one split per oversized block and level
            at = order[starts[b] : starts[b] + counts[b]]
            axis = int(np.argmax(extent[b]))
            split = np.argsort(centres[at, axis], kind="stable")
            block[at[split[len(at) // 2 :]]] = n
            n += 1


def _unwrap_file(path: Path) -> None:  # pragma: no cover  (in the child process)
    import xatlas

    with np.load(path / "in.npz") as data:
        vertices, faces, block = data["vertices"], data["faces"], data["block"]
        size_px, padding_px = int(data["size_px"]), int(data["padding_px"])
        texels_per_unit = float(data["texels_per_unit"])
    atlas = xatlas.Atlas()
    parts = []
    for b in range(int(block.max()) + 1):
        at = np.nonzero(block == b)[0]
        used, local = np.unique(faces[at], return_inverse=True)
        atlas.add_mesh(vertices[used], local.reshape(-1, 3).astype(np.uint32))
        parts.append((at, used))
    chart_options = xatlas.ChartOptions()
    chart_options.max_iterations = 1  # xatlas's default; more: better charts, slower
    pack_options = xatlas.PackOptions()
    pack_options.resolution = size_px  # 0: one page as large as texels_per_unit makes it
    pack_options.texels_per_unit = texels_per_unit
    pack_options.padding = padding_px
    pack_options.bilinear = True
    atlas.generate(chart_options, pack_options)
    vertex_of, out_faces, uv = [], np.zeros_like(faces, dtype=np.int64), []
    page = np.zeros(len(faces), np.int64)
    offset = 0
    for i, (at, used) in enumerate(parts):
        vmapping, indices, uvs = atlas[i]
        indices = np.asarray(indices, np.int64).reshape(-1, 3)
        vertex_of.append(used[vmapping])
        out_faces[at] = indices + offset
        uv.append(uvs)
        if atlas.atlas_count > 1:
            vertex_page = np.asarray(atlas.get_mesh_vertex_assignment(i)[0], np.int64)
            page[at] = vertex_page[indices[:, 0]]  # a chart lies on one page
        offset += len(vmapping)
    np.savez(
        path / "out.npz", vertex_of=np.concatenate(vertex_of), faces=out_faces,
        uv=np.concatenate(uv), page=page,
        size=np.array([atlas.width, atlas.height, atlas.chart_count, atlas.atlas_count]),
        texels_per_unit=np.array(atlas.texels_per_unit),
    )  # fmt: skip


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    return float(
        0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    )


def unwrap(
    vertices: np.ndarray,
    faces: np.ndarray,
    size_px: int,
    padding_px: int,
    texels_per_unit: float = 0.0,
    max_pages: int = 1,
) -> Atlas:
    """The atlas of the mesh (``vertices`` (V, 3), ``faces`` (F, 3)) at ``texels_per_unit``
    texels per model unit (0: as many as fill one page), in pages of at most ``size_px`` on a
    side, ``padding_px`` texels between charts.

    The pages the surface needs at that density are estimated first (its area over
    :data:`PAGE_FILL` of a page); beyond ``max_pages`` the density is lowered to fit them. Where
    one page should do, the charts are packed into one page as small as they fit in; where that
    comes out larger than ``size_px`` (xatlas's packing is not exactly predictable), or more pages
    are needed, into pages of ``size_px`` (the last page cropped to its charts). More pages than
    ``max_pages`` (a bad estimate) lower the density and unwrap again; AtlasError after
    :data:`UNWRAP_TRIES` unwrappings."""
    area = surface_area(vertices, faces)
    if area <= 0:
        raise AtlasError("the mesh has no area to unwrap")
    page_texels = PAGE_FILL * float(size_px) ** 2
    density = float(texels_per_unit) if texels_per_unit > 0 else np.sqrt(page_texels / area)
    need = area * density**2 / page_texels
    if need > max_pages:
        log.info(
            "texture: the photos' %.1f texels per unit need about %.1f pages of %d px: %.1f "
            "to fit %d", density, need, size_px, density * np.sqrt(max_pages / need), max_pages,
        )  # fmt: skip
        density *= np.sqrt(max_pages / need)
        need = float(max_pages)
    paged = need > 1
    for _ in range(UNWRAP_TRIES):
        atlas = _unwrap_once(vertices, faces, size_px if paged else 0, padding_px, density)
        if not paged:
            longest = max(atlas.width_px, atlas.height_px)
            if longest <= size_px:
                return atlas
            log.info("texture: one page came out %d px, more than %d", longest, size_px)
            if max_pages > 1:
                paged = True
            else:
                density *= 0.98 * size_px / longest
        elif atlas.pages <= max_pages:
            return atlas
        else:
            log.info("texture: %d pages, more than %d", atlas.pages, max_pages)
            density *= 0.97 * np.sqrt(max_pages / atlas.pages)
    raise AtlasError(
        f"xatlas did not fit {len(faces)} faces into {max_pages} page(s) of {size_px} px in "
        f"{UNWRAP_TRIES} tries"
    )


def _unwrap_once(
    vertices: np.ndarray, faces: np.ndarray, size_px: int, padding_px: int, texels_per_unit: float
) -> Atlas:
    """One xatlas run, in a child process ``python -m mvs_cli.texture.atlas DIR`` that reads
    and writes its arrays in a temporary folder (see the module docstring). ``size_px`` 0: one
    page as large as the charts need; else pages of ``size_px``, the last cropped."""
    with tempfile.TemporaryDirectory(prefix="mvs-atlas-") as tmp:
        folder = Path(tmp)
        np.savez(
            folder / "in.npz",
            vertices=np.ascontiguousarray(vertices, np.float32),
            faces=np.ascontiguousarray(faces, np.uint32),
            block=blocks(np.asarray(vertices, np.float64)[np.asarray(faces)].mean(axis=1),
                         BLOCK_FACES, _max_block_extent(size_px, texels_per_unit)),
            size_px=size_px, padding_px=padding_px, texels_per_unit=texels_per_unit,
        )  # fmt: skip
        proc = subprocess.Popen(
            [sys.executable, "-m", "mvs_cli.texture.atlas", str(folder), str(os.getpid())],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )  # fmt: skip
        try:
            while proc.poll() is None:
                time.sleep(POLL_S)
        finally:
            if proc.poll() is None:  # Ctrl-C while xatlas runs
                proc.kill()
                proc.wait()
        err = proc.stderr.read().decode(errors="replace").strip() if proc.stderr else ""
        if proc.stderr:
            proc.stderr.close()
        if proc.returncode != 0 or not (folder / "out.npz").is_file():
            last = err.splitlines()[-1] if err else "no message"
            raise AtlasError(f"xatlas's process ended with status {proc.returncode}: {last}")
        with np.load(folder / "out.npz") as out:
            vmapping, indices, uvs, page = out["vertex_of"], out["faces"], out["uv"], out["page"]
            width, height, charts, pages = (int(x) for x in out["size"])
            density = float(out["texels_per_unit"])
    indices = np.asarray(indices, np.int64)
    if indices.shape != (len(faces), 3):
        raise AtlasError(f"xatlas returned {indices.shape} faces for {len(faces)}")
    uv = np.asarray(uvs, np.float64)
    if pages == 1 and size_px == 0:
        return Atlas(np.asarray(vmapping, np.int64), indices, uv, width, height, charts,
                     texels_per_unit=density)  # fmt: skip
    return _cropped(
        Atlas(np.asarray(vmapping, np.int64), indices, uv, width, height, charts,
              np.asarray(page, np.int64), ((width, height),) * pages, density),
        padding_px,
    )  # fmt: skip


def _max_block_extent(size_px: int, texels_per_unit: float) -> float:
    """Pages: the longest side of a block (model units) whose charts fit in 0.9 of a page at
    the density (a chart unrolled within a box spans at most about its diagonal, sqrt(3) its
    side). xatlas shrinks a chart larger than a page to fit it (a planar region is one chart
    whatever its size), which would lower the density there."""
    if size_px <= 0 or texels_per_unit <= 0:
        return float(np.inf)
    return 0.9 * size_px / (np.sqrt(3.0) * texels_per_unit)


def _cropped(atlas: Atlas, padding_px: int) -> Atlas:
    """Pages of ``size_px`` cut down to the texels their charts reach (plus the padding): the
    last page is often part-filled. Texture coordinates are scaled to the new sizes."""
    uv = atlas.uv.copy()
    sizes = []
    for k in range(atlas.pages):
        w, h = atlas.size_of(k)
        on = np.unique(atlas.faces[atlas.faces_on(k)])
        if len(on) == 0:
            sizes.append((1, 1))
            continue
        reach = uv[on].max(axis=0) * np.array([w, h])
        new_w = int(min(w, np.ceil(reach[0]) + padding_px))
        new_h = int(min(h, np.ceil(reach[1]) + padding_px))
        uv[on] *= np.array([w / new_w, h / new_h])
        sizes.append((new_w, new_h))
    w0, h0 = sizes[0]
    return dataclasses.replace(atlas, uv=uv, width_px=w0, height_px=h0, page_sizes=tuple(sizes))


def obj_uv(uv: np.ndarray) -> np.ndarray:
    """Texture coordinates with v up (OBJ, glTF through trimesh) from the atlas's v-down ones."""
    return np.column_stack([uv[:, 0], 1.0 - uv[:, 1]])


@nb.njit(cache=True)
def _rasterise(tri_px, width, height, face_of, bary):  # fmt: skip
    for f in range(tri_px.shape[0]):
        x0, y0 = tri_px[f, 0, 0], tri_px[f, 0, 1]
        x1, y1 = tri_px[f, 1, 0], tri_px[f, 1, 1]
        x2, y2 = tri_px[f, 2, 0], tri_px[f, 2, 1]
        det = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
        if abs(det) < 1e-12:
            continue
        lo_x = max(0, int(np.floor(min(x0, x1, x2))))
        hi_x = min(width - 1, int(np.ceil(max(x0, x1, x2))))
        lo_y = max(0, int(np.floor(min(y0, y1, y2))))
        hi_y = min(height - 1, int(np.ceil(max(y0, y1, y2))))
        for y in range(lo_y, hi_y + 1):
            py = y + 0.5
            for x in range(lo_x, hi_x + 1):
                px = x + 0.5
                b0 = ((y1 - y2) * (px - x2) + (x2 - x1) * (py - y2)) / det
                b1 = ((y2 - y0) * (px - x2) + (x0 - x2) * (py - y2)) / det
                b2 = 1.0 - b0 - b1
                if b0 < -1e-6 or b1 < -1e-6 or b2 < -1e-6:
                    continue
                face_of[y, x] = f
                bary[y, x, 0] = b0
                bary[y, x, 1] = b1
                bary[y, x, 2] = b2


def rasterise(atlas: Atlas, page: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Which face every texel of the atlas page ``page`` lies in (H, W) int32 (an index into
    the atlas's faces), -1 for none, and its barycentric coordinates there (H, W, 3) float32
    (weights of the face's three corners), for the texel centres."""
    w, h = atlas.size_of(page)
    on = atlas.faces_on(page)
    tri_px = atlas.uv[atlas.faces[on]] * np.array([w, h], np.float64)  # (f, 3, 2)
    local = np.full((h, w), -1, np.int32)
    bary = np.zeros((h, w, 3), np.float32)
    _rasterise(np.ascontiguousarray(tri_px), w, h, local, bary)
    face_of = np.where(local >= 0, on[np.maximum(local, 0)], -1).astype(np.int32)
    return face_of, bary


if __name__ == "__main__":  # pragma: no cover  (the child process of :func:`unwrap`)
    from mvs_cli.procs import die_with_parent

    die_with_parent(int(sys.argv[2]))  # a killed `mvs` leaves no xatlas running
    _unwrap_file(Path(sys.argv[1]))
