"""Fault injection: every kind of artifact deleted, truncated and replaced in turn, then
``mvs run`` again. It must end with the outputs of an untouched run and redo only what depended
on the damaged file.

The scene: eight views of the sample still life at 320 px, through the whole pipeline (about
15 s); each case then works on a copy of that workspace. What "the same outputs" means, per
artifact: the database's rows, the models' files, the undistorted images and the depth maps'
arrays are equal to the untouched run's; the volume is compared by its fused point count and
the mesh by its vertex and face counts (open3d's hash map orders blocks differently from run
to run, so their bytes differ).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from mvs_cli.cli import cli
from mvs_cli.io.database import database_digest
from mvs_cli.pipeline.runner import STAGE_NAMES, run_pipeline
from mvs_cli.workspace import Workspace

from conftest import small_config

pytestmark = pytest.mark.slow

VIEWS = 8
REF = "view_003.png"  # the view whose files are damaged
UPSTREAM = {s: STAGE_NAMES[i:] for i, s in enumerate(STAGE_NAMES)}  # a stage and all after it


@dataclasses.dataclass(frozen=True)
class Outputs:
    """What a finished workspace holds, in comparable form."""

    database: str | None
    model: dict[str, bytes]
    images: dict[str, bytes]
    depth: dict[str, bytes]  # the arrays' bytes, per view
    cloud_points: int
    mesh: tuple[int, int]


def _outputs(ws: Workspace) -> Outputs:
    import trimesh

    engine = ws.details("sfm").engine
    model = {p.name: p.read_bytes() for p in sorted(ws.sparse_dir(engine).glob("*.bin"))}
    images = {p.name: p.read_bytes() for p in sorted(ws.dense_images_dir.iterdir())}
    depth = {}
    for name in ws.depth_maps():
        dm = ws.load_depth_map(name)
        depth[name] = b"".join(
            np.ascontiguousarray(a).tobytes() for a in (dm.depth, dm.normal, dm.confidence)
        )
    mesh = trimesh.load(ws.mesh_path, process=False)
    cloud = ws.load_points(ws.fused_cloud_path)
    return Outputs(
        database_digest(ws.database_path),
        model,
        images,
        depth,
        len(cloud),
        (len(mesh.vertices), len(mesh.faces)),
    )


@pytest.fixture(scope="module")
def scene(still_life: Path, tmp_path_factory) -> Path:
    images = tmp_path_factory.mktemp("faults") / "images"
    images.mkdir()
    for p in sorted((still_life / "images").iterdir())[:VIEWS]:
        shutil.copy2(p, images / p.name)
    return images


@pytest.fixture(scope="module")
def finished(scene: Path, tmp_path_factory) -> tuple[Workspace, Outputs]:
    ws = Workspace(tmp_path_factory.mktemp("faults_ws") / "ws")
    run_pipeline(ws, small_config(), scene)
    return ws, _outputs(ws)


def _copy(finished, tmp_path: Path) -> Workspace:
    shutil.copytree(finished[0].root, tmp_path / "ws")  # copy2: sizes and times kept
    return Workspace(tmp_path / "ws")


def _rerun(ws: Workspace, scene: Path) -> tuple[list[str], dict[str, dict]]:
    results = run_pipeline(ws, small_config(), scene)
    return [r.stage for r in results if not r.skipped], {r.stage: r.counts for r in results}


def _artifact(ws: Workspace, kind: str) -> Path:
    return {
        "database": ws.database_path,
        "model": ws.sparse_dir(ws.details("sfm").engine) / "images.bin",
        "undistorted image": ws.undistorted_image_path(REF),
        "depth map": ws.depth_path(REF),
        "volume": ws.fused_dir / "volume.npz",
        "mesh": ws.mesh_path,
    }[kind]


# the stage that makes each kind: it and every stage after it run again
MADE_BY = {
    "database": "features",
    "model": "sfm",
    "undistorted image": "undistort",
    "depth map": "depth",
    "volume": "fuse",
    "mesh": "mesh",
}


def _damage(path: Path, how: str) -> None:
    """``replace``: another view's file of the same kind in its place where there is one (an
    undistorted image, a depth map), else 4 KB of garbage over its middle (same size)."""
    if how == "delete":
        path.unlink()
        return
    data = path.read_bytes()
    if how == "truncate":
        path.write_bytes(data[: len(data) // 2])
        return
    if path.name.startswith("view_"):
        siblings = sorted(path.parent.glob(f"view_*{path.suffix}"))
        other = next(p for p in siblings if p.name > path.name)
        shutil.copyfile(other, path)
        return
    middle = len(data) // 2
    path.write_bytes(data[:middle] + os.urandom(4096) + data[middle + 4096 :])


@pytest.mark.parametrize("how", ["delete", "truncate", "replace"])
@pytest.mark.parametrize("kind", list(MADE_BY))
def test_a_damaged_artifact_is_remade_and_only_what_depends_on_it(
    finished, scene, tmp_path, kind, how
):
    ws = _copy(finished, tmp_path)
    target = _artifact(ws, kind)
    others = {  # depth maps of the other views: must not be rewritten
        p: p.stat().st_mtime_ns for n, p in ws.depth_maps().items() if n != REF
    }
    _damage(target, how)
    ran, counts = _rerun(ws, scene)
    assert ran == list(UPSTREAM[MADE_BY[kind]]), (kind, how, ran)
    if "depth" in ran:
        assert counts["depth"]["computed"] == 0  # raw maps still current: no PatchMatch again
        assert {p: p.stat().st_mtime_ns for p in others} == others  # only the damaged view
    assert _outputs(ws) == finished[1]


def test_damage_its_size_and_time_do_not_show_is_remade_once(finished, scene, tmp_path):
    """Garbage written over the volume with its size and time kept: the next stage that reads
    it (the mesh, forgotten here) gets a DamagedFileError, and `mvs run` remakes the volume."""
    ws = _copy(finished, tmp_path)
    volume = ws.fused_dir / "volume.npz"
    st = volume.stat()
    volume.write_bytes(os.urandom(st.st_size))
    os.utime(volume, ns=(st.st_atime_ns, st.st_mtime_ns))
    ws.invalidate("mesh")
    ran, _ = _rerun(ws, scene)
    assert ran == ["fuse", "mesh", "texture"], ran  # the texture reads the remade mesh
    assert _outputs(ws) == finished[1]


def test_a_damaged_manifest_is_set_aside(finished, scene, tmp_path, caplog):
    ws = _copy(finished, tmp_path)
    text = ws.manifest_path.read_text()
    ws.manifest_path.write_text(text[: len(text) // 2])
    r = CliRunner().invoke(cli, ["mesh", str(ws.root)])  # one stage: a clear error
    assert r.exit_code == 2 and "workspace.json is unreadable" in r.output
    ran, counts = _rerun(ws, scene)
    assert ran == list(STAGE_NAMES)  # nothing recorded any more...
    again = _outputs(ws)
    if again.model == finished[1].model and again.images == finished[1].images:
        assert counts["depth"]["computed"] == 0  # ...but the depth maps are still current
    else:  # the rerun of sfm did not reproduce its model bit for bit: its maps are stale
        assert counts["depth"]["computed"] == VIEWS
    assert (ws.root / "workspace.json.damaged").read_text() == text[: len(text) // 2]
    assert json.loads(ws.manifest_path.read_text())["stages"].keys() >= set(STAGE_NAMES)
    assert _outputs(ws) == finished[1]


def test_damaged_workspace_settings_are_one_line(finished, tmp_path):
    ws = _copy(finished, tmp_path)
    ws.config_path.write_bytes(b"\xff\xfe garbage \x00")
    r = CliRunner().invoke(cli, ["mesh", str(ws.root)])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert f"{ws.config_path} is not a text file; fix or delete it" in r.output


def test_depth_eval_aligns_a_self_calibrated_workspace_or_refuses(finished, still_life):
    ws = finished[0]
    gt = still_life / "gt"
    r = CliRunner().invoke(cli, ["depth-eval", str(ws.root), "--gt-depth", str(gt / "depth")])
    assert r.exit_code == 2 and "give --gt-cameras" in r.output
    r = CliRunner().invoke(
        cli,
        ["depth-eval", str(ws.root), "--gt-depth", str(gt / "depth"), "--json"]
        + ["--gt-cameras", str(gt / "sparse")],
    )
    assert r.exit_code == 0, r.output
    mean = json.loads(r.stdout)["mean"]
    assert mean["accuracy"]["1%"] > 0.9, mean  # 0.000 on every view without the alignment


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            out += [int(c) for c in (task / "children").read_text().split()]
    return out


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {
        p.relative_to(root).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in root.rglob("*")
        if p.is_file()
    }


def _pool_workers(pid: int) -> list[int]:
    """The process pool's workers among ``pid``'s children (not multiprocessing's resource
    tracker, which lives as long as the process whether a pool runs or not)."""
    out = []
    for child in _children(pid):
        with contextlib.suppress(OSError):
            if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes():
                out.append(child)
    return out


def test_nothing_is_written_after_a_depth_run_is_killed(finished, tmp_path):
    """kill -9 of `mvs depth` while its workers compute: within a second no worker lives, and
    no file of the workspace changes after that."""
    ws = _copy(finished, tmp_path)
    started = time.time_ns()

    def new_raw_maps() -> int:
        return sum(p.stat().st_mtime_ns > started for p in ws.root.glob("depth_raw/*.npz"))

    proc = subprocess.Popen(
        [sys.executable, "-m", "mvs_cli.cli", "depth", str(ws.root), "--force"]
        + ["--num-workers", "2"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None and not new_raw_maps():
            time.sleep(0.05)  # until the first new raw map is there
        workers = _pool_workers(proc.pid)
        assert proc.poll() is None, "mvs depth ended before it could be killed"
        assert new_raw_maps(), "no raw map in 60 s: the kill would not be in the middle"
        assert workers, "the depth pool should be running"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        # killed in the middle: views were still to compute
        assert new_raw_maps() < VIEWS, "the kill came after every view's PatchMatch"
        time.sleep(1.0)
        assert not [w for w in workers if _alive(w)]
        before = _snapshot(ws.root)
        time.sleep(3.0)
        assert _snapshot(ws.root) == before
    finally:
        proc.kill()


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False
