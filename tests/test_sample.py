"""Tests of the synthetic sample scenes (mvs_cli.sample): layout, determinism, GT conventions.

The small scene is generated once per module (about 10 s); the geometric tests pin the
conventions that later stages rely on: cam_from_world poses, COLMAP's pixel centres at
half-integers, z-depth (not range) in world units, and the mesh in the world frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from mvs_cli.errors import SampleSceneError
from mvs_cli.sample import DEFAULT_SCENE, SceneSummary, list_scenes, write_scene

SMALL = "plane_box"


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SceneSummary]:
    out = tmp_path_factory.mktemp("sample") / SMALL
    return out, write_scene(SMALL, out)


@pytest.fixture(scope="module")
def gt_model(small_scene: tuple[Path, SceneSummary]) -> pycolmap.Reconstruction:
    return pycolmap.Reconstruction(str(small_scene[0] / "gt" / "sparse"))


def _depth(root: Path, name: str) -> np.ndarray:
    with np.load(root / "gt" / "depth" / f"{name}.npz") as z:
        return z["depth"]


def _image_by_name(model: pycolmap.Reconstruction, name: str) -> pycolmap.Image:
    return next(im for im in model.images.values() if im.name == name)


def _cam_from_world(image: pycolmap.Image) -> tuple[np.ndarray, np.ndarray]:
    m = np.asarray(image.cam_from_world().matrix())
    return m[:, :3], m[:, 3]


def _backproject(
    camera: pycolmap.Camera, image: pycolmap.Image, xy: np.ndarray, depth: np.ndarray
) -> np.ndarray:
    """World points of pixel positions ``xy`` (COLMAP pixels) at z-depths ``depth``."""
    R, t = _cam_from_world(image)
    xn = np.asarray(camera.cam_from_img(xy.astype(np.float64)))
    X_cam = np.column_stack([xn, np.ones(len(xn))]) * depth[:, None]
    return (X_cam - t) @ R  # R^T (X_cam - t), row vectors


def _project(
    camera: pycolmap.Camera, image: pycolmap.Image, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions and z-depths of world points ``X`` in ``image``."""
    R, t = _cam_from_world(image)
    X_cam = X @ R.T + t
    return np.asarray(camera.img_from_cam(X_cam)), X_cam[:, 2]


