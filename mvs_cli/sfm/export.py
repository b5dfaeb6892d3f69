"""Turning a mapper :class:`~mvs_cli.sfm.mapper.Model` into a COLMAP model on disk."""

from __future__ import annotations

import threading

import numpy as np
import pycolmap

from mvs_cli.images import ImageInfo, UnreadableImageError, load_image
from mvs_cli.sfm.data import MatchGraph
from mvs_cli.sfm.mapper import Model, NativeMapper

COLOR_SUBSAMPLE = 4  # point colours are read from images downscaled by this factor


def mapper_reconstruction(
    mapper: NativeMapper, model: Model, colors: dict[int, np.ndarray] | None = None
) -> pycolmap.Reconstruction:
    """The COLMAP model of ``model``: the mapper's own reconstruction of it, brought up to date
    (cameras, registered images with all their keypoints as points2D, triangulated points with
    their inlier observations), with point colours from ``colors`` (track id -> RGB, see
    :func:`track_colors`; grey where missing)."""
    rec = mapper.reconstruction(model)
    colors = colors or {}
    grey = np.full(3, 128, np.uint8)
    pid = model.rec_point
    for t in np.flatnonzero(pid >= 0).tolist():
        rec.point3D(int(pid[t])).color = colors.get(t, grey)
    return rec


def keypoint_colors(
    graph: MatchGraph,
    infos: dict[str, ImageInfo] | None,
    cancel: threading.Event | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """RGB at every keypoint that belongs to a track, reading every image once (``infos``:
    name -> image as `mvs features` read it). Returns (colours (G, 3) uint8, valid (G,)) over
    global keypoint indices, or None without images. Independent of the reconstruction, so it
    can run while the mapper does (the decoders release the GIL); ``cancel`` stops it early."""
    if not infos:
        return None
    rgb_all = np.zeros((len(graph.track_of), 3), dtype=np.uint8)
    valid = np.zeros(len(graph.track_of), dtype=bool)
    for image_id in graph.image_ids.tolist():
        if cancel is not None and cancel.is_set():
            return None
        info = infos.get(graph.names[image_id])
        if info is None:
            continue
        s = graph.offset[image_id]
        g_idx = s + np.flatnonzero(graph.track_of[s : s + len(graph.keypoints[image_id])] >= 0)
        if len(g_idx) == 0:
            continue
        try:
            # a quarter of the size is plenty for a point's colour, and JPEGs decode at
            # reduced resolution (several times faster)
            side = max(info.width_px, info.height_px)
            rgb = load_image(info, max(64, side // COLOR_SUBSAMPLE), gray=False)
        except UnreadableImageError:
            continue
        scale = np.array([rgb.shape[1] / info.width_px, rgb.shape[0] / info.height_px])
        xy = graph.keypoints[image_id][graph.kp_of[g_idx]] * scale
        col = np.clip((xy - 0.5).round().astype(int), 0, [rgb.shape[1] - 1, rgb.shape[0] - 1])
        rgb_all[g_idx] = rgb[col[:, 1], col[:, 0]]
        valid[g_idx] = True
    return rgb_all, valid


def track_colors(
    graph: MatchGraph,
    models: list[Model],
    infos: dict[str, ImageInfo] | None,
    kp_colors: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[int, np.ndarray]:
    """Mean RGB of each triangulated track over its inlier observations in ``models``, from
    :func:`keypoint_colors` (``kp_colors``, computed from ``infos`` when not given)."""
    inlier = np.zeros(len(graph.track_of), dtype=bool)
    for model in models:
        ok = model.inlier & (graph.track_of >= 0)
        ok[ok] &= model.triangulated[graph.track_of[ok]]
        inlier |= ok
    if not inlier.any():
        return {}
    if kp_colors is None:
        kp_colors = keypoint_colors(graph, infos)
    if kp_colors is None:
        return {}
    rgb, valid = kp_colors
    g_idx = np.flatnonzero(inlier & valid)
    tracks = graph.track_of[g_idx]
    cnt = np.bincount(tracks, minlength=graph.num_tracks)
    acc = np.stack(
        [np.bincount(tracks, rgb[g_idx, c], minlength=graph.num_tracks) for c in range(3)], axis=1
    )
    have = np.flatnonzero(cnt)
    mean = (acc[have] / cnt[have, None]).round().astype(np.uint8)
    return {int(t): c for t, c in zip(have, mean, strict=True)}
