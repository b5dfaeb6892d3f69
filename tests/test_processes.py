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


@pytest.mark.parametrize("pool", ["executor", "features"])
def test_ctrl_c_stops_busy_workers_within_seconds(pool: str):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) while two workers run
    tasks that do not see it (like a compiled kernel: here they ignore SIGINT and sleep 30 s):
    the command is gone, workers included, within 5 s, not after its tasks."""
    if pool == "executor":  # the depth stage's local pool
        body = """
            from mvs_cli.executors import LocalExecutor
            args = dict(init=signal.signal, init_args=(signal.SIGINT, signal.SIG_IGN), workers=2)
            it = LocalExecutor().map(time.sleep, [30, 30, 30], **args)
            """
    else:  # the feature extractor's pool
        body = """
            import mvs_cli.sift as sift
            from mvs_cli.config import FeaturesConfig
            sift._extract_one = time.sleep
            real = sift._init_worker
            sift._init_worker = lambda *a: (real(*a), signal.signal(signal.SIGINT, signal.SIG_IGN))
            ctx = sift.extraction(FeaturesConfig(num_threads=2), 3)
            it = ctx.__enter__()([30, 30, 30])
            """
    script = (
        textwrap.dedent(
            """
        import os, signal, sys, time
        """
        )
        + textwrap.dedent(body)
        + textwrap.dedent(
            """
        print(os.getpid(), flush=True)
        try:
            next(iter(it))
        except KeyboardInterrupt:
            if "ctx" in globals():
                ctx.__exit__(*sys.exc_info())
            print("interrupted", flush=True)
        """
        )
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        proc.stdout.readline()
        time.sleep(4)  # the workers are started and inside their tasks
        workers = [
            int(p)
            for p in subprocess.run(
                ["pgrep", "-g", str(proc.pid)], capture_output=True, text=True
            ).stdout.split()
            if int(p) != proc.pid
        ]
        assert workers, "no worker started"
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        took = time.monotonic() - t0
        assert "interrupted" in out and took < 5, took
        time.sleep(0.5)
        assert not any(_alive(p) for p in workers)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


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
