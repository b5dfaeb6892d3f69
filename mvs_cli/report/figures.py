"""The report's interactive plots (plotly figures): cameras and sparse points in 3D, the mesh in
3D, the verified matches per pair, histograms of reprojection error and track length, and the
time per stage."""

from __future__ import annotations

from typing import Any

import numpy as np

from mvs_cli.report.collect import SparseData

_LAYOUT_3D = {
    "margin": {"l": 0, "r": 0, "t": 30, "b": 0},
    "height": 600,
    "showlegend": True,
    "legend": {"x": 0, "y": 1},
}


def _rgb_strings(rgb: np.ndarray) -> list[str]:
    return [f"rgb({r},{g},{b})" for r, g, b in np.asarray(rgb, np.int64)[:, :3]]


def scene_up(views: list[dict[str, Any]]) -> np.ndarray:
    """The world's up as the cameras saw it: the mean of their image "up" (-y) directions."""
    if not views:
        return np.array([0.0, 0.0, 1.0])
    ups = np.array([-np.asarray(v["cam_from_world"])[1, :3] for v in views])
    up = ups.mean(axis=0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


def _frustum_lines(views: list[dict[str, Any]], size: float) -> np.ndarray:
    """Polylines (NaN-separated) of each camera's frustum, ``size`` deep, in the world."""
    segs = []
    for v in views:
        K, T = np.asarray(v["K"]), np.asarray(v["cam_from_world"])
        R, t = T[:, :3], T[:, 3]
        centre = -R.T @ t
        w, h = v["width_px"], v["height_px"]
        px = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], np.float64)
        rays = (np.linalg.inv(K) @ px.T).T * size
        corners = rays @ R + centre  # R.T @ ray + centre, row-wise
        for c in corners:
            segs += [centre, c, [np.nan] * 3]
        segs += [*corners, corners[0], [np.nan] * 3]
    return np.array(segs, np.float64).reshape(-1, 3)


def _camera_for(up: np.ndarray, eye: np.ndarray | None = None) -> dict[str, Any]:
    eye = np.array([1.25, 1.25, 0.9]) if eye is None else eye
    return {
        "up": {"x": float(up[0]), "y": float(up[1]), "z": float(up[2])},
        "eye": {"x": float(eye[0]), "y": float(eye[1]), "z": float(eye[2])},
    }


