"""Pictures for the report: thumbnails, colour-mapped depth, still renders of the mesh, and the
decimated mesh the page's 3D view draws. numpy and OpenCV only (no display, no GPU).

A still render splats points of a triangular lattice on each face, under a pixel apart on the
screen, into a z-buffer (the nearest point wins each pixel), and shades them by their face's
normal against a light at the viewer (headlight): no holes, and no per-pixel loop (a loop over
the few distinct lattice sizes only).
"""

from __future__ import annotations

import base64

import cv2
import numpy as np


def data_uri(rgb: np.ndarray, quality: int = 85) -> str:
    """A JPEG ``data:`` URI of an RGB uint8 image (the page embeds its pictures)."""
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise ValueError(f"cannot encode an image of shape {rgb.shape} as JPEG")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def fit(rgb: np.ndarray, max_size_px: int) -> np.ndarray:
    """``rgb`` scaled down so its longer side is at most ``max_size_px``."""
    h, w = rgb.shape[:2]
    s = max_size_px / max(h, w)
    if s >= 1:
        return rgb
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)


def colour_depth(depth_m: np.ndarray) -> np.ndarray:
    """Depth colour-mapped (turbo, near = red, far = blue) between its 2nd and 98th
    percentiles; pixels without depth are black. RGB uint8."""
    valid = depth_m > 0
    out = np.zeros((*depth_m.shape, 3), np.uint8)
    if not valid.any():
        return out
    lo, hi = np.percentile(depth_m[valid], [2, 98])
    t = np.clip((depth_m - lo) / max(hi - lo, 1e-12), 0, 1)
    grey = ((1 - t) * 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(grey, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    out[valid] = rgb[valid]
    return out


def _o3d_mesh(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray):
    from mvs_cli.o3d import open3d

    o3d = open3d()  # loads the libusb that open3d's wheel links first

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(faces, np.int32)),
    )
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colors[:, :3], np.float64) / 255.0)
    return mesh


def _arrays(mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    mesh.remove_unreferenced_vertices()
    rgb = np.clip(np.asarray(mesh.vertex_colors) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles), rgb


def coarsen(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, max_faces: int):
    """The mesh with about ``max_faces`` faces or fewer by vertex clustering (open3d; linear
    time, for meshes of millions of faces), colours averaged. Returns (vertices, faces,
    colours uint8); the mesh itself when it is small enough."""
    if len(faces) <= max_faces:
        return vertices, faces, colors
    v = np.asarray(vertices, np.float64)
    area = (
        0.5
        * np.linalg.norm(
            np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]]), axis=1
        ).sum()
    )
    # a cell of side s leaves about 2 area / s^2 faces on the surface
    cell = float(np.sqrt(2.0 * area / max_faces))
    return _arrays(_o3d_mesh(v, faces, colors).simplify_vertex_clustering(cell))


def decimate(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, max_faces: int):
    """The mesh with at most ``max_faces`` faces (open3d's quadric decimation), colours kept.
    Returns (vertices, faces, colours uint8)."""
    if len(faces) <= max_faces:
        return vertices, faces, colors
    return _arrays(_o3d_mesh(vertices, faces, colors).simplify_quadric_decimation(int(max_faces)))


def look_at(centre: np.ndarray, eye: np.ndarray, up: np.ndarray) -> np.ndarray:
    """cam_from_world (3x4, OpenCV axes: x right, y down, z forward) of a camera at ``eye``
    looking at ``centre`` with ``up`` upwards."""
    z = centre - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along up: any side will do
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.hstack([R, (-R @ eye)[:, None]])


