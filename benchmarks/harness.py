"""What every benchmark script shares: where the data is, how a run is timed and measured, and
how its results are written.

- paths: :data:`REPO_ROOT`, :data:`DATASETS_ROOT` (``../shared/datasets`` beside the checkout,
  outside the repository: a script skips, with the reason, what is not there) and
  :data:`TOOLS_ROOT`; :func:`dataset` and :func:`not_found`;
- the machine: :func:`machine_info` (the ``Machine:`` line of every section),
  :func:`machine_busy_s` and :func:`cpu_s` (the contention a run suffered);
- timing: :func:`timed` (warm-up runs, then timed repeats: per-run wall and CPU seconds and
  their median);
- subprocesses: :func:`run_command` and :func:`run_mvs` (wall and CPU seconds, the machine's
  other processes' CPU meanwhile, and the child's peak resident memory, read with
  :func:`mvs_cli.memory.high_water_mb`);
- results: number formatting (:func:`num`, :func:`ratio`, :func:`verdict`), tables
  (:func:`text_table`, :func:`md_table`, :func:`target_rows`) and the ``BENCHMARKS.md``
  section writer (:func:`replace_section`, :func:`write_section`);
- the command line: :func:`add_common_arguments`, :func:`chosen` and :func:`work_folder`;
- COLMAP's log: :func:`quiet_colmap`.

The scripts import it as a sibling module (``sys.path`` holds ``benchmarks/`` when one runs as
``python benchmarks/X.py``).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import logging
import math
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

from mvs_cli.memory import high_water_mb

log = logging.getLogger(__name__)

R = TypeVar("R")

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_ROOT = REPO_ROOT.parent / "shared"  # beside the checkout, not in it
DATASETS_ROOT = SHARED_ROOT / "datasets"
TOOLS_ROOT = SHARED_ROOT / "tools"
BENCHMARKS_MD = REPO_ROOT / "BENCHMARKS.md"
MVS = Path(sys.executable).with_name("mvs")  # the entry point of the interpreter's environment
STAGES = ("features", "match", "sfm", "undistort", "depth", "fuse", "mesh")  # pipeline order
MISSING = "–"  # a figure that is absent (an en dash)
TARGET_HEADER = ("target", "measured", "verdict")


# ---- data ------------------------------------------------------------------------------------


def dataset(rel: str | Path) -> Path:
    """``DATASETS_ROOT / rel`` (it may be absent: see :func:`not_found`)."""
    return DATASETS_ROOT / rel


def not_found(folder: Path) -> str | None:
    """The reason to skip ``folder`` (``"<folder> not found"``), or None when it is there."""
    return None if folder.is_dir() else f"{folder} not found"


# ---- the machine -----------------------------------------------------------------------------


def machine_info() -> str:
    """Platform, Python, CPUs, pycolmap and today's date: the ``Machine:`` line of a section."""
    import pycolmap  # here, not at import: the harness loads without it

    return (
        f"{platform.platform()}, Python {platform.python_version()}, "
        f"{os.cpu_count()} CPUs (os.cpu_count()), pycolmap {pycolmap.__version__}, "
        f"{dt.date.today().isoformat()}"
    )


def machine_busy_s() -> float:
    """Busy CPU seconds of the whole machine since boot (``/proc/stat``)."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    return (v[0] + v[1] + v[2] + v[5] + v[6] + v[7]) / os.sysconf("SC_CLK_TCK")


def cpu_s(self_too: bool = True) -> float:
    """User + system seconds of the waited-for child processes, and of this process unless
    ``self_too`` is False."""
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    total = c.ru_utime + c.ru_stime
    if self_too:
        s = resource.getrusage(resource.RUSAGE_SELF)
        total += s.ru_utime + s.ru_stime
    return total


# ---- timing ----------------------------------------------------------------------------------


@dataclass
class Timing(Generic[R]):
    """The timed runs of :func:`timed`: wall and CPU (this process) seconds per run, and the
    last run's result."""

    seconds: list[float]
    cpu_seconds: list[float]
    result: R

    @property
    def median(self) -> float:
        return statistics.median(self.seconds)

    @property
    def cpu_median(self) -> float:
        return statistics.median(self.cpu_seconds)


def timed(
    fn: Callable[..., R],
    repeats: int = 1,
    warmup: int = 0,
    setup: Callable[[], Any] | None = None,
) -> Timing[R]:
    """Call ``fn`` ``warmup`` times untimed, then ``repeats`` times timed (``time.perf_counter``
    and ``time.process_time``). With ``setup``, each call is ``fn(setup())`` and the set-up is
    not timed (a fresh copy of what ``fn`` changes, say)."""
    if repeats < 1 or warmup < 0:
        raise ValueError(f"{repeats=} must be >= 1 and {warmup=} >= 0")

    walls: list[float] = []
    cpus: list[float] = []
    result: Any = None
    for k in range(warmup + repeats):
        arg = setup() if setup is not None else None
        t0, c0 = time.perf_counter(), time.process_time()
        result = fn() if setup is None else fn(arg)
        if k >= warmup:
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
    return Timing(walls, cpus, result)


