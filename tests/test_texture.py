"""The texture stage: a textured plane seen by known cameras renders back into them within a few
grey levels; an occluder in one photo (not in the mesh) is not baked in; the stage's files load
in other readers, score better than the vertex colours, and obey the stage lifecycle."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest

from mvs_cli.config import TextureConfig
from mvs_cli.eval.render import MeshRenderer, SurfaceColours
from mvs_cli.texture.model import texture
from mvs_cli.texture.views import PhotoView, edge_neighbours

SIZE = (200, 150)


def _pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The plane's colours (n, 3), 0-255, smooth at the photos' resolution."""
    return np.column_stack(
        [
            128 + 80 * np.sin(3.0 * x),
            128 + 80 * np.cos(4.0 * y),
            128 + 60 * np.sin(2.0 * (x + y)),
        ]
    )


def _plane(n: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """The square [-1, 1]^2 of the plane z = 0 as a grid of 2 n^2 triangles."""
    g = np.linspace(-1.0, 1.0, n + 1)
    gx, gy = np.meshgrid(g, g)
    vertices = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]
    a, b, c, d = i.ravel(), i.ravel() + 1, i.ravel() + n + 1, i.ravel() + n + 2
    faces = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    return vertices, faces


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world (3, 4) of a camera at ``centre`` looking at ``target`` (y down)."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 1.0, 0.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.column_stack([R, -R @ centre])


def _camera():
    import pycolmap

    w, h = SIZE
    # a lens with distortion: the texture is baked through it
    return pycolmap.Camera(
        model="SIMPLE_RADIAL", width=w, height=h, params=[180.0, w / 2, h / 2, -0.05]
    )


def _photo(camera, cam_from_world: np.ndarray) -> np.ndarray:
    """The plane's photo through ``camera`` (black off the square)."""
    w, h = camera.width, camera.height
    gx, gy = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.asarray(camera.cam_from_img(np.column_stack([gx.ravel(), gy.ravel()])))
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    centre = -R.T @ t
    dirs = np.column_stack([rays, np.ones(len(rays))]) @ R
    s = -centre[2] / dirs[:, 2]
    p = centre + s[:, None] * dirs
    inside = (s > 0) & (np.abs(p[:, 0]) <= 1) & (np.abs(p[:, 1]) <= 1)
    rgb = np.zeros((len(p), 3))
    rgb[inside] = _pattern(p[inside, 0], p[inside, 1])
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8).reshape(h, w, 3)


CENTRES = (
    (0.3, 0.2, 1.6),  # view 0: straight above the occluder's point, nearest: its best view
    (-1.0, -0.8, 2.6),
    (1.2, -0.9, 2.6),
    (-0.9, 1.1, 2.6),
    (1.1, 1.2, 2.6),
)
OCCLUDED = np.array([0.3, 0.2, 0.0])


def _views(occluder: bool) -> tuple[list[PhotoView], list[np.ndarray], list[np.ndarray]]:
    """(views, photos as baked, photos of the plane alone) of the cameras of CENTRES; with
    ``occluder``, view 0's photo shows a red disc over OCCLUDED that the mesh does not hold."""
    import cv2

    views, photos, clean = [], [], []
    for c in CENTRES:
        camera = _camera()
        pose = _look_at(np.array(c), np.array([c[0] * 0.3, c[1] * 0.3, 0.0]))
        photo = _photo(camera, pose)
        clean.append(photo)
        if occluder and not views:
            xy = camera.img_from_cam((pose[:, :3] @ OCCLUDED + pose[:, 3])[None])[0]
            photo = photo.copy()
            cv2.circle(photo, (int(xy[0]), int(xy[1])), 18, (230, 20, 20), -1)
        small = cv2.GaussianBlur(photo, (0, 0), 1.5)
        views.append(PhotoView(f"v{len(views)}", camera, pose, small, 1.0))
        photos.append(photo)
    return views, photos, clean


def _textured(occluder: bool, **settings):
    vertices, faces = _plane()
    views, photos, clean = _views(occluder)
    cfg = TextureConfig(**{"target_faces": None, "atlas_size_px": 512, **settings})
    result = texture(vertices, faces, None, views, lambda k: photos[k], cfg)
    return result, views, clean


