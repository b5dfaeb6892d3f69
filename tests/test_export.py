"""mvs export: every format read back by the library that opens it (pycolmap, nerfstudio's
conventions, open3d, trimesh) and compared with the finished workspace; the refusals; the
command."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import trimesh
from click.testing import CliRunner
from PIL import Image

from mvs_cli.cli import cli
from mvs_cli.errors import ExportFormatError, ExportTargetError, MissingInputError
from mvs_cli.export import FORMATS, ExportResult, export
from mvs_cli.o3d import open3d
from mvs_cli.workspace import Workspace

pytestmark = pytest.mark.slow  # reads the finished workspace of the whole pipeline


@pytest.fixture(scope="module")
def exports(small_finished_ws: Workspace, tmp_path_factory) -> dict[str, ExportResult]:
    """Every format exported once from the shared workspace (which is only read)."""
    base = tmp_path_factory.mktemp("exports")
    return {fmt: export(small_finished_ws, fmt, base / fmt) for fmt in FORMATS}


@pytest.fixture
def ws_copy(small_finished_ws: Workspace, tmp_path: Path) -> Workspace:
    shutil.copytree(small_finished_ws.root, tmp_path / "ws")
    return Workspace(tmp_path / "ws")


def by_name(rec: pycolmap.Reconstruction) -> dict[str, pycolmap.Image]:
    return {im.name: im for im in rec.images.values()}


def assert_same_model(got: pycolmap.Reconstruction, ref: pycolmap.Reconstruction) -> None:
    """Same images (by name), cameras, poses within 1e-9 and point count."""
    got_images, ref_images = by_name(got), by_name(ref)
    assert sorted(got_images) == sorted(ref_images)
    for name, ref_im in ref_images.items():
        im = got_images[name]
        assert im.has_pose == ref_im.has_pose, name
        cam, ref_cam = got.cameras[im.camera_id], ref.cameras[ref_im.camera_id]
        assert cam.model == ref_cam.model, name
        assert (cam.width, cam.height) == (ref_cam.width, ref_cam.height), name
        np.testing.assert_allclose(cam.params, ref_cam.params, rtol=0, atol=1e-9)
        np.testing.assert_allclose(
            im.cam_from_world().matrix(), ref_im.cam_from_world().matrix(), rtol=0, atol=1e-9
        )
    assert got.num_points3D() == ref.num_points3D()


# ---- COLMAP --------------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt, suffix", [("colmap-text", ".txt"), ("colmap-bin", ".bin")])
def test_colmap_export_reads_back_as_the_workspace_models(
    exports: dict[str, ExportResult], small_finished_ws: Workspace, fmt: str, suffix: str
):
    ws, out = small_finished_ws, exports[fmt].out
    for folder in (out / "sparse", out / "dense" / "sparse"):
        assert {p.suffix for p in folder.iterdir()} == {suffix}, folder
    _, ref = ws.load_sfm_model("test")
    sparse = pycolmap.Reconstruction(str(out / "sparse"))
    assert_same_model(sparse, ref)
    assert sparse.num_points3D() == ws.record("sfm").details.models[0]["points3D"]
    assert {c.model.name for c in sparse.cameras.values()} != {"PINHOLE"}  # original cameras

    dense_ref = ws.load_dense_model("test")
    dense = pycolmap.Reconstruction(str(out / "dense" / "sparse"))
    assert_same_model(dense, dense_ref)
    assert {c.model.name for c in dense.cameras.values()} == {"PINHOLE"}
    for im in dense.images.values():
        copied = out / "dense" / "images" / im.name
        assert copied.read_bytes() == ws.undistorted_image_path(im.name).read_bytes()
        cam = dense.cameras[im.camera_id]
        with Image.open(copied) as img:
            assert img.size == (cam.width, cam.height)
    assert exports[fmt].counts == {
        "images": ref.num_reg_images(),
        "points": ref.num_points3D(),
        "dense_images": dense_ref.num_reg_images(),
    }


# ---- nerfstudio ----------------------------------------------------------------------------------
def cam_from_world_of(transform_matrix: list[list[float]]) -> np.ndarray:
    """nerfstudio's camera-to-world (OpenGL camera axes) back to COLMAP's (3, 4) world-to-camera
    (OpenCV camera axes)."""
    world_from_cam = np.array(transform_matrix, dtype=np.float64)
    assert world_from_cam.shape == (4, 4)
    np.testing.assert_allclose(world_from_cam[3], [0, 0, 0, 1], atol=0)
    world_from_cam[:3, 1:3] *= -1  # OpenGL (y up, z back) to OpenCV (y down, z forward)
    return np.linalg.inv(world_from_cam)[:3]


def test_nerfstudio_transforms_give_back_the_undistorted_cameras(
    exports: dict[str, ExportResult], small_finished_ws: Workspace
):
    ws, out = small_finished_ws, exports["nerfstudio"].out
    meta = json.loads((out / "transforms.json").read_text())
    ref = ws.load_dense_model("test")
    images = {n: im for n, im in by_name(ref).items() if im.has_pose}
    assert meta["camera_model"] == "OPENCV"
    assert "applied_transform" not in meta  # the workspace's own world frame
    frames = {f["file_path"].removeprefix("images/"): f for f in meta["frames"]}
    assert sorted(frames) == sorted(images) and len(frames) == len(meta["frames"])
    for name, frame in frames.items():
        im = images[name]
        cam = ref.cameras[im.camera_id]
        np.testing.assert_allclose(
            cam_from_world_of(frame["transform_matrix"]),
            im.cam_from_world().matrix(),
            rtol=0,
            atol=1e-6,
        )
        assert [frame[k] for k in ("fl_x", "fl_y", "cx", "cy")] == list(cam.params)
        assert (frame["w"], frame["h"]) == (cam.width, cam.height)
        assert frame["camera_model"] == "OPENCV"
        assert all(frame[k] == 0 for k in ("k1", "k2", "p1", "p2"))
        assert frame["colmap_im_id"] == im.image_id
        path = out / frame["file_path"]
        assert path.read_bytes() == ws.undistorted_image_path(name).read_bytes()
        with Image.open(path) as img:
            assert img.size == (frame["w"], frame["h"])


def test_nerfstudio_cameras_project_the_sparse_points_onto_their_observations(
    exports: dict[str, ExportResult], small_finished_ws: Workspace
):
    """The OpenGL convention end to end: a point in front of a camera has z < 0 in its frame,
    and pixel rows grow downwards while y grows upwards."""
    out = exports["nerfstudio"].out
    meta = json.loads((out / "transforms.json").read_text())
    ref = small_finished_ws.load_dense_model("test")
    errors = []
    for frame in meta["frames"]:
        im = ref.images[frame["colmap_im_id"]]
        cam_from_world = np.linalg.inv(np.array(frame["transform_matrix"]))[:3]
        obs = [p for p in im.points2D if p.has_point3D()]
        xyz = np.array([ref.points3D[p.point3D_id].xyz for p in obs])
        cam = xyz @ cam_from_world[:, :3].T + cam_from_world[:, 3]
        assert (cam[:, 2] < 0).all()
        u = frame["cx"] + frame["fl_x"] * cam[:, 0] / -cam[:, 2]
        v = frame["cy"] - frame["fl_y"] * cam[:, 1] / -cam[:, 2]
        errors.append(np.linalg.norm(np.stack([u, v], 1) - [p.xy for p in obs], axis=1))
    errors = np.concatenate(errors)
    assert len(errors) > 100 and np.median(errors) < 1.0, np.median(errors)


def test_nerfstudio_sparse_points_are_the_models(
    exports: dict[str, ExportResult], small_finished_ws: Workspace
):
    out = exports["nerfstudio"].out
    meta = json.loads((out / "transforms.json").read_text())
    cloud = open3d().io.read_point_cloud(str(out / meta["ply_file_path"]))
    ref = small_finished_ws.load_dense_model("test")
    ids = sorted(ref.points3D)
    xyz = np.array([ref.points3D[i].xyz for i in ids])
    rgb = np.array([ref.points3D[i].color for i in ids])
    assert len(cloud.points) == len(ids) == exports["nerfstudio"].counts["points"]
    np.testing.assert_allclose(np.asarray(cloud.points), xyz, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.round(np.asarray(cloud.colors) * 255), rgb)


# ---- fused points --------------------------------------------------------------------------------
def test_ply_export_has_unit_normals_towards_the_cameras(
    exports: dict[str, ExportResult], small_finished_ws: Workspace
):
    ws, res = small_finished_ws, exports["ply"]
    assert [p.name for p in res.files] == ["fused.ply"]
    cloud = open3d().io.read_point_cloud(str(res.out / "fused.ply"))
    assert cloud.has_normals() and cloud.has_colors()
    n = len(cloud.points)
    assert n == ws.record("fuse").counts["points"] == res.counts["points"] > 1000
    assert n == len(trimesh.load(ws.fused_cloud_path).vertices)
    normals = np.asarray(cloud.normals)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3)
    colours = np.asarray(cloud.colors)
    assert colours.std() > 0.01  # the images' colours, not a constant
    # oriented: towards the camera that sees the point best (the nearest one)
    xyz = np.asarray(cloud.points)
    centres = np.array([im.projection_center() for im in ws.load_dense_model("t").images.values()])
    nearest = centres[np.argmin(np.linalg.norm(xyz[:, None] - centres[None], axis=2), axis=1)]
    facing = np.sum((nearest - xyz) * normals, axis=1) > 0
    assert facing.mean() > 0.95, facing.mean()


# ---- mesh ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "fmt, name", [("obj", "mesh.obj"), ("glb", "mesh.glb"), ("mesh-ply", "mesh.ply")]
)
def test_mesh_exports_keep_vertices_faces_and_colours(
    exports: dict[str, ExportResult], small_finished_ws: Workspace, fmt: str, name: str
):
    ws, res = small_finished_ws, exports[fmt]
    assert [p.name for p in res.files] == [name]
    ref = trimesh.load(ws.mesh_path, process=False)
    got = trimesh.load(res.out / name, force="mesh", process=False)
    counts = ws.record("mesh").counts
    assert len(got.vertices) == len(ref.vertices) == counts["vertices"] == res.counts["vertices"]
    assert len(got.faces) == len(ref.faces) == counts["faces"] == res.counts["faces"]
    want = ref.vertices
    if fmt == "glb":  # glTF is y up: the model's (x, y, z) is stored as (x, z, -y)
        want = np.column_stack([want[:, 0], want[:, 2], -want[:, 1]])
    np.testing.assert_allclose(got.vertices, want, atol=1e-6)
    np.testing.assert_array_equal(got.faces, ref.faces)
    assert got.visual.kind == "vertex"
    np.testing.assert_array_equal(got.visual.vertex_colors, ref.visual.vertex_colors)


def test_the_textured_export_opens_where_it_is_moved(
    exports: dict[str, ExportResult], small_finished_ws: Workspace, tmp_path: Path
):
    res = exports["textured"]
    names = ["textured.glb", "textured.mtl", "textured.obj", "textured.png"]
    assert sorted(p.name for p in res.files) == names
    moved = tmp_path / "elsewhere"
    shutil.copytree(res.out, moved)  # relative paths: the folder works anywhere
    got = trimesh.load(moved / "textured.obj", force="mesh", process=False)
    assert got.visual.kind == "texture" and got.visual.material.image is not None
    faces = small_finished_ws.record("texture").counts["faces"]
    assert len(got.faces) == res.counts["faces"] == faces


# ---- refusals ------------------------------------------------------------------------------------
def test_an_export_before_the_mesh_names_the_command(ws_copy: Workspace, tmp_path: Path):
    ws_copy.invalidate("mesh")
    shutil.rmtree(ws_copy.mesh_dir)
    out = tmp_path / "out"
    with pytest.raises(MissingInputError, match=r"no mesh in .*: run `mvs mesh .*` before"):
        export(ws_copy, "glb", out)
    assert not out.exists()  # inputs checked before anything is written
    assert export(ws_copy, "ply", out).counts["points"] > 0  # the stages before it still export


def test_a_non_empty_folder_is_replaced_only_with_force(
    small_finished_ws: Workspace, tmp_path: Path
):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(ExportTargetError, match="not empty.*--force"):
        export(small_finished_ws, "mesh-ply", out)
    assert (out / "keep.txt").read_text() == "mine"
    res = export(small_finished_ws, "mesh-ply", out, force=True)
    assert sorted(p.name for p in out.iterdir()) == ["mesh.ply"] == [p.name for p in res.files]


def test_bad_formats_and_folders_are_refused(ws_copy: Workspace, tmp_path: Path):
    ws = ws_copy
    with pytest.raises(ExportFormatError, match="'stl'.*colmap-text, colmap-bin, nerfstudio"):
        export(ws, "stl", tmp_path / "out")
    for inside in (ws.root, ws.root / "exports", ws.root.parent):
        with pytest.raises(ExportTargetError, match="overlaps the workspace"):
            export(ws, "ply", inside, force=True)
    (tmp_path / "file").write_text("")
    with pytest.raises(ExportTargetError, match="not a folder"):
        export(ws, "ply", tmp_path / "file", force=True)
    assert not (ws.root / "exports").exists()


# ---- the command ---------------------------------------------------------------------------------
def test_export_command(ws_copy: Workspace, tmp_path: Path):
    out = tmp_path / "out"
    run = CliRunner().invoke(cli, ["export", str(ws_copy.root), "nerfstudio", str(out)])
    assert run.exit_code == 0, run.output
    lines = run.stdout.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"export: nerfstudio in {out}: frames 8, ")
    assert (out / "transforms.json").is_file()
    again = CliRunner().invoke(cli, ["export", str(ws_copy.root), "nerfstudio", str(out)])
    assert again.exit_code == 2 and "mvs: error: export folder" in again.stderr
    assert "Traceback" not in again.stderr
    forced = CliRunner().invoke(cli, ["export", str(ws_copy.root), "ply", str(out), "--force"])
    assert forced.exit_code == 0 and "export: ply in" in forced.stdout
    bad = CliRunner().invoke(cli, ["export", str(ws_copy.root), "stl", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "colmap-text" in bad.stderr