# ---- subprocesses ----------------------------------------------------------------------------


@dataclass
class CommandRun:
    """One command run by :func:`run_command`."""

    returncode: int
    stdout: str  # "" when it went to the log
    wall_s: float  # from start to exit, seen from here (Python's start-up included)
    cpu_s: float  # user + system of the command and the processes it waited for
    others_cpu_s: float  # what the machine's other processes used meanwhile (the contention)
    peak_mb: float | None = None  # the largest VmHWM of the command's process seen (MiB)
    samples: int = field(default=0, repr=False)  # readings of its VmHWM


def run_command(
    cmd: Sequence[str | Path],
    log_file: Path | None = None,
    *,
    capture: bool = True,
    append: bool = True,
    cwd: Path | None = None,
    poll_s: float = 0.05,
) -> CommandRun:
    """Run ``cmd`` and wait for it. ``capture``: its stdout is returned and its stderr goes to
    ``log_file`` (appended to, unless ``append`` is False; without a log file, to ours); else
    both go to ``log_file``. Peak memory: the process's own high-water mark (``VmHWM``, via
    :func:`mvs_cli.memory.high_water_mb`), read every ``poll_s`` seconds while it runs, the
    largest reading (``mvs`` resets its mark at each stage, so this is the largest stage
    peak seen, its worker processes not included; a peak in the last ``poll_s`` may be
    missed)."""
    args = [str(c) for c in cmd]
    with contextlib.ExitStack() as stack:
        log_f = None
        if log_file is not None:
            log_f = stack.enter_context(log_file.open("a" if append else "w"))
        if capture:
            out, err = subprocess.PIPE, log_f
        else:
            out, err = log_f, subprocess.STDOUT if log_f is not None else None
        busy0, cpu0, t0 = machine_busy_s(), cpu_s(self_too=False), time.perf_counter()
        proc = subprocess.Popen(args, stdout=out, stderr=err, text=True, cwd=cwd)
        peaks: list[float] = []
        done = threading.Event()

        def sample() -> None:  # until it has exited; a reading of a process gone is None
            while True:
                mb = high_water_mb(proc.pid)
                if mb is not None and not done.is_set():
                    peaks.append(mb)
                if done.wait(poll_s):
                    return

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            stdout, _ = proc.communicate()
        finally:
            done.set()
            sampler.join()
        wall = time.perf_counter() - t0
    ours = cpu_s(self_too=False) - cpu0
    others = max(0.0, machine_busy_s() - busy0 - ours)
    return CommandRun(
        proc.returncode,
        stdout or "",
        wall,
        ours,
        others,
        max(peaks) if peaks else None,
        len(peaks),
    )


def run_mvs(args: Sequence[str | Path], log_file: Path | None = None, **kw: Any) -> CommandRun:
    """``mvs ARGS`` (the environment's entry point, :data:`MVS`) through :func:`run_command`."""
    return run_command([MVS, *args], log_file, **kw)


# ---- numbers and tables ----------------------------------------------------------------------


def num(x: float | None, digits: int = 3, missing: str = MISSING) -> str:
    """``x`` with ``digits`` decimals; ``missing`` when it is None, NaN or infinite."""
    if x is None or not math.isfinite(x):
        return missing
    return f"{x:.{digits}f}"


def ratio(a: float | None, b: float | None, digits: int = 2, missing: str = MISSING) -> str:
    """``a / b`` with ``digits`` decimals; ``missing`` when either is absent or ``b`` <= 0."""
    if a is None or b is None or b <= 0:
        return missing
    return f"{a / b:.{digits}f}"


def verdict(ok: bool | None) -> str:
    """PASS, FAIL, or n/a (None: the target does not apply)."""
    return "n/a" if ok is None else ("PASS" if ok else "FAIL")


def target_rows(verdicts: Iterable[tuple[str, str, bool]]) -> list[list[str]]:
    """(target, measured, ok) triples as the rows of a :data:`TARGET_HEADER` table."""
    return [[name, value, verdict(ok)] for name, value, ok in verdicts]


def text_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A table for the console: columns padded to their widest cell."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    lines = [fmt.format(*header), fmt.format(*("-" * w for w in widths))]
    lines += [fmt.format(*r) for r in rows]
    return "\n".join(lines)


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A markdown (GitHub) table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """Print the table for the console (:func:`text_table`) and return it in markdown."""
    print(text_table(header, rows))
    return md_table(header, rows)


