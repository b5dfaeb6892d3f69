"""Baking the atlas: every texel's surface point looked up in the photo its face was given.

Each texel inside a chart (:func:`mvs_cli.texture.atlas.rasterise`) is a point of a face; the
point is projected through the camera of the face's view, lens distortion included
(``camera.img_from_cam``), into the **original photo** (as ``mvs features`` read it, EXIF
orientation applied, at full size unless ``photo_max_size_px``), sampled bilinearly, and the
seam correction of its face added (:mod:`mvs_cli.texture.views`). A face no view sees takes the
mesh's vertex colours there (the fused colour), a neutral grey where the mesh has none. Last,
the texels around the charts take the colour of the nearest chart texel for ``padding_px``
texels, so that a viewer's filtering at a chart's edge never blends in the empty background.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mvs_cli.texture.views import Corrections, PhotoView, sample

log = logging.getLogger(__name__)

NEUTRAL_RGB = 128.0


@dataclass(frozen=True)
class Baked:
    rgb: np.ndarray  # (H, W, 3) uint8, the atlas image (row 0 at the top: v = 0)
    texels: int  # inside charts
    texels_from_photos: int
    texels_unseen: int


def bake(
    face_of: np.ndarray,
    bary: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    vertex_rgb: np.ndarray | None,
    labels: np.ndarray,
    views: list[PhotoView],
    load_photo: Callable[[int], np.ndarray],
    corrections: Corrections,
    padding_px: int,
) -> Baked:
    """The image of an atlas page whose texels lie in the faces ``face_of`` (H, W; -1: none)
    at ``bary`` (H, W, 3) (see the module docstring). ``load_photo(k)``: view ``k``'s photo as
    uint8 RGB, of any size with the camera's aspect (its pixel positions are scaled)."""
    h, w = face_of.shape
    ys, xs = np.nonzero(face_of >= 0)
    face = face_of[ys, xs].astype(np.int64)
    b = bary[ys, xs]
    out = np.zeros((len(face), 3), np.float32)
    done = np.zeros(len(face), bool)
    label = labels[face]
    order = np.argsort(label, kind="stable")
    bounds = np.searchsorted(label[order], np.arange(len(views) + 1))
    for k in range(len(views)):  # only the views some face of the page took are read
        at = order[bounds[k] : bounds[k + 1]]
        if len(at) == 0:
            continue
        corners = vertices[faces[face[at]]]  # (n, 3, 3)
        points = np.einsum("nk,nkc->nc", b[at].astype(np.float64), corners)
        xy, ok = views[k].project(points)
        at, xy = at[ok], xy[ok]
        photo = load_photo(k)
        scale = np.array(
            [photo.shape[1] / views[k].camera.width, photo.shape[0] / views[k].camera.height]
        )
        rgb = sample(photo, xy * scale) + corrections.at(face[at], b[at])
        out[at] = rgb
        done[at] = True
        log.debug("texture: %s baked into %d texels", views[k].name, len(at))
    rest = ~done
    if rest.any():
        if vertex_rgb is not None:
            corner_rgb = vertex_rgb[faces[face[rest]]].astype(np.float32)  # (n, 3, 3)
            out[rest] = np.einsum("nk,nkc->nc", b[rest], corner_rgb)
        else:
            out[rest] = NEUTRAL_RGB
    image = np.zeros((h, w, 3), np.uint8)
    image[ys, xs] = np.clip(np.round(out), 0, 255).astype(np.uint8)
    filled = pad_charts(image, face_of >= 0, padding_px)
    return Baked(filled, len(face), int(done.sum()), int(rest.sum()))


def pad_charts(image: np.ndarray, inside: np.ndarray, padding_px: int) -> np.ndarray:
    """``image`` with the texels within ``padding_px`` of a chart given the mean colour of
    their chart neighbours, one ring at a time."""
    import cv2

    img = image.astype(np.float32)
    mask = inside.astype(np.float32)
    kernel = np.ones((3, 3), np.float32)
    for _ in range(padding_px):
        total = cv2.filter2D(img * mask[..., None], -1, kernel, borderType=cv2.BORDER_CONSTANT)
        weight = cv2.filter2D(mask, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        ring = (mask == 0) & (weight > 0)
        if not ring.any():
            break
        img[ring] = total[ring] / weight[ring][:, None]
        mask[ring] = 1.0
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
