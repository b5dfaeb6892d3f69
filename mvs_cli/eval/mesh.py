"""Scoring a mesh against a ground-truth mesh, as DTU and ETH3D report it.

Points are sampled uniformly by area on both surfaces (``num_samples`` each, seeded). The
distance of a point to the other surface is the exact point-to-triangle distance (open3d's
``RaycastingScene``), so the sampling density of the other surface does not bias it.

- accuracy: distances of the mesh's samples to the ground truth (mean, median);
- completeness: distances of the ground truth's samples to the mesh (mean, median);
- Chamfer distance: the mean of the two means;
- at a tolerance tau: precision (mesh samples within tau), recall (ground-truth samples
  within tau) and F-score (their harmonic mean). tau is absolute (model units) or a fraction
  of the diagonal of the ground truth's bounding box (of its visible samples when the
  evaluation is restricted to them).

With ``gt_cameras`` (a COLMAP model in the ground truth's frame), completeness is measured
only on the ground-truth samples that some camera sees (in its image, in front of it, and the
first surface along its ray); accuracy always uses the whole ground truth. With ``align``
(the COLMAP model the mesh was made in), the mesh is first moved into the ground truth's
frame by the similarity that aligns the model's cameras to ``gt_cameras`` (by image name).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mvs_cli.errors import ToleranceError, UserInputError
from mvs_cli.fusion.meshing import MeshReadError, load_mesh
from mvs_cli.o3d import open3d

DEFAULT_TAUS = ("0.5%", "1%")


@dataclass(frozen=True)
class Tolerance:
    """A tolerance as given (``text``) and in model units (``value``)."""

    text: str
    value: float
    precision: float
    recall: float
    fscore: float


@dataclass
class MeshScores:
    accuracy_mean: float
    accuracy_median: float
    completeness_mean: float
    completeness_median: float
    chamfer: float
    gt_diagonal: float
    num_mesh_samples: int
    num_gt_samples: int
    visible_fraction: float
    tolerances: list[Tolerance] = field(default_factory=list)
    alignment_scale: float | None = None
    # the error-coloured mesh's scale: blue at 0, red at ``error_colour_max`` (model units)
    # and beyond, turbo colours; its legend image beside it
    error_colour_max: float | None = None
    error_legend: str | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["tolerances"] = [asdict(t) for t in self.tolerances]
        return d


def parse_tau(text: str) -> tuple[float, bool]:
    """``"0.5%"`` -> (0.005, True) (a fraction of the diagonal); ``"0.01"`` -> (0.01, False)."""
    s = str(text).strip()
    relative = s.endswith("%")
    try:
        value = float(s[:-1]) / 100 if relative else float(s)
    except ValueError:
        raise ToleranceError(f"--tau: {text!r} is not a number or a percentage") from None
    if not (value > 0 and math.isfinite(value)):
        raise ToleranceError(f"--tau: {text!r} must be positive")
    return value, relative


def _scene(mesh) -> Any:
    o3d = open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
    )
    return scene


def surface_distances(points: np.ndarray, mesh) -> np.ndarray:
    """Unsigned distance of each point (N, 3) to the surface of ``mesh``."""
    if len(points) == 0:
        return np.zeros(0)
    o3c = open3d().core
    d = _scene(mesh).compute_distance(o3c.Tensor(np.asarray(points, dtype=np.float32)))
    return d.numpy().astype(np.float64)


def sample_surface(mesh, n: int, seed: int) -> np.ndarray:
    """``n`` points uniformly by area on ``mesh`` (deterministic for ``seed``)."""
    import trimesh

    points, _ = trimesh.sample.sample_surface(mesh, int(n), seed=seed)
    return np.asarray(points, dtype=np.float64)


def visible_mask(points: np.ndarray, mesh, rec) -> np.ndarray:
    """Which points (N, 3) on ``mesh`` some registered camera of ``rec`` sees: inside its
    image, in front of it, and not hidden by the surface (ray cast from the camera centre)."""
    o3c = open3d().core
    scene = _scene(mesh)
    seen = np.zeros(len(points), bool)
    ext = points.max(0) - points.min(0) if len(points) else np.ones(3)
    eps = 1e-4 * float(np.linalg.norm(ext))
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = rec.cameras[image.camera_id]
        pose = image.cam_from_world().matrix()
        R, t = pose[:, :3], pose[:, 3]
        x_cam = points @ R.T + t
        front = x_cam[:, 2] > 1e-9
        idx = np.nonzero(front & ~seen)[0]
        if len(idx) == 0:
            continue
        uv = cam.img_from_cam(x_cam[idx])
        inside = (
            (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        )
        idx = idx[inside]
        if len(idx) == 0:
            continue
        centre = -R.T @ t
        ray = points[idx] - centre
        dist = np.linalg.norm(ray, axis=1)
        rays = np.hstack([np.broadcast_to(centre, ray.shape), ray / dist[:, None]])
        hit = scene.cast_rays(o3c.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        seen[idx[hit >= dist * (1 - 1e-4) - eps]] = True
    return seen


def apply_alignment(mesh, model, gt_rec):
    """Move ``mesh`` (made in ``model``'s frame) into the frame of ``gt_rec`` by the
    similarity aligning the model's cameras to the ground truth's; returns the scale."""
    from mvs_cli.eval.sfm import compare_models

    al = compare_models(gt_rec, model).alignment
    s, R, t = float(al["scale"]), np.asarray(al["rotation"]), np.asarray(al["translation"])
    mesh.vertices = s * np.asarray(mesh.vertices) @ R.T + t
    return s


def error_colours(distance: np.ndarray, scale: float) -> np.ndarray:
    """Turbo colours (N, 3) uint8 of ``distance`` from 0 (blue) to ``scale`` and more (red)."""
    import cv2

    level = np.clip(distance / max(scale, 1e-300), 0, 1)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)
    return lut[(level * 255).astype(np.int64), 0, ::-1]


def write_legend(path: Path, scale: float, width_px: int = 512) -> None:
    """The colour scale of :func:`error_colours` as a PNG: the bar from 0 to ``scale`` with
    five labelled ticks (model units; the last means ``scale`` and more)."""
    import cv2

    from mvs_cli.atomic import atomic_path

    bar_h, pad, h = 28, 16, 76
    img = np.full((h, width_px + 2 * pad, 3), 255, np.uint8)
    ramp = error_colours(np.linspace(0, scale, width_px), scale)[:, ::-1]  # BGR for OpenCV
    img[8 : 8 + bar_h, pad : pad + width_px] = ramp[None]
    for k in range(5):
        x = pad + int(round(k / 4 * (width_px - 1)))
        cv2.line(img, (x, 8 + bar_h), (x, 14 + bar_h), (0, 0, 0), 1)
        label = f"{k / 4 * scale:.3g}" + ("+" if k == 4 else "")
        (tw, _), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        x0 = min(max(x - tw // 2, 0), img.shape[1] - tw)
        cv2.putText(img, label, (x0, 30 + bar_h), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    with atomic_path(Path(path), keep_suffix=True) as tmp:
        cv2.imwrite(str(tmp), img)


def evaluate_mesh(
    mesh_path: Path,
    gt_path: Path,
    taus: tuple[str, ...] = DEFAULT_TAUS,
    num_samples: int = 200_000,
    gt_cameras: Path | None = None,
    align: Path | None = None,
    error_ply: Path | None = None,
    seed: int = 0,
) -> MeshScores:
    """Scores of the module docstring; writes the mesh coloured by its distance to the
    ground truth to ``error_ply`` (blue 0 .. red at the first tolerance) when given."""
    from mvs_cli.io.colmap_model import load_model

    parsed = [(t, *parse_tau(t)) for t in taus]
    if align is not None and gt_cameras is None:
        raise UserInputError("--align needs --gt-cameras (the ground truth's cameras)")
    mesh = load_mesh(Path(mesh_path), "mesh")
    gt = load_mesh(Path(gt_path), "ground-truth mesh")
    gt_rec = load_model(Path(gt_cameras)) if gt_cameras is not None else None
    scale = None
    if align is not None:
        scale = apply_alignment(mesh, load_model(Path(align)), gt_rec)
    mesh_pts = sample_surface(mesh, num_samples, seed)
    gt_pts = sample_surface(gt, num_samples, seed + 1)
    visible = np.ones(len(gt_pts), bool) if gt_rec is None else visible_mask(gt_pts, gt, gt_rec)
    if not visible.any():
        raise UserInputError(f"no point of {gt_path} is seen by the cameras of {gt_cameras}")
    gt_pts = gt_pts[visible]
    diagonal = float(np.linalg.norm(gt_pts.max(0) - gt_pts.min(0)))
    acc = surface_distances(mesh_pts, gt)
    comp = surface_distances(gt_pts, mesh)
    tolerances = []
    for text, value, relative in parsed:
        tau = value * diagonal if relative else value
        p = float((acc <= tau).mean())
        r = float((comp <= tau).mean())
        f = 0.0 if p + r == 0 else 2 * p * r / (p + r)
        tolerances.append(Tolerance(text, tau, p, r, f))
    if error_ply is not None:
        from mvs_cli.fusion.meshing import export_mesh

        coloured = mesh.copy()
        d_vertex = surface_distances(np.asarray(mesh.vertices), gt)
        ref = tolerances[0].value if tolerances else float(np.percentile(acc, 90))
        coloured.visual.vertex_colors = error_colours(d_vertex, ref)
        export_mesh(coloured, Path(error_ply))
        legend = Path(error_ply).with_suffix(".legend.png")
        write_legend(legend, ref)
    return MeshScores(
        accuracy_mean=float(acc.mean()),
        accuracy_median=float(np.median(acc)),
        completeness_mean=float(comp.mean()),
        completeness_median=float(np.median(comp)),
        chamfer=float(0.5 * (acc.mean() + comp.mean())),
        gt_diagonal=diagonal,
        num_mesh_samples=len(mesh_pts),
        num_gt_samples=len(gt_pts),
        visible_fraction=float(visible.mean()),
        tolerances=tolerances,
        alignment_scale=scale,
        error_colour_max=None if error_ply is None else ref,
        error_legend=None if error_ply is None else str(legend),
    )


def format_scores(s: MeshScores) -> str:
    diag = s.gt_diagonal
    lines = [
        f"ground truth: diagonal {diag:.4g}, {s.num_gt_samples} samples "
        f"({100 * s.visible_fraction:.1f} % visible); mesh: {s.num_mesh_samples} samples",
        f"accuracy     mean {s.accuracy_mean:.4g} ({100 * s.accuracy_mean / diag:.3f} % of diag)"
        f", median {s.accuracy_median:.4g}",
        f"completeness mean {s.completeness_mean:.4g} "
        f"({100 * s.completeness_mean / diag:.3f} % of diag), median {s.completeness_median:.4g}",
        f"chamfer      {s.chamfer:.4g}",
    ]
    if s.alignment_scale is not None:
        lines.append(f"aligned to the ground truth's cameras (scale {s.alignment_scale:.4g})")
    for t in s.tolerances:
        lines.append(
            f"tau {t.text} ({t.value:.4g}): precision {t.precision:.4f}, recall {t.recall:.4f}, "
            f"F-score {t.fscore:.4f}"
        )
    return "\n".join(lines)


__all__ = ["MeshReadError", "MeshScores", "evaluate_mesh", "format_scores", "parse_tau"]
