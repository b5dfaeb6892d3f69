"""One writer per workspace, workers that die with their command, SIGTERM as Ctrl-C."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from mvs_cli.cli import cli
from mvs_cli.errors import WorkspaceBusyError
from mvs_cli.workspace import Workspace


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (dead, not yet reaped by init) counts as dead
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_a_second_process_is_refused_naming_the_holder(tmp_path: Path):
    ws = Workspace(tmp_path / "ws")
    with ws.locked("run", create=True):
        with (
            pytest.raises(
                WorkspaceBusyError, match=rf"in use by process {os.getpid()} on .*\(mvs run\)"
            ),
            ws.locked("match"),
        ):
            pass
        res = CliRunner().invoke(cli, ["match", str(ws.root)])
        assert res.exit_code == 2 and "is in use by process" in res.stderr
    with ws.locked("match"):  # released
        pass
    assert ws.lock_path.read_text() == ""


def test_the_lock_of_a_dead_process_is_taken_over(tmp_path: Path, caplog):
    ws = Workspace(tmp_path / "ws")
    ws.ensure_writable()
    ws.lock_path.write_text("process 999999 on elsewhere (mvs run)")  # its holder was killed
    with caplog.at_level(logging.WARNING), ws.locked("depth"):
        assert f"process {os.getpid()}" in ws.lock_path.read_text()
    assert "taking over the lock of process 999999" in caplog.text


def test_pool_workers_die_with_a_killed_parent(tmp_path: Path):
    """The parent starts a pool with the feature extractor's initializer, prints its workers'
    process ids and waits; after kill -9 of the parent no worker lives."""
    script = textwrap.dedent(
        """
        import multiprocessing, os, sys, time
        from concurrent.futures import ProcessPoolExecutor
        from mvs_cli.config import FeaturesConfig
        from mvs_cli.sift import _init_worker
        ctx = multiprocessing.get_context("fork")
        pool = ProcessPoolExecutor(2, ctx, _init_worker, (FeaturesConfig(), os.getpid()))
        list(pool.map(int, [0, 1]))  # both workers started
        print(" ".join(str(p) for p in pool._processes), flush=True)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        workers = [int(p) for p in proc.stdout.readline().split()]
        assert len(workers) == 2 and all(_alive(p) for p in workers)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(p) for p in workers)
    finally:
        proc.kill()


def test_sigterm_stops_a_command_like_ctrl_c(tmp_path: Path):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "from mvs_cli.cli import main; main()",
            "sample",
            "still_life",
            str(tmp_path / "scene"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(4)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert err.strip().splitlines() == ["mvs: terminated; finished artifacts are kept"]
    assert not any(p.name.startswith(".mvs-sample-") for p in tmp_path.iterdir())


def test_temporaries_of_an_interrupted_write_are_removed_under_the_lock(tmp_path: Path):
    ws = Workspace(tmp_path / "ws")
    ws.ensure_writable()
    (ws.root / "depth").mkdir()
    left = [
        ws.root / "depth" / ".view_003.png.npz.k2j4_x9a.tmp",  # atomic_path's
        ws.root / "fused" / ".volume.npz.ab12cd34.npz",  # with the suffix kept
        ws.root / ".database.db.zz99yy88.tmp-wal",  # SQLite's side file of one
        ws.root / ".sparse.q1w2e3r4" / "0" / "images.bin",  # atomic_dir's
    ]
    kept = [ws.root / "depth" / "view_003.png.npz", ws.root / ".hidden-by-the-user"]
    for p in left + kept:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
    with ws.locked("run"):
        pass
    assert [p for p in left if p.exists()] == [] and not (ws.root / ".sparse.q1w2e3r4").exists()
    assert all(p.exists() for p in kept)