def _bilinear(img: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear sample of ``img`` at COLMAP pixel positions; also the 4-neighbour min/max ratio."""
    x = xy[:, 0] - 0.5
    y = xy[:, 1] - 0.5
    x0 = np.clip(np.floor(x).astype(int), 0, img.shape[1] - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, img.shape[0] - 2)
    fx = (x - x0)[:, None] if img.ndim == 3 else x - x0
    fy = (y - y0)[:, None] if img.ndim == 3 else y - y0
    a, b = img[y0, x0], img[y0, x0 + 1]
    c, d = img[y0 + 1, x0], img[y0 + 1, x0 + 1]
    val = (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy
    stack = np.stack([a, b, c, d], axis=-1)
    spread = stack.min(axis=-1) / np.maximum(stack.max(axis=-1), 1e-12)
    return val, spread


# ---------------------------------------------------------------------- API


def test_list_scenes_has_default() -> None:
    scenes = dict(list_scenes())
    assert DEFAULT_SCENE == "still_life"
    assert DEFAULT_SCENE in scenes and SMALL in scenes
    assert all(desc and "\n" not in desc for desc in scenes.values())


def test_unknown_scene_raises(tmp_path: Path) -> None:
    with pytest.raises(SampleSceneError) as info:
        write_scene("no_such_scene", tmp_path / "x")
    msg = str(info.value)
    assert "no_such_scene" in msg and "still_life" in msg and SMALL in msg
    assert "\n" not in msg
    assert not (tmp_path / "x").exists()


def test_foreign_folder_refused(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(SampleSceneError, match=str(tmp_path)):
        write_scene(SMALL, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_uncreatable_folder_raises(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(SampleSceneError, match="file"):
        write_scene(SMALL, blocker / "scene")
    with pytest.raises(SampleSceneError, match="file"):
        write_scene(SMALL, blocker)


def _fake_render(spec: object, meta: dict, tmp: Path) -> None:
    """Stand-in for the renderer: the layout's folders and scene.json, no pixels."""
    root = tmp / "scene"
    (root / "images").mkdir(parents=True)
    (root / "images" / "view_000.png").write_bytes(b"png")
    (root / "gt" / "sparse").mkdir(parents=True)
    (root / "scene.json").write_text(json.dumps(meta))


def test_force_replaces_only_our_entries(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import mvs_cli.sample.writer as writer

    monkeypatch.setattr(writer, "_render_into", _fake_render)
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "old.jpg").write_bytes(b"old")
    summary = write_scene(SMALL, tmp_path, force=True)
    assert not summary.reused
    assert (tmp_path / "notes.txt").read_text() == "mine"
    assert [p.name for p in (tmp_path / "images").iterdir()] == ["view_000.png"]
    assert json.loads((tmp_path / "scene.json").read_text())["name"] == SMALL
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp left


def test_previous_other_scene_is_replaced(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import mvs_cli.sample.writer as writer

    monkeypatch.setattr(writer, "_render_into", _fake_render)
    out = tmp_path / "scene"
    write_scene(DEFAULT_SCENE, out)  # a (fake) previous output of ours, another scene
    assert json.loads((out / "scene.json").read_text())["name"] == DEFAULT_SCENE
    write_scene(SMALL, out)  # no force needed
    assert json.loads((out / "scene.json").read_text())["name"] == SMALL
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]


def test_same_scene_is_reused(small_scene: tuple[Path, SceneSummary]) -> None:
    root, first = small_scene
    again = write_scene(SMALL, root)
    assert again.reused and not first.reused
    assert again.num_views == first.num_views


# ---------------------------------------------------------------------- layout


def test_layout_shapes_and_dtypes(small_scene: tuple[Path, SceneSummary]) -> None:
    root, summary = small_scene
    meta = json.loads((root / "scene.json").read_text())
    assert meta["name"] == SMALL and meta["num_views"] == summary.num_views
    assert isinstance(meta["seed"], int) and "world_units" in meta
    names = sorted(p.name for p in (root / "images").iterdir())
    assert names == [f"view_{i:03d}.png" for i in range(summary.num_views)]
    assert names == meta["images"]
    for name in names:
        img = cv2.imread(str(root / "images" / name), cv2.IMREAD_UNCHANGED)
        assert img.shape == (summary.height_px, summary.width_px, 3)
        assert img.dtype == np.uint8
        depth = _depth(root, name)
        assert depth.dtype == np.float32
        assert depth.shape == (summary.height_px, summary.width_px)
        assert np.all(np.isfinite(depth)) and depth.min() >= 0.0
        assert 0.3 < (depth > 0).mean() < 0.98  # surfaces and some sky
    pts = (root / "gt" / "sparse" / "points3D.txt").read_text()
    assert all(line.startswith("#") for line in pts.splitlines())
    assert (root / "gt" / "mesh.ply").stat().st_size > 0


def test_deterministic(small_scene: tuple[Path, SceneSummary], tmp_path: Path) -> None:
    root, _ = small_scene
    other = tmp_path / "again"
    write_scene(SMALL, other)
    files = sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(other) for p in other.rglob("*") if p.is_file())
    for rel in files:
        assert (root / rel).read_bytes() == (other / rel).read_bytes(), rel


# ---------------------------------------------------------------------- ground truth


def test_gt_model_loads(
    small_scene: tuple[Path, SceneSummary], gt_model: pycolmap.Reconstruction
) -> None:
    _, summary = small_scene
    assert len(gt_model.cameras) == 1 and len(gt_model.images) == summary.num_views
    cam = gt_model.cameras[1]
    assert cam.model.name == "PINHOLE"
    assert (cam.width, cam.height) == (summary.width_px, summary.height_px)
    fx, fy, cx, cy = cam.params
    assert fx == fy and 1.0 <= fx / cam.width <= 1.2
    assert (cx, cy) == (cam.width / 2, cam.height / 2)
    assert all(im.camera_id == 1 for im in gt_model.images.values())
    assert len(gt_model.points3D) == 0
    centers = np.array([im.projection_center() for im in gt_model.images.values()])
    # Cameras above the ground, all around the scene, not coplanar.
    assert centers[:, 2].min() > 0.5
    assert np.ptp(centers[:, 2]) > 0.3
    az = np.sort(np.arctan2(centers[:, 1], centers[:, 0]))
    assert np.diff(np.concatenate([az, az[:1] + 2 * np.pi])).max() < np.deg2rad(45)


