"""The report (`mvs report`), `mvs info`, the end of `mvs run` (summary, --json, WS/logs/mvs.log,
progress lines off a terminal) and the per-stage peak memory.

Tier 1: the renderer, the colour map, the summary table, the progress lines and the memory
meter on tiny inputs. Tier 2: a finished eight-view sample workspace (``small_finished_ws``):
report.json against the manifest and the model, the page offline and under its size budget,
the report skipped when current and remade when not; `mvs info` done, stale with the reason,
pending; the reasons of images that did not register.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from mvs_cli.cli import cli
from mvs_cli.workspace import Workspace


# ---- tier 1 --------------------------------------------------------------------------------
def _square(z: float, colour: tuple[int, int, int], half: float = 1.0):
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return v, f, np.tile(np.array(colour, np.uint8), (4, 1))


def test_render_mesh_draws_the_nearest_surface_and_leaves_no_holes():
    from mvs_cli.report.render import look_at, render_mesh

    v1, f1, c1 = _square(0.0, (255, 0, 0), half=0.5)  # red, nearer the camera
    v2, f2, c2 = _square(-1.0, (0, 0, 255), half=2.0)  # blue, behind and larger
    v = np.vstack([v1, v2])
    f = np.vstack([f1, f2 + 4])
    c = np.vstack([c1, c2])
    T = look_at(np.zeros(3), np.array([0.0, 0.0, 5.0]), np.array([0.0, 1.0, 0.0]))
    img = render_mesh(v, f, c, T, (200, 150), fov_deg=40)
    assert img.shape == (150, 200, 3)
    centre = img[65:85, 90:110].reshape(-1, 3)
    assert (centre[:, 0] > 150).all() and (centre[:, 2] < 50).all()  # red wins the middle
    ring = img[75, 20:40]  # left of the red square, on the blue one
    assert (ring[:, 2] > 150).all() and (ring[:, 0] < 50).all()
    corner = img[:5, :5].reshape(-1, 3)
    assert (corner == 255).all()  # background
    # the two squares cover their projected area without holes
    f_px = 100 / np.tan(np.radians(20))
    red_side = 2 * 0.5 * f_px / 5
    red = (img[..., 0] > 150) & (img[..., 2] < 50)
    assert red.sum() == pytest.approx(red_side**2, rel=0.1)


def test_coarsen_and_decimate_keep_the_surface_and_the_colours():
    import trimesh

    from mvs_cli.report.render import coarsen, decimate

    sphere = trimesh.creation.icosphere(subdivisions=6)  # 81920 faces, radius 1
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)

    def colour_at(p: np.ndarray) -> np.ndarray:  # linear in the position: a colour moved to
        return 127.5 + 127.0 * p  # another vertex, or averaged over far ones, shows

    colours = np.round(colour_at(v)).astype(np.uint8)
    for reduce, target in ((coarsen, 20_000), (decimate, 5_000)):
        rv, rf, rc = reduce(v, f, colours, target)
        assert 0.4 * target <= len(rf) <= 1.25 * target, (reduce.__name__, len(rf))
        assert np.abs(np.linalg.norm(rv, axis=1) - 1).max() < 0.05
        assert rf.max() < len(rv) and len(rc) == len(rv)
        # each vertex keeps the colour of where it is (measured: within 1.0 and 3.6)
        err = np.abs(rc.astype(float) - colour_at(rv)).max()
        assert err < 5, (reduce.__name__, err)
    assert coarsen(v, f, colours, 10**6)[1] is f  # small enough: the mesh itself


def test_colour_depth_is_black_where_there_is_no_depth_and_near_is_warm():
    from mvs_cli.report.render import colour_depth

    depth = np.tile(np.linspace(1.0, 5.0, 50, dtype=np.float32), (20, 1))
    depth[:, :5] = 0
    rgb = colour_depth(depth)
    assert (rgb[:, :5] == 0).all()
    near, far = rgb[10, 6].astype(int), rgb[10, -1].astype(int)
    assert near[0] > near[2] and far[2] > far[0]  # turbo: near red, far blue


def test_run_summary_table_recaps_warnings_and_json_agrees():
    from mvs_cli.pipeline.lifecycle import StageResult
    from mvs_cli.pipeline.summary import RunSummary

    s = RunSummary("ws")
    s.add(StageResult("features", False, 2.5, {"images": 3, "keypoints_mean": 1234.5}, ("w1",)))
    s.add(StageResult("sfm", True, 0.0, {"registered_images": 3, "images": 3}, (), 321.0))
    s.warnings = ["loose"]
    s.report = "ws/report/index.html"
    text = s.format()
    lines = text.splitlines()
    assert lines[0].split() == ["stage", "time", "memory", "warnings", "key", "counts"]
    assert (
        lines[1].startswith("features")
        and "2.5 s" in lines[1]
        and "keypoints/image 1234" in lines[1]
    )
    assert "up to date" in lines[2] and "321 MB" in lines[2]
    assert "2 warning(s):" in text and "features: w1" in text and "run: loose" in text
    assert text.endswith("report: ws/report/index.html")
    d = s.to_dict()
    assert [x["stage"] for x in d["stages"]] == ["features", "sfm"]
    assert d["stages"][0]["ran"] and not d["stages"][1]["ran"]
    assert d["stages"][0]["counts"] == {"images": 3, "keypoints_mean": 1234.5}
    json.dumps(d)


def test_progress_off_a_terminal_is_log_lines_not_a_bar(caplog):
    from tqdm import tqdm

    from mvs_cli.stages.common import progress_options

    logging.getLogger("mvs_cli").setLevel(logging.INFO)
    options = progress_options()  # pytest's stderr is not a terminal
    assert "file" in options and options["mininterval"] >= 5
    with caplog.at_level(logging.INFO, logger="mvs_cli"):
        for _ in tqdm(range(1000), desc="depth", unit="view", **options):
            pass
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("depth:")]
    assert 1 <= len(lines) <= 3, lines  # the start and the end, not one per item
    assert lines[-1].startswith("depth: 1000/1000 view (100 %)")
    assert all("\r" not in x for x in lines)


def test_peak_memory_sees_an_allocation_of_the_block(monkeypatch):
    """Each block gets its own peak: a 400 MB array freed inside one block shows in its peak
    and not in the next block's. Where the kernel's high-water mark cannot be reset the
    meter says so (exact False) and gives the process's peak so far, an upper bound."""
    from mvs_cli import memory
    from mvs_cli.memory import peak_memory

    with peak_memory() as small:
        np.ones(1000)
    if not small.exact:
        pytest.skip(
            "this kernel does not let the process reset its peak memory (/proc/self/clear_refs):"
            " a block's own peak cannot be told from the process's peak so far"
        )
    with peak_memory() as big:
        a = np.ones(50_000_000)  # 400 MB, touched
        del a
    with monkeypatch.context() as m:  # as where the reset is refused: the peak so far
        m.setattr(memory, "_reset_high_water", lambda: False)
        with peak_memory() as bound:
            np.ones(1000)
    with peak_memory() as after:
        np.ones(1000)
    assert big.exact and after.exact and not bound.exact
    assert big.peak_mb > 400 and big.peak_mb - small.peak_mb > 300, (small, big)
    assert bound.peak_mb >= big.peak_mb, (big, bound)
    assert big.peak_mb - after.peak_mb > 300, (big, after)  # the block's own, not the past's


