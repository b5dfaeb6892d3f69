"""What several stages share: COLMAP's log redirection, progress bars, the original images."""

from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mvs_cli.images import ExifCamera, ImageInfo
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)


@contextlib.contextmanager
def colmap_log(ws: Workspace, stage: str) -> Iterator[None]:
    """Send COLMAP's (glog) messages to ``WS/logs/<stage>.log.*``; only errors reach stderr."""
    import pycolmap

    L = pycolmap.logging
    old = (L.logtostderr, L.alsologtostderr, L.stderrthreshold)
    ws.logs_dir.mkdir(parents=True, exist_ok=True)
    L.logtostderr = False
    L.alsologtostderr = False
    L.stderrthreshold = int(L.ERROR)
    L.set_log_destination(L.INFO, str(ws.log_path(stage)) + ".")
    try:
        yield
    finally:
        L.logtostderr, L.alsologtostderr, L.stderrthreshold = old


PROGRESS_INTERVAL_S = 10.0
"""Off a terminal (CI logs), a progress line per stage at most this often, and one at its end."""


class _ProgressLines:
    """A file for tqdm that turns its bar into log lines: off a terminal a bar would be one
    endless line of carriage returns, or nothing at all."""

    def __init__(self) -> None:
        self._last = ""

    def write(self, text: str) -> None:
        line = text.strip("\r\n ")
        if line and line != self._last:  # tqdm repeats its last state when it closes
            log.info("%s", line)
            self._last = line

    def flush(self) -> None:
        pass


def progress_enabled() -> bool | None:
    """tqdm's ``disable`` argument: shown unless ``-q`` (None: tqdm's own choice)."""
    if logging.getLogger("mvs_cli").getEffectiveLevel() > logging.INFO:
        return True
    return None if sys.stderr.isatty() else False


def progress_options() -> dict[str, Any]:
    """tqdm's arguments for a stage's progress: a bar on a terminal; off one, a log line at
    most every :data:`PROGRESS_INTERVAL_S` seconds and at the end; nothing with ``-q``."""
    disable = progress_enabled()
    if disable or sys.stderr.isatty():
        return {"disable": disable}
    return {
        "file": _ProgressLines(),
        "mininterval": PROGRESS_INTERVAL_S,
        "maxinterval": PROGRESS_INTERVAL_S * 3,
        "bar_format": "{desc}: {n_fmt}/{total_fmt} {unit} ({percentage:.0f} %), "
        "{elapsed} elapsed, {remaining} to go",
    }


def image_infos(ws: Workspace) -> dict[str, ImageInfo]:
    """The images as `mvs features` read them (size and EXIF orientation), for point colours;
    empty when the image folder has gone."""
    rec = ws.details("features")
    if rec is None or not Path(rec.image_dir).is_dir():
        return {}
    folder, geometry = Path(rec.image_dir), rec.image_geometry
    return {
        name: ImageInfo(name, folder / name, w, h, orientation, ExifCamera(), 0, 0)
        for name, (w, h, orientation) in geometry.items()
        if (folder / name).is_file()
    }
