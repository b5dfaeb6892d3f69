import json
from pathlib import Path

import numpy as np
import pytest

from mvs_cli.atomic import atomic_path, atomic_write_text
from mvs_cli.errors import DamagedFileError, MissingInputError, WorkspaceError
from mvs_cli.io.depthmap import DepthMap
from mvs_cli.pipeline.lifecycle import Needs, Outcome, Stage, run_stage
from mvs_cli.pipeline.runner import downstream
from mvs_cli.records import FeaturesRecord, StageRecord, record_from_json
from mvs_cli.workspace import Workspace


def _depth_map(name: str, seed: int = 0, **extra) -> DepthMap:
    rng = np.random.default_rng(seed)
    depth = rng.uniform(1, 2, (6, 8)).astype(np.float32)
    depth[0, 0] = 0
    K = np.array([[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]])
    pose = np.hstack([np.eye(3), [[0.1], [0.2], [0.3]]])
    return DepthMap(name, depth, K, pose, **extra)


def test_depth_maps_round_trip_by_image_name_with_sub_folders(tmp_path: Path):
    ws = Workspace(tmp_path)
    for i, name in enumerate(("top.jpg", "a/b.jpg", "c/b.jpg", "raw/x.jpg")):
        ws.save_depth_map(_depth_map(name, i, confidence=np.full((6, 8), 0.5, np.float32)))
    ws.save_depth_map(_depth_map("x.jpg", 9, cost=np.zeros((6, 8), np.float32)), raw=True)
    assert list(ws.depth_maps()) == ["a/b.jpg", "c/b.jpg", "raw/x.jpg", "top.jpg"]
    assert list(ws.depth_maps(["top.jpg", "nope"])) == ["top.jpg"]
    back = ws.load_depth_map("c/b.jpg")
    want = _depth_map("c/b.jpg", 2)
    assert back.name == "c/b.jpg" and back.size_px == (8, 6)
    np.testing.assert_array_equal(back.depth, want.depth)
    np.testing.assert_array_equal(back.cam_from_world, want.cam_from_world)
    assert back.confidence is not None and float(back.confidence.mean()) == 0.5
    assert back.normal is None and back.cost is None
    assert ws.load_depth_map("c/b.jpg", maps=()).confidence is None  # only what is asked for
    raw = ws.load_depth_map("x.jpg", raw=True)
    assert raw.cost is not None and ws.depth_maps(["x.jpg"]) == {}  # raw maps apart


def test_damaged_depth_maps_name_the_file_and_the_command(tmp_path: Path):
    ws = Workspace(tmp_path)
    ws.save_depth_map(_depth_map("v.png", fingerprint="abc"))
    assert ws.depth_fingerprint("v.png") == "abc"
    path = ws.depth_path("v.png")
    path.write_bytes(path.read_bytes()[:50])  # truncated
    assert ws.depth_fingerprint("v.png") is None  # computed again, not trusted
    with pytest.raises(DamagedFileError, match=r"v\.png\.npz cannot be read .*rerun `mvs depth"):
        ws.load_depth_map("v.png")
    with pytest.raises(DamagedFileError, match="is missing"):
        ws.load_depth_map("other.png")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, depth=np.zeros((4, 4)), K=np.eye(3), cam_from_world=np.eye(3))
    with pytest.raises(DamagedFileError, match="wrong shapes"):
        ws.load_depth_map("v.png")


def test_fusion_view_drops_bad_and_low_confidence_depths():
    dm = _depth_map("v", confidence=np.linspace(0, 1, 48, dtype=np.float32).reshape(6, 8))
    dm.depth[1, 1] = np.nan
    out = dm.for_fusion(min_confidence=0.5)
    assert out.depth[1, 1] == 0 and (out.confidence[out.depth == 0] == 0).all()
    assert (out.confidence[out.depth > 0] > 0.5).all()
    assert len(dm.world_points()) == 48 - 2  # no depth at (0, 0), NaN at (1, 1)
    # the world points project back onto their pixels
    X = out.world_points()
    x = X @ out.cam_from_world[:, :3].T + out.cam_from_world[:, 3]
    uv = (x[:, :2] / x[:, 2:]) * 10 + [4, 3]
    rows, cols = np.nonzero(out.depth > 0)
    np.testing.assert_allclose(uv, np.c_[cols + 0.5, rows + 0.5], atol=1e-9)


def test_atomic_path_keeps_old_file_when_interrupted(tmp_path: Path):
    target = tmp_path / "x.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["x.txt"]  # no temporary left
    atomic_write_text(target, "new")
    assert target.read_text() == "new"


