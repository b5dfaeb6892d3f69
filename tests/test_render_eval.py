"""`mvs render-eval`: a mesh rendered into the photos through their cameras, scored by PSNR.

Tier 1: texture sampling and colour interpolation on tiny arrays. Tier 2: a textured plane
seen by distorted cameras renders back what an independent computation of the same view gives
(the plane intersected analytically, the texture sampled by OpenCV). Tier 3: the command on a
finished workspace of the sample scene.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from mvs_cli.cli import cli
from mvs_cli.eval.render import (
    MeshRenderer,
    SurfaceColours,
    psnr_db,
    read_mesh,
    sample_bilinear,
)
from mvs_cli.workspace import Workspace


def test_bilinear_sampling_is_exact_at_texel_centres_and_halfway_between():
    tex = np.arange(12, dtype=np.float64).reshape(2, 3, 2)  # 2 rows, 3 columns, 2 channels
    # texel (row 0, col 0) is the top-left: u = 0.5 / 3, v = 1 - 0.5 / 2
    got = sample_bilinear(tex, np.array([[0.5 / 3, 0.75], [1.5 / 3, 0.25], [1.0 / 3, 0.5]]))
    assert got[0] == pytest.approx(tex[0, 0])
    assert got[1] == pytest.approx(tex[1, 1])
    assert got[2] == pytest.approx(tex[:, 0:2].mean(axis=(0, 1)))  # the four around it


def test_colours_are_interpolated_with_the_barycentric_weights():
    faces = np.array([[0, 1, 2]])
    rgb = np.array([[255.0, 0, 0], [0, 255.0, 0], [0, 0, 255.0]])
    colours = SurfaceColours(vertex_rgb=rgb)
    got = colours.at(faces, np.array([0, 0]), np.array([[0.0, 0.0], [0.25, 0.5]]))
    assert got[0] == pytest.approx([255, 0, 0])
    assert got[1] == pytest.approx([0.25 * 255, 0.25 * 255, 0.5 * 255])
    assert SurfaceColours().at(faces, np.array([0]), np.zeros((1, 2)))[0] == pytest.approx(128)


def test_psnr_is_over_the_mask_only():
    a = np.zeros((4, 4, 3))
    b = np.zeros((4, 4, 3), np.uint8)
    b[0, 0] = 255  # outside the mask below
    mask = np.ones((4, 4), bool)
    mask[0, 0] = False
    assert psnr_db(a, b, mask) == float("inf")
    b[1, 1] = 10
    assert psnr_db(a, b, mask) == pytest.approx(10 * np.log10(255**2 / (100 / 15)))
    assert np.isnan(psnr_db(a, b, np.zeros((4, 4), bool)))


def _textured_plane(tmp_path: Path, size: float = 2.0) -> tuple[Path, np.ndarray]:
    """A square of side ``size`` on z = 0 centred on the origin, textured with a smooth
    pattern, written as OBJ + MTL + PNG; returns the OBJ and the texture (RGB)."""
    import trimesh

    h, w = 256, 256
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    tex = np.stack(
        [
            128 + 100 * np.sin(xx / 13.0),
            128 + 100 * np.cos(yy / 17.0),
            128 + 60 * np.sin((xx + yy) / 23.0),
        ],
        axis=2,
    ).astype(np.uint8)
    half = size / 2
    vertices = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64)  # v up: y = +half is the top
    from PIL import Image

    material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(tex))
    mesh = trimesh.Trimesh(
        vertices, faces, visual=trimesh.visual.TextureVisuals(uv=uv, material=material),
        process=False,
    )  # fmt: skip
    out = tmp_path / "plane.obj"
    mesh.export(out)
    return out, tex


def _looking_down(x: float, y: float, height: float) -> np.ndarray:
    """cam_from_world of a camera at (x, y, height) looking down -z (image x along world x)."""
    R = np.diag([1.0, -1.0, -1.0])
    C = np.array([x, y, height])
    return np.hstack([R, (-R @ C)[:, None]])


def test_a_textured_plane_renders_back_within_a_few_grey_levels(tmp_path):
    obj, tex = _textured_plane(tmp_path)
    vertices, faces, colours = read_mesh(obj)
    assert colours.texture is not None and colours.uv is not None  # read through its MTL
    renderer = MeshRenderer(vertices, faces, colours)
    camera = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.OPENCV, 300.0, 320, 240)
    camera.params = [300.0, 305.0, 158.0, 121.0, -0.12, 0.03, 0.001, -0.0005]  # distorted
    for pose in (_looking_down(0.0, 0.0, 2.0), _looking_down(0.3, -0.2, 1.6)):
        got, covered = renderer.render(camera, pose, (320, 240))
        # the same view computed independently: each pixel's ray meets z = 0 where t = -C_z/d_z
        ys, xs = np.mgrid[0:240, 0:320] + 0.5
        n = camera.cam_from_img(np.column_stack([xs.ravel(), ys.ravel()]))
        R, t = pose[:, :3], pose[:, 3]
        d = np.column_stack([n, np.ones(len(n))]) @ R
        c = -R.T @ t
        hit = c + d * (-c[2] / d[:, 2])[:, None]
        inside = (np.abs(hit[:, 0]) < 1.0) & (np.abs(hit[:, 1]) < 1.0)
        u, v = (hit[:, 0] + 1.0) / 2.0, (hit[:, 1] + 1.0) / 2.0
        map_x = (u * 256 - 0.5).astype(np.float32).reshape(240, 320)
        map_y = ((1 - v) * 256 - 0.5).astype(np.float32).reshape(240, 320)
        want = cv2.remap(tex, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        inside = inside.reshape(240, 320)
        # the border pixels the two may disagree on (a ray grazing an edge) are few
        assert np.mean(covered != inside) < 0.002
        both = covered & inside
        assert both.mean() > 0.5
        diff = np.abs(got[both] - want[both].astype(np.float64))
        assert np.median(diff) < 1.0 and np.percentile(diff, 99) < 3.0
        assert psnr_db(got, want, both) > 40.0


def test_render_eval_scores_the_sample_mesh_and_the_report_shows_it(
    small_finished_ws: Workspace, tmp_path
):
    shutil.copytree(small_finished_ws.root, tmp_path / "ws")
    ws = Workspace(tmp_path / "ws")
    res = CliRunner().invoke(cli, ["render-eval", str(ws.root), "--max-size-px", "160", "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    _, rec = ws.load_sfm_model("test")
    assert len(data["views"]) == rec.num_reg_images() == 8
    # the fast 320 px run meshes the objects and part of the ground: 22-44 % of each view
    # (measured), at 20-28 dB against the photos at 160 px
    for v in data["views"]:
        assert v["width_px"] == 160 and 0.15 < v["covered_fraction"] < 0.7, v
        assert 17.0 < v["psnr_db"] < 40.0, v
    assert data["mean_covered_fraction"] > 0.25 and data["mean_psnr_db"] > 22.0
    assert json.loads(ws.render_scores_path.read_text())["mean_psnr_db"] == data["mean_psnr_db"]
    # a mesh that is not the scene's scores far lower: the check can tell
    import trimesh

    other = trimesh.load(ws.mesh_path, process=False, force="mesh")
    other.visual.vertex_colors = np.full((len(other.vertices), 4), [0, 255, 0, 255], np.uint8)
    other.export(tmp_path / "green.ply")
    res = CliRunner().invoke(
        cli, ["render-eval", str(ws.root), "--mesh", str(tmp_path / "green.ply"),
              "--max-size-px", "160", "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["mean_psnr_db"] < data["mean_psnr_db"] - 8.0
    # the report shows the last run's table
    from mvs_cli.report import write_report

    html = write_report(ws).index_path.read_text()
    assert "photometric check" in html and data["views"][0]["name"] in html


def test_render_eval_refuses_a_missing_mesh_with_one_line(small_finished_ws, tmp_path):
    res = CliRunner().invoke(
        cli, ["render-eval", str(small_finished_ws.root), "--mesh", str(tmp_path / "no.ply")]
    )
    assert res.exit_code == 2
    assert res.stderr.strip().startswith("mvs: error: no mesh") and "no.ply" in res.stderr
    res = CliRunner().invoke(cli, ["render-eval", str(tmp_path / "nothing")])
    assert res.exit_code == 2 and "is not an mvs workspace" in res.stderr
