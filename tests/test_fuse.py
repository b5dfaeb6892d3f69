"""Fusion and meshing: exact synthetic depth maps of a sphere and a box (surface error, closed
mesh, region, chunks, exports), ground-truth depth of the sample scene scored by
mesh-eval, and bad input through the CLI."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from scipy.spatial import cKDTree

from mvs_cli.cli import cli
from mvs_cli.config import load_config
from mvs_cli.errors import MissingInputError
from mvs_cli.eval.mesh import evaluate_mesh, parse_tau
from mvs_cli.fusion.plan import BlockGrid, Region, VolumeTooLargeError
from mvs_cli.fusion.volume import TsdfVolume, _local_voxels, canonical_mesh
from mvs_cli.stages import fuse, mesh
from mvs_cli.stages.depth import record_given_maps
from mvs_cli.workspace import Workspace

from synth_depth import box_workspace, sphere_workspace  # isort: skip

CFG = load_config()


def colour_at(p: np.ndarray) -> np.ndarray:
    """The sphere's colour at world points (N, 3), 0..255: linear in the position, so that a
    colour moved to another vertex shows (a flat colour would hide it)."""
    return 127.5 + 127.0 * np.asarray(p, float)


def colour_error(m) -> float:
    """The largest difference between a mesh's (or cloud's) vertex colours and colour_at."""
    c = np.asarray(m.visual.vertex_colors)[:, :3].astype(float)
    return float(np.abs(c - colour_at(m.vertices)).max())


# a voxel (0.04 here) moves the colour by 5: TSDF colours are the views' at the voxels, within
# a voxel of the surface point (measured: at most 4.4)
COLOUR_TOLERANCE = 8.0


@pytest.fixture(scope="module")
def sphere_ws(tmp_path_factory) -> Workspace:
    ws = sphere_workspace(tmp_path_factory.mktemp("sphere") / "ws", colour=colour_at)
    fuse.run(ws, CFG.fuse)
    mesh.run(ws, dataclasses.replace(CFG.mesh, formats=("ply", "obj", "glb")))
    return ws


def test_local_voxel_layout_matches_open3d():
    from mvs_cli.o3d import open3d

    o3d = open3d()
    o3c = o3d.core
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf",),
        attr_dtypes=(o3c.float32,),
        attr_channels=((1),),
        voxel_size=0.1,
        block_resolution=4,
        block_count=4,
        device=o3c.Device("CPU:0"),
    )
    keys = o3c.Tensor(np.array([[2, -1, 3]], np.int32))
    grid.hashmap().activate(keys)
    buf, _ = grid.hashmap().find(keys)
    coords, flat = grid.voxel_coordinates_and_flattened_indices(buf)
    offsets, ours = _local_voxels(4)
    expected = (np.array([2, -1, 3]) * 4 + offsets) * 0.1
    order = np.argsort(flat.numpy())
    np.testing.assert_allclose(coords.numpy()[order], expected[np.argsort(ours)], atol=1e-6)


def test_sphere_surface_within_half_a_voxel(sphere_ws: Workspace):
    vol = TsdfVolume.load(sphere_ws.fused_dir)
    voxel = vol.spec.voxel_size
    v, f, _ = vol.extract_mesh(CFG.mesh.min_weight)
    err = np.abs(np.linalg.norm(v, axis=1) - 1.0)
    assert len(f) > 5000
    assert np.percentile(err, 99) < 0.5 * voxel, (np.percentile(err, 99), voxel)
    assert err.mean() < 0.15 * voxel
    assert err.max() < voxel


def test_sphere_mesh_is_closed_and_coloured(sphere_ws: Workspace):
    rec = sphere_ws.record("mesh")
    assert rec.counts["watertight"] is True and rec.counts["components"] == 1
    m = trimesh.load(sphere_ws.mesh_path)
    assert m.is_watertight
    assert abs(m.volume - 4 / 3 * np.pi) / (4 / 3 * np.pi) < 0.01
    assert colour_error(m) < COLOUR_TOLERANCE


def test_exports_read_back(sphere_ws: Workspace):
    from mvs_cli.fusion.meshing import GLTF_FROM_MODEL, load_mesh

    ref = trimesh.load(sphere_ws.mesh_path)
    for fmt in ("obj", "glb"):
        m = load_mesh(sphere_ws.mesh_export_path(fmt))  # a glTF file back in the z-up frame
        assert len(m.faces) == len(ref.faces), fmt
        assert abs(m.area - ref.area) / ref.area < 1e-4, fmt
        assert colour_error(m) < COLOUR_TOLERANCE, fmt
    # in the file, glTF's y is up: the model's (x, y, z) is stored as (x, z, -y)
    raw = trimesh.load(sphere_ws.mesh_export_path("glb"), force="mesh", process=False)
    lo, hi = ref.bounds
    assert raw.bounds[0] == pytest.approx([lo[0], lo[2], -hi[1]], abs=1e-5)
    assert GLTF_FROM_MODEL[:3, :3] @ [0, 0, 1.0] == pytest.approx([0, 1, 0])


def test_fused_points_lie_on_the_sphere(sphere_ws: Workspace):
    cloud = trimesh.load(sphere_ws.fused_cloud_path)
    r = np.linalg.norm(cloud.vertices, axis=1)
    voxel = sphere_ws.record("fuse").counts["voxel_size"]
    assert len(r) > 5000 and np.percentile(np.abs(r - 1), 99) < 0.5 * voxel
    assert voxel == pytest.approx(0.04, rel=0.05)  # COLOUR_TOLERANCE's voxel
    c = np.asarray(cloud.colors)[:, :3].astype(float)
    assert np.abs(c - colour_at(cloud.vertices)).max() < COLOUR_TOLERANCE


def test_mesh_reruns_from_the_saved_volume(sphere_ws: Workspace):
    before = sphere_ws.record("fuse").finished_at
    assert mesh.run(sphere_ws, dataclasses.replace(CFG.mesh, formats=("ply", "obj", "glb"))).skipped
    res = mesh.run(sphere_ws, dataclasses.replace(CFG.mesh, target_faces=2000))
    assert not res.skipped and 1800 <= res.counts["faces"] <= 2000
    assert sphere_ws.record("fuse").finished_at == before
    assert fuse.run(sphere_ws, CFG.fuse).skipped


def test_a_mesh_of_other_formats_leaves_no_stale_file(sphere_ws: Workspace, tmp_path: Path):
    import shutil

    ws = Workspace(tmp_path / "ws")
    shutil.copytree(sphere_ws.root, ws.root)
    mesh.run(ws, dataclasses.replace(CFG.mesh, formats=("obj", "glb"), target_faces=500))
    assert {p.name for p in ws.mesh_dir.iterdir()} >= {"mesh.ply", "mesh.obj", "mesh.glb"}
    res = mesh.run(ws, CFG.mesh)  # the defaults: ply only, not decimated
    assert not res.skipped
    assert sorted(p.name for p in ws.mesh_dir.iterdir()) == ["mesh.ply"]
    assert res.counts["faces"] > 500


def test_box_surface_and_closed_mesh(tmp_path: Path):
    ws = box_workspace(tmp_path / "ws")
    cfg = dataclasses.replace(CFG.fuse, voxel_size=0.02)
    fuse.run(ws, cfg)
    res = mesh.run(ws, CFG.mesh)
    m = trimesh.load(ws.mesh_path)
    lo, hi = np.array([-0.5, -0.4, -0.3]), np.array([0.5, 0.4, 0.3])
    # distance of each vertex to the box surface
    q = np.abs(m.vertices) - hi
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    inside = np.minimum(q.max(axis=1), 0)
    err = np.abs(outside + inside)
    # faces within half a voxel; the edges and corners are rounded off by about a voxel
    assert np.percentile(err, 90) < 0.5 * 0.02, np.percentile(err, 90)
    assert res.counts["watertight"] is True
    assert abs(m.volume - np.prod(hi - lo)) / np.prod(hi - lo) < 0.03


def test_depth_outside_the_region_is_ignored(tmp_path: Path):
    ws = sphere_workspace(tmp_path / "ws", n=6)
    # A stray patch far away in one view: put it 30 radii behind the sphere.
    name = next(iter(ws.depth_maps()))
    view = ws.load_depth_map(name)
    view.depth[:10, :10] = 120.0
    view.confidence[:10, :10] = 1.0
    ws.save_depth_map(view)
    with pytest.raises(MissingInputError, match="changed since `mvs depth` made them"):
        fuse.run(ws, CFG.fuse)  # a depth map edited after its stage recorded it
    record_given_maps(ws, "edited synthetic views")
    cfg = dataclasses.replace(CFG.fuse, bbox=(-1.5, -1.5, -1.5, 1.5, 1.5, 1.5), voxel_size=0.05)
    res = fuse.run(ws, cfg)
    cloud = trimesh.load(ws.fused_cloud_path)
    assert np.abs(cloud.vertices).max() < 1.5 + 0.05 * 8
    free = fuse.run(ws, dataclasses.replace(cfg, bbox=None), force=True)
    assert free.counts["blocks"] <= 1.3 * res.counts["blocks"]  # robust region: strays left out


def test_a_replaced_volume_is_not_trusted(tmp_path: Path):
    ws = sphere_workspace(tmp_path / "ws", n=4)
    cfg = dataclasses.replace(CFG.fuse, voxel_size=0.05)
    fuse.run(ws, cfg)
    mesh.run(ws, CFG.mesh)
    assert fuse.run(ws, cfg).skipped and mesh.run(ws, CFG.mesh).skipped
    spec = ws.fused_dir / "volume.json"
    spec.write_text(spec.read_text() + "\n")  # another run's file, or a half-written one
    with pytest.raises(MissingInputError, match=r"changed since `mvs fuse` made them"):
        mesh.run(ws, CFG.mesh)
    assert not fuse.run(ws, cfg).skipped  # made again, and the mesh with it
    assert ws.record("mesh") is None and not mesh.run(ws, CFG.mesh).skipped


def test_split_chunks_cover_every_block_once_with_its_neighbours():
    from mvs_cli.fusion.plan import split_chunks

    grid = BlockGrid(0.1, 8, (0, 0, 0), (19, 9, 4))
    rng = np.random.default_rng(4)
    keys = np.unique(rng.integers(0, [20, 10, 5], (400, 3)), axis=0)
    dims = grid.dims
    codes = np.sort(keys[:, 0] + dims[0] * (keys[:, 1] + dims[1] * keys[:, 2]))
    keys = grid.keys_of(codes).astype(np.int64)  # in the codes' order
    chunks = split_chunks(grid, codes, 120)
    assert len(chunks) >= 4 and all(len(c.codes) <= 120 for c in chunks)
    owned = np.zeros(len(codes), int)
    for c in chunks:
        k = grid.keys_of(c.codes)
        own = ((k >= c.own_lo) & (k < c.own_hi)).all(axis=1)
        owned[np.searchsorted(codes, c.codes[own])] += 1
        # every planned neighbour of an own block is in the chunk
        mine = k[own].astype(np.int64)
        near = (np.abs(keys[:, None, :] - mine[None]) <= 1).all(axis=2).any(axis=1)
        assert set(codes[near]) <= set(c.codes)
    assert (owned == 1).all()  # each block meshed by exactly one chunk
    assert len(split_chunks(grid, codes, 10**6)) == 1
    with pytest.raises(VolumeTooLargeError, match="larger --voxel-size"):
        split_chunks(grid, codes, 5)


def test_a_volume_larger_than_the_memory_budget_is_fused_in_chunks_to_the_same_mesh(
    tmp_path: Path,
):
    """max_memory_mb below the whole volume: fused in chunks that each fit it, the mesh and
    the fused points the same as in one piece (within a voxel: the seams' vertices are the
    same, computed from the same voxels); a rerun in one piece drops the chunks' files."""
    ws = sphere_workspace(tmp_path / "ws", n=4, colour=colour_at)
    whole = fuse.run(ws, CFG.fuse)
    mesh.run(ws, CFG.mesh)
    assert whole.counts["chunks"] == 1
    one = trimesh.load(ws.mesh_path)
    one_points = trimesh.load(ws.fused_cloud_path).vertices
    budget_mb = whole.counts["volume_mb"] * 2 / 3  # the plan counts the volume twice
    cfg = dataclasses.replace(CFG.fuse, max_memory_mb=budget_mb)
    parts = fuse.run(ws, cfg, force=True)
    assert parts.counts["chunks"] >= 3
    assert parts.counts["volume_mb"] < whole.counts["volume_mb"] / 2
    assert len(list(ws.fused_dir.glob("volume_*.npz"))) == parts.counts["chunks"] - 1
    mesh.run(ws, CFG.mesh)
    chunked = trimesh.load(ws.mesh_path)
    voxel = whole.counts["voxel_size"]
    assert abs(len(chunked.faces) - len(one.faces)) <= 0.001 * len(one.faces)
    for a, b in ((one, chunked), (chunked, one)):
        d, _ = cKDTree(b.vertices).query(a.vertices)
        assert d.max() < voxel and np.mean(d < 1e-9) > 0.999
    assert chunked.is_watertight  # the seams are closed
    _, at = cKDTree(one.vertices).query(chunked.vertices)
    rgb = np.asarray(chunked.visual.vertex_colors)[:, :3].astype(int)
    rgb_one = np.asarray(one.visual.vertex_colors)[at, :3].astype(int)
    assert np.mean(np.abs(rgb - rgb_one).max(axis=1) <= 1) > 0.999  # the same voxels' colours
    points = trimesh.load(ws.fused_cloud_path).vertices
    assert abs(len(points) - len(one_points)) <= 0.001 * len(one_points)
    # the fusion in one piece again: no chunk of this one left to be read
    fuse.run(ws, CFG.fuse, force=True)
    assert not list(ws.fused_dir.glob("volume_*"))
    mesh.run(ws, CFG.mesh)
    assert len(trimesh.load(ws.mesh_path).faces) == len(one.faces)