def test_records_are_typed_and_read_version_1_manifests(tmp_path: Path):
    ws = Workspace(tmp_path / "ws")
    ws.ensure_writable()
    details = FeaturesRecord("/imgs", False, [], [], {"a.png": 10}, {"a.png": [4, 3, 1]})
    rec = StageRecord("features", {"a": 1}, "c1", "i1", ["out.bin"], 1.23, {"n": 3}, details)
    ws.save_record(rec, section="features")
    entry = json.loads(ws.manifest_path.read_text())["stages"]["features"]
    assert entry["details"]["image_dir"] == "/imgs" and entry["wall_time_s"] == 1.23
    assert entry["details_type"] == "FeaturesRecord"
    back = ws.record("features")
    assert back.details == details and back.run_id == "i1:c1" and back.finished_at
    assert "features:" in ws.config_path.read_text()
    # the record names its type, so any stage name reads back (a stage added later too)
    assert record_from_json("texture", entry).details == details
    for bad in ("PathLike", "Details", "mvs_cli.records.FeaturesRecord", "StageRecord"):
        assert record_from_json("features", entry | {"details_type": bad}) is None
    # version 2 named no type: the stage's type then
    v2 = {k: v for k, v in entry.items() if k != "details_type"}
    assert record_from_json("features", v2).details == details
    # version 1 kept the details beside the common fields
    old = {k: v for k, v in v2.items() if k != "details"} | entry["details"]
    assert record_from_json("features", old).details == details
    assert record_from_json("features", {"status": "done"}) is None  # unreadable: not done


def _toy_stages(calls: list[str]):
    """Three stages a -> b -> c that each write one file (its name and the run's number)."""

    def make(name: str, after: tuple[str, ...]):
        def action(ctx):
            calls.append(name)
            out = ctx.ws.root / f"{name}.txt"
            out.write_text(f"{name} {len(calls)} {ctx.cfg}")
            return Outcome({"n": len(calls)}, [out])

        needs = tuple(Needs(a, f"{a} output", f"mvs {a} {{ws}}") for a in after)
        return Stage(name, name, action, requires=needs)

    return make("a", ()), make("b", ("a",)), make("c", ("b",))


def test_lifecycle_skips_reruns_and_invalidates_downstream(tmp_path: Path):
    from mvs_cli.config import MeshConfig

    calls: list[str] = []
    a, b, c = _toy_stages(calls)  # in no table: the records alone say what reads what
    ws = Workspace(tmp_path / "ws")
    cfg = MeshConfig()
    with pytest.raises(
        MissingInputError, match=r"no a output in .*: run `mvs a .*` before `mvs b`"
    ):
        run_stage(b, ws, cfg)
    for s in (a, b, c):
        assert not run_stage(s, ws, cfg).skipped
    assert [run_stage(s, ws, cfg).skipped for s in (a, b, c)] == [True, True, True]
    assert calls == ["a", "b", "c"]
    # a missing output makes its stage run again, and the stages after it are forgotten
    (ws.root / "a.txt").unlink()
    assert not run_stage(a, ws, cfg).skipped
    assert ws.record("b") is None and ws.record("c") is None
    with pytest.raises(MissingInputError):
        run_stage(c, ws, cfg)
    # other settings: that stage only (the next one's input is this one's run id)
    run_stage(b, ws, cfg)
    run_stage(c, ws, cfg)
    assert run_stage(c, ws, MeshConfig(smooth_iterations=2)).skipped is False
    assert run_stage(b, ws, cfg).skipped is True
    assert calls == ["a", "b", "c", "a", "b", "c", "c"]
    assert downstream("a", (a, b, c)) == ["b", "c"]


def test_not_writable_workspace(tmp_path: Path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(WorkspaceError, match="exists and is not a folder"):
        Workspace(f).ensure_writable()
    with pytest.raises(WorkspaceError, match="is not writable"):
        Workspace(f / "sub").ensure_writable()


def test_damaged_manifest_is_a_clear_error(tmp_path: Path):
    ws = Workspace(tmp_path)
    ws.manifest_path.write_text("{not json")
    with pytest.raises(DamagedFileError, match="workspace.json is unreadable"):
        ws.record("features")


def test_updating_database_replaces_only_on_success(tmp_path: Path):
    ws = Workspace(tmp_path)
    ws.database_path.write_bytes(b"v1")
    with pytest.raises(ValueError), ws.updating_database() as tmp:
        assert tmp.read_bytes() == b"v1"
        tmp.write_bytes(b"broken")
        raise ValueError
    assert ws.database_path.read_bytes() == b"v1"
    with ws.updating_database() as tmp:
        tmp.write_bytes(b"v2")
    assert ws.database_path.read_bytes() == b"v2"


@pytest.mark.parametrize(
    "umask, file_mode, dir_mode", [(0o022, 0o644, 0o755), (0o077, 0o600, 0o700)]
)
def test_written_files_follow_the_umask(tmp_path: Path, umask: int, file_mode: int, dir_mode: int):
    import os
    import stat

    from mvs_cli.atomic import atomic_dir

    old = os.umask(umask)
    try:
        ws = Workspace(tmp_path / "ws")
        ws.save_depth_map(_depth_map("a.png"))
        atomic_write_text(ws.root / "x.txt", "x")
        with atomic_dir(ws.root / "folder") as tmp:
            (tmp / "inside.txt").write_text("y")
    finally:
        os.umask(old)
    for path in (ws.depth_path("a.png"), ws.root / "x.txt", ws.root / "folder" / "inside.txt"):
        assert stat.S_IMODE(path.stat().st_mode) == file_mode, path
    assert stat.S_IMODE((ws.root / "folder").stat().st_mode) == dir_mode
