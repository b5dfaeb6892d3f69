"""Atomic file and folder writes: a temporary sibling, renamed into place only on success, so an
interrupted write leaves the previous artifact (or none), never a half-written one."""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

from mvs_cli.errors import StorageError

_umask_lock = threading.Lock()

_SQLITE_SIDE_FILES = ("-wal", "-shm", "-journal")  # of a database being built
_FULL = {errno.ENOSPC: "no space left on the device", errno.EDQUOT: "disk quota exceeded"}
_DENIED = {
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EROFS: "read-only file system",
}


def free_bytes(path: Path) -> int | None:
    """Free bytes on the file system of ``path`` (its nearest existing folder)."""
    path = Path(path).absolute()
    for folder in (path, *path.parents):
        if folder.exists():
            try:
                return shutil.disk_usage(folder).free
            except OSError:
                return None
    return None


def storage_error(
    e: OSError, path: Path, needed_bytes: int | None = None, writing: bool = True
) -> StorageError | None:
    """The StorageError for an OSError met writing ``path`` (full disk, quota, read-only or
    forbidden folder; ``writing=False``: met reading or writing, e.g. in a stage's work);
    None for other errors. A temporary sibling of ``path`` is named as ``path`` itself."""
    path = Path(path)
    named = Path(e.filename) if isinstance(e.filename, str) else path
    same_folder = os.path.abspath(named.parent) == os.path.abspath(path.parent)
    if same_folder and named.name.startswith(f".{path.name}."):
        named = path
    if e.errno in _FULL:
        return StorageError(named, _FULL[e.errno], free_bytes(named), needed_bytes)
    if e.errno in _DENIED:
        return StorageError(named, _DENIED[e.errno], verb="write" if writing else "access")
    return None


def check_free_space(path: Path, needed_bytes: int) -> None:
    """StorageError before writing ``needed_bytes`` to ``path`` when they do not fit (for
    writers that abort the process on a full disk, such as open3d's)."""
    free = free_bytes(path)
    if free is not None and free < needed_bytes:
        raise StorageError(path, "not enough space on the device", free, needed_bytes)


def _umask() -> int:
    with _umask_lock:  # reading the umask means setting it
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def _publish_mode(path: Path, directory: bool = False) -> None:
    """The mode a plain ``open``/``mkdir`` would give under the umask (temporary files and
    folders are created private: 0600 / 0700)."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())


@contextlib.contextmanager
def atomic_path(path: Path, keep_suffix: bool = False) -> Iterator[Path]:
    """Yield a temporary sibling of ``path``; rename it onto ``path`` only on success.

    The temporary file is removed when the block raises, so an interrupted write leaves no
    half-written artifact and the previous ``path`` (if any) untouched. ``keep_suffix``: the
    temporary name ends as ``path`` does (for writers that choose the format by suffix).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        suffix = path.suffix if keep_suffix else ".tmp"
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
        os.close(fd)
    except OSError as e:
        raise (storage_error(e, path) or e) from None
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        _publish_mode(tmp_path)
        os.replace(tmp_path, path)
    except BaseException as e:
        for leftover in (tmp_path, *(Path(f"{tmp_path}{x}") for x in _SQLITE_SIDE_FILES)):
            with contextlib.suppress(FileNotFoundError):
                leftover.unlink()
        mapped = storage_error(e, path) if isinstance(e, OSError) else None
        if mapped is not None:
            raise mapped from None
        raise


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield a temporary sibling folder of ``path``; it replaces ``path`` (and all it held)
    only on success, so a failed rebuild leaves the previous folder as it was."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    except OSError as e:
        raise (storage_error(e, path) or e) from None
    try:
        yield tmp
        _publish_mode(tmp, directory=True)
        old = path.parent / f".{path.name}.old"
        if old.exists():
            shutil.rmtree(old)
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    except OSError as e:
        raise (storage_error(e, path) or e) from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def atomic_write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