def test_canonical_mesh_does_not_depend_on_the_order_it_came_in():
    rng = np.random.default_rng(3)
    v = rng.integers(0, 4, (40, 3)).astype(np.float64)  # ties in position: colour decides
    c = rng.integers(0, 255, (40, 3)).astype(np.uint8)
    f = np.array([rng.choice(40, 3, replace=False) for _ in range(60)])
    perm = rng.permutation(40)
    rank = np.argsort(perm)  # vertex i of the original is vertex rank[i] of the shuffled
    shuffled = (v[perm], np.roll(rank[f], 1, axis=1)[rng.permutation(60)], c[perm])
    a, b = canonical_mesh(v, f, c), canonical_mesh(*shuffled)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)

    # the same triangles, winding kept: each face's normal direction is unchanged
    def normals(v, f):
        return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])

    key = lambda v, f: sorted(map(tuple, np.round(normals(v, f), 9)))  # noqa: E731
    assert key(a[0], a[1]) == key(v, f)


def test_block_grid_codes_round_trip():
    grid = BlockGrid.over(Region((-1, -2, 0), (3, 1, 2), "t"), 0.05, 8)
    pts = np.random.default_rng(0).uniform([-1, -2, 0], [3, 1, 2], (1000, 3))
    codes = grid.codes_of(pts)
    keys = grid.keys_of(codes)
    side = 0.4
    assert set(map(tuple, keys)) == set(map(tuple, np.floor(pts / side).astype(int)))


