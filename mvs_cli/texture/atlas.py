"""The UV atlas: charts unwrapped and packed by xatlas, and the atlas's texels rasterised.

xatlas (the ``xatlas`` package, a binding of Jonathan Young's library) cuts the mesh (in spatial
blocks, :data:`BLOCK_FACES`) into charts, flattens each and packs them into one atlas of at most
``atlas_size_px`` on a side. It holds the GIL for its whole run (seconds to tens of seconds), so
it runs in a child process that the
parent waits on in short steps: Ctrl-C stops the stage (and kills the child) within a fraction
of a second.

Conventions: ``uv`` is in [0, 1], ``u`` to the right and ``v`` *down* the atlas image (row
``v * height``), as the rasteriser uses them; :func:`obj_uv` turns them into OBJ's and glTF's
v-up coordinates (trimesh's).
"""

from __future__ import annotations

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

POLL_S = 0.2  # how often the parent looks up from waiting for the child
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


def blocks(centres: np.ndarray, max_faces: int) -> np.ndarray:
    """A block number for every face (by its centre, ``centres`` (F, 3)): halved along the
    longest side of the block's bounding box at the median until no block has more than
    ``max_faces`` faces. Vectorised over the blocks of each level."""
    block = np.zeros(len(centres), np.int64)
    while True:
        counts = np.bincount(block)
        big = np.nonzero(counts > max_faces)[0]
        if len(big) == 0:
            return np.unique(block, return_inverse=True)[1]
        n = int(block.max()) + 1
        for b in big:  # one split per oversized block and level: at most log2(F) levels
            at = np.nonzero(block == b)[0]
            c = centres[at]
            axis = int(np.argmax(c.max(axis=0) - c.min(axis=0)))
            order = np.argsort(c[:, axis], kind="stable")
            block[at[order[len(at) // 2 :]]] = n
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
    pack_options.resolution = size_px  # 0: as large as texels_per_unit makes it
    pack_options.texels_per_unit = texels_per_unit  # 0: as many as fill size_px
    pack_options.padding = padding_px
    pack_options.bilinear = True
    atlas.generate(chart_options, pack_options)
    if atlas.atlas_count != 1:
        (path / "error.txt").write_text(f"xatlas made {atlas.atlas_count} atlas pages, not 1")
        return
    vertex_of, out_faces, uv = [], np.zeros_like(faces, dtype=np.int64), []
    offset = 0
    for i, (at, used) in enumerate(parts):
        vmapping, indices, uvs = atlas[i]
        vertex_of.append(used[vmapping])
        out_faces[at] = np.asarray(indices, np.int64) + offset
        uv.append(uvs)
        offset += len(vmapping)
    np.savez(
        path / "out.npz", vertex_of=np.concatenate(vertex_of), faces=out_faces,
        uv=np.concatenate(uv), size=np.array([atlas.width, atlas.height, atlas.chart_count]),
    )  # fmt: skip


def unwrap(
    vertices: np.ndarray,
    faces: np.ndarray,
    size_px: int,
    padding_px: int,
    texels_per_unit: float = 0.0,
) -> Atlas:
    """The atlas of the mesh (``vertices`` (V, 3), ``faces`` (F, 3)) at ``texels_per_unit``
    texels per model unit (0: as many as fill ``size_px``), at most ``size_px`` on a side, with
    ``padding_px`` texels between charts. An atlas that comes out larger is made again at the
    density that fits (xatlas's packing is not exactly predictable: at most twice), and last
    packed into ``size_px`` whatever the density."""
    density = float(texels_per_unit)
    for _ in range(3 if density > 0 else 0):
        atlas = _unwrap_once(vertices, faces, 0, padding_px, density)
        longest = max(atlas.width_px, atlas.height_px)
        if longest <= size_px:
            return atlas
        density *= 0.98 * size_px / longest
    return _unwrap_once(vertices, faces, size_px, padding_px, 0.0)


def _unwrap_once(
    vertices: np.ndarray, faces: np.ndarray, size_px: int, padding_px: int, texels_per_unit: float
) -> Atlas:
    """One xatlas run, in a child process ``python -m mvs_cli.texture.atlas DIR`` that reads
    and writes its arrays in a temporary folder (see the module docstring)."""
    with tempfile.TemporaryDirectory(prefix="mvs-atlas-") as tmp:
        folder = Path(tmp)
        np.savez(
            folder / "in.npz",
            vertices=np.ascontiguousarray(vertices, np.float32),
            faces=np.ascontiguousarray(faces, np.uint32),
            block=blocks(np.asarray(vertices, np.float64)[np.asarray(faces)].mean(axis=1),
                         BLOCK_FACES),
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
        if (folder / "error.txt").is_file():
            raise AtlasError((folder / "error.txt").read_text())
        if proc.returncode != 0 or not (folder / "out.npz").is_file():
            last = err.splitlines()[-1] if err else "no message"
            raise AtlasError(f"xatlas's process ended with status {proc.returncode}: {last}")
        with np.load(folder / "out.npz") as out:
            vmapping, indices, uvs = out["vertex_of"], out["faces"], out["uv"]
            width, height, charts = (int(x) for x in out["size"])
    indices = np.asarray(indices, np.int64)
    if indices.shape != (len(faces), 3):
        raise AtlasError(f"xatlas returned {indices.shape} faces for {len(faces)}")
    return Atlas(
        np.asarray(vmapping, np.int64), indices, np.asarray(uvs, np.float64),
        width, height, charts,
    )  # fmt: skip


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


def rasterise(atlas: Atlas) -> tuple[np.ndarray, np.ndarray]:
    """Which face every texel of the atlas image lies in (H, W) int32, -1 for none, and its
    barycentric coordinates there (H, W, 3) float32 (weights of the face's three corners), for
    the texel centres."""
    h, w = atlas.height_px, atlas.width_px
    tri_px = atlas.uv[atlas.faces] * np.array([w, h], np.float64)  # (F, 3, 2)
    face_of = np.full((h, w), -1, np.int32)
    bary = np.zeros((h, w, 3), np.float32)
    _rasterise(np.ascontiguousarray(tri_px), w, h, face_of, bary)
    return face_of, bary


if __name__ == "__main__":  # pragma: no cover  (the child process of :func:`unwrap`)
    from mvs_cli.procs import die_with_parent

    die_with_parent(int(sys.argv[2]))  # a killed `mvs` leaves no xatlas running
    _unwrap_file(Path(sys.argv[1]))
