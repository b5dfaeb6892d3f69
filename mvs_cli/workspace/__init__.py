"""The workspace: one folder per reconstruction, and the one class that knows its layout.

:mod:`~mvs_cli.workspace.artifacts` holds :class:`Workspace` (every artifact's path, loader and
saver), :mod:`~mvs_cli.workspace.manifest` the stage records and the resolved configuration it
keeps, :mod:`~mvs_cli.workspace.lock` its lock (one writer at a time).
"""

from mvs_cli.workspace.artifacts import DenseFolder, SparseFolder, Workspace, depth_map_files

__all__ = ["DenseFolder", "SparseFolder", "Workspace", "depth_map_files"]