def test_parse_tau():
    assert parse_tau("0.5%") == (0.005, True) and parse_tau("0.02") == (0.02, False)


@pytest.fixture(scope="module")
def gt_ws(still_life: Path, tmp_path_factory) -> Workspace:
    """The sample scene's ground-truth depth maps of its 20 views, fused and meshed."""
    from mvs_cli.eval.ground_truth import write_ground_truth_views

    ws = Workspace(tmp_path_factory.mktemp("gt_fuse") / "ws")
    write_ground_truth_views(
        ws, still_life / "gt" / "sparse", still_life / "gt" / "depth", still_life / "images"
    )
    fuse.run(ws, dataclasses.replace(CFG.fuse, voxel_size=0.012))
    mesh.run(ws, CFG.mesh)
    return ws


@pytest.mark.slow
def test_ground_truth_depth_fusion_meets_the_target(gt_ws: Workspace, still_life: Path):
    s = evaluate_mesh(
        gt_ws.mesh_path,
        still_life / "gt" / "mesh.ply",
        ("0.5%", "1%"),
        num_samples=50_000,
        gt_cameras=still_life / "gt" / "sparse",
        error_ply=gt_ws.mesh_dir / "error.ply",
    )
    # bench-mesh (20 views, automatic voxel 0.006): F@0.5 % 0.996. Here voxel 0.012.
    assert s.tolerances[0].fscore >= 0.97, s
    assert s.accuracy_mean < 0.001 * s.gt_diagonal, s
    assert 0.8 < s.visible_fraction < 0.95
    err = trimesh.load(gt_ws.mesh_dir / "error.ply")
    assert len(err.vertices) == len(trimesh.load(gt_ws.mesh_path).vertices)


