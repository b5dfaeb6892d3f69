"""Worker processes that do not outlive the command that started them, and SIGTERM as Ctrl-C.

A pool worker calls :func:`die_with_parent` first: on Linux the kernel sends it SIGKILL when
its parent dies (``prctl(PR_SET_PDEATHSIG)``), so a killed ``mvs`` leaves no worker writing
into the workspace; elsewhere a watchdog thread ends it within a second of its parent's death.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

_PR_SET_PDEATHSIG = 1

CORES_ENV = "MVS_MAX_CORES"
"""Environment variable: the cores a command may use at most (`mvs batch` gives each of its
parallel scenes a share); unset, all the cores the process may run on."""


def available_cores() -> int:
    """The cores this process may use: those it may run on (its CPU affinity), at most
    ``$MVS_MAX_CORES`` when that is a positive integer."""
    n = os.cpu_count() or 1
    with_affinity = getattr(os, "sched_getaffinity", None)
    if with_affinity is not None:
        n = len(with_affinity(0))
    limit = os.environ.get(CORES_ENV, "")
    if limit.isdigit() and int(limit) > 0:
        n = min(n, int(limit))
    return max(1, n)


def cores(n: int | None) -> int:
    """A setting's count of threads or processes, where None means all cores: ``n``, else
    :func:`available_cores` (so ``$MVS_MAX_CORES`` bounds every stage's default alike)."""
    return available_cores() if n is None else n


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as Ctrl-C: the command stops, finished artifacts are kept."""


def die_with_parent(parent_pid: int) -> None:
    """End this process when ``parent_pid`` (its parent) dies."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the line above
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="mvs-parent-watch", daemon=True).start()


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block (main thread only), SIGTERM raises :class:`Terminated`."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def abort_pool(pool: Any, grace_s: float = 1.0) -> None:
    """Stop a ``concurrent.futures.ProcessPoolExecutor`` now (Ctrl-C, an error): pending tasks
    cancelled, running workers terminated (a compiled kernel does not see KeyboardInterrupt
    until it returns, which can take many seconds), killed after ``grace_s``. Without this the
    pool's shutdown waits for the running tasks."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + grace_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(1.0)