def _render(result, view: PhotoView) -> tuple[np.ndarray, np.ndarray]:
    pages = tuple(p.astype(np.float64) for p in result.pages)
    colours = SurfaceColours(uv=result.uv, textures=pages, face_texture=result.face_page)
    renderer = MeshRenderer(result.vertices, result.faces, colours)
    return renderer.render(view.camera, view.cam_from_world, SIZE)


def _interior(covered: np.ndarray, margin_px: int = 3) -> np.ndarray:
    import cv2

    kernel = np.ones((2 * margin_px + 1,) * 2, np.uint8)
    return cv2.erode(covered.astype(np.uint8), kernel).astype(bool)


def test_a_textured_plane_renders_back_within_a_few_grey_levels():
    result, views, clean = _textured(occluder=False)
    assert result.counts["faces_unseen"] == 0 and result.counts["faces"] == 2048
    assert result.atlas_rgb.shape[0] >= 64
    for view, photo in zip(views, clean, strict=True):
        rgb, covered = _render(result, view)
        inside = _interior(covered)
        assert inside.mean() > 0.3
        err = np.abs(rgb[inside] - photo[inside].astype(np.float64))
        assert err.mean() < 3.0, (view.name, err.mean())
        assert np.percentile(err, 99) < 15.0, (view.name, np.percentile(err, 99))


def _disc_error(result, views, clean) -> float:
    """Mean error, in view 0, over the pixels where view 0's photo had the occluder."""
    import cv2

    view = views[0]
    xy = view.camera.img_from_cam(
        (view.cam_from_world[:, :3] @ OCCLUDED + view.cam_from_world[:, 3])[None]
    )[0]
    disc = np.zeros(SIZE[::-1], np.uint8)
    cv2.circle(disc, (int(xy[0]), int(xy[1])), 14, 1, -1)
    rgb, covered = _render(result, view)
    mask = disc.astype(bool) & covered
    return float(np.abs(rgb[mask] - clean[0][mask].astype(np.float64)).mean())


def test_an_occluder_in_one_photo_is_not_baked_in():
    result, views, clean = _textured(occluder=True)
    assert result.counts["views_rejected"] > 0
    assert _disc_error(result, views, clean) < 6.0
    # without the photo-consistency check the nearest view wins there and bakes the disc in
    unchecked, views, clean = _textured(occluder=True, outlier_rgb=0.0)
    assert _disc_error(unchecked, views, clean) > 40.0


def test_seam_levelling_evens_out_a_brighter_photo():
    """The nearest photo (the centre's patch) 25 grey levels brighter than the others: levelled,
    the patches agree at the seams, so the model's colours are the true ones up to one offset."""
    vertices, faces = _plane()
    views, photos, clean = _views(False)

    def brighter(rgb: np.ndarray) -> np.ndarray:
        return np.clip(rgb.astype(np.int16) + 25, 0, 255).astype(np.uint8)

    photos[0] = brighter(photos[0])
    views[0] = dataclasses.replace(views[0], small_rgb=brighter(views[0].small_rgb))

    def error(level: bool) -> float:
        cfg = TextureConfig(target_faces=None, atlas_size_px=512, level_seams=level)
        res = texture(vertices, faces, None, views, lambda k: photos[k], cfg)
        errs = []
        for view, photo in zip(views[1:], clean[1:], strict=True):
            rgb, covered = _render(res, view)
            inside = _interior(covered)
            diff = rgb[inside] - photo[inside].astype(np.float64)
            # levelling makes the patches agree, not any photo right: one offset for all is fine
            errs.append(np.abs(diff - np.median(diff, axis=0)).mean())
        return float(np.mean(errs))

    plain, levelled = error(False), error(True)
    assert plain > 3.0  # the brighter patch shows
    assert levelled < 0.5 * plain, (plain, levelled)


def test_edge_neighbours_of_two_triangles():
    nbr = edge_neighbours(np.array([[0, 1, 2], [2, 1, 3]]))
    assert nbr.tolist() == [[-1, 1, -1], [0, -1, -1]]  # edge 1-2: slot 1 of face 0, 0 of face 1


