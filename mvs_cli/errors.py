"""Every exception mvs raises on purpose. Only the CLI (:mod:`mvs_cli.cli.app`) turns them
into messages and exit codes.

Every subclass of :class:`UserInputError` is a user's mistake or a bad input file (bad path,
bad option, bad image folder, damaged artifact): the CLI prints its one-line message and exits
with status 2, with no traceback unless ``-v`` is given. The other subclasses of
:class:`MvsError` are handled where they are raised (an unreadable image is skipped with a
warning) or name a fault of the program.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


class MvsError(Exception):
    """Base class of every error raised on purpose by mvs."""


class UserInputError(MvsError):
    """Bad input from the user: the CLI reports it in one line and exits with status 2."""


# ---- configuration and the workspace ---------------------------------------------------------
class ConfigError(UserInputError):
    """A configuration file or option is invalid (unknown key, wrong type, bad value)."""


class FieldError(ConfigError):
    """A setting's value is out of its bounds or set of values."""

    def __init__(self, section: str, key: str, value: Any, rule: str):
        self.section, self.key, self.value, self.rule = section, key, value, rule
        super().__init__(f"{section}.{key} = {value!r} must be {rule}")

    def labelled(self, label: str) -> str:
        return f"{label} = {self.value!r} must be {self.rule}"


class WorkspaceError(UserInputError):
    """The workspace folder cannot be created or written."""


class StorageError(WorkspaceError):
    """A file cannot be written: the disk is full, or the folder is read-only or not ours. The
    message names the file and, for a full disk, the free space; what was computed before is
    kept (every write is atomic)."""

    def __init__(
        self,
        path: Path | str,
        reason: str,
        free_bytes: int | None = None,
        needed_bytes: int | None = None,
        verb: str = "write",
    ):
        self.path, self.reason, self.verb = Path(path), reason, verb
        self.free_bytes, self.needed_bytes = free_bytes, needed_bytes
        space = ""
        if free_bytes is not None:
            space = f" ({free_bytes / 1e6:.1f} MB free on its disk"
            space += f", about {needed_bytes / 1e6:.1f} MB needed)" if needed_bytes else ")"
        super().__init__(
            f"cannot {verb} {path}: {reason}{space}; earlier results are kept, rerun when fixed"
        )

    def __reduce__(self):  # picklable across process pools
        args = (self.path, self.reason, self.free_bytes, self.needed_bytes, self.verb)
        return (type(self), args)


class WorkspaceBusyError(WorkspaceError):
    """Another mvs process holds the workspace's lock."""


class MissingInputError(UserInputError):
    """A stage's input artifact does not exist yet; the message names the command that makes it."""


class DamagedFileError(UserInputError):
    """An artifact exists but cannot be read or fails its checks; the message names the file
    and the command that writes it again."""

    def __init__(self, path: Path | str, problem: str, remade_by: str):
        self.path, self.problem, self.remade_by = Path(path), problem, remade_by
        super().__init__(f"{path} {problem}: rerun `{remade_by}`")

    def __reduce__(self):  # picklable across process pools
        return (type(self), (self.path, self.problem, self.remade_by))


# ---- inputs ------------------------------------------------------------------------------------
class ImageFolderError(UserInputError):
    """The image folder is missing, empty, or holds fewer than two readable images."""


class PngFormatError(MvsError):
    """A PNG's structure or data are damaged (the band reader of large PNGs); the image is
    then skipped as unreadable."""


class UnreadableImageError(MvsError):
    """One image cannot be decoded; the caller skips it with a warning."""

    def __init__(self, name: str, reason: str):
        super().__init__(f"{name}: {reason}")
        self.name = name
        self.reason = reason

    def __reduce__(self):  # picklable across the extraction process pool
        return (type(self), (self.name, self.reason))


class SampleSceneError(UserInputError):
    """Unknown sample scene name or unusable output folder."""


class KnownPosesError(UserInputError):
    """The --known-poses model cannot be used with this workspace."""