def targets_block(rows: Sequence[Sequence[str]], echo: bool = True) -> list[str]:
    """The lines that end most sections: ``Targets:`` and the :data:`TARGET_HEADER` table
    (printed for the console too, unless ``echo`` is False)."""
    if echo:
        print(text_table(TARGET_HEADER, rows))
    return ["Targets:", "", md_table(TARGET_HEADER, rows), ""]


# ---- BENCHMARKS.md ---------------------------------------------------------------------------


def replace_section(text: str, section: str, title: str, before: str | None = None) -> str:
    """``text`` with the section titled ``title`` (a ``## ...`` line, up to the next ``## `` or
    ``# `` heading) replaced by ``section``. When there is none: inserted before the heading
    ``before`` when given and present, else appended (to ``# Benchmarks`` when ``text`` is
    empty). The rest of ``text`` is kept byte for byte."""
    lines = text.splitlines(keepends=True)
    titles = [ln.rstrip() for ln in lines]
    if title not in titles and before is not None and before in titles:
        i = titles.index(before)
        return "".join(lines[:i]) + section.rstrip("\n") + "\n\n" + "".join(lines[i:])
    start = next((i for i, t in enumerate(titles) if t == title), None)
    if start is None:
        head = text.rstrip("\n")
        return (head + "\n\n" if head else "# Benchmarks\n\n") + section
    end = next(
        (i for i in range(start + 1, len(lines)) if lines[i].startswith(("## ", "# "))),
        len(lines),
    )
    tail = "".join(lines[end:])
    return "".join(lines[:start]) + section + ("\n" + tail if tail else "")


def write_section(path: Path, section: str, title: str, before: str | None = None) -> None:
    """Write ``section`` (titled ``title``) into the markdown file ``path``, keeping the rest
    (see :func:`replace_section`)."""
    old = path.read_text() if path.is_file() else ""
    path.write_text(replace_section(old, section, title, before))
    log.info("wrote section %r to %s", title, path)


# ---- command line ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Key:
    """A thing a script can be told to run (a part, a preset), by its name."""

    key: str


def keys(*names: str) -> list[Key]:
    """The :class:`Key` of each name, for :func:`add_common_arguments` and :func:`chosen`."""
    return [Key(n) for n in names]


def add_common_arguments(
    p: argparse.ArgumentParser,
    keys: Sequence[str] = (),
    what: str | None = None,
    keep_help: str = "keep the work folders in DIR (default: temp)",
) -> None:
    """``--<what>`` (a comma-separated subset of ``keys``; left out when ``what`` is None),
    ``--out`` and ``--keep``: the arguments every benchmark script takes."""
    if what is not None:
        p.add_argument(
            f"--{what}",
            default=",".join(keys),
            help=f"comma-separated subset of {', '.join(keys)} (default: all)",
        )
    p.add_argument(
        "--out",
        type=Path,
        default=BENCHMARKS_MD,
        help="markdown file whose section is written (default: BENCHMARKS.md)",
    )
    p.add_argument("--keep", type=Path, help=keep_help)


def chosen(p: argparse.ArgumentParser, names: str, specs: Sequence, what: str) -> list:
    """The specs (objects with a ``key``) named in the comma-separated ``names``."""
    keys = [s.key for s in specs]
    picked = [k.strip() for k in names.split(",") if k.strip()]
    unknown = sorted(set(picked) - set(keys))
    if unknown:
        p.error(f"unknown {what} {', '.join(unknown)}; known: {', '.join(keys)}")
    return [s for s in specs if s.key in picked]


@contextlib.contextmanager
def work_folder(keep: Path | None, prefix: str) -> Iterator[Path]:
    """``keep`` (made when absent, left at the end), or a fresh temporary folder removed at
    the end."""
    work = keep or Path(tempfile.mkdtemp(prefix=prefix))
    work.mkdir(parents=True, exist_ok=True)
    try:
        yield work
    finally:
        if keep is None:
            shutil.rmtree(work, ignore_errors=True)


# ---- COLMAP ----------------------------------------------------------------------------------


@contextlib.contextmanager
def quiet_colmap(log_dir: Path) -> Iterator[None]:
    """Send COLMAP's glog messages to files in ``log_dir``; only errors reach stderr."""
    import pycolmap

    L = pycolmap.logging
    old = (L.logtostderr, L.alsologtostderr, L.stderrthreshold)
    log_dir.mkdir(parents=True, exist_ok=True)
    L.logtostderr = False
    L.alsologtostderr = False
    L.stderrthreshold = int(L.ERROR)
    L.set_log_destination(L.INFO, str(log_dir / "colmap.log."))
    try:
        yield
    finally:
        L.logtostderr, L.alsologtostderr, L.stderrthreshold = old