def test_unwrapping_makes_pages_of_the_atlas_size_at_the_density_asked():
    from mvs_cli.texture.atlas import rasterise, unwrap

    vertices, faces = _plane(16)  # area 4: at 150 texels per unit, about 11 pages of 128 px
    atlas = unwrap(vertices, faces, 128, 2, 150.0, max_pages=32)
    assert 6 <= atlas.pages <= 24
    assert abs(atlas.texels_per_unit - 150.0) < 1.0  # the density asked: nothing was lowered
    assert all(w <= 128 and h <= 128 for w, h in atlas.page_sizes)
    assert np.bincount(atlas.page, minlength=atlas.pages).min() > 0
    texels = 0
    for k in range(atlas.pages):
        face_of, _ = rasterise(atlas, k)
        assert set(np.unique(face_of[face_of >= 0])) <= set(atlas.faces_on(k))
        texels += int((face_of >= 0).sum())
    assert abs(texels / (4 * 150.0**2) - 1) < 0.05  # the surface, once, at that density
    few = unwrap(vertices, faces, 128, 2, 150.0, max_pages=3)  # too few pages: lower density
    assert few.pages <= 3 and all(max(s) <= 128 for s in few.page_sizes)
    assert few.texels_per_unit < 150.0 * np.sqrt(3 / 6)
    one = unwrap(vertices, faces, 128, 2, 150.0, max_pages=1)
    assert one.pages == 1 and max(one.width_px, one.height_px) <= 128


def test_a_model_of_several_pages_renders_back_and_is_written_whole(tmp_path: Path):
    from mvs_cli.eval.render import read_mesh
    from mvs_cli.o3d import open3d
    from mvs_cli.workspace import Workspace

    result, views, clean = _textured(occluder=False, atlas_size_px=64, atlas_max_pages=12)
    assert result.counts["atlas_pages"] == len(result.pages) >= 2
    assert all(max(p.shape[:2]) <= 64 for p in result.pages)
    ws = Workspace(tmp_path / "ws")
    ws.mesh_dir.mkdir(parents=True)
    files = ws.save_textured(result)
    pngs = [p.name for p in files if p.suffix == ".png"]
    assert pngs[:2] == ["textured.png", "textured_1.png"] and len(pngs) == len(result.pages)
    mtl = ws.textured_path("mtl").read_text()
    assert all(f"map_Kd {name}" in mtl for name in pngs)
    o3d_mesh = open3d().io.read_triangle_mesh(str(ws.textured_path("obj")), True)
    assert len(o3d_mesh.triangles) == len(result.faces)
    assert len(o3d_mesh.textures) >= len(pngs)
    for path in (ws.textured_path("obj"), ws.textured_path("glb")):
        v, f, colours = read_mesh(path)
        assert len(colours.textures) == len(pngs) and len(f) == len(result.faces)
        renderer = MeshRenderer(v, f, colours)
        for view, photo in zip(views[:2], clean[:2], strict=True):
            rgb, covered = renderer.render(view.camera, view.cam_from_world, SIZE)
            inside = _interior(covered)
            err = np.abs(rgb[inside] - photo[inside].astype(np.float64))
            assert inside.mean() > 0.3 and err.mean() < 3.0, (path.name, err.mean())
    single, _, _ = _textured(occluder=False, atlas_size_px=1024)
    assert len(single.pages) == 1
    ws.save_textured(single)  # the earlier atlas's other pages go
    assert sorted(p.name for p in ws.mesh_dir.glob("*.png")) == ["textured.png"]
    assert "textured_1" not in ws.textured_path("mtl").read_text()


# ---- the stage on the small finished workspace --------------------------------------------
@pytest.fixture
def textured_ws(small_finished_ws, tmp_path: Path):
    from mvs_cli.workspace import Workspace

    shutil.copytree(small_finished_ws.root, tmp_path / "ws")
    return Workspace(tmp_path / "ws")