def test_depth_matches_mesh_raycast(
    small_scene: tuple[Path, SceneSummary], gt_model: pycolmap.Reconstruction
) -> None:
    """Casting the mesh through pycolmap's pixel centres reproduces the GT depth exactly."""
    from mvs_cli.o3d import open3d

    o3d = open3d()
    root, summary = small_scene
    mesh = o3d.t.io.read_triangle_mesh(str(root / "gt" / "mesh.ply"))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    cam = gt_model.cameras[1]
    jj, ii = np.mgrid[0 : summary.height_px, 0 : summary.width_px]
    xy = np.column_stack([ii.ravel() + 0.5, jj.ravel() + 0.5])
    xn = np.asarray(cam.cam_from_img(xy))
    for name in ("view_000.png", "view_005.png"):
        image = _image_by_name(gt_model, name)
        R, _ = _cam_from_world(image)
        dirs = np.column_stack([xn, np.ones(len(xn))]) @ R  # R^T (x, y, 1): z-depth = t_hit
        origin = np.broadcast_to(np.asarray(image.projection_center()), dirs.shape)
        rays = np.hstack([origin, dirs]).astype(np.float32)
        t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        expected = np.where(np.isfinite(t_hit), t_hit, 0.0).reshape(ii.shape)
        depth = _depth(root, name)
        assert np.array_equal(depth > 0, expected > 0)
        fg = depth > 0
        rel = np.abs(depth[fg] - expected[fg]) / depth[fg]
        assert rel.max() < 1e-4


def test_two_view_consistency_and_mesh(
    small_scene: tuple[Path, SceneSummary], gt_model: pycolmap.Reconstruction
) -> None:
    """Back-project view A with its depth, project into B: agreeing points reproject exactly."""
    from mvs_cli.o3d import open3d

    o3d = open3d()
    root, _ = small_scene
    cam = gt_model.cameras[1]
    mesh = o3d.t.io.read_triangle_mesh(str(root / "gt" / "mesh.ply"))
    mesh_scene = o3d.t.geometry.RaycastingScene()
    mesh_scene.add_triangles(mesh)
    for name_a, name_b in (("view_000.png", "view_001.png"), ("view_003.png", "view_005.png")):
        im_a, im_b = _image_by_name(gt_model, name_a), _image_by_name(gt_model, name_b)
        depth_a, depth_b = _depth(root, name_a), _depth(root, name_b)
        jj, ii = np.nonzero(depth_a[::3, ::3] > 0)
        jj, ii = jj * 3, ii * 3
        xy_a = np.column_stack([ii + 0.5, jj + 0.5])
        X = _backproject(cam, im_a, xy_a, depth_a[jj, ii].astype(np.float64))

        # The back-projected points lie on the GT mesh.
        dist = mesh_scene.compute_distance(o3d.core.Tensor(X.astype(np.float32))).numpy()
        assert np.median(dist) < 1e-5 and dist.max() < 1e-3

        uv_b, z_b = _project(cam, im_b, X)
        inside = (
            (z_b > 0)
            & (uv_b[:, 0] >= 0.5)
            & (uv_b[:, 0] <= cam.width - 0.5)
            & (uv_b[:, 1] >= 0.5)
            & (uv_b[:, 1] <= cam.height - 0.5)
        )
        assert inside.mean() > 0.5  # neighbouring views overlap strongly
        d_b, spread = _bilinear(depth_b.astype(np.float64), uv_b[inside])
        smooth = spread > 0.98  # four neighbours on one surface
        agree = smooth & (np.abs(d_b - z_b[inside]) < 0.005 * z_b[inside])
        assert agree.sum() > 0.5 * inside.sum()

        X_b = _backproject(cam, im_b, uv_b[inside][agree], d_b[agree])
        uv_a, _ = _project(cam, im_a, X_b)
        err = np.linalg.norm(uv_a - xy_a[inside][agree], axis=1)
        assert np.median(err) < 0.05 and np.quantile(err, 0.99) < 0.5

        # Lambertian and same lighting: the two views see the same colours there.
        rgb_a = cv2.imread(str(root / "images" / name_a))[..., ::-1].astype(np.float64)
        rgb_b = cv2.imread(str(root / "images" / name_b))[..., ::-1].astype(np.float64)
        col_a = rgb_a[jj, ii][inside][agree]
        col_b, _ = _bilinear(rgb_b, uv_b[inside][agree])
        assert np.median(np.abs(col_a - col_b)) < 12.0