# ---- tier 2: a finished workspace ------------------------------------------------------------
pytestmark_slow = pytest.mark.slow


@pytest.fixture(scope="module")
def reported(small_finished_ws: Workspace, tmp_path_factory) -> Workspace:
    """A copy of the finished workspace, with its report."""
    from mvs_cli.report import write_report

    root = tmp_path_factory.mktemp("reported") / "ws"
    shutil.copytree(small_finished_ws.root, root)
    ws = Workspace(root)
    res = write_report(ws)
    assert not res.skipped
    return ws


@pytestmark_slow
def test_report_json_holds_the_manifests_numbers(reported: Workspace):
    import pycolmap

    numbers = json.loads(reported.report_json_path.read_text())
    stages = {s["stage"]: s for s in numbers["stages"]}
    assert list(stages) == [
        "features",
        "match",
        "sfm",
        "undistort",
        "depth",
        "fuse",
        "mesh",
        "texture",
    ]
    for name, s in stages.items():
        rec = reported.record(name)
        assert s["state"] == "done" and s["counts"] == rec.counts
        assert s["wall_time_s"] == pytest.approx(rec.wall_time_s, abs=1e-3)
        assert s["peak_memory_mb"] > 50
    # settings that differ from the default preset: the small config's
    changed = {c["key"]: c["value"] for c in stages["features"]["settings_changed"]}
    assert changed["features.max_image_size_px"] == 320
    model = pycolmap.Reconstruction(str(reported.sparse_dir(reported.details("sfm").engine)))
    assert numbers["sparse"]["points"] == model.num_points3D()
    assert numbers["sparse"]["registered_images"] == model.num_reg_images() == 8
    assert sum(numbers["sparse"]["track_length_hist"]["counts"]) == model.num_points3D()
    assert sum(numbers["sparse"]["reprojection_error_hist"]["counts"]) == model.num_points3D()
    assert numbers["sparse"]["mean_track_length"] == pytest.approx(
        model.compute_mean_track_length(), abs=1e-3
    )
    images = numbers["images"]
    assert len(images) == 8 and all(im["registered"] and im["reason"] is None for im in images)
    cam = numbers["cameras"][0]
    assert cam["before"]["params"]["f"] == pytest.approx(768.0)  # the prior
    assert cam["after"]["params"]["f"] == pytest.approx(
        next(iter(model.cameras.values())).params[0]
    )
    depth = {d["name"]: d for d in numbers["depth"]}
    assert len(depth) == 8
    for name, d in depth.items():
        dm = reported.load_depth_map(name, maps=())
        assert d["valid_fraction"] == pytest.approx(np.mean(dm.depth > 0), abs=1e-4)
    pairs = numbers["matches"]["pairs"]
    assert len(pairs) >= reported.record("match").counts["verified_pairs"]


