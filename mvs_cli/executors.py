"""Where the per-view work runs: this machine's process pool (the default) or a Dask cluster.

One small interface, :class:`Executor`: ``map(fn, tasks, ...)`` runs ``fn`` on every task and
yields the results as they finish (or in order). Feature extraction and the depth stage's
PatchMatch and filter passes go through it (locally, feature extraction keeps its own forked
pool). The executor of a command is set with :func:`using` (``mvs run --scheduler ADDRESS`` or
``--dask-workers N``) and found by the stages with :func:`current`.

With Dask (``dask.distributed``, the optional extra ``mvs-cli[dask]``) the tasks carry only
paths and settings: workers read their inputs from the workspace and write their outputs there
(each output is written under a temporary name and renamed, as in a local run), so the
workspace must be on storage every worker sees; :class:`DaskExecutor` checks that each worker
can read a probe file written there and names the worker and the path when one cannot. Tasks
are pure functions of their inputs (same seeds, same maps as a local run); a task that fails is
retried (Dask's ``retries``) and one that keeps failing is reported with the view it was for;
a worker that dies mid-run has its tasks run again elsewhere by the scheduler.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import contextvars
import logging
import multiprocessing
import os
import secrets
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, Protocol

from mvs_cli.errors import (
    DaskMissingError,
    TaskFailedError,
    UserInputError,
    WorkerCannotSeeWorkspaceError,
)

log = logging.getLogger(__name__)

DASK_INSTALL = "pip install 'mvs-cli[dask]' (or `pip install dask distributed`)"


class Executor(Protocol):
    def map(
        self,
        fn: Callable[[Any], Any],
        tasks: list[Any],
        init: Callable[..., None] | None = None,
        init_args: tuple = (),
        workers: int | None = None,
        name: Callable[[Any], str] = str,
        ordered: bool = False,
    ) -> Iterator[Any]:
        """Run ``fn`` on each task (``init(*init_args)`` first in each process), yielding the
        results as they finish (``ordered``: in the tasks' order); ``workers``: at most that
        many at once (local pool); ``name``: a task's name in messages (its view)."""
        ...

    def check_workspace(self, root: Path) -> None:
        """Raise WorkerCannotSeeWorkspaceError when a worker cannot read ``root``."""
        ...


class LocalExecutor:
    """Worker processes of this machine (spawned; they die with the command)."""

    def map(
        self,
        fn: Callable[[Any], Any],
        tasks: list[Any],
        init: Callable[..., None] | None = None,
        init_args: tuple = (),
        workers: int | None = None,
        name: Callable[[Any], str] = str,
        ordered: bool = False,
    ) -> Iterator[Any]:
        n = max(1, min(workers or 1, len(tasks)))
        if n <= 1:
            if init is not None:
                init(*init_args)
            for t in tasks:
                yield fn(t)
            return
        from mvs_cli.procs import abort_pool

        ctx = multiprocessing.get_context("spawn")
        pool = cf.ProcessPoolExecutor(
            n, mp_context=ctx, initializer=_local_init, initargs=(init, init_args, os.getpid())
        )
        try:
            futures = [pool.submit(fn, t) for t in tasks]
            for fut in futures if ordered else cf.as_completed(futures):
                yield fut.result()
        except BaseException:  # Ctrl-C, a failed task, the caller stopping: stop the workers now
            abort_pool(pool)
            raise
        pool.shutdown(wait=True)

    def check_workspace(self, root: Path) -> None:
        return None


def _local_init(init: Callable[..., None] | None, init_args: tuple, parent_pid: int) -> None:
    from mvs_cli.procs import die_with_parent

    die_with_parent(parent_pid)  # a pool worker must not outlive the command
    if init is not None:
        init(*init_args)


def _dask() -> Any:
    try:
        import distributed
    except ImportError:
        raise DaskMissingError(
            f"--scheduler and --dask-workers need dask.distributed: {DASK_INSTALL}"
        ) from None
    return distributed


def _read_probe(path: str, token: str) -> str | None:
    """On a worker: None when ``path`` holds ``token``, else what is wrong."""
    try:
        text = Path(path).read_text()
    except OSError as e:
        return f"cannot read {path}: {e.strerror or e}"
    return None if text == token else f"{path} holds something else (another storage?)"


_INITIALISED: set[tuple[str, str, str]] = set()  # on a Dask worker: the inits it ran


def _file_size(path: str) -> int | None:
    """On a worker: the size of ``path``, None when it cannot be seen."""
    try:
        return os.stat(path).st_size
    except OSError:
        return None


def _run_with_init(fn: Callable[[Any], Any], init: Any, init_args: tuple, task: Any) -> Any:
    """On a worker: ``init`` once per worker process (threads and caches), then the task."""
    key = (getattr(init, "__module__", ""), getattr(init, "__qualname__", ""), repr(init_args))
    if init is not None and key not in _INITIALISED:
        init(*init_args)
        _INITIALISED.add(key)
    return fn(task)


class DaskExecutor:
    """Tasks on a Dask cluster: a running scheduler (``address``) or a LocalCluster of
    ``num_workers`` processes started here (one thread each: the kernels are threaded
    themselves). ``retries``: Dask's retries per task."""

    def __init__(
        self, address: str | None = None, num_workers: int | None = None, retries: int = 2
    ) -> None:
        distributed = _dask()
        self.retries = retries
        self._cluster = None
        if address is None:
            self._cluster = distributed.LocalCluster(
                n_workers=num_workers or 1,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=logging.ERROR,
            )
            address = self._cluster.scheduler_address
        self.client = distributed.Client(address, set_as_default=False)
        self.address = address

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()

    def check_workspace(self, root: Path) -> None:
        root = Path(root).resolve()
        probe = root / f".worker-probe-{secrets.token_hex(4)}"
        token = secrets.token_hex(8)
        probe.write_text(token)
        try:
            answers = self.client.run(_read_probe, str(probe), token)
        finally:
            probe.unlink(missing_ok=True)
        for worker, problem in sorted(answers.items()):
            if problem is not None:
                raise WorkerCannotSeeWorkspaceError(
                    f"Dask worker {worker} cannot see the workspace {root}: {problem}; the "
                    "workspace must be on storage every worker mounts at the same path"
                )

    def check_file(self, path: Path, what: str) -> None:
        """Raise WorkerCannotSeeWorkspaceError when a worker does not see ``path`` (a file
        of ``what``, e.g. the image folder) as this process does."""
        path = Path(path).absolute()
        size = path.stat().st_size
        for worker, seen in sorted(self.client.run(_file_size, str(path)).items()):
            if seen != size:
                how = "cannot see it" if seen is None else f"sees {seen} bytes, not {size}"
                raise WorkerCannotSeeWorkspaceError(
                    f"Dask worker {worker} {how}: {path} ({what}); it must be on storage "
                    "every worker mounts at the same path"
                )

    def map(
        self,
        fn: Callable[[Any], Any],
        tasks: list[Any],
        init: Callable[..., None] | None = None,
        init_args: tuple = (),
        workers: int | None = None,
        name: Callable[[Any], str] = str,
        ordered: bool = False,
    ) -> Iterator[Any]:
        distributed = _dask()
        if not tasks:
            return
        token = secrets.token_hex(4)
        futures = {}
        for i, t in enumerate(tasks):
            key = f"mvs-{getattr(fn, '__name__', 'task')}-{token}-{i}"
            fut = self.client.submit(
                _run_with_init, fn, init, init_args, t, key=key, retries=self.retries, pure=False
            )
            futures[fut] = t
        try:
            if ordered:
                done: Iterable[Any] = list(futures)
            else:
                with self.client.as_current():
                    done = distributed.as_completed(list(futures), loop=self.client.loop)
            for fut in done:
                try:
                    yield fut.result()
                except Exception as e:
                    raise TaskFailedError(
                        f"{getattr(fn, '__name__', 'task')} of {name(futures[fut])} failed on "
                        f"{self.retries + 1} tries: {type(e).__name__}: {e}"
                    ) from e
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


_CURRENT: contextvars.ContextVar[Executor | None] = contextvars.ContextVar(
    "mvs_executor", default=None
)


def current() -> Executor:
    """The executor of this command (the local pool unless :func:`using` set another)."""
    ex = _CURRENT.get()
    return ex if ex is not None else LocalExecutor()


@contextlib.contextmanager
def using(executor: Executor) -> Iterator[Executor]:
    """Run the block's per-view work on ``executor``."""
    token = _CURRENT.set(executor)
    try:
        yield executor
    finally:
        _CURRENT.reset(token)


@contextlib.contextmanager
def from_options(scheduler: str | None, dask_workers: int | None) -> Iterator[Executor]:
    """The executor that ``--scheduler`` / ``--dask-workers`` ask for (none: the local pool),
    set as current for the block and closed after it."""
    if scheduler is None and dask_workers is None:
        yield current()
        return
    if scheduler is not None and dask_workers is not None:
        raise UserInputError("give --scheduler or --dask-workers, not both")
    ex = DaskExecutor(address=scheduler, num_workers=dask_workers)
    log.info("per-view work on the Dask cluster at %s", ex.address)
    try:
        with using(ex):
            yield ex
    finally:
        ex.close()
