import json
from pathlib import Path

import pytest

from mvs_cli.errors import MissingInputError, WorkspaceError
from mvs_cli.workspace import StageRecord, Workspace, atomic_path, atomic_write_text


def test_paths_follow_the_layout(tmp_path: Path):
    ws = Workspace(tmp_path / "ws")
    assert ws.database_path == tmp_path / "ws" / "database.db"
    assert ws.sparse_dir("native", 1) == tmp_path / "ws" / "sparse" / "native" / "1"
    assert ws.depth_path("a/b.png") == tmp_path / "ws" / "depth" / "a/b.png.npz"
    assert ws.mesh_path == tmp_path / "ws" / "mesh" / "mesh.ply"
    assert ws.manifest_path.name == "workspace.json" and ws.config_path.name == "config.yaml"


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


def test_manifest_records_and_up_to_date(tmp_path: Path):
    ws = Workspace(tmp_path / "ws")
    ws.ensure_writable()
    (ws.root / "out.bin").write_bytes(b"1")
    rec = StageRecord("features", {"a": 1}, "c1", "i1", ["out.bin"], 1.23, {"images": 3})
    ws.record_stage(rec)
    data = json.loads(ws.manifest_path.read_text())
    entry = data["stages"]["features"]
    assert entry["status"] == "done" and entry["counts"] == {"images": 3}
    assert entry["wall_time_s"] == 1.23 and entry["config"] == {"a": 1}
    assert ws.is_up_to_date("features", "i1", "c1")
    assert not ws.is_up_to_date("features", "i2", "c1")
    assert not ws.is_up_to_date("features", "i1", "c2")
    assert ws.fingerprint("features") == rec.fingerprint
    assert "features:" in ws.config_path.read_text()
    (ws.root / "out.bin").unlink()
    assert not ws.is_up_to_date("features", "i1", "c1")  # outputs must still exist
    ws.invalidate("features")
    assert ws.stage_record("features") is None


def test_not_writable_workspace(tmp_path: Path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(WorkspaceError, match="exists and is not a folder"):
        Workspace(f).ensure_writable()
    with pytest.raises(WorkspaceError, match="is not writable"):
        Workspace(f / "sub").ensure_writable()


def test_missing_database_names_the_command(tmp_path: Path):
    with pytest.raises(MissingInputError, match=r"run `mvs features IMAGES .*` before `mvs match`"):
        Workspace(tmp_path).require_database("match")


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


def test_depth_maps_are_listed_by_image_name_with_sub_folders(tmp_path):
    from mvs_cli.workspace import Workspace

    ws = Workspace(tmp_path)
    for name in ("top.jpg", "a/b.jpg", "c/b.jpg", "raw/x.jpg"):
        path = ws.depth_path(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"")
    assert list(ws.depth_maps()) == ["a/b.jpg", "c/b.jpg", "raw/x.jpg", "top.jpg"]
    assert ws.depth_raw_path("x.jpg") != ws.depth_path("raw/x.jpg")