def test_cli_bad_input(tmp_path: Path, sphere_ws: Workspace):
    runner = CliRunner()

    def err(*args):
        r = runner.invoke(cli, [str(a) for a in args])
        assert r.exit_code == 2, r.output
        lines = [ln for ln in r.stderr.splitlines() if ln.startswith("mvs: error:")]
        assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
        return lines[0]

    assert "mvs depth" in err("fuse", tmp_path / "empty")
    assert "mvs fuse" in err("mesh", tmp_path / "empty")
    root = sphere_ws.root
    assert "--bbox = (0.0, 0.0, 0.0, 1.0, 1.0) must be 6 numbers" in err(
        "fuse", root, "--bbox", "0,0,0,1,1"
    )
    assert "min<max" in err("fuse", root, "--bbox", "0,0,0,-1,1,1")
    assert "--voxel-size" in err("fuse", root, "--voxel-size", "-1")
    line = err("fuse", root, "--voxel-size", "0.0005", "--max-volume-mb", "200", "--force")
    assert "would fit" in line and "fuse.max_volume_mb" in line
    bad = tmp_path / "bad.ply"
    bad.write_text("not a mesh")
    assert "bad.ply" in err("mesh-eval", bad, "--gt", sphere_ws.mesh_path)
    assert "missing.ply" in err("mesh-eval", sphere_ws.mesh_path, "--gt", tmp_path / "missing.ply")
    assert "--tau" in err(
        "mesh-eval", sphere_ws.mesh_path, "--gt", sphere_ws.mesh_path, "--tau", "x"
    )
    with pytest.raises(MissingInputError):
        fuse.run(Workspace(tmp_path / "none"), CFG.fuse)


