"""``mvs report WS``: ``WS/report/index.html``, one page that opens from disk with no network,
and ``WS/report/report.json``, the same numbers (:mod:`mvs_cli.report.collect`).

The page: the stages (state, time, peak memory, key counts, settings that differ from the
default preset); the images as thumbnails, registered or not and why; the cameras before and
after bundle adjustment; the cameras and sparse points in 3D; the matches per pair; histograms
of reprojection error and track length; the depth maps beside their images; the mesh in 3D
(decimated to :data:`PAGE_MESH_FACES`) and still renders of it.

The report is up to date while the workspace's records (run ids and output signatures), its
settings and this module's format are those it was made from, and both files are intact
(report.json keeps index.html's SHA-256); then ``write_report`` does nothing.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mvs_cli.atomic import atomic_write_text
from mvs_cli.eval.render import file_sha256
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)

FORMAT = 3  # raise it when the page changes: reports made before are then remade
PAGE_MESH_FACES = 60_000
"""The mesh of the page's 3D view has at most this many faces (quadric decimation)."""
RENDER_MESH_FACES = 250_000
"""Larger meshes are coarsened to about this many faces (vertex clustering, linear time)
before the still renders and the decimation: plenty for 480 x 360 pictures."""
THUMB_PX = 200
DEPTH_THUMB_PX = 240
RENDER_SIZE_PX = (480, 360)


@dataclass(frozen=True)
class ReportResult:
    index_path: Path
    json_path: Path
    skipped: bool
    wall_time_s: float
    size_mb: float


def source_hash(ws: Workspace) -> str:
    """What the report is made from: the records' run ids and output signatures, the
    settings, the report format and mvs's version."""
    from mvs_cli import __version__
    from mvs_cli.pipeline.runner import STAGES

    h = hashlib.sha256(f"{FORMAT}:{__version__}".encode())
    for s in STAGES:
        rec = ws.record(s.name)
        h.update(f"|{s.name}:{rec.run_id}:{rec.output_signature}".encode() if rec else b"|-")
    if ws.config_path.is_file():
        h.update(ws.config_path.read_bytes())
    if ws.render_scores_path.is_file():  # `mvs render-eval` ran since
        h.update(ws.render_scores_path.read_bytes())
    return h.hexdigest()[:20]


def is_current(ws: Workspace) -> bool:
    """Whether the report exists, is intact and was made from the workspace as it is."""
    try:
        numbers = json.loads(ws.report_json_path.read_text())
        return numbers.get("source_hash") == source_hash(ws) and numbers.get(
            "index_sha256"
        ) == file_sha256(ws.report_index_path)
    except (OSError, ValueError, AttributeError):
        return False


def write_report(ws: Workspace, force: bool = False) -> ReportResult:
    """Write the report of ``ws`` (see the module docstring); skip it when it is current."""
    t0 = time.perf_counter()
    if not force and is_current(ws):
        size = ws.report_index_path.stat().st_size / 1e6
        return ReportResult(ws.report_index_path, ws.report_json_path, True, 0.0, size)
    from mvs_cli.report.collect import as_plain, collect

    data = collect(ws)
    numbers = as_plain(data.numbers)
    numbers["source_hash"] = source_hash(ws)
    text = _page(ws, data, numbers)
    ws.report_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(ws.report_index_path, text)
    numbers["index_sha256"] = hashlib.sha256(text.encode()).hexdigest()
    atomic_write_text(ws.report_json_path, json.dumps(numbers, indent=1) + "\n")
    wall = time.perf_counter() - t0
    size = len(text.encode()) / 1e6
    log.debug("report: %s (%.1f MB, %.1f s)", ws.report_index_path, size, wall)
    return ReportResult(ws.report_index_path, ws.report_json_path, False, wall, size)


# ---- the page's sections -----------------------------------------------------------------
def _page(ws: Workspace, data: Any, numbers: dict[str, Any]) -> str:
    from mvs_cli.report import page

    sections = [
        ("summary", _summary(numbers)),
        ("stages", _stages(numbers)),
        ("images", _images(ws, numbers)),
        ("cameras before and after bundle adjustment", _cameras(numbers)),
    ]
    sections += _sparse(data, numbers)
    sections.append(("depth maps", _depth(ws, numbers)))
    sections.append(("mesh", _mesh(ws, data)))
    sections.append(("photometric check", _render_scores(ws, numbers)))
    return page.page(f"mvs report: {ws.root.resolve().name}", sections, numbers)


def _summary(numbers: dict[str, Any]) -> str:
    from mvs_cli.report import figures, page

    t = numbers["totals"]
    facts = [
        ["workspace", numbers["workspace"]],
        ["mvs", numbers["mvs_version"]],
        ["preset", numbers["preset"]],
        ["images registered", f"{t['registered_images']} of {t['images']}"],
        ["time of the stages' last runs", f"{t['wall_time_s']:.1f} s"],
        ["peak memory of a stage", f"{t['peak_memory_mb']:.0f} MB"],
    ]
    out = page.table(["", ""], facts)
    if any("wall_time_s" in s for s in numbers["stages"]):
        out += page.figure_html(figures.timing_figure(numbers["stages"]), "timing")
    return out