def test_the_stage_writes_a_model_other_readers_open(small_finished_ws):
    import trimesh

    from mvs_cli.o3d import open3d

    ws = small_finished_ws
    obj, mtl, png, glb = ws.textured_paths()
    assert all(p.is_file() for p in (obj, mtl, png, glb))
    assert "mtllib textured.mtl" in obj.read_text()[:200]
    assert "map_Kd textured.png" in mtl.read_text()  # relative, beside the OBJ
    loaded = trimesh.load(obj, process=False, force="mesh")
    assert loaded.visual.kind == "texture" and loaded.visual.material.image is not None
    counts = ws.record("texture").counts
    assert len(loaded.faces) == counts["faces"] <= ws.record("mesh").counts["faces"]
    o3d_mesh = open3d().io.read_triangle_mesh(str(obj), True)  # with its textures
    assert len(o3d_mesh.triangles) == counts["faces"] and o3d_mesh.has_textures()
    from mvs_cli.fusion.meshing import load_mesh

    back = load_mesh(glb)  # glTF's y-up frame turned back
    assert np.allclose(np.sort(back.vertices[:, 2]), np.sort(loaded.vertices[:, 2]), atol=1e-5)


def test_the_textured_model_scores_above_the_vertex_colours(small_finished_ws):
    from mvs_cli.eval.render import render_eval

    ws = small_finished_ws
    # at the photos' full size, as the texture is made for (a render has no mip-maps: at a
    # fraction of it, the atlas's detail aliases where the vertex colours are already blurred)
    full = render_eval(ws)
    textured = render_eval(ws, ws.textured_path("obj"))
    assert textured.mean_covered_fraction == pytest.approx(full.mean_covered_fraction, abs=0.05)
    assert textured.mean_psnr_db > full.mean_psnr_db + 1.0


def test_the_stage_is_up_to_date_and_remakes_a_damaged_atlas(textured_ws):
    from mvs_cli.config import load_config
    from mvs_cli.stages import texture as stage

    ws = textured_ws
    cfg = load_config("fast").texture
    cfg = dataclasses.replace(cfg, target_faces=3000)
    first = stage.run(ws, cfg)
    assert not first.skipped and first.counts["faces"] <= 3000
    assert stage.run(ws, cfg).skipped
    png = ws.textured_path("png")
    good = png.read_bytes()
    png.write_bytes(good[: len(good) // 2])  # truncated
    again = stage.run(ws, cfg)
    assert not again.skipped and png.read_bytes()[:8] == good[:8]
    assert png.stat().st_size > len(good) // 2
    changed = stage.run(ws, dataclasses.replace(cfg, smoothness=0.0))
    assert not changed.skipped


def test_bad_settings_are_refused_in_one_line(textured_ws):
    from click.testing import CliRunner

    from mvs_cli.cli import cli

    res = CliRunner().invoke(cli, ["texture", str(textured_ws.root), "--atlas-size-px", "10"])
    assert res.exit_code == 2
    assert "--atlas-size-px" in res.output and "Traceback" not in res.output


def test_ctrl_c_stops_the_unwrapping_within_seconds():
    """xatlas holds the GIL for its whole run: it runs in a child process, which Ctrl-C (here a
    SIGINT to the parent alone) ends at once, instead of after the unwrapping."""
    import os
    import signal
    import subprocess
    import sys
    import textwrap
    import time

    script = textwrap.dedent(
        """
        import time, trimesh
        from mvs_cli.texture.atlas import unwrap
        sphere = trimesh.creation.icosphere(subdivisions=8)  # 1.3M faces: xatlas takes > 5 s
        print("started", flush=True)
        try:
            unwrap(sphere.vertices, sphere.faces, 4096, 2)
            print("finished", flush=True)
        except KeyboardInterrupt:
            print("interrupted", flush=True)
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        assert proc.stdout.readline().strip() == "started"
        children: list[str] = []
        for _ in range(100):  # the child starts once the blocks are written
            children = subprocess.run(
                ["pgrep", "-P", str(proc.pid)], capture_output=True, text=True
            ).stdout.split()
            if children:
                break
            time.sleep(0.2)
        assert children, "no xatlas process"
        time.sleep(0.5)  # inside xatlas
        t0 = time.monotonic()
        os.kill(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        assert "interrupted" in out and time.monotonic() - t0 < 3.0
        assert not any(Path(f"/proc/{c}").exists() for c in children)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