@pytestmark_slow
def test_report_page_is_offline_and_within_budget(reported: Workspace):
    from plotly.offline import get_plotlyjs

    text = reported.report_index_path.read_text()
    assert get_plotlyjs() in text  # plotly's script, inlined
    ours = text.replace(get_plotlyjs(), "")
    assert "src=" not in ours.replace("src='data:image/jpeg;base64,", "")  # nothing fetched
    assert "http://" not in ours and "https://" not in ours
    for div in ("timing", "cameras3d", "reprojection", "tracks", "matches", "mesh3d"):
        assert f'id="{div}"' in text, div
    assert text.count("class='tile ok'") == 8  # the image grid
    assert text.count("class='tile depth ok'") == 8  # the depth thumbnails
    assert text.count("<img") >= 8 + 16 + 4  # thumbnails, depth pairs, four still renders
    size_mb = reported.report_index_path.stat().st_size / 1e6
    assert size_mb < 20
    # the still renders are pictures of the mesh, not white boxes
    renders = text.split("class='renders'>")[1]
    import base64

    uri = renders.split("src='")[1].split("'")[0]
    jpg = np.frombuffer(base64.b64decode(uri.split(",", 1)[1]), np.uint8)
    img = cv2.imdecode(jpg, cv2.IMREAD_COLOR)
    assert img.shape[:2] == (360, 480) and (img < 200).any(axis=2).mean() > 0.02


