"""Exact synthetic depth maps of a sphere and a box (ray casting in closed form), and a
workspace holding them as ``mvs depth`` writes them, for the fusion and meshing tests."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image

from mvs_cli.workspace import Workspace


def look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """3x4 cam_from_world of a camera at ``centre`` looking at ``target`` (y down, world z up)."""
    z = target - centre
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.hstack([R, (-R @ centre)[:, None]])


def ring_cameras(
    n: int, radius: float, heights: tuple[float, ...] = (0.6, -0.6), target=(0.0, 0.0, 0.0)
) -> list[np.ndarray]:
    """Cameras on rings around ``target`` (each ring ``n`` views, at the given heights),
    plus one above and one below."""
    target = np.asarray(target, dtype=float)
    poses = []
    for k, h in enumerate(heights):
        for i in range(n):
            a = 2 * np.pi * (i + 0.5 * k) / n
            c = target + np.array([radius * np.cos(a), radius * np.sin(a), h * radius])
            poses.append(look_at(c, target))
    poses.append(look_at(target + [0.01, 0, radius * 1.2], target))
    poses.append(look_at(target + [0.01, 0, -radius * 1.2], target))
    return poses


def intrinsics(width: int, height: int, f: float) -> np.ndarray:
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])


def _rays(K: np.ndarray, pose: np.ndarray, width: int, height: int):
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    r_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    R, t = pose[:, :3], pose[:, 3]
    return -R.T @ t, r_cam.reshape(-1, 3) @ R  # origin, world directions with z_cam = 1


def sphere_depth(K, pose, size, centre, radius) -> np.ndarray:
    """z-depth of the sphere (0 = missed), (H, W) float32."""
    w, h = size
    o, d = _rays(K, pose, w, h)
    oc = o - np.asarray(centre)
    a = (d * d).sum(1)
    b = d @ oc
    c = oc @ oc - radius**2
    disc = b * b - a * c
    s = (-b - np.sqrt(np.maximum(disc, 0))) / a
    return np.where((disc > 0) & (s > 0), s, 0).reshape(h, w).astype(np.float32)


def box_depth(K, pose, size, lo, hi) -> np.ndarray:
    """z-depth of the axis-aligned box lo..hi (0 = missed), (H, W) float32 (slab method)."""
    w, h = size
    o, d = _rays(K, pose, w, h)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.asarray(lo) - o) / d
        t2 = (np.asarray(hi) - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tmax >= tmin) & (tmin > 0)
    return np.where(hit, tmin, 0).reshape(h, w).astype(np.float32)


def world_points(depth: np.ndarray, K: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """The world point seen at each pixel of a z-depth map, (H, W, 3) (garbage where 0)."""
    h, w = depth.shape
    o, d = _rays(K, pose, w, h)
    return (o + d * depth.reshape(-1, 1)).reshape(h, w, 3)


def write_views(
    ws: Workspace,
    depths: list[np.ndarray],
    K: np.ndarray,
    poses: list[np.ndarray],
    colour: tuple[int, int, int] | Callable[[np.ndarray], np.ndarray] = (200, 120, 40),
) -> list[str]:
    """Depth maps (confidence 1 where there is depth) and colour images written through the
    workspace, recorded as given depth maps; returns the names. ``colour``: one for every
    pixel, or a function of the world points (N, 3) giving their colours (N, 3) in 0..255."""
    from mvs_cli.io.depthmap import DepthMap
    from mvs_cli.stages.depth import record_given_maps

    ws.dense_images_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for i, (d, pose) in enumerate(zip(depths, poses, strict=True)):
        name = f"v{i:03d}.png"
        ws.save_depth_map(
            DepthMap(
                name,
                d,
                K,
                pose,
                normal=np.zeros(d.shape + (3,), np.float32),
                confidence=(d > 0).astype(np.float32),
            )
        )
        img = np.zeros(d.shape + (3,), np.uint8)
        if callable(colour):
            seen = d > 0
            rgb = colour(world_points(d, K, pose)[seen])
            img[seen] = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
        else:
            img[...] = colour
        Image.fromarray(img).save(ws.dense_images_dir / name)
        names.append(name)
    record_given_maps(ws, "synthetic views")
    return names


def sphere_workspace(
    root: Path, radius: float = 1.0, size=(160, 120), n: int = 8, colour=(200, 120, 40)
) -> Workspace:
    ws = Workspace(root)
    K = intrinsics(*size, f=size[0] * 0.9)
    poses = ring_cameras(n, 4.0 * radius)
    depths = [sphere_depth(K, p, size, (0, 0, 0), radius) for p in poses]
    write_views(ws, depths, K, poses, colour)
    return ws


def box_workspace(root: Path, lo=(-0.5, -0.4, -0.3), hi=(0.5, 0.4, 0.3), size=(160, 120)):
    ws = Workspace(root)
    K = intrinsics(*size, f=size[0] * 0.9)
    poses = ring_cameras(8, 3.0)
    depths = [box_depth(K, p, size, lo, hi) for p in poses]
    write_views(ws, depths, K, poses)
    return ws