def render_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray,
    cam_from_world: np.ndarray,
    size_px: tuple[int, int] = (480, 360),
    fov_deg: float = 40.0,
) -> np.ndarray:
    """A still render (RGB uint8, ``size_px`` = (width, height)) of the coloured mesh seen by
    a pinhole camera with horizontal field of view ``fov_deg`` (see the module docstring);
    background white."""
    w, h = size_px
    f = 0.5 * w / np.tan(np.radians(fov_deg) / 2)
    v = np.asarray(vertices, np.float64)
    tri = v[np.asarray(faces)]  # (F, 3, 3)
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal = normal / np.maximum(np.linalg.norm(normal, axis=1), 1e-30)[:, None]
    cam_tri = tri @ R.T + t
    ahead = (cam_tri[..., 2] > 1e-6).all(axis=1)  # faces crossing the camera plane: dropped
    uv = f * cam_tri[..., :2] / np.where(ahead[:, None, None], cam_tri[..., 2:], 1.0)
    edge_px = np.linalg.norm(uv - uv[:, [1, 2, 0]], axis=2).max(axis=1)
    on_screen = ahead & (uv[..., 0].max(1) > -w / 2) & (uv[..., 0].min(1) < w / 2)
    on_screen &= (uv[..., 1].max(1) > -h / 2) & (uv[..., 1].min(1) < h / 2)
    keep = np.flatnonzero(on_screen)
    # each face: a triangular lattice of k steps per edge, under 0.7 px apart on the screen
    k = np.clip(np.ceil(edge_px[keep] / 0.7), 1, 4096).astype(np.int64)
    budget = 6_000_000
    total = int(((k + 1) * (k + 2) // 2).sum())
    if total > budget:  # a huge face fills the view: thinner, still dense enough to show it
        k = np.maximum(1, (k * np.sqrt(budget / total)).astype(np.int64))
    face_parts, pts_parts = [], []
    for kk in np.unique(k):
        faces_k = keep[k == kk]
        i, j = np.meshgrid(np.arange(kk + 1), np.arange(kk + 1), indexing="ij")
        ok = (i + j) <= kk
        a, b = (i[ok] / kk)[None, :, None], (j[ok] / kk)[None, :, None]
        c0, c1, c2 = (cam_tri[faces_k, n][:, None, :] for n in range(3))
        pts_parts.append((c0 + a * (c1 - c0) + b * (c2 - c0)).reshape(-1, 3))
        face_parts.append(np.repeat(faces_k, int(ok.sum())))
    if not pts_parts:
        return np.full((h, w, 3), 255, np.uint8)
    face, pts = np.concatenate(face_parts), np.concatenate(pts_parts)
    z = pts[:, 2]
    front = z > 1e-6
    u = np.round(f * pts[:, 0] / np.where(front, z, 1) + w / 2).astype(np.int64)
    vv = np.round(f * pts[:, 1] / np.where(front, z, 1) + h / 2).astype(np.int64)
    inside = front & (u >= 0) & (u < w) & (vv >= 0) & (vv < h)
    face, z, u, vv, pts = face[inside], z[inside], u[inside], vv[inside], pts[inside]
    pix = vv * w + u
    order = np.lexsort((z, pix))  # by pixel, nearest first
    first = np.ones(len(order), bool)
    first[1:] = pix[order][1:] != pix[order][:-1]
    win = order[first]
    n_cam = normal[face[win]] @ R.T
    view = pts[win] / np.linalg.norm(pts[win], axis=1, keepdims=True)
    shade = 0.35 + 0.65 * np.abs(np.sum(n_cam * view, axis=1))
    col = np.asarray(colors)[np.asarray(faces)[face[win]], :3].astype(np.float64).mean(axis=1)
    img = np.full((h * w, 3), 255, np.uint8)
    img[pix[win]] = np.clip(col * shade[:, None], 0, 255).astype(np.uint8)
    return img.reshape(h, w, 3)


def orbit_views(
    vertices: np.ndarray,
    up: np.ndarray,
    count: int = 4,
    elevation_deg: float = 25.0,
    size_px: tuple[int, int] = (480, 360),
    fov_deg: float = 40.0,
) -> list[np.ndarray]:
    """``count`` cameras (cam_from_world) around the mesh, evenly in azimuth, at
    ``elevation_deg`` above the plane normal to ``up``, each far enough that the box of the
    2nd to 98th percentiles of the vertices fits its view (``size_px``, ``fov_deg`` as
    :func:`render_mesh` takes them)."""
    v = np.asarray(vertices, np.float64)
    lo, hi = np.percentile(v, [2, 98], axis=0)
    centre = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    up = up / np.linalg.norm(up)
    side = np.cross(up, [1.0, 0.0, 0.0])
    if np.linalg.norm(side) < 1e-6:
        side = np.cross(up, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    front = np.cross(side, up)
    w, h = size_px
    half = np.arctan(np.tan(np.radians(fov_deg) / 2) * min(w, h) / w)  # the narrower half-angle
    dist = 1.05 * radius / np.sin(half)
    out = []
    el = np.radians(elevation_deg)
    for k in range(count):
        az = 2 * np.pi * k / count
        d = np.cos(el) * (np.cos(az) * front + np.sin(az) * side) + np.sin(el) * up
        out.append(look_at(centre, centre + dist * d, up))
    return out