@pytestmark_slow
def test_report_is_skipped_when_current_and_remade_when_not(reported: Workspace, tmp_path):
    from mvs_cli.report import write_report

    assert write_report(reported).skipped
    before = reported.report_index_path.read_bytes()
    reported.report_index_path.write_bytes(before[: len(before) // 2])  # damaged
    res = write_report(reported)
    assert not res.skipped and reported.report_index_path.read_bytes() == before
    assert write_report(reported).skipped
    text = reported.config_path.read_text()
    reported.config_path.write_text(text.replace("min_weight:", "min_weight: 2.5 #"))
    assert not write_report(reported).skipped  # the settings changed (mesh is now stale)
    numbers = json.loads(reported.report_json_path.read_text())
    mesh = next(s for s in numbers["stages"] if s["stage"] == "mesh")
    assert mesh["state"] == "stale" and "mesh.min_weight" in mesh["reasons"][0]
    reported.config_path.write_text(text)


@pytestmark_slow
def test_info_says_done_stale_and_pending_with_the_reason(small_finished_ws: Workspace, tmp_path):
    root = tmp_path / "ws"
    shutil.copytree(small_finished_ws.root, root)
    ws = Workspace(root)
    runner = CliRunner()
    res = runner.invoke(cli, ["info", str(root), "--json"])
    assert res.exit_code == 0, res.output
    states = {s["stage"]: s for s in json.loads(res.output)["stages"]}
    assert all(s["state"] == "done" for s in states.values())
    assert states["sfm"]["counts"]["registered_images"] == 8
    assert states["depth"]["wall_time_s"] > 0 and states["depth"]["finished_at"]
    # a setting of depth changed: depth stale with the key, fuse and mesh after it
    text = ws.config_path.read_text()
    ws.config_path.write_text(text.replace("num_sources: 3", "num_sources: 4"))
    res = runner.invoke(cli, ["info", str(root)])
    assert res.exit_code == 0, res.output
    assert "depth is stale: settings changed: depth.num_sources 3 -> 4" in res.output
    assert "fuse is stale: depth, before it, is not done" in res.output
    rows = {line.split()[0]: line.split()[1] for line in res.output.splitlines()[2:9]}
    assert rows == {
        "features": "done",
        "match": "done",
        "sfm": "done",
        "undistort": "done",
        "depth": "stale",
        "fuse": "stale",
        "mesh": "stale",
    }
    ws.config_path.write_text(text)
    # a depth map deleted: depth stale, its outputs changed
    name = next(iter(ws.depth_maps()))
    ws.depth_path(name).unlink()
    res = runner.invoke(cli, ["info", str(root), "--json"])
    depth = next(s for s in json.loads(res.output)["stages"] if s["stage"] == "depth")
    assert depth["state"] == "stale" and "outputs changed" in depth["reasons"][0]
    # mesh forgotten (as after a rerun of fuse): pending
    ws.invalidate("mesh")
    res = runner.invoke(cli, ["info", str(root), "--json"])
    mesh = next(s for s in json.loads(res.output)["stages"] if s["stage"] == "mesh")
    assert mesh["state"] == "pending" and "finished_at" not in mesh
    assert runner.invoke(cli, ["info", str(tmp_path / "nothing")]).exit_code == 2


@pytestmark_slow
def test_images_that_did_not_register_say_why(small_finished_ws: Workspace, tmp_path):
    """A noise image (no verified pair) and a file that is not an image among the sample's
    views: the report marks both, with their reasons."""
    from mvs_cli.pipeline.runner import run_pipeline
    from mvs_cli.report.collect import collect

    from conftest import small_config

    images = tmp_path / "images"
    shutil.copytree(small_finished_ws.details("features").image_dir, images)
    rng = np.random.default_rng(0)
    cv2.imwrite(str(images / "noise.png"), rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    (images / "notes.png").write_text("not an image")
    ws = Workspace(tmp_path / "ws")
    run_pipeline(ws, small_config(), images, until="sfm")
    by_name = {im["name"]: im for im in collect(ws).numbers["images"]}
    assert by_name["noise.png"]["registered"] is False
    assert by_name["noise.png"]["reason"] == "no verified pair"
    assert by_name["notes.png"]["reason"].startswith("not read: not an image")
    assert sum(im["registered"] for im in by_name.values()) == 8


@pytestmark_slow
def test_run_ends_with_the_summary_json_the_report_and_the_log(small_finished_ws, tmp_path):
    root = tmp_path / "ws"
    shutil.copytree(small_finished_ws.root, root)
    images = small_finished_ws.details("features").image_dir
    runner = CliRunner()
    res = runner.invoke(cli, ["run", images, str(root), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)  # stdout is the JSON alone
    assert [s["stage"] for s in summary["stages"]][-1] == "texture"
    assert not any(s["ran"] for s in summary["stages"])  # all up to date
    assert Path(summary["report"]).is_file() and summary["report"].endswith("index.html")
    assert summary["stages"][2]["counts"]["registered_images"] == 8
    res = runner.invoke(cli, ["run", images, str(root)])
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert any(line.startswith("stage") and "key counts" in line for line in lines)
    assert lines[-1] == f"report: {root / 'report' / 'index.html'}"
    res = runner.invoke(cli, ["report", str(root)])
    assert res.exit_code == 0 and res.stdout.strip().endswith("(up to date)"), res.output
    log = (root / "logs" / "mvs.log").read_text()
    assert log.count(": run in ") == 2
    assert Workspace(root).preset() == "default"  # none given: the settings' origin unknown
    res = runner.invoke(cli, ["run", images, str(root), "--preset", "fast", "--until", "match"])
    assert res.exit_code == 0, res.output
    assert Workspace(root).preset() == "fast"


@pytestmark_slow
def test_warnings_and_errors_also_go_to_the_workspace_log(tmp_path, still_life):
    images = tmp_path / "images"
    images.mkdir()
    for p in sorted((still_life / "images").iterdir())[:3]:
        shutil.copy2(p, images / p.name)
    (images / "empty.png").write_bytes(b"")
    runner = CliRunner()
    res = runner.invoke(
        cli, ["features", str(images), str(tmp_path / "ws"), "--max-image-size-px", "320"]
    )
    assert res.exit_code == 0, res.output
    log = (tmp_path / "ws" / "logs" / "mvs.log").read_text()
    assert "WARNING" in log and "empty.png: empty file" in log
    res = runner.invoke(cli, ["fuse", str(tmp_path / "ws")])
    assert res.exit_code == 2
    log = (tmp_path / "ws" / "logs" / "mvs.log").read_text()
    assert "ERROR" in log and "no depth maps" in log


def test_dataclass_records_round_trip_peak_memory_and_inputs():
    from mvs_cli.records import StageRecord, record_from_json, record_to_json

    rec = StageRecord("mesh", {}, "c", "i", [], 1.0, peak_memory_mb=12.5, inputs={"fuse": "a:b"})
    back = record_from_json("mesh", json.loads(json.dumps(record_to_json(rec))))
    assert dataclasses.replace(back, finished_at="") == rec


def test_the_cameras_plot_is_scaled_to_the_scene_not_to_outliers():
    from mvs_cli.report.collect import SparseData
    from mvs_cli.report.figures import cameras_figure, plot_bounds

    rng = np.random.default_rng(3)
    xyz = rng.uniform(-1.0, 1.0, (2000, 3))
    xyz[:5] = [[500.0, 0, 0], [0, -800.0, 0], [0, 0, 900.0], [300, 300, 300], [-400, 0, 0]]
    K = [[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]]
    views = [
        {"name": f"v{i}.png", "K": K, "width_px": 100, "height_px": 80,
         "cam_from_world": np.hstack([np.eye(3), [[x], [0.0], [4.0]]]).tolist()}
        for i, x in enumerate((-0.5, 0.5))
    ]  # fmt: skip
    lo, hi = plot_bounds(xyz, np.array([[0.5, 0, -4.0], [-0.5, 0, -4.0]]))
    # the unit cube and the cameras (z = -4), padded by 5 % of the largest side; no outlier
    assert np.all(lo < [-0.9, -0.9, -4.0]) and np.all(hi > [0.9, 0.9, 0.9])
    assert np.all(hi - lo < 6.0) and lo[2] > -4.5
    sparse = SparseData(
        xyz, np.full((2000, 3), 200, np.uint8), np.zeros(2000), np.zeros(2000), views
    )
    scene = cameras_figure(sparse).layout.scene
    assert scene.xaxis.range == pytest.approx((lo[0], hi[0]))
    assert scene.zaxis.range == pytest.approx((lo[2], hi[2]))
    assert scene.aspectmode == "manual" and max(scene.aspectratio.z, scene.aspectratio.x) == 1.0
    points = cameras_figure(sparse).data[0]
    assert len(points.x) < 2000 and max(np.abs(points.x)) <= 1.0  # the outliers are left out
