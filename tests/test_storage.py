"""A full disk and a folder we may not write: one line naming the file (and the free space),
exit 2, nothing earlier lost, no temporary file left behind."""

from __future__ import annotations

import errno
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from mvs_cli.atomic import atomic_path, storage_error
from mvs_cli.errors import StorageError

from conftest import planar_views, write_views

MVS = [sys.executable, "-m", "mvs_cli.cli"]


def _mvs(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([*MVS, *args], capture_output=True, text=True, timeout=300, **kwargs)


# ---- tier 1: the mapping ---------------------------------------------------------------------
def test_a_full_disk_names_the_file_and_the_free_space(tmp_path: Path):
    target = tmp_path / "fused" / "volume.npz"
    tmp = tmp_path / "fused" / ".volume.npz.abc123.npz"  # atomic_path's temporary sibling
    e = storage_error(OSError(errno.ENOSPC, "No space left on device", str(tmp)), target)
    assert isinstance(e, StorageError) and e.path == target  # named as the artifact
    assert str(e).startswith(f"cannot write {target}: no space left on the device (")
    assert re.search(r"\(\d+\.\d MB free on its disk\); earlier results are kept", str(e))
    denied = storage_error(OSError(errno.EACCES, "Permission denied", "/x/y"), target)
    assert str(denied).startswith("cannot write /x/y: permission denied;")
    assert storage_error(OSError(errno.ENOENT, "No such file"), target) is None


def test_a_failed_write_leaves_no_temporary_file(tmp_path: Path):
    target = tmp_path / "database.db"
    target.write_bytes(b"the previous database")
    with pytest.raises(StorageError, match="no space left"), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        Path(f"{tmp}-wal").write_bytes(b"sqlite's side file")
        raise OSError(errno.ENOSPC, "No space left on device")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["database.db"]
    assert target.read_bytes() == b"the previous database"


def test_the_volume_is_not_written_when_it_cannot_fit(tmp_path: Path, monkeypatch):
    """open3d aborts the process on a full disk: the volume's size is checked first."""
    from mvs_cli import atomic
    from mvs_cli.fusion.plan import BlockGrid, Region
    from mvs_cli.fusion.volume import TsdfVolume, VolumeSpec

    region = Region((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), "test")
    grid = BlockGrid.over(region, 0.05, 8)
    codes = grid.codes_of(np.array([[0.5, 0.5, 0.5]]))
    volume = TsdfVolume.create(VolumeSpec.of(grid, region, 3.0, len(codes)), codes)
    monkeypatch.setattr(atomic, "free_bytes", lambda path: 1000)
    with pytest.raises(StorageError, match=r"volume.npz: not enough space .*0.0 MB free"):
        volume.save(tmp_path / "fused")
    assert not (tmp_path / "fused").exists() or not any((tmp_path / "fused").iterdir())


# ---- tier 3: a real full disk and a real read-only folder -----------------------------------
@pytest.fixture
def small_disk():
    """A 1 MB tmpfs, mounted for the test (needs root, or skips)."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root")
    mnt = Path(tempfile.mkdtemp(prefix="mvs-full-"))
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], text=True)
    if r.returncode != 0:
        mnt.rmdir()
        pytest.skip("cannot mount a tmpfs here")
    yield mnt
    subprocess.run(["umount", str(mnt)], check=False)
    mnt.rmdir()


def test_features_on_a_full_disk(tmp_path: Path, small_disk: Path):
    images = tmp_path / "images"
    write_views(images, planar_views(3, (480, 360)))
    ws = small_disk / "ws"
    r = _mvs("features", str(images), str(ws), "--max-image-size-px", "480")
    assert r.returncode == 2, r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("mvs: error:")]
    assert len(errors) == 1 and "Traceback" not in r.stderr
    assert "no space left on the device" in errors[0] and "MB free on its disk" in errors[0]
    leftovers = sorted(p.name for p in ws.iterdir() if p.name not in (".lock", "logs"))
    assert leftovers == []  # no temporary database, no SQLite side files


@pytest.fixture
def as_nobody():
    """A command prefix that runs as user ``nobody`` (needs root and setpriv, or skips)."""
    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        pytest.skip("running as another user needs root and setpriv")
    return ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]


def test_a_read_only_output_folder(as_nobody):
    """`mvs sfm` into a workspace whose sparse/ folder is read-only: one line naming it, the
    features and matches kept."""
    shared = Path(tempfile.mkdtemp(prefix="mvs-perm-"))  # not below pytest's private folder
    try:
        ws = shared / "ws"
        write_views(shared / "images", planar_views(4, (480, 360)))
        assert _mvs("features", str(shared / "images"), str(ws)).returncode == 0
        assert _mvs("match", str(ws)).returncode == 0
        (shared / "home").mkdir()
        subprocess.run(["chown", "-R", "65534:65534", str(shared)], check=True)
        os.chmod(shared, 0o755)
        (ws / "sparse").mkdir(exist_ok=True)
        os.chmod(ws / "sparse", 0o555)
        db_before = (ws / "database.db").stat().st_size
        env = {**os.environ, "HOME": str(shared / "home")}  # numba's cache
        r = subprocess.run(
            [*as_nobody, *MVS, "sfm", str(ws)], capture_output=True, text=True, env=env
        )
        assert r.returncode == 2, r.stderr
        assert "Traceback" not in r.stderr
        assert f"cannot write {ws}/sparse/native: permission denied" in r.stderr
        assert (ws / "database.db").stat().st_size == db_before
        assert sorted(p.name for p in (ws / "sparse").iterdir()) == []
    finally:
        shutil.rmtree(shared, ignore_errors=True)
