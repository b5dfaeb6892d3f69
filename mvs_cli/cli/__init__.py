"""The ``mvs`` command, by family: :mod:`~mvs_cli.cli.app` (the group, exit codes, logging),
:mod:`~mvs_cli.cli.common` (what the commands share), :mod:`~mvs_cli.cli.stages` (one command
per step of the pipeline table, made from its declaration), :mod:`~mvs_cli.cli.workspaces`
(run, batch, info, report, sample, export, config), :mod:`~mvs_cli.cli.evaluation` (the
scoring commands), :mod:`~mvs_cli.cli.rig` (calibration and two-view stereo).

The commands are thin: each calls a stage's ``run`` (or the pipeline runner) or a library
function; a user's mistake becomes a one-line message and exit status 2.
"""

from mvs_cli.cli import evaluation, rig, workspaces  # noqa: F401  (they add their commands)
from mvs_cli.cli.app import cli, main

__all__ = ["cli", "main"]
