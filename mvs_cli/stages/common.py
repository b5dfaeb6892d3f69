"""What every stage shares: its result, input hashing, COLMAP's log redirection."""

from __future__ import annotations

import contextlib
import hashlib
import logging
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mvs_cli.images import ExifCamera, ImageInfo
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StageResult:
    """What ``run()`` returns: the stage, whether it was skipped as up to date, its counts."""

    stage: str
    skipped: bool
    wall_time_s: float
    counts: dict[str, Any] = field(default_factory=dict)
    outputs: tuple[Path, ...] = ()
    warnings: tuple[str, ...] = ()


def hash_items(items: Iterable[Any]) -> str:
    h = hashlib.sha256()
    for item in items:
        h.update(repr(item).encode())
        h.update(b"\0")
    return h.hexdigest()[:16]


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
    rec = ws.stage_record("features") or {}
    folder = Path(rec.get("image_dir", ""))
    geometry = rec.get("image_geometry", {})
    if not folder.is_dir():
        return {}
    return {
        name: ImageInfo(name, folder / name, w, h, orientation, ExifCamera(), 0, 0)
        for name, (w, h, orientation) in geometry.items()
        if (folder / name).is_file()
    }
