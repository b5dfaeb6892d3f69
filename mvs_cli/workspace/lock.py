"""One writer at a time: the workspace's lock (``WS/.lock``), taken by every command that
writes, and the clean-up of writes a killed process left half done.

:class:`WorkspaceLock` is a part of :class:`mvs_cli.workspace.Workspace`; it uses the
workspace's ``root``, ``logs_dir`` and ``relative``.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from mvs_cli.atomic import storage_error
from mvs_cli.errors import WorkspaceBusyError, WorkspaceError

log = logging.getLogger(__name__)


class WorkspaceLock:
    """The lock of a workspace folder, and the check that it can be written."""

    root: Path
    logs_dir: Path

    def ensure_writable(self) -> None:
        """Create the folder if needed and prove that files can be written there.

        Raises WorkspaceError naming the folder otherwise.
        """
        if self.root.exists() and not self.root.is_dir():
            raise WorkspaceError(f"workspace {self.root} exists and is not a folder")
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            self.logs_dir.mkdir(exist_ok=True)
            fd, probe = tempfile.mkstemp(prefix=".write-test.", dir=self.root)
            os.close(fd)
            os.unlink(probe)
        except OSError as e:
            reason = e.strerror or str(e)
            if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
                reason = "permission denied" if e.errno != errno.EROFS else "read-only file system"
            raise WorkspaceError(f"workspace {self.root} is not writable: {reason}") from None

    @property
    def lock_path(self) -> Path:
        return self.root / ".lock"

    @contextlib.contextmanager
    def locked(self, command: str, create: bool = False) -> Iterator[None]:
        """Hold the workspace's lock while ``command`` runs: an exclusive ``flock`` of
        ``WS/.lock``, which names the holder (process id, host, command). The system releases
        it when the holder dies; a name left in the file by a dead holder is taken over with a
        warning. A second process gets a WorkspaceBusyError naming the holder. ``create``:
        make the folder first (commands that start a workspace); otherwise a folder that does
        not exist is not locked (the command fails on its missing inputs)."""
        import fcntl
        import logging
        import socket

        if create:
            self.ensure_writable()
        elif not self.root.is_dir():
            yield
            return
        try:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as e:
            raise WorkspaceError(f"cannot lock {self.root}: {e.strerror or e}") from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"
                raise WorkspaceBusyError(
                    f"workspace {self.root} is in use by {holder}; wait for it to finish "
                    "(or use another workspace)"
                ) from None
            previous = os.pread(fd, 4096, 0).decode(errors="replace").strip()
            if previous:
                logging.getLogger(__name__).warning(
                    "taking over the lock of %s in %s: that process is no longer running",
                    previous,
                    self.root,
                )
            me = f"process {os.getpid()} on {socket.gethostname()} (mvs {command})"
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, me.encode(), 0)
            except OSError as e:  # a full disk: nothing else could be written either
                raise (storage_error(e, self.lock_path) or e) from None
            self._remove_stale_temporaries()
            try:
                yield
            finally:
                os.ftruncate(fd, 0)
        finally:
            os.close(fd)  # releases the flock

    def _remove_stale_temporaries(self) -> None:
        """Temporary files and folders of writes that never finished (a process killed with
        -9, a power cut): with the lock held nobody else is writing them."""
        import re
        import shutil

        pattern = re.compile(r"^\..+\.([a-z0-9_]{8}(\.[A-Za-z0-9]+)?(-wal|-shm|-journal)?|old)$")
        for path in sorted(self.root.rglob(".*"), reverse=True):
            if path == self.lock_path or not pattern.match(path.name):
                continue
            log.warning("removing %s, left by an interrupted write", self.relative(path))
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