def test_images_are_textured(small_scene: tuple[Path, SceneSummary]) -> None:
    root, summary = small_scene
    for i in (0, summary.num_views // 2):
        name = f"view_{i:03d}.png"
        grey = cv2.imread(str(root / "images" / name), cv2.IMREAD_GRAYSCALE).astype(np.float32)
        mean = cv2.blur(grey, (5, 5))
        std = np.sqrt(np.maximum(cv2.blur(grey * grey, (5, 5)) - mean * mean, 0.0))
        fg = cv2.erode((_depth(root, name) > 0).astype(np.uint8), np.ones((5, 5))) > 0
        assert fg.mean() > 0.3
        assert (std[fg] > 4.0).mean() > 0.85
        sky = cv2.erode((_depth(root, name) == 0).astype(np.uint8), np.ones((5, 5))) > 0
        assert np.median(std[sky]) < 1.0  # smooth background


def test_a_scene_renders_from_any_number_of_views_at_any_size(tmp_path: Path) -> None:
    """``--views``/``--size``: the same scene and field of view, other cameras; the ground
    truth follows (the depth of the grid's views agrees with their poses and the mesh)."""
    import trimesh

    from mvs_cli.sample.scenes import get_scene, variant

    base = get_scene(SMALL)
    spec = variant(base, num_views=30, size_px=(160, 100))
    assert spec.rig.num_views == 30 and spec.rig.focal_px == base.rig.focal_px / 4
    assert variant(base) is base
    with pytest.raises(SampleSceneError, match="--views 1"):
        variant(base, num_views=1)
    with pytest.raises(SampleSceneError, match="--layout"):
        variant(base, layout="spiral")

    out = tmp_path / "grid"
    s = write_scene(SMALL, out, num_views=9, size_px=(96, 72), layout="grid")
    assert (s.num_views, s.width_px, s.height_px) == (9, 96, 72)
    names = sorted(p.name for p in (out / "images").iterdir())
    assert len(names) == 9 and cv2.imread(str(out / "images" / names[0])).shape == (72, 96, 3)
    model = pycolmap.Reconstruction(str(out / "gt" / "sparse"))
    rig = variant(base, 9, (96, 72), "grid").rig
    mesh = trimesh.load(out / "gt" / "mesh.ply", force="mesh")
    ground_top = float(mesh.vertices[:, 2].max())
    for im in model.images.values():
        R, t = _cam_from_world(im)
        centre = -R.T @ t
        assert abs(centre[2] - (rig.target[2] + rig.grid_height)) < 0.1 * rig.grid_height
        assert R[2, 2] < -np.cos(np.deg2rad(rig.grid_tilt_deg + 3))  # looking down
        depth = _depth(out, im.name)
        assert (depth > 0).mean() > 0.95  # the survey sees the ground, not the sky
        # the nearest surface is no nearer than the top of the scene allows
        assert depth[depth > 0].min() > (centre[2] - ground_top) * 0.9
    again = write_scene(SMALL, out, num_views=9, size_px=(96, 72), layout="grid")
    assert again.reused
    other = write_scene(SMALL, out, num_views=4, size_px=(96, 72), layout="grid")
    assert not other.reused and len(list((out / "images").iterdir())) == 4


def test_the_sample_command_refuses_a_bad_size_in_one_line(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from mvs_cli.cli import cli

    for args in (["--size", "800"], ["--size", "8x8"], ["--views", "1"]):
        res = CliRunner().invoke(cli, ["sample", SMALL, str(tmp_path / "x"), *args])
        assert res.exit_code == 2, (args, res.output)
        assert args[0] in res.output and "Traceback" not in res.output
    assert not (tmp_path / "x").exists()
