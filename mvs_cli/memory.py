"""Peak resident memory of a block of work: this process and the worker processes it waited on.

On Linux the kernel's high-water mark of this process (``VmHWM``) can be reset by writing ``5``
to ``/proc/self/clear_refs``, so each stage gets its own peak; where that is not allowed the
peak is the process's peak so far (an upper bound). Worker processes (the depth stage's pool)
count through ``RUSAGE_CHILDREN``, the largest child that has ended: when it grew during the
block, the block's peak is the larger of the two.
"""

from __future__ import annotations

import contextlib
import resource
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def _maxrss_mb(who: int) -> float:
    rss = resource.getrusage(who).ru_maxrss  # KiB on Linux, bytes on macOS
    return rss / (1 << 20) if sys.platform == "darwin" else rss / 1024.0


def high_water_mb(pid: int | None = None) -> float | None:
    """The kernel's high-water mark of resident memory (``VmHWM``, MiB) of this process, or of
    the process ``pid``; None where ``/proc`` does not say (not Linux, the process gone)."""
    status = _STATUS if pid is None else Path(f"/proc/{pid}/status")
    try:
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError, IndexError):
        return None
    return None


def _reset_high_water() -> bool:
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return True


@dataclass
class PeakMemory:
    """Filled in when the block ends: ``peak_mb`` (MiB), and whether it is the block's own
    (``exact``) or the process's peak so far."""

    peak_mb: float = 0.0
    exact: bool = False


@contextlib.contextmanager
def peak_memory() -> Iterator[PeakMemory]:
    """Measure the peak resident memory of the block (see the module docstring)."""
    meter = PeakMemory()
    exact = _reset_high_water()
    children_before = _maxrss_mb(resource.RUSAGE_CHILDREN)
    try:
        yield meter
    finally:
        own = high_water_mb()
        if own is None:
            own, exact = _maxrss_mb(resource.RUSAGE_SELF), False
        children = _maxrss_mb(resource.RUSAGE_CHILDREN)
        peak = max(own, children) if children > children_before else own
        meter.peak_mb, meter.exact = round(peak, 1), exact
