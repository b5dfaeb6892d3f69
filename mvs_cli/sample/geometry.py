"""Triangle-mesh primitives with texture coordinates, built with numpy.

Every primitive is a :class:`Part`: one triangle mesh in the world frame (z up, world units)
with per-vertex texture coordinates and per-vertex shading normals, and the name of the
texture it is painted with. Flat faces get their own vertices (so their normals are flat);
curved surfaces (sphere, cylinder side) share vertices and carry analytic smooth normals.

Texture coordinates ``uv`` follow the image convention of :mod:`mvs_cli.sample.textures`:
``u`` runs along the texture's columns, ``v`` along its rows (``v = 0`` is the top row), and
one unit of ``uv`` spans the whole texture once (values beyond 1 tile it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class Part:
    """One textured triangle mesh in the world frame.

    Attributes:
        name: Human-readable name (``"box.+x"``), for logs and scene.json.
        vertices: ``(N, 3)`` vertex positions, world frame, world units.
        triangles: ``(M, 3)`` vertex indices, counter-clockwise seen from outside.
        uvs: ``(N, 2)`` texture coordinates per vertex (see module docstring).
        normals: ``(N, 3)`` unit shading normals per vertex, world frame, pointing outwards.
        texture: Name of the texture (a key of the scene's texture table).
    """

    name: str
    vertices: FloatArray
    triangles: IntArray
    uvs: FloatArray
    normals: FloatArray
    texture: str

    def transformed(self, R: FloatArray, t: FloatArray) -> Part:
        """Return this part moved by ``x -> R x + t`` (``R``: 3x3 rotation, ``t``: world units)."""
        return Part(
            name=self.name,
            vertices=self.vertices @ R.T + t,
            triangles=self.triangles,
            uvs=self.uvs,
            normals=self.normals @ R.T,
            texture=self.texture,
        )

    def texel_density(self, texture_size_px: tuple[int, int]) -> FloatArray:
        """Texels per world unit of each triangle, ``(M,)``, for a texture of ``(W, H)`` pixels.

        The isotropic estimate ``sqrt(texel area / world area)``; used to pick a mip level.
        """
        w_px, h_px = texture_size_px
        p = self.vertices[self.triangles]
        q = self.uvs[self.triangles] * np.array([w_px, h_px], dtype=np.float64)
        world_area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
        e1 = q[:, 1] - q[:, 0]
        e2 = q[:, 2] - q[:, 0]
        texel_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        return np.sqrt(texel_area / np.maximum(world_area, 1e-12))


def rot_z(angle_deg: float) -> FloatArray:
    """Rotation by ``angle_deg`` degrees about the world z axis (counter-clockwise from above)."""
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quad(
    name: str,
    corner: FloatArray,
    edge_u: FloatArray,
    edge_v: FloatArray,
    texture: str,
    uv_repeat: tuple[float, float] = (1.0, 1.0),
) -> Part:
    """A planar parallelogram ``corner + a * edge_u + b * edge_v`` for ``a, b`` in [0, 1].

    ``corner`` is where the texture's top-left pixel goes, ``edge_u`` runs along the texture's
    rows (to the right), ``edge_v`` down its columns. The outward normal is
    ``edge_v x edge_u`` (so a face seen from outside reads upright). ``uv_repeat`` tiles the
    texture that many times along each edge.
    """
    corner = np.asarray(corner, dtype=np.float64)
    edge_u = np.asarray(edge_u, dtype=np.float64)
    edge_v = np.asarray(edge_v, dtype=np.float64)
    vertices = np.stack([corner, corner + edge_u, corner + edge_u + edge_v, corner + edge_v])
    ru, rv = uv_repeat
    uvs = np.array([[0.0, 0.0], [ru, 0.0], [ru, rv], [0.0, rv]])
    n = np.cross(edge_v, edge_u)
    n = n / np.linalg.norm(n)
    # Counter-clockwise seen from the side n points to: 0 -> 3 -> 2 and 0 -> 2 -> 1.
    triangles = np.array([[0, 3, 2], [0, 2, 1]], dtype=np.int64)
    return Part(name, vertices, triangles, uvs, np.tile(n, (4, 1)), texture)


def triangle(name: str, corners: FloatArray, uvs: FloatArray, texture: str) -> Part:
    """One flat triangle with explicit corner texture coordinates (counter-clockwise outside)."""
    corners = np.asarray(corners, dtype=np.float64)
    n = np.cross(corners[1] - corners[0], corners[2] - corners[0])
    n = n / np.linalg.norm(n)
    return Part(
        name,
        corners,
        np.array([[0, 1, 2]], dtype=np.int64),
        np.asarray(uvs, dtype=np.float64),
        np.tile(n, (3, 1)),
        texture,
    )


def box(name: str, size: tuple[float, float, float], textures: list[str]) -> list[Part]:
    """Axis-aligned box of ``size = (sx, sy, sz)`` world units, bottom face centred at the origin.

    ``textures`` gives the texture of the faces ``+x, -x, +y, -y, +z, -z`` in that order; the
    four side faces read upright (texture top at the box top).
    """
    sx, sy, sz = (float(s) for s in size)
    hx, hy = sx / 2, sy / 2
    x, y, z = np.eye(3)
    faces = [
        ("+x", np.array([hx, -hy, sz]), sy * y, -sz * z),
        ("-x", np.array([-hx, hy, sz]), -sy * y, -sz * z),
        ("+y", np.array([hx, hy, sz]), -sx * x, -sz * z),
        ("-y", np.array([-hx, -hy, sz]), sx * x, -sz * z),
        ("+z", np.array([-hx, hy, sz]), sx * x, -sy * y),
        ("-z", np.array([-hx, -hy, 0.0]), sx * x, sy * y),
    ]
    return [
        quad(f"{name}.{label}", c, eu, ev, tex)
        for (label, c, eu, ev), tex in zip(faces, textures, strict=True)
    ]


def sphere(
    name: str,
    radius: float,
    texture: str,
    n_lat: int = 48,
    n_lon: int = 96,
    uv_repeat: tuple[float, float] = (1.0, 1.0),
) -> Part:
    """Latitude-longitude sphere of ``radius`` world units centred at the origin.

    ``u`` follows the longitude (one turn = ``uv_repeat[0]``), ``v`` runs from the north pole
    (``v = 0``) to the south pole. Shading normals are the exact sphere normals.
    """
    theta = np.linspace(0.0, np.pi, n_lat + 1)  # polar angle from +z
    phi = np.linspace(0.0, 2.0 * np.pi, n_lon + 1)  # longitude; the seam column is duplicated
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    dirs = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=-1)
    vertices = (radius * dirs).reshape(-1, 3)
    normals = dirs.reshape(-1, 3)
    uvs = np.stack([ph / (2 * np.pi) * uv_repeat[0], th / np.pi * uv_repeat[1]], axis=-1).reshape(
        -1, 2
    )
    triangles = _grid_triangles(n_lat, n_lon)
    # Drop the degenerate triangles at the poles (two coincident corners).
    p = vertices[triangles]
    area = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    triangles = triangles[area > 1e-12 * radius * radius]
    return Part(name, vertices, triangles, uvs, normals, texture)


def cylinder(
    name: str,
    radius: float,
    height: float,
    side_texture: str,
    cap_texture: str,
    n_seg: int = 96,
    uv_repeat: tuple[float, float] = (1.0, 1.0),
) -> list[Part]:
    """Upright cylinder of ``radius`` and ``height`` world units standing on the origin.

    The side is one part (``u`` around, ``v`` from top to bottom, smooth normals); the top and
    bottom caps are flat parts textured with a planar projection.
    """
    phi = np.linspace(0.0, 2.0 * np.pi, n_seg + 1)
    zs = np.array([height, 0.0])
    zz, ph = np.meshgrid(zs, phi, indexing="ij")
    ring = np.stack([np.cos(ph), np.sin(ph), np.zeros_like(ph)], axis=-1)
    vertices = (radius * ring + zz[..., None] * np.array([0.0, 0.0, 1.0])).reshape(-1, 3)
    normals = ring.reshape(-1, 3)
    uvs = np.stack(
        [ph / (2 * np.pi) * uv_repeat[0], (height - zz) / height * uv_repeat[1]], axis=-1
    ).reshape(-1, 2)
    side = Part(f"{name}.side", vertices, _grid_triangles(1, n_seg), uvs, normals, side_texture)
    caps = []
    for label, z, up in (("top", height, 1.0), ("bottom", 0.0, -1.0)):
        rim = np.stack([radius * np.cos(phi[:-1]), radius * np.sin(phi[:-1])], axis=-1)
        xy = np.vstack([[0.0, 0.0], rim])
        v = np.column_stack([xy, np.full(len(xy), z)])
        k = np.arange(1, n_seg + 1)
        tris = np.column_stack([np.zeros(n_seg, dtype=np.int64), k, k % n_seg + 1])
        if up < 0:
            tris = tris[:, [0, 2, 1]]
        cap_uv = 0.5 + xy / (2 * radius) * np.array([1.0, -1.0])
        n = np.tile([0.0, 0.0, up], (len(v), 1))
        caps.append(Part(f"{name}.{label}", v, tris, cap_uv, n, cap_texture))
    return [side, *caps]


def wedge(
    name: str, size: tuple[float, float, float], slope_texture: str, side_texture: str
) -> list[Part]:
    """Triangular prism (a ramp): footprint ``sx`` by ``sy``, rising from 0 at ``x = -sx/2`` to
    ``sz`` at ``x = +sx/2``; bottom face centred at the origin. Flat faces, world units."""
    sx, sy, sz = (float(s) for s in size)
    hx, hy = sx / 2, sy / 2
    x, y, z = np.eye(3)
    low_b = np.array([-hx, -hy, 0.0])
    top_a, top_b = np.array([hx, hy, sz]), np.array([hx, -hy, sz])
    parts = [
        quad(f"{name}.slope", top_a, -sy * y, low_b - top_b, slope_texture),
        quad(f"{name}.back", np.array([hx, -hy, sz]), sy * y, -sz * z, side_texture),
        quad(f"{name}.bottom", np.array([-hx, -hy, 0.0]), sx * x, sy * y, side_texture),
    ]
    for label, yy, order in (("left", hy, (0, 2, 1)), ("right", -hy, (0, 1, 2))):
        c = np.array([[-hx, yy, 0.0], [hx, yy, 0.0], [hx, yy, sz]])
        uv = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0]])
        idx = list(order)
        parts.append(triangle(f"{name}.{label}", c[idx], uv[idx], side_texture))
    return parts


def check_parts(parts: list[Part]) -> None:
    """Raise AssertionError when a part's triangle winding disagrees with its normals.

    Winding does not matter to the ray caster; it matters to mesh.ply's readers (normals).
    """
    for part in parts:
        p = part.vertices[part.triangles]
        face_n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        vert_n = part.normals[part.triangles].mean(axis=1)
        if np.any(np.einsum("ij,ij->i", face_n, vert_n) <= 0):
            raise AssertionError(f"inconsistent winding in {part.name}")


def _grid_triangles(n_rows: int, n_cols: int) -> IntArray:
    """Triangles of a ``(n_rows + 1) x (n_cols + 1)`` vertex grid (row-major indices)."""
    r, c = np.meshgrid(np.arange(n_rows), np.arange(n_cols), indexing="ij")
    a = (r * (n_cols + 1) + c).ravel()
    b = a + 1
    d = a + (n_cols + 1)
    e = d + 1
    tris = np.concatenate([np.column_stack([a, d, b]), np.column_stack([b, d, e])])
    return tris.astype(np.int64)