def _stages(numbers: dict[str, Any]) -> str:
    from mvs_cli.pipeline.summary import format_counts
    from mvs_cli.report import page

    rows = []
    for s in numbers["stages"]:
        state = f"<span class='state-{page.esc(s['state'])}'>{page.esc(s['state'])}</span>"
        if s["reasons"]:
            state += "<br><span class='muted'>" + page.esc("; ".join(s["reasons"])) + "</span>"
        changed = ", ".join(
            f"{c['key']} = {c['value']!r} ({numbers['preset']}: {c['preset']!r})"
            for c in s.get("settings_changed", [])
        )
        rows.append(
            [
                page.esc(s["stage"]),
                state,
                page.esc(s.get("finished_at", "")),
                page.esc(f"{s['wall_time_s']:.1f} s" if "wall_time_s" in s else ""),
                page.esc(f"{s['peak_memory_mb']:.0f} MB" if s.get("peak_memory_mb") else ""),
                page.esc(format_counts(s["stage"], s.get("counts", {}))),
                page.esc(changed or f"as the preset ({numbers['preset']})"),
            ]
        )
    header = ["stage", "state", "finished", "time", "peak memory", "key counts", "settings"]
    out = page.table(header, rows, raw=True)
    all_counts = [
        [s["stage"], ", ".join(f"{k} {v}" for k, v in s.get("counts", {}).items())]
        for s in numbers["stages"]
        if s.get("counts")
    ]
    return (
        out
        + "<details><summary>every count</summary>"
        + page.table(["stage", "counts"], all_counts)
        + "</details>"
    )


def _thumb(ws: Workspace, infos: dict[str, Any], name: str, max_px: int) -> np.ndarray | None:
    """A thumbnail of an original image (the undistorted one when the original is gone)."""
    from mvs_cli.errors import MvsError
    from mvs_cli.images import load_image

    info = infos.get(name)
    try:
        if info is not None and info.path.is_file():
            return load_image(info, max_px, gray=False)
    except (MvsError, OSError, ValueError) as e:
        log.debug("report: no thumbnail of %s: %s", name, e)
    if ws.undistorted_image_path(name).is_file():
        import cv2

        from mvs_cli.report.render import fit

        bgr = cv2.imread(str(ws.undistorted_image_path(name)), cv2.IMREAD_COLOR)
        if bgr is not None:
            return fit(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), max_px)
    return None


def _images(ws: Workspace, numbers: dict[str, Any]) -> str:
    from mvs_cli.report import page
    from mvs_cli.report.render import data_uri
    from mvs_cli.stages.common import image_infos

    infos = image_infos(ws)  # once: where each original image is
    tiles = []
    for im in numbers["images"]:
        rgb = _thumb(ws, infos, im["name"], THUMB_PX) if im["keypoints"] else None
        pic = f"<img src='{data_uri(rgb)}' alt='{page.esc(im['name'])}'>" if rgb is not None else ""
        status = "registered" if im["registered"] else f"not registered: {im['reason']}"
        cls = "ok" if im["registered"] else "bad"
        tiles.append(
            f"<div class='tile {cls}'>{pic}<b>{page.esc(im['name'])}</b><br>"
            f"{page.esc(status)}<br><span class='muted'>{im['keypoints']} keypoints</span></div>"
        )
    t = numbers["totals"]
    head = f"<p>{t['registered_images']} of {t['images']} images registered in the largest model."
    others = numbers.get("other_files", [])
    if others:
        more = f" and {len(others) - 10} more" if len(others) > 10 else ""
        head += f" Not images, ignored: {page.esc(', '.join(others[:10]))}{more}."
    return head + "</p>" + "<div class='grid'>" + "".join(tiles) + "</div>"


def _camera_params(cam: dict[str, Any] | None) -> str:
    if not cam:
        return "not oriented"
    return ", ".join(f"{k} {v:.6g}" for k, v in cam["params"].items())


def _cameras(numbers: dict[str, Any]) -> str:
    from mvs_cli.report import page

    rows = []
    for c in numbers["cameras"]:
        before, after = c["before"], c["after"]
        rows.append(
            [
                c["camera_id"],
                f"{before['model']} {before['width_px']}x{before['height_px']}",
                c["num_images"],
                f"{c['focal_source']}{', fixed' if c['params_fixed'] else ''}",
                _camera_params(before),
                _camera_params(after),
            ]
        )
    header = [
        "camera",
        "model",
        "images",
        "focal prior",
        "before (priors)",
        "after (bundle adjustment)",
    ]
    return page.table(header, rows)