def plot_bounds(
    xyz: np.ndarray, centres: np.ndarray, pad: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """The box a 3D plot of points ``xyz`` and camera ``centres`` shows: the points' 1st to
    99th percentiles on each axis and every centre, padded by ``pad`` of its largest side. A
    few far outliers (a point triangulated at a tiny angle) would otherwise set the axes and
    leave the scene a speck in a corner."""
    parts = []
    if len(xyz):
        parts += list(np.percentile(np.asarray(xyz, np.float64), [1, 99], axis=0))
    if len(centres):
        parts += [centres.min(axis=0), centres.max(axis=0)]
    if not parts:
        return -np.ones(3), np.ones(3)
    lo, hi = np.min(parts, axis=0), np.max(parts, axis=0)
    margin = pad * max(float((hi - lo).max()), 1e-9)
    return lo - margin, hi + margin


def cameras_figure(sparse: SparseData):
    """The registered cameras as frusta, their centres (hover: image name) and the sparse
    points in their colours."""
    import plotly.graph_objects as go

    xyz = sparse.xyz
    centres = np.array(
        [
            -np.asarray(v["cam_from_world"])[:, :3].T @ np.asarray(v["cam_from_world"])[:, 3]
            for v in sparse.views
        ]
    ).reshape(-1, 3)
    lo, hi = plot_bounds(xyz, centres)
    xyz_in = np.all((xyz >= lo) & (xyz <= hi), axis=1) if len(xyz) else np.zeros(0, bool)
    rgb = sparse.rgb[xyz_in] if len(sparse.rgb) == len(xyz) else sparse.rgb
    xyz = xyz[xyz_in]
    lines = _frustum_lines(sparse.views, 0.05 * float((hi - lo).max()))
    fig = go.Figure()
    if len(xyz):
        fig.add_trace(
            go.Scatter3d(
                x=xyz[:, 0],
                y=xyz[:, 1],
                z=xyz[:, 2],
                mode="markers",
                name=f"{len(xyz)} points",
                marker={"size": 1.5, "color": _rgb_strings(rgb)},
                hoverinfo="skip",
            )
        )
    fig.add_trace(
        go.Scatter3d(
            x=lines[:, 0],
            y=lines[:, 1],
            z=lines[:, 2],
            mode="lines",
            name="cameras",
            line={"color": "crimson", "width": 2},
            hoverinfo="skip",
        )
    )
    fig.add_trace(
        go.Scatter3d(
            x=centres[:, 0],
            y=centres[:, 1],
            z=centres[:, 2],
            mode="markers",
            name="centres",
            marker={"size": 3, "color": "crimson"},
            text=[v["name"] for v in sparse.views],
            hoverinfo="text",
        )
    )
    up = scene_up(sparse.views)
    fig.update_layout(
        **_LAYOUT_3D,
        scene={
            **{
                axis: {"range": [float(lo[i]), float(hi[i])]}
                for i, axis in enumerate(("xaxis", "yaxis", "zaxis"))
            },
            "aspectmode": "manual",  # one scale on every axis, over the bounds
            "aspectratio": dict(zip("xyz", ((hi - lo) / (hi - lo).max()).tolist(), strict=True)),
            "camera": _camera_for(up),
            "dragmode": "orbit",
        },
        title="cameras and sparse points",
    )
    return fig


def mesh_figure(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, up: np.ndarray):
    """The (decimated) mesh with its vertex colours."""
    import plotly.graph_objects as go

    v, f = np.asarray(vertices), np.asarray(faces)
    fig = go.Figure(
        go.Mesh3d(
            x=v[:, 0],
            y=v[:, 1],
            z=v[:, 2],
            i=f[:, 0],
            j=f[:, 1],
            k=f[:, 2],
            vertexcolor=_rgb_strings(colors),
            flatshading=False,
            hoverinfo="skip",
            lighting={"ambient": 0.55, "diffuse": 0.6, "specular": 0.05},
            name=f"mesh, {len(f)} faces",
        )
    )
    fig.update_layout(
        **_LAYOUT_3D,
        scene={
            "aspectmode": "data",
            "camera": _camera_for(up),
            "dragmode": "orbit",
            **{axis: {"visible": False} for axis in ("xaxis", "yaxis", "zaxis")},
        },
        title=f"mesh ({len(f)} faces on this page)",
    )
    return fig


def matches_figure(names: list[str], matrix: np.ndarray):
    """Verified inlier matches per image pair, as a symmetric matrix (0: no verified pair)."""
    import plotly.graph_objects as go

    z = np.where(matrix > 0, matrix, np.nan).astype(np.float64)
    fig = go.Figure(
        go.Heatmap(
            z=z,
            x=names,
            y=names,
            colorscale="Viridis",
            colorbar={"title": "inliers"},
            hovertemplate="%{y} - %{x}: %{z} inliers<extra></extra>",
        )
    )
    side = int(min(900, max(320, 14 * len(names))))
    fig.update_layout(
        title="verified matches per image pair",
        height=side + 160,
        width=side + 260,
        margin={"l": 120, "r": 20, "t": 40, "b": 120},
        yaxis={"autorange": "reversed"},
    )
    return fig


def histogram_figure(hist: dict[str, list[float]], title: str, x_label: str):
    import plotly.graph_objects as go

    edges = np.asarray(hist["edges"])
    centres = 0.5 * (edges[1:] + edges[:-1])
    fig = go.Figure(
        go.Bar(x=centres, y=hist["counts"], width=np.diff(edges), marker_color="#4477aa")
    )
    fig.update_layout(
        title=title,
        height=320,
        margin={"l": 50, "r": 20, "t": 40, "b": 40},
        xaxis_title=x_label,
        yaxis_title="points",
        bargap=0.05,
    )
    return fig


def timing_figure(stages: list[dict[str, Any]]):
    """Wall time per stage (what the last runs took)."""
    import plotly.graph_objects as go

    done = [s for s in stages if "wall_time_s" in s]
    fig = go.Figure(
        go.Bar(
            x=[s["wall_time_s"] for s in done],
            y=[s["stage"] for s in done],
            orientation="h",
            text=[f"{s['wall_time_s']:.1f} s, {s['peak_memory_mb']:.0f} MB" for s in done],
            textposition="auto",
            marker_color="#66aa55",
        )
    )
    fig.update_layout(
        title="where the time went",
        height=60 + 30 * len(done),
        margin={"l": 90, "r": 20, "t": 40, "b": 30},
        xaxis_title="s",
        yaxis={"autorange": "reversed"},
    )
    return fig
