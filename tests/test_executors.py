"""Per-view work on Dask (``mvs_cli.executors``): a real ``distributed.LocalCluster`` of two
workers runs the depth stage of the finished eight-view sample workspace and gives the same
depth maps, bit for bit, as the local pool did; a worker killed in the middle of that does not
fail it; a worker that cannot see the workspace is named; a task that keeps failing names its
view. Skipped, with the reason, without the dask extra."""

from __future__ import annotations

import os
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mvs_cli import executors
from mvs_cli.workspace import Workspace

pytest.importorskip("distributed", reason="the dask extra is not installed (pip install .[dask])")
pytestmark = pytest.mark.slow


def _maps(ws: Workspace) -> dict[str, bytes]:
    out = {}
    for name in ws.depth_maps():
        dm = ws.load_depth_map(name)
        out[name] = b"".join(
            np.ascontiguousarray(a).tobytes() for a in (dm.depth, dm.normal, dm.confidence)
        )
    return out


@pytest.fixture(scope="module")
def cluster():
    ex = executors.DaskExecutor(num_workers=2)
    yield ex
    ex.close()


def _copy(small_finished_ws: Workspace, tmp_path: Path) -> Workspace:
    shutil.copytree(small_finished_ws.root, tmp_path / "ws")
    return Workspace(tmp_path / "ws")


def _depth_again(ws: Workspace) -> None:
    from mvs_cli.stages import depth

    from conftest import small_config

    res = depth.run(ws, small_config().depth, force=True)
    assert res.counts["computed"] == res.counts["views"] == 8


def test_dask_depth_maps_equal_the_local_ones(cluster, small_finished_ws, tmp_path):
    ws = _copy(small_finished_ws, tmp_path)
    cluster.check_workspace(ws.root)
    with executors.using(cluster):
        _depth_again(ws)
    assert _maps(ws) == _maps(small_finished_ws)


def _keypoints(db_path: Path) -> dict[str, bytes]:
    from mvs_cli.io.database import open_database

    with open_database(db_path) as db:
        return {
            im.name: np.ascontiguousarray(db.read_keypoints(im.image_id)).tobytes()
            + np.ascontiguousarray(db.read_descriptors(im.image_id).data).tobytes()
            for im in db.read_all_images()
        }


def test_dask_features_equal_the_local_ones(cluster, small_finished_ws, tmp_path):
    from mvs_cli.stages import features

    from conftest import small_config

    images = Path(small_finished_ws.details("features").image_dir)
    ws = Workspace(tmp_path / "ws")
    with executors.using(cluster):
        res = features.run(images, ws, small_config().features)
    assert res.counts["images"] == 8
    assert _keypoints(ws.database_path) == _keypoints(small_finished_ws.database_path)


def test_a_worker_killed_mid_run_does_not_fail_it(cluster, small_finished_ws, tmp_path):
    ws = _copy(small_finished_ws, tmp_path)
    for p in (ws.root / "depth_raw").rglob("*.npz"):
        p.unlink()  # so that the first raw map written marks the middle of the run
    killed: list[str] = []
    at_kill: dict = {}  # what the run was doing when the first raw map appeared
    run_over = threading.Event()

    pids = cluster.client.run(os.getpid)  # {worker address: process id}

    def raw_maps() -> int:
        return len(list((ws.root / "depth_raw").rglob("*.npz")))

    def kill_one_when_started() -> None:
        until = time.monotonic() + 120
        while time.monotonic() < until and not run_over.is_set() and not raw_maps():
            time.sleep(0.1)
        busy = sorted(w for w, keys in cluster.client.processing().items() if keys)
        at_kill.update(raw_maps=raw_maps(), busy=busy, run_over=run_over.is_set())
        if busy:  # a worker with a view of its own to compute, not an idle one
            os.kill(pids[busy[0]], signal.SIGKILL)
            killed.append(busy[0])

    t = threading.Thread(target=kill_one_when_started, daemon=True)
    t.start()
    with executors.using(cluster):
        _depth_again(ws)
    run_over.set()
    t.join(5)
    assert killed, f"a busy worker was killed during the run: {at_kill}"
    assert not at_kill["run_over"] and 1 <= at_kill["raw_maps"] < 8, at_kill  # in the middle
    assert killed[0] not in cluster.client.scheduler_info()["workers"]  # it died; its nanny
    assert len(cluster.client.scheduler_info()["workers"]) == 2  # started another
    assert _maps(ws) == _maps(small_finished_ws)


def test_a_worker_that_cannot_see_the_workspace_is_named(cluster, tmp_path, monkeypatch):
    monkeypatch.setattr(executors, "_read_probe", lambda path, token: f"cannot read {path}")
    with pytest.raises(executors.WorkerCannotSeeWorkspaceError, match="Dask worker tcp://"):
        cluster.check_workspace(tmp_path)
    assert not list(tmp_path.glob(".worker-probe-*"))  # the probe is removed


def test_a_worker_that_cannot_see_the_images_is_named(cluster, tmp_path, monkeypatch):
    image = tmp_path / "view.png"
    image.write_bytes(b"x" * 10)
    cluster.check_file(image, "the image folder")  # the LocalCluster's workers see it
    monkeypatch.setattr(executors, "_file_size", lambda path: None)
    with pytest.raises(executors.WorkerCannotSeeWorkspaceError, match="cannot see it: .*view.png"):
        cluster.check_file(image, "the image folder")


def _fails(task: str) -> str:
    raise ValueError(f"no good: {task}")


def test_a_task_that_keeps_failing_names_its_view(cluster):
    with pytest.raises(executors.TaskFailedError, match="_fails of view_003.png failed on 3 tries"):
        list(cluster.map(_fails, ["view_003.png"], name=str))


def test_without_dask_the_options_say_how_to_install_it(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_distributed(name, *args, **kwargs):
        if name == "distributed":
            raise ImportError(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_distributed)
    missing = pytest.raises(executors.DaskMissingError, match=r"pip install 'mvs-cli\[dask\]'")
    with missing, executors.from_options(None, 2):
        pass