def _sparse(data: Any, numbers: dict[str, Any]) -> list[tuple[str, str]]:
    from mvs_cli.report import figures, page

    out = []
    if data.sparse is not None:
        s = numbers["sparse"]
        head = (
            f"<p>{s['registered_images']} cameras, {s['points']} points, mean track length "
            f"{s['mean_track_length']}, mean reprojection error "
            f"{s['mean_reprojection_error_px']} px ({s['models']} model(s)). Drag to turn, "
            "scroll to zoom.</p>"
        )
        fig = page.figure_html(figures.cameras_figure(data.sparse), "cameras3d")
        hists = page.figure_html(
            figures.histogram_figure(s["reprojection_error_hist"], "reprojection error", "px"),
            "reprojection",
        ) + page.figure_html(
            figures.histogram_figure(s["track_length_hist"], "track length", "images per point"),
            "tracks",
        )
        out.append(("cameras and sparse points", head + fig))
        out.append(("reprojection error and track length", hists))
    if data.match_matrix is not None and len(data.match_names) > 1:
        fig = figures.matches_figure(data.match_names, data.match_matrix)
        out.append(("matches", page.figure_html(fig, "matches")))
    return out


def _depth(ws: Workspace, numbers: dict[str, Any]) -> str:
    from mvs_cli.report import page
    from mvs_cli.report.render import colour_depth, data_uri, fit

    if not numbers["depth"]:
        return "<p class='muted'>no depth maps yet (`mvs depth`).</p>"
    tiles = []
    for d in numbers["depth"]:
        if d.get("skipped"):
            tiles.append(
                f"<div class='tile depth bad'><b>{page.esc(d['name'])}</b><br>"
                f"skipped: {page.esc(d['skipped'])}</div>"
            )
            continue
        dm = ws.load_depth_map(d["name"], maps=())
        depth_rgb = fit(colour_depth(dm.depth), DEPTH_THUMB_PX // 2 * 2)
        h, w = depth_rgb.shape[:2]
        image = ws.load_undistorted_rgb(d["name"], dm.shape)
        pics = f"<img src='{data_uri(fit(image, max(h, w)))}'>" if image is not None else ""
        pics += f"<img src='{data_uri(depth_rgb)}'>"
        tiles.append(
            f"<div class='tile depth ok'><div class='pair'>{pics}</div><b>{page.esc(d['name'])}</b>"
            f" valid {100 * d['valid_fraction']:.1f} %</div>"
        )
    return "<div class='grid'>" + "".join(tiles) + "</div>"


def _mesh(ws: Workspace, data: Any) -> str:
    from mvs_cli.report import figures, page
    from mvs_cli.report.render import coarsen, data_uri, decimate, orbit_views, render_mesh

    rec = ws.record("mesh")
    if rec is None or not ws.mesh_path.is_file():
        return "<p class='muted'>no mesh yet (`mvs mesh`).</p>"
    import trimesh

    mesh = trimesh.load(ws.mesh_path, process=False, force="mesh")
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    colors = (
        np.asarray(mesh.visual.vertex_colors)[:, :3]
        if hasattr(mesh.visual, "vertex_colors")
        else np.full((len(v), 3), 180, np.uint8)
    )
    up = (
        figures.scene_up(data.sparse.views)
        if data.sparse is not None
        else np.array([0.0, 0.0, 1.0])
    )
    cv_, cf, cc = coarsen(v, f, colors, RENDER_MESH_FACES)
    renders = "".join(
        f"<img src='{data_uri(render_mesh(cv_, cf, cc, T, RENDER_SIZE_PX))}'>"
        for T in orbit_views(cv_, up, size_px=RENDER_SIZE_PX)
    )
    sv, sf, sc = decimate(cv_, cf, cc, PAGE_MESH_FACES)
    head = (
        f"<p>{len(f)} faces, {len(v)} vertices in {page.esc(ws.relative(ws.mesh_path))}; "
        f"the view below has {len(sf)}. Still renders from four sides below it.</p>"
    )
    fig = page.figure_html(figures.mesh_figure(sv, sf, sc, up), "mesh3d")
    return head + fig + "<div class='renders'>" + renders + "</div>"


def _render_scores(ws: Workspace, numbers: dict[str, Any]) -> str:
    from mvs_cli.report import page

    scores = numbers.get("render")
    if not scores:
        return (
            "<p class='muted'>not run: `mvs render-eval WS` renders the mesh into every photo "
            "and gives the PSNR over the pixels it covers.</p>"
        )

    def db(x: Any) -> str:
        return "-" if x is None else f"{x:.2f}"

    stale = "" if scores.get("current") else " <b>(the mesh has changed since: run it again)</b>"
    rows = "".join(
        f"<tr><td>{page.esc(v['name'])}</td><td>{db(v['psnr_db'])}</td>"
        f"<td>{100 * v['covered_fraction']:.1f} %</td>"
        f"<td>{v['width_px']}x{v['height_px']}</td></tr>"
        for v in scores["views"]
    )
    return (
        f"<p>{page.esc(Path(scores['mesh']).name)} rendered into the photos through their "
        f"cameras: mean PSNR {db(scores['mean_psnr_db'])} dB over the pixels it covers, "
        f"{100 * scores['mean_covered_fraction']:.1f} % covered{stale}.</p>"
        "<table><tr><th>view</th><th>PSNR dB</th><th>covered</th><th>size</th></tr>"
        f"{rows}</table>"
    )
