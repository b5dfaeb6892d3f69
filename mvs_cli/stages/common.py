"""What several stages share: COLMAP's log redirection, progress bars, the original images."""

from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Iterator
from pathlib import Path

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


def progress_enabled() -> bool | None:
    """tqdm's ``disable`` argument: bars only on a terminal, and not with ``-q``."""
    if logging.getLogger("mvs_cli").getEffectiveLevel() > logging.INFO:
        return True
    return None if sys.stderr.isatty() else True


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


def threads(n: int | None) -> int:
    """pycolmap's thread count for a setting where None means all cores (pycolmap's -1)."""
    return -1 if n is None else n
