"""The TSDF volume: open3d's tensor ``VoxelBlockGrid`` on the CPU, updated by our own
confidence-weighted, chunked integration, one view at a time.

open3d holds the hashed blocks (``tsdf``, ``weight``, ``color`` per voxel), saves and loads
them, and extracts the zero level set (marching cubes) and the surface points. The update of
a view is ours (numpy on the voxels of the blocks its truncation band touches, in chunks of
``chunk_voxels``): each voxel is projected into the view, the z-depth of its pixel read, and
the signed distance ``depth - z`` (truncated to ``trunc`` and divided by it) averaged in with
the pixel's confidence as weight; voxels more than ``trunc`` behind the surface are left as
they are. Colours are averaged with the same weights (0-255, as open3d's extraction expects).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mvs_cli.atomic import atomic_path, atomic_write_text, check_free_space
from mvs_cli.errors import VolumeFileError
from mvs_cli.fusion.plan import BlockGrid, Chunk, Region
from mvs_cli.io.depthmap import DepthMap
from mvs_cli.o3d import open3d

VOLUME_FILE = "volume.npz"
SPEC_FILE = "volume.json"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class VolumeSpec:
    """What a volume was built with: voxel size (world units), block resolution (voxels),
    truncation (voxels), the region and the block lattice over it, and the block count."""

    voxel_size: float
    block_resolution: int
    trunc_voxels: float
    region: dict[str, Any]
    key_lo: tuple[int, int, int]
    key_hi: tuple[int, int, int]
    num_blocks: int
    format_version: int = FORMAT_VERSION
    chunk: int = 0  # this volume's place among the chunks the volume was fused in
    chunks: int = 1
    own_lo: tuple[int, int, int] | None = None  # the block keys [own_lo, own_hi) it meshes;
    own_hi: tuple[int, int, int] | None = None  # None: every block (one chunk)

    @property
    def trunc(self) -> float:
        return self.trunc_voxels * self.voxel_size

    @property
    def grid(self) -> BlockGrid:
        return BlockGrid(self.voxel_size, self.block_resolution, self.key_lo, self.key_hi)

    @classmethod
    def of(
        cls,
        grid: BlockGrid,
        region: Region,
        trunc_voxels: float,
        num_blocks: int,
        chunk: Chunk | None = None,
        chunks: int = 1,
    ):
        own = (
            {} if chunk is None or chunks == 1 else {"own_lo": chunk.own_lo, "own_hi": chunk.own_hi}
        )
        return cls(
            grid.voxel_size,
            grid.block_resolution,
            trunc_voxels,
            region.to_dict(),
            grid.key_lo,
            grid.key_hi,
            num_blocks,
            chunk=0 if chunk is None else chunk.index,
            chunks=chunks,
            **own,
        )

    def owns(self, points: np.ndarray) -> np.ndarray:
        """Which of ``points`` (N, 3) this chunk gives: those whose voxel cell (the voxel at
        the floor of their position, as open3d's extraction assigns cells to blocks) lies in
        one of its own blocks."""
        if self.own_lo is None or self.own_hi is None:
            return np.ones(len(points), bool)
        voxel = np.floor(np.asarray(points, np.float64) / self.voxel_size).astype(np.int64)
        key = np.floor_divide(voxel, self.block_resolution)
        return ((key >= np.asarray(self.own_lo)) & (key < np.asarray(self.own_hi))).all(axis=1)


def _local_voxels(res: int) -> tuple[np.ndarray, np.ndarray]:
    """(res^3, 3) voxel offsets inside a block and their flat index in open3d's layout
    (x fastest: ``i + res * (j + res * k)``)."""
    k, j, i = np.meshgrid(np.arange(res), np.arange(res), np.arange(res), indexing="ij")
    offsets = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1)
    return offsets, offsets[:, 0] + res * (offsets[:, 1] + res * offsets[:, 2])


class TsdfVolume:
    """A hashed TSDF volume whose blocks are all allocated up front (from the plan)."""

    def __init__(self, grid: Any, spec: VolumeSpec):
        self._grid = grid
        self.spec = spec
        self._offsets, self._flat = _local_voxels(spec.block_resolution)

    # ---- construction ----------------------------------------------------------------------
    @classmethod
    def create(cls, spec: VolumeSpec, codes: np.ndarray) -> TsdfVolume:
        """A volume with the blocks of ``codes`` (from :meth:`BlockGrid.codes_of`) allocated,
        every voxel at tsdf 1, weight 0, colour 0."""
        o3d = open3d()
        o3c = o3d.core
        grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=float(spec.voxel_size),
            block_resolution=int(spec.block_resolution),
            block_count=max(int(len(codes)), 1),
            device=o3c.Device("CPU:0"),
        )
        keys = spec.grid.keys_of(np.asarray(codes, dtype=np.int64))
        if len(keys):
            grid.hashmap().activate(o3c.Tensor(keys))
        vol = cls(grid, spec)
        vol._attr("tsdf")[...] = 1.0
        vol._attr("weight")[...] = 0.0
        vol._attr("color")[...] = 0.0
        return vol

    def _attr(self, name: str) -> np.ndarray:
        """A numpy view (shared memory) of an attribute: (capacity, res, res, res, C)."""
        return self._grid.attribute(name).numpy()

    @property
    def num_blocks(self) -> int:
        return int(self._grid.hashmap().size())

    @property
    def nbytes(self) -> int:
        return sum(self._attr(n).nbytes for n in ("tsdf", "weight", "color"))

    # ---- integration ------------------------------------------------------------------------
    def _buffer_indices(self, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(block keys, buffer indices) of the allocated blocks among ``codes``."""
        o3c = open3d().core
        keys = self.spec.grid.keys_of(codes)
        if len(keys) == 0:
            return keys, np.zeros(0, np.int64)
        buf, found = self._grid.hashmap().find(o3c.Tensor(keys))
        found = found.numpy().astype(bool)
        return keys[found], buf.numpy()[found].astype(np.int64)

    def integrate(
        self,
        view: DepthMap,
        codes: np.ndarray,
        colour: np.ndarray | None,
        chunk_voxels: int = 4_000_000,
    ) -> int:
        """Fuse one view into the blocks of ``codes``; ``colour``: (H, W, 3) uint8 or None.
        Returns the number of voxel updates."""
        keys, buf = self._buffer_indices(np.asarray(codes, dtype=np.int64))
        res = self.spec.block_resolution
        nvox = res**3
        vs = np.float32(self.spec.voxel_size)
        trunc = np.float32(self.spec.trunc)
        tsdf = self._attr("tsdf").reshape(-1)
        weight = self._attr("weight").reshape(-1)
        rgb = self._attr("color").reshape(-1, 3)
        R = view.cam_from_world[:, :3].astype(np.float32)
        t = view.cam_from_world[:, 3].astype(np.float32)
        K = view.K
        fx, fy, cx, cy = (np.float32(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        H, W = view.shape
        depth, conf = view.depth, view.confidence
        col_img = None if colour is None else colour.reshape(-1, 3)
        offsets = self._offsets.astype(np.int64)
        updates = 0
        per_chunk = max(1, chunk_voxels // nvox)
        for start in range(0, len(keys), per_chunk):
            kb = keys[start : start + per_chunk].astype(np.int64)
            bb = buf[start : start + per_chunk]
            ijk = (kb[:, None, :] * res + offsets[None]).reshape(-1, 3)
            world = ijk.astype(np.float32) * vs
            flat = (bb[:, None] * nvox + self._flat[None]).reshape(-1)
            cam = world @ R.T + t
            z = cam[:, 2]
            front = z > 1e-6
            zf = np.where(front, z, 1)
            col = np.floor(fx * cam[:, 0] / zf + cx).astype(np.int64)
            row = np.floor(fy * cam[:, 1] / zf + cy).astype(np.int64)
            sel = np.nonzero(front & (col >= 0) & (col < W) & (row >= 0) & (row < H))[0]
            pix = row[sel] * W + col[sel]
            d = depth.reshape(-1)[pix]
            sdf = d - z[sel]
            good = (d > 0) & (sdf >= -trunc)
            sel, pix, sdf = sel[good], pix[good], sdf[good]
            w_obs = conf.reshape(-1)[pix]
            keep = w_obs > 0
            sel, pix, sdf, w_obs = sel[keep], pix[keep], sdf[keep], w_obs[keep]
            idx = flat[sel]
            obs = np.minimum(sdf / trunc, 1.0)
            w_old = weight[idx]
            w_new = w_old + w_obs
            tsdf[idx] = (tsdf[idx] * w_old + obs * w_obs) / w_new
            if col_img is not None:
                c_obs = col_img[pix].astype(np.float32)
                rgb[idx] = (rgb[idx] * w_old[:, None] + c_obs * w_obs[:, None]) / w_new[:, None]
            weight[idx] = w_new
            updates += len(idx)
        return updates

    # ---- extraction -------------------------------------------------------------------------
    def extract_points(self, min_weight: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Surface points of the zero crossings: (N, 3) positions, (N, 3) uint8 colours,
        (N, 3) normals."""
        pcd = self._grid.extract_point_cloud(float(min_weight))
        if "positions" not in pcd.point or len(pcd.point.positions) == 0:
            z = np.zeros((0, 3))
            return z, z.astype(np.uint8), z
        xyz = pcd.point.positions.numpy().astype(np.float64)
        rgb = _colours(pcd.point.colors.numpy() if "colors" in pcd.point else None, len(xyz))
        nrm = pcd.point.normals.numpy() if "normals" in pcd.point else np.zeros_like(xyz)
        mine = self.spec.owns(xyz)  # a chunk: the points of its own blocks
        xyz, rgb, nrm = xyz[mine], rgb[mine], nrm[mine]
        order = np.lexsort((*rgb.T[::-1], *xyz.T[::-1]))  # open3d's order follows its hash map
        return xyz[order], rgb[order], nrm.astype(np.float64)[order]

    def extract_mesh(self, min_weight: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Marching cubes: (V, 3) vertices, (F, 3) int64 faces, (V, 3) uint8 colours."""
        mesh = self._grid.extract_triangle_mesh(float(min_weight))
        if "positions" not in mesh.vertex or len(mesh.vertex.positions) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.uint8)
        v = mesh.vertex.positions.numpy().astype(np.float64)
        f = mesh.triangle.indices.numpy().astype(np.int64)
        c = _colours(mesh.vertex.colors.numpy() if "colors" in mesh.vertex else None, len(v))
        if self.spec.own_lo is not None:  # a chunk: the triangles of its own blocks' cells
            f = f[self.spec.owns(v[f].mean(axis=1))]
            used, f = np.unique(f, return_inverse=True)
            v, c, f = v[used], c[used], f.reshape(-1, 3)
        return canonical_mesh(v, f, c)

    # ---- files ------------------------------------------------------------------------------
    def save(self, folder: Path) -> list[Path]:
        """``folder/volume.npz`` (open3d's format) and ``folder/volume.json`` (the spec), or
        ``volume_<k>.*`` for the chunk ``k`` > 0, each written under a temporary name and
        renamed; returns the two files."""
        data, spec = chunk_files(Path(folder), self.spec.chunk)
        # open3d aborts the process on a full disk: make sure the file fits first
        check_free_space(data, int(self.nbytes * 1.02) + (1 << 20))
        with atomic_path(data, keep_suffix=True) as tmp:
            self._grid.save(str(tmp))
        atomic_write_text(spec, json.dumps(asdict(self.spec), indent=2))
        return [data, spec]

    @classmethod
    def load(cls, folder: Path, chunk: int = 0) -> TsdfVolume:
        data_path, spec_path = chunk_files(Path(folder), chunk)
        try:
            data = json.loads(spec_path.read_text())
            for key in ("key_lo", "key_hi", "own_lo", "own_hi"):
                if data.get(key) is not None:
                    data[key] = tuple(data[key])
            spec = VolumeSpec(**data)
        except (OSError, ValueError, TypeError) as e:
            raise VolumeFileError(f"cannot read {spec_path}: {e}") from None
        if spec.chunk != chunk:
            raise VolumeFileError(f"{spec_path} is the spec of chunk {spec.chunk}, not {chunk}")
        if not data_path.is_file():
            raise VolumeFileError(f"{data_path} does not exist")
        try:
            grid = open3d().t.geometry.VoxelBlockGrid.load(str(data_path))
        except RuntimeError as e:
            why = " ".join(str(e).split()) or type(e).__name__  # open3d's are multi-line
            raise VolumeFileError(f"cannot read {data_path}: {why}") from None
        return cls(grid, spec)


def chunk_files(folder: Path, chunk: int) -> tuple[Path, Path]:
    """(volume data, spec) of the chunk ``chunk``: ``volume.npz`` / ``volume.json`` for the
    first (the only one of a volume that fits in memory), ``volume_<k>.*`` for the others."""
    if chunk == 0:
        return folder / VOLUME_FILE, folder / SPEC_FILE
    return folder / f"volume_{chunk}.npz", folder / f"volume_{chunk}.json"


def merge_meshes(
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The chunks' meshes as one: a vertex on a seam (the same position in two chunks, as
    marching cubes computes it from the same voxels) is one vertex; canonical order."""
    parts = [p for p in parts if len(p[1])]
    if not parts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.uint8)
    offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
    v = np.concatenate([p[0] for p in parts])
    c = np.concatenate([p[2] for p in parts])
    f = np.concatenate([p[1] + o for p, o in zip(parts, offsets, strict=True)])
    _, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
    return canonical_mesh(v[first], inverse.reshape(-1)[f], c[first])


def canonical_mesh(
    v: np.ndarray, f: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The same mesh in an order that depends on its geometry only: vertices sorted by
    position (then colour), each face turned to start at its lowest index (its winding kept),
    faces sorted. open3d's extraction lists blocks in its hash map's order, which changes from
    run to run; the clean-up after it (merges, small components, decimation) depends on the
    order, so without this the same volume could give meshes a few faces apart."""
    order = np.lexsort((*c.T[::-1], *v.T[::-1]))
    rank = np.empty(len(v), np.int64)
    rank[order] = np.arange(len(v))
    f = rank[f]
    if len(f):
        turn = np.argmin(f, axis=1)
        f = np.take_along_axis(f, (turn[:, None] + np.arange(3)[None]) % 3, axis=1)
        f = f[np.lexsort(f.T[::-1])]
    return v[order], f, c[order]


def _colours(values: np.ndarray | None, n: int) -> np.ndarray:
    """open3d's extracted colours (0..1) as uint8; mid grey without colours."""
    if values is None:
        return np.full((n, 3), 128, np.uint8)
    return np.clip(np.round(values * 255), 0, 255).astype(np.uint8)