class ModelFileError(UserInputError):
    """A COLMAP model folder or file cannot be read."""


# ---- stages ------------------------------------------------------------------------------------
class NoInitialPairError(UserInputError):
    """No image pair is good enough to start a model."""


class UndistortError(MissingInputError):
    """An image of the model cannot be read for undistortion."""


class NoDepthViewsError(UserInputError):
    """No view of the model can get a depth map."""


class RegionError(UserInputError):
    """The fusion region (``--bbox`` or the automatic one) is empty or invalid."""


class VolumeTooLargeError(UserInputError):
    """The volume would need more memory than allowed; the message gives a voxel size that fits."""


class VolumeFileError(MvsError):
    """A saved volume cannot be read (the stage turns it into a DamagedFileError)."""


class AtlasError(MvsError):
    """xatlas failed (its process ended badly) or returned an atlas that does not fit the mesh."""


class ColmapArrayError(MvsError, ValueError):
    """A file is not a COLMAP dense array."""


class MeshReadError(UserInputError):
    """A mesh file cannot be read or holds no triangles."""


# ---- evaluation --------------------------------------------------------------------------------
class GroundTruthError(UserInputError):
    """Ground truth missing or unreadable."""


class ModelMismatchError(UserInputError):
    """The two models cannot be compared (fewer than two common registered images, or
    degenerate camera positions)."""


class ToleranceError(UserInputError):
    """A --tau value is neither a positive number nor a positive percentage."""


# ---- calibration (mvs calibrate, mvs calibrate-stereo) ---------------------------------------
class CalibrationError(UserInputError):
    """A calibration cannot be made: a bad --board or --square, no images, or the pattern found
    in too few of them (the message says how many and where it was not found)."""


class CameraFileError(UserInputError):
    """A camera or rig file (``mvs calibrate --output``) is unreadable, of another format, or
    does not fit the images it is used for; the message names the file."""


# ---- exports (mvs export) ----------------------------------------------------------------------
class ExportFormatError(UserInputError):
    """An export format mvs does not write; the message lists those it does."""


class ExportTargetError(UserInputError):
    """The export's folder cannot be used: not empty (without ``--force``), not a folder, or
    overlapping the workspace."""


class ThresholdError(UserInputError):
    """`mvs batch --min/--max`: not KEY=VALUE with a known key and a number."""


class DaskMissingError(UserInputError):
    """``--scheduler`` / ``--dask-workers`` without dask.distributed installed."""


class WorkerCannotSeeWorkspaceError(UserInputError):
    """A Dask worker cannot read the workspace (it is not on storage the workers share)."""


class TaskFailedError(MvsError):
    """A per-view task that failed on every try; names the task (the view) and the error."""


# ---- resection (mvs_cli.rig.resection) ---------------------------------------------------------
class ResectionError(UserInputError):
    """A camera cannot be resected from the 3D-2D correspondences: fewer than 6, badly shaped
    or not finite, a degenerate configuration (coplanar 3D points: use ``mvs calibrate``), or
    points behind the solved camera. The message gives the offending value."""


class CorrespondenceFileError(ResectionError):
    """A correspondence file (lines ``X Y Z u v``) cannot be read; the message names the file
    and, for a bad line, its number."""

    def __init__(self, path: Path | str, line: int | None, problem: str):
        self.path, self.line, self.problem = Path(path), line, problem
        where = f"{path}, line {line}" if line is not None else f"{path}"
        super().__init__(f"{where}: {problem}")

    def __reduce__(self):  # picklable across process pools
        return (type(self), (self.path, self.line, self.problem))


# ---- two-view stereo (mvs_cli.rig.block) ---------------------------------------------------------
class StereoInputError(UserInputError):
    """Two-view stereo cannot run on these inputs: images of different sizes or not grey or
    colour, a bad disparity range, window or cost name, or a bad depth conversion; the message
    names the bad value."""