def test_cli_mesh_eval_of_a_mesh_against_itself(sphere_ws: Workspace, tmp_path: Path):
    import json

    r = CliRunner().invoke(
        cli,
        [
            "mesh-eval",
            str(sphere_ws.mesh_path),
            "--gt",
            str(sphere_ws.mesh_path),
            "--json",
            "--samples",
            "20000",
            "--error-ply",
            str(tmp_path / "e.ply"),
        ],
    )
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    assert s["accuracy_mean"] < 1e-5 and s["tolerances"][0]["fscore"] == 1.0
    assert (tmp_path / "e.ply").is_file()
    # the colour scale: red at the first tolerance, and its legend beside the mesh
    assert s["error_colour_max"] == pytest.approx(s["tolerances"][0]["value"])
    legend = cv2.imread(s["error_legend"])
    assert s["error_legend"] == str(tmp_path / "e.legend.png") and legend.shape[1] > 500
    bar = legend[20, 16:-16]  # BGR: blue end first, red end last
    assert bar[0, 0] > bar[0, 2] and bar[-1, 2] > bar[-1, 0]


def test_decimation_leaves_no_debris(small_finished_ws: Workspace):
    """Quadric decimation splits off lone triangles and slivers; the cleanup after it drops
    them, so a decimated mesh has no more components than the full one."""
    from mvs_cli.fusion.meshing import clean_mesh, decimate, load_mesh, mesh_stats

    full = load_mesh(small_finished_ws.mesh_path)
    before = mesh_stats(full).components
    raw = decimate(full.copy(), len(full.faces) // 8)
    assert mesh_stats(raw).components > before  # what the cleanup is for
    cleaned, dropped = clean_mesh(full.copy(), 0.01, 0, len(full.faces) // 8)
    assert mesh_stats(cleaned).components <= before and dropped > 0
    assert 0.8 * len(full.faces) // 8 <= len(cleaned.faces) <= len(full.faces) // 8


def test_fusing_and_meshing_again_gives_the_same_bytes(small_finished_ws: Workspace, tmp_path):
    """open3d lists the volume's blocks in its hash map's order, which changes between runs;
    the mesh and the fused points must not: twice here, then once more in a second process
    (its own hash seed too), as a rerun of `mvs fuse` and `mvs mesh` would be."""
    import hashlib
    import os
    import shutil
    import subprocess
    import sys

    from conftest import REPO, small_config

    ws = Workspace(tmp_path / "ws")
    shutil.copytree(small_finished_ws.root, ws.root)
    cfg = small_config()

    def outputs() -> tuple[str, str]:  # digests: a failure does not print megabytes
        return tuple(
            hashlib.sha256(p.read_bytes()).hexdigest() for p in (ws.mesh_path, ws.fused_cloud_path)
        )

    runs = []
    for _ in range(2):
        fuse.run(ws, cfg.fuse, force=True)
        res = mesh.run(ws, cfg.mesh, force=True)
        runs.append((*outputs(), res.counts["dropped_components"]))
    assert runs[0] == runs[1]
    ws.mesh_path.unlink()
    ws.fused_cloud_path.unlink()
    again = (
        "import sys; sys.path.insert(0, sys.argv[2])\n"
        "from conftest import small_config\n"
        "from mvs_cli.stages import fuse, mesh\n"
        "from mvs_cli.workspace import Workspace\n"
        "ws, cfg = Workspace(sys.argv[1]), small_config()\n"
        "fuse.run(ws, cfg.fuse, force=True)\n"
        "print(mesh.run(ws, cfg.mesh, force=True).counts['dropped_components'])\n"
    )
    env = {**os.environ, "PYTHONHASHSEED": "random"}
    done = subprocess.run(
        [sys.executable, "-c", again, str(ws.root), str(REPO / "tests")],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert (*outputs(), int(done.stdout.split()[-1])) == runs[0]


def test_nonmanifold_vertices_are_split_one_vertex_per_fan():
    """Faces that meet at a vertex only (fans sharing no edge there: here a bowtie of two
    triangles, and three closed cones tip to tip) made OpenMVS's TextureMesh abort; the split
    leaves every vertex one fan, the same triangles, colours and edges."""
    from mvs_cli.fusion.meshing import split_nonmanifold_vertices, vertex_fans

    ring = [(np.cos(t), np.sin(t)) for t in np.linspace(0, 2 * np.pi, 6, endpoint=False)]
    vertices = [(0.0, 0.0, 0.0), (1, 1, 0), (1, -1, 0), (-1, 1, 0), (-1, -1, 0)]  # bowtie at 0
    faces = [(0, 1, 2), (0, 4, 3)]
    apex = len(vertices)
    vertices.append((5.0, 0.0, 0.0))
    for height in (1.0, -1.0, 2.0):  # three cones sharing their apex, each a closed fan there
        base = len(vertices)
        vertices += [(5.0 + x, y, height) for x, y in ring]
        faces += [(apex, base + i, base + (i + 1) % 6) for i in range(6)]
    colours = np.arange(4 * len(vertices), dtype=np.uint8).reshape(-1, 4)
    m = trimesh.Trimesh(vertices, faces, vertex_colors=colours, process=False)

    fans = np.bincount(vertex_fans(m.faces)[1], minlength=len(m.vertices))
    assert fans[0] == 2 and fans[apex] == 3 and (fans > 1).sum() == 2

    out, split = split_nonmanifold_vertices(m)
    assert split == 2
    assert len(out.vertices) == len(m.vertices) + 1 + 2 and len(out.faces) == len(m.faces)
    fans_after = np.bincount(vertex_fans(out.faces)[1], minlength=len(out.vertices))
    assert (fans_after == 1).all()
    assert np.array_equal(out.vertices[out.faces], m.vertices[m.faces])  # same triangles
    old_colours = np.asarray(m.visual.vertex_colors)[m.faces]
    assert np.array_equal(np.asarray(out.visual.vertex_colors)[out.faces], old_colours)
    assert len(out.edges_unique) == len(m.edges_unique)  # no edge lost or made
    assert out.faces[0, 0] == 0 and out.faces[1, 0] != 0  # the first fan keeps the vertex

    sphere = trimesh.creation.icosphere(2)
    same, none = split_nonmanifold_vertices(sphere)
    assert none == 0 and same is sphere
