"""Which photo textures each face, and the colour corrections that hide the seams.

The method is that of Waechter, Moehrle and Goesele, "Let there be color! Large-scale texturing
of 3D reconstructions" (ECCV 2014), in a simpler form:

1. **Candidates** (:func:`face_candidates`): a view may texture a face when the face's centre
   projects into its photo, in front of the camera, seen less obliquely than
   ``max_view_angle_deg``, and the ray from the camera's centre to it reaches the face itself
   (open3d's ray casting against the mesh: nothing of the mesh in between). Its data score is
   the face's area in the photo's pixels (full resolution: near, head-on and high-resolution
   views score high).
2. **Photo consistency** (:func:`consistent`): the colours the candidate views see at four
   points of the face (:data:`SAMPLE_BARY`; blurred, downscaled photos) are mean-shifted to
   their mode; a view farther than ``outlier_rgb`` from it (the RMS of the four points'
   distances) is dropped, where three or more views see the face. A passer-by or
   an occluder that the mesh does not hold shows in one view only, and is not baked in.
3. **Choice** (:func:`choose_views`): each face takes the candidate of the least cost
   ``1 - score / best score + smoothness * (neighbours with another view)``, by iterated
   conditional modes over the faces' edge neighbours (the paper's graph cut, approximated), so
   that faces form large patches and seams are few.
4. **Levelling** (:func:`seam_corrections`): an additive colour correction per mesh vertex and
   patch, solved in the least-squares sense so that on every seam vertex the colours of the
   patches meeting there agree, and that within a patch the correction varies smoothly (the
   paper's global adjustment). Left out: a vertex's colour in a view that step 2 found an
   outlier for a face around it (the edge of an occluder), and seam vertices whose colours
   differ by more than twice ``outlier_rgb`` (content, not exposure). The texels of a face
   take the barycentric blend of its corners' corrections.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

MIN_VIEWS_FOR_CONSISTENCY = 3  # with two views, neither can be told the outlier
SAMPLE_BARY = np.array(
    [[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]]
)  # where a face's colours are compared between views: its centre, and towards each corner
RAY_SLACK = 1e-3  # a ray reaching this close to the face's centre (relative to its length) sees it
SEAM_WEIGHT = 1.0
SMOOTH_WEIGHT = 0.1  # of a patch's edges' equal corrections, against the seams' agreement
ROW = 4096  # samples per row of the maps cv2.remap takes
RIDGE = 1e-4  # of every correction towards 0 (fixes the free offset of an isolated patch)


@dataclass(frozen=True)
class PhotoView:
    """A registered photo as the texture sees it: the camera of the full-size photo (pycolmap,
    COLMAP's pixel convention), its pose, and a blurred copy of the photo of ``small_scale``
    times the camera's size, for colours that need no detail."""

    name: str
    camera: Any
    cam_from_world: np.ndarray  # (3, 4)
    small_rgb: np.ndarray  # (h, w, 3) uint8
    small_scale: float

    @property
    def centre(self) -> np.ndarray:
        R, t = self.cam_from_world[:, :3], self.cam_from_world[:, 3]
        return -R.T @ t

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pixels (n, 2) in the full-size photo, COLMAP's convention; valid (n,)) of world
        ``points``: in front of the camera and inside the photo."""
        R, t = self.cam_from_world[:, :3], self.cam_from_world[:, 3]
        cam = np.asarray(points, np.float64) @ R.T + t
        valid = cam[:, 2] > 1e-9
        xy = np.full((len(cam), 2), np.nan)
        if valid.any():
            xy[valid] = np.asarray(self.camera.img_from_cam(cam[valid]), np.float64)
        valid &= np.all(np.isfinite(xy), axis=1)
        with np.errstate(invalid="ignore"):
            inside = (
                (xy[:, 0] >= 0) & (xy[:, 0] < self.camera.width)
                & (xy[:, 1] >= 0) & (xy[:, 1] < self.camera.height)
            )  # fmt: skip
        return xy, valid & inside

    def small_colour(self, xy: np.ndarray) -> np.ndarray:
        """(n, 3) float colours of the blurred small photo at full-size pixels ``xy``."""
        return sample(self.small_rgb, xy * self.small_scale)


def sample(rgb: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples (n, C) float32 of the image ``rgb`` at COLMAP-convention pixel
    positions ``xy`` (n, 2) (pixel centres at +0.5), the border repeated."""
    import cv2

    if len(xy) == 0:
        return np.zeros((0, rgb.shape[2]), np.float32)
    # cv2.remap's maps are 2-D, under 32767 on a side: the samples in rows of ROW
    n = len(xy)
    rows = -(-n // ROW)
    maps = np.zeros((2, rows * ROW), np.float32)
    maps[0, :n] = xy[:, 0] - 0.5
    maps[1, :n] = xy[:, 1] - 0.5
    maps = maps.reshape(2, rows, ROW)
    out = np.empty((rows, ROW, rgb.shape[2]), np.float32)
    for r0 in range(0, rows, 32000):
        got = cv2.remap(
            rgb, maps[0, r0 : r0 + 32000], maps[1, r0 : r0 + 32000], cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )  # fmt: skip
        out[r0 : r0 + 32000] = got.reshape(got.shape[0], ROW, -1)
    return out.reshape(-1, rgb.shape[2])[:n]


@dataclass(frozen=True)
class Candidates:
    """Every (face, view) pair that may texture: sorted by face, then view."""

    face: np.ndarray  # (n,) int64
    view: np.ndarray  # (n,) int64
    score: np.ndarray  # (n,) float64: the face's area in the view's photo, px^2
    rgb: np.ndarray  # (n, 12) float32: its colours there at SAMPLE_BARY (blurred small photo)

    def select(self, keep: np.ndarray) -> Candidates:
        return Candidates(self.face[keep], self.view[keep], self.score[keep], self.rgb[keep])


def face_candidates(
    vertices: np.ndarray,
    faces: np.ndarray,
    views: list[PhotoView],
    max_view_angle_deg: float,
    scene: Any,
) -> Candidates:
    """The candidates of step 1 of the module docstring. ``scene``: an open3d
    ``RaycastingScene`` of the mesh."""
    import open3d as o3d

    tri = vertices[faces]  # (F, 3, 3)
    centre = tri.mean(axis=1)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1)
    normal = normal / np.maximum(length, 1e-30)[:, None]
    cos_max = np.cos(np.radians(max_view_angle_deg))
    parts: list[tuple[np.ndarray, ...]] = []
    for k, view in enumerate(views):
        c = view.centre
        to_cam = c - centre
        dist = np.linalg.norm(to_cam, axis=1)
        # the mesh's orientation is not assumed: a face is seen from either side
        cos = np.abs(np.einsum("ij,ij->i", normal, to_cam)) / np.maximum(dist, 1e-30)
        xy, ok = view.project(centre)
        ok &= (cos >= cos_max) & (length > 0)
        idx = np.nonzero(ok)[0]
        if len(idx) == 0:
            continue
        corners, corner_ok = view.project(tri[idx].reshape(-1, 3))
        corner_ok = corner_ok.reshape(-1, 3).all(axis=1)
        corners = corners.reshape(-1, 3, 2)
        area = 0.5 * np.abs(
            (corners[:, 1, 0] - corners[:, 0, 0]) * (corners[:, 2, 1] - corners[:, 0, 1])
            - (corners[:, 2, 0] - corners[:, 0, 0]) * (corners[:, 1, 1] - corners[:, 0, 1])
        )
        idx, area = idx[corner_ok], area[corner_ok]
        if len(idx) == 0:
            continue
        rays = np.empty((len(idx), 6), np.float32)
        rays[:, :3] = c
        rays[:, 3:] = centre[idx] - c  # t = 1 at the face's centre
        hits = scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = hits["t_hit"].numpy()
        prim = hits["primitive_ids"].numpy().astype(np.int64)
        seen = (prim == idx) | (t_hit >= 1.0 - RAY_SLACK)
        idx, area = idx[seen], area[seen]
        points = np.einsum("sk,nkc->nsc", SAMPLE_BARY, tri[idx]).reshape(-1, 3)
        pxy, p_ok = view.project(points)
        rgb = view.small_colour(np.where(p_ok[:, None], pxy, 0.0))
        # a sample off the photo takes the face centre's colour
        rgb = np.where(p_ok[:, None], rgb, np.repeat(view.small_colour(xy[idx]), 4, axis=0))
        rgb = rgb.reshape(len(idx), -1)
        parts.append((idx, np.full(len(idx), k, np.int64), area, rgb))
    if not parts:
        z = np.zeros(0, np.int64)
        return Candidates(z, z, np.zeros(0), np.zeros((0, 3 * len(SAMPLE_BARY)), np.float32))
    face = np.concatenate([p[0] for p in parts])
    view = np.concatenate([p[1] for p in parts])
    order = np.lexsort((view, face))
    return Candidates(
        face[order], view[order],
        np.concatenate([p[2] for p in parts])[order], np.concatenate([p[3] for p in parts])[order],
    )  # fmt: skip


def _group_mean(index: np.ndarray, values: np.ndarray, weights: np.ndarray, n: int) -> np.ndarray:
    total = np.bincount(index, weights, minlength=n)
    out = np.stack(
        [np.bincount(index, weights * values[:, c], minlength=n) for c in range(values.shape[1])],
        1,
    )
    return out / np.maximum(total, 1e-30)[:, None]


def consistent(cands: Candidates, n_faces: int, outlier_rgb: float) -> np.ndarray:
    """Step 2 of the module docstring: which candidates to keep (bool (n,))."""
    keep = np.ones(len(cands.face), bool)
    if outlier_rgb <= 0 or len(keep) == 0:
        return keep
    counts = np.bincount(cands.face, minlength=n_faces)
    checked = counts[cands.face] >= MIN_VIEWS_FOR_CONSISTENCY
    rgb = cands.rgb.astype(np.float64)
    sigma = outlier_rgb / 2.0
    mode = _group_mean(cands.face, rgb, np.ones(len(rgb)), n_faces)
    samples = rgb.shape[1] // 3
    for _ in range(8):
        d2 = np.sum((rgb - mode[cands.face]) ** 2, axis=1) / samples
        mode = _group_mean(cands.face, rgb, np.exp(-d2 / (2 * sigma**2)) + 1e-12, n_faces)
    # the RMS over the face's samples of the RGB distance to the mode
    dist = np.sqrt(np.sum((rgb - mode[cands.face]) ** 2, axis=1) / samples)
    keep = ~checked | (dist <= outlier_rgb)
    # a face whose every view is an outlier keeps the one nearest the mode
    kept_any = np.bincount(cands.face, keep, minlength=n_faces) > 0
    lost = ~kept_any[cands.face]
    if lost.any():
        order = np.lexsort((dist, cands.face))
        first = np.r_[True, cands.face[order][1:] != cands.face[order][:-1]]
        nearest = order[first]
        keep[nearest[lost[nearest]]] = True
    return keep


def edge_neighbours(faces: np.ndarray) -> np.ndarray:
    """(F, 3) the faces across each face's edges (-1: a border edge, or an edge of more than
    two faces)."""
    F = len(faces)
    nbr = np.full((F, 3), -1, np.int64)
    if F == 0:
        return nbr
    a = faces[:, [0, 1, 2]].ravel()
    b = faces[:, [1, 2, 0]].ravel()
    key = np.minimum(a, b) * (int(faces.max()) + 1) + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    k = key[order]
    start = np.r_[True, k[1:] != k[:-1]]
    run = np.diff(np.r_[np.nonzero(start)[0], len(k)])
    pair = np.nonzero(start)[0][run == 2]  # edges of exactly two faces
    e0, e1 = order[pair], order[pair + 1]
    nbr[e0 // 3, e0 % 3] = e1 // 3
    nbr[e1 // 3, e1 % 3] = e0 // 3
    return nbr


def choose_views(
    cands: Candidates, faces: np.ndarray, smoothness: float, iterations: int = 10, seed: int = 0
) -> np.ndarray:
    """Step 3 of the module docstring: the view of every face (F,), -1 where none sees it."""
    F = len(faces)
    labels = np.full(F, -1, np.int64)
    if len(cands.face) == 0:
        return labels
    best = np.zeros(F)
    np.maximum.at(best, cands.face, cands.score)
    data = 1.0 - cands.score / np.maximum(best[cands.face], 1e-30)
    order = np.lexsort((data, cands.face))  # the best candidate of each face first
    first = order[np.r_[True, cands.face[order][1:] != cands.face[order][:-1]]]
    labels[cands.face[first]] = cands.view[first]
    if smoothness <= 0:
        return labels
    nbr = edge_neighbours(faces)
    rng = np.random.default_rng(seed)
    cf = cands.face
    for _ in range(iterations):
        nl = np.where(nbr >= 0, labels[np.maximum(nbr, 0)], -2)  # (F, 3)
        has = (nbr >= 0).sum(axis=1)
        same = (nl[cf] == cands.view[:, None]).sum(axis=1)
        cost = data + smoothness * (has[cf] - same)
        order = np.lexsort((cost, cf))
        first = order[np.r_[True, cf[order][1:] != cf[order][:-1]]]
        new = labels.copy()
        new[cf[first]] = cands.view[first]
        # half the faces at a time: both sides of an edge changing at once would oscillate
        move = rng.random(F) < 0.5
        changed = move & (new != labels)
        if not changed.any():
            break
        labels = np.where(move, new, labels)
    return labels


@dataclass(frozen=True)
class Corrections:
    """The colour correction of every face corner: ``rgb`` (K, 3) per (vertex, patch view)
    unknown, and ``corner`` (F, 3) the unknown of each corner (-1: the face has no view)."""

    rgb: np.ndarray
    corner: np.ndarray

    def at(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """(n, 3) corrections at the barycentric points ``bary`` (n, 3) of ``face`` (n,)."""
        if len(self.rgb) == 0:
            return np.zeros((len(face), 3), np.float32)
        k = self.corner[face]  # (n, 3)
        g = self.rgb[np.maximum(k, 0)] * (k >= 0)[..., None]
        return np.einsum("nk,nkc->nc", bary, g).astype(np.float32)


def seam_corrections(
    vertices: np.ndarray,
    faces: np.ndarray,
    labels: np.ndarray,
    views: list[PhotoView],
    max_seam_rgb: float | None = None,
    suspect: np.ndarray | None = None,
) -> Corrections:
    """Step 4 of the module docstring. Left out of it: a seam vertex whose two colours differ
    by more than ``max_seam_rgb`` (RMS over the channels), and the colours of the (vertex,
    view) pairs of ``suspect`` (k, 2): the corners of faces the view was an outlier for."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import factorized

    F = len(faces)
    corner_vertex = faces.ravel()
    corner_label = np.repeat(labels, 3)
    labelled = corner_label >= 0
    key = corner_vertex * (len(views) + 1) + corner_label
    keys, inverse = np.unique(key[labelled], return_inverse=True)
    corner = np.full(3 * F, -1, np.int64)
    corner[labelled] = inverse
    corner = corner.reshape(F, 3)
    n = len(keys)
    if n == 0:
        return Corrections(np.zeros((0, 3), np.float32), corner)
    unknown_vertex = keys // (len(views) + 1)
    unknown_view = keys % (len(views) + 1)
    # each unknown's colour: its vertex seen in its patch's view (blurred small photo)
    colour = np.zeros((n, 3))
    valid = np.zeros(n, bool)
    for k, view in enumerate(views):
        at = np.nonzero(unknown_view == k)[0]
        if len(at) == 0:
            continue
        xy, ok = view.project(vertices[unknown_vertex[at]])
        colour[at[ok]] = view.small_colour(xy[ok])
        valid[at[ok]] = True
    # seam rows: consecutive unknowns of one vertex (sorted by vertex, then view)
    same_vertex = unknown_vertex[1:] == unknown_vertex[:-1]
    i0 = np.nonzero(same_vertex & valid[1:] & valid[:-1])[0]
    i1 = i0 + 1
    if suspect is not None and len(suspect):
        bad = np.isin(keys, suspect[:, 0] * (len(views) + 1) + suspect[:, 1])
        ok = ~bad[i0] & ~bad[i1]
        i0, i1 = i0[ok], i1[ok]
    if max_seam_rgb is not None:
        # a difference this large is not exposure but content (an occluder at a patch's edge)
        diff = np.sqrt(np.mean((colour[i1] - colour[i0]) ** 2, axis=1))
        i0, i1 = i0[diff <= max_seam_rgb], i1[diff <= max_seam_rgb]
    # smoothness rows: the edges of each labelled face, between its corners' unknowns
    fl = labels >= 0
    c = corner[fl]
    e_a = np.concatenate([c[:, 0], c[:, 1], c[:, 2]])
    e_b = np.concatenate([c[:, 1], c[:, 2], c[:, 0]])
    e = np.unique(np.column_stack([np.minimum(e_a, e_b), np.maximum(e_a, e_b)]), axis=0)
    e = e[e[:, 0] != e[:, 1]]
    rows_s, rows_e = len(i0), len(e)
    r = np.arange(rows_s + rows_e)
    ws, we = np.sqrt(SEAM_WEIGHT), np.sqrt(SMOOTH_WEIGHT)
    A = coo_matrix(
        (
            np.r_[np.full(rows_s, ws), np.full(rows_s, -ws), np.full(rows_e, we),
                  np.full(rows_e, -we)],
            (np.r_[r[:rows_s], r[:rows_s], r[rows_s:], r[rows_s:]],
             np.r_[i0, i1, e[:, 0], e[:, 1]]),
        ),
        shape=(rows_s + rows_e, n),
    ).tocsr()  # fmt: skip
    # g_i0 - g_i1 = f_i1 - f_i0 on seams; 0 along edges
    b = np.zeros((rows_s + rows_e, 3))
    b[:rows_s] = ws * (colour[i1] - colour[i0])
    normal = (A.T @ A).tocsc()
    normal = normal + RIDGE * coo_matrix((np.ones(n), (np.arange(n), np.arange(n))), (n, n))
    solve = factorized(normal.tocsc())
    rhs = A.T @ b
    g = np.column_stack([solve(rhs[:, ch]) for ch in range(3)])
    log.debug("texture: levelled %d seam vertex pairs, %d unknowns", rows_s, n)
    return Corrections(g.astype(np.float32), corner)
