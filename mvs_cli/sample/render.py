"""CPU ray caster for the sample scenes (open3d's RaycastingScene, numpy shading).

One ray per (supersampled) pixel, direction ``R^T K^-1 (x, y, 1)`` in the world frame, from
the camera centre ``C = -R^T t`` (``R, t``: ``cam_from_world``). Because the direction's
camera-frame z component is 1, the hit distance ``t_hit`` *is* the z-depth. Pixel ``(i, j)``
(column, row) has its centre at ``(x, y) = (i + 0.5, j + 0.5)`` (COLMAP's convention).

Shading: albedo from a mip-mapped texture (times an optional detail layer), Lambertian with
one directional light and an ambient term, cast shadows by a shadow ray towards the light.
The colour image is rendered at ``supersample`` times its size and area-averaged; the depth
map is cast separately at the output pixel centres, so it is exact there.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mvs_cli.sample.geometry import Part
from mvs_cli.sample.scenes import SceneSpec, build_parts
from mvs_cli.sample.textures import MipTexture, detail_layer, make_texture

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
Float32Array = NDArray[np.float32]
UInt8Array = NDArray[np.uint8]

_SHADOW_OFFSET = 1e-3  # world units: shadow rays start this far off the surface
_MIN_COS = 0.05  # clamp of |cos| of the viewing angle in the mip-level estimate


@dataclass(frozen=True)
class _Hits:
    """Ray-cast results for ``n`` rays (flattened image), world frame, world units."""

    depth: Float32Array  # (n,) z-depth, inf where nothing is hit
    geometry_ids: NDArray[np.int64]  # (n,) part index, -1 where nothing is hit
    primitive_ids: NDArray[np.int64]  # (n,) triangle index within the part
    bary: Float32Array  # (n, 2) Embree's (u, v): p = (1 - u - v) p0 + u p1 + v p2
    geo_normals: Float32Array  # (n, 3) unit face normals (either side)


class SceneRenderer:
    """Renders colour images and depth maps of one :class:`SceneSpec`.

    Build once (textures and the acceleration structure), then call :meth:`render` per view.
    """

    def __init__(self, spec: SceneSpec) -> None:
        from mvs_cli.o3d import open3d

        o3d = open3d()
        self.spec = spec
        self.parts: list[Part] = build_parts(spec)
        used = sorted({part.texture for part in self.parts})
        self.textures: dict[str, MipTexture] = {
            name: make_texture(spec.textures[name], spec.seed) for name in used
        }
        self.detail = MipTexture(detail_layer())
        self._o3d: Any = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        tex_names = sorted(self.textures)
        tri_uv, tri_n, tri_tex, dens_base, dens_detail, offsets = [], [], [], [], [], []
        offset = 0
        for k, part in enumerate(self.parts):
            gid = self.scene.add_triangles(
                o3d.core.Tensor(part.vertices.astype(np.float32)),
                o3d.core.Tensor(part.triangles.astype(np.uint32)),
            )
            if gid != k:
                raise AssertionError("open3d geometry ids are expected to count from 0")
            m = part.triangles.shape[0]
            tri_uv.append(part.uvs[part.triangles])
            tri_n.append(part.normals[part.triangles])
            tri_tex.append(np.full(m, tex_names.index(part.texture), dtype=np.int64))
            dens_base.append(part.texel_density(self.textures[part.texture].size_px))
            tspec = spec.textures[part.texture]
            detail_px = self.detail.size_px
            scale = max(tspec.detail_repeat, 1e-6)
            dens_detail.append(
                part.texel_density((int(detail_px[0] * scale), int(detail_px[1] * scale)))
            )
            offsets.append(offset)
            offset += m
        self._tex_names = tex_names
        self._tri_uv = np.concatenate(tri_uv).astype(np.float32)  # (T, 3, 2)
        self._tri_n = np.concatenate(tri_n).astype(np.float32)  # (T, 3, 3)
        self._tri_tex = np.concatenate(tri_tex)  # (T,)
        self._dens_base = np.concatenate(dens_base).astype(np.float32)  # (T,) texels/unit
        self._dens_detail = np.concatenate(dens_detail).astype(np.float32)  # (T,)
        self._tri_offset = np.asarray(offsets, dtype=np.int64)
        self._sun = spec.light.sun_direction()
        self._grids: dict[int, tuple[Float32Array, Float32Array]] = {}

    # ------------------------------------------------------------------ rays
    def _rays(self, R: FloatArray, t: FloatArray, scale: int) -> tuple[FloatArray, Float32Array]:
        """Camera centre (world) and ``(n, 6)`` float32 rays ``[origin, direction]``, world frame.

        ``n = H * scale * W * scale`` in row-major pixel order; direction ``R^T K_s^-1 (x, y, 1)``
        with ``K_s`` the camera matrix of the image scaled by ``scale``.
        """
        gx, gy = self._pixel_grid(scale)
        center = -R.T @ t
        n = gx.shape[0]
        rays = np.empty((n, 6), dtype=np.float32)
        rays[:, :3] = center.astype(np.float32)
        Rf = R.astype(np.float32)
        for c in range(3):  # d_world[c] = sum_k d_cam[k] R[k, c]; cheaper than an (n, 3) matmul
            rays[:, 3 + c] = gx * Rf[0, c] + gy * Rf[1, c] + Rf[2, c]
        return center, rays

    def _pixel_grid(self, scale: int) -> tuple[Float32Array, Float32Array]:
        """``K_s^-1`` applied to every pixel centre: ``(n,)`` x and y of the camera-frame ray."""
        cached = self._grids.get(scale)
        if cached is not None:
            return cached
        rig = self.spec.rig
        K = rig.intrinsics()
        fx, fy = K[0, 0] * scale, K[1, 1] * scale
        cx, cy = K[0, 2] * scale, K[1, 2] * scale
        w, h = rig.width_px * scale, rig.height_px * scale
        xs = (np.arange(w, dtype=np.float64) + 0.5 - cx) / fx
        ys = (np.arange(h, dtype=np.float64) + 0.5 - cy) / fy
        gx, gy = np.meshgrid(xs.astype(np.float32), ys.astype(np.float32))
        grid = (gx.ravel(), gy.ravel())
        self._grids[scale] = grid
        return grid

    def _cast(self, rays: Float32Array) -> _Hits:
        o3d = self._o3d
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        gid[gid == int(self.scene.INVALID_ID)] = -1
        return _Hits(
            depth=ans["t_hit"].numpy(),
            geometry_ids=gid,
            primitive_ids=ans["primitive_ids"].numpy().astype(np.int64),
            bary=ans["primitive_uvs"].numpy(),
            geo_normals=ans["primitive_normals"].numpy(),
        )

    # ------------------------------------------------------------------ public
    def render_depth(self, R: FloatArray, t: FloatArray) -> Float32Array:
        """z-depth (world units) at each output pixel centre, ``(H, W)`` float32, 0 = no surface."""
        rig = self.spec.rig
        _, rays = self._rays(R, t, 1)
        hits = self._cast(rays)
        depth = np.where(hits.geometry_ids >= 0, hits.depth, 0.0).astype(np.float32)
        return depth.reshape(rig.height_px, rig.width_px)

    def render_rgb(self, R: FloatArray, t: FloatArray) -> UInt8Array:
        """8-bit RGB image ``(H, W, 3)`` of the view ``cam_from_world = (R, t)``."""
        rig = self.spec.rig
        s = self.spec.supersample
        center, rays = self._rays(R, t, s)
        hits = self._cast(rays)
        rgb = self._shade(center, rays[:, 3:], hits, focal_px=rig.focal_px * s)
        rgb = rgb.reshape(rig.height_px * s, rig.width_px * s, 3)
        acc = np.zeros((rig.height_px, rig.width_px, 3), dtype=np.float32)
        for a in range(s):  # area average of each s x s block
            for b in range(s):
                acc += rgb[a::s, b::s]
        rgb = acc / np.float32(s * s)
        return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)

    def render(self, R: FloatArray, t: FloatArray) -> tuple[UInt8Array, Float32Array]:
        """``(rgb, depth)`` of one view; see :meth:`render_rgb` and :meth:`render_depth`."""
        return self.render_rgb(R, t), self.render_depth(R, t)

    # ------------------------------------------------------------------ shading
    def _shade(
        self, center: FloatArray, dirs: Float32Array, hits: _Hits, focal_px: float
    ) -> Float32Array:
        """Linear RGB in [0, ~1] per ray, ``(n, 3)`` float32 (``dirs``: world, unnormalised)."""
        light = self.spec.light
        out = np.empty((dirs.shape[0], 3), dtype=np.float32)
        hit = np.nonzero(hits.geometry_ids >= 0)[0]
        miss = np.nonzero(hits.geometry_ids < 0)[0]
        out[miss] = self._sky(dirs[miss])
        if hit.size == 0:
            return out

        d = dirs[hit]
        depth = hits.depth[hit]
        tri = self._tri_offset[hits.geometry_ids[hit]] + hits.primitive_ids[hit]
        bary = hits.bary[hit]
        w1 = bary[:, 0:1]  # corner weights (m, 1) each
        w2 = bary[:, 1:2]
        w0 = 1.0 - w1 - w2
        tuv = self._tri_uv[tri]
        uv = w0 * tuv[:, 0] + w1 * tuv[:, 1] + w2 * tuv[:, 2]  # (m, 2)
        tn = self._tri_n[tri]
        n = w0 * tn[:, 0] + w1 * tn[:, 1] + w2 * tn[:, 2]  # (m, 3) interpolated shading normal
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        ng = hits.geo_normals[hit].copy()
        # Face normals towards the camera; shading normals on the same side as the face normal.
        ng[_rowdot(ng, d) > 0.0] *= -1.0
        n[_rowdot(n, ng) < 0.0] *= -1.0

        # Albedo: base texture (and detail layer), mip level from the sample's footprint.
        cos_view = np.abs(_rowdot(ng, d)) / np.linalg.norm(d, axis=1)
        footprint = depth / np.float32(focal_px) / np.sqrt(np.maximum(cos_view, _MIN_COS))
        albedo = np.empty((hit.size, 3), dtype=np.float32)
        tex_id = self._tri_tex[tri]
        for k, name in enumerate(self._tex_names):
            sel = np.nonzero(tex_id == k)[0]
            if sel.size == 0:
                continue
            tsel = tri[sel]
            fp = footprint[sel]
            lod = np.log2(np.maximum(fp * self._dens_base[tsel], 1e-9))
            u, v = uv[sel, 0], uv[sel, 1]
            col = self.textures[name].sample(u, v, lod)
            tspec = self.spec.textures[name]
            if tspec.detail_repeat > 0.0:
                r = np.float32(tspec.detail_repeat)
                lod_d = np.log2(np.maximum(fp * self._dens_detail[tsel], 1e-9))
                g = self.detail.sample(u * r, v * r, lod_d)[:, 0]
                col *= np.clip(1.0 + np.float32(tspec.detail_strength) * g, 0.3, 1.7)[:, None]
            albedo[sel] = col

        # Lighting: ambient + Lambertian sun, zero where the shadow ray hits something.
        sun = self._sun.astype(np.float32)
        cos_sun = n @ sun
        lit = (cos_sun > 0.0) & (ng @ sun > 0.0)
        idx = np.nonzero(lit)[0]
        if idx.size:
            rays = np.empty((idx.size, 6), dtype=np.float32)
            rays[:, :3] = (
                center.astype(np.float32)
                + depth[idx, None] * d[idx]
                + np.float32(_SHADOW_OFFSET) * ng[idx]
            )
            rays[:, 3:] = sun
            occluded = self.scene.test_occlusions(self._o3d.core.Tensor.from_numpy(rays))
            lit[idx[occluded.numpy().astype(bool)]] = False
        shade = np.float32(light.ambient) + np.float32(light.diffuse) * np.where(lit, cos_sun, 0.0)
        out[hit] = albedo * shade[:, None]
        return out

    def _sky(self, dirs: Float32Array) -> Float32Array:
        """Smooth background colour per ray direction (world), ``(n, 3)`` float32."""
        light = self.spec.light
        d = dirs.astype(np.float64)
        z = d[:, 2] / np.linalg.norm(d, axis=1)
        zen = np.asarray(light.sky_zenith_rgb)
        hor = np.asarray(light.sky_horizon_rgb)
        below = np.asarray(light.sky_below_rgb)
        up = np.clip(z, 0.0, 1.0) ** 0.7
        down = np.clip(-z * 3.0, 0.0, 1.0)
        col = np.where(
            (z >= 0.0)[:, None],
            hor + (zen - hor) * up[:, None],
            hor + (below - hor) * down[:, None],
        )
        return col.astype(np.float32)


def _rowdot(a: Float32Array, b: Float32Array) -> Float32Array:
    """Row-wise dot product of two ``(n, 3)`` arrays."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]
