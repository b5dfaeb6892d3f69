"""Exceptions raised by library code. Only ``cli.py`` turns them into messages and exit codes.

Every subclass of :class:`UserInputError` is a user's mistake (bad path, bad option, bad image
folder): the CLI prints its one-line message and exits with status 2, with no traceback unless
``-v`` is given.
"""

from __future__ import annotations


class MvsError(Exception):
    """Base class of every error raised on purpose by mvs."""


class UserInputError(MvsError):
    """Bad input from the user: the CLI reports it in one line and exits with status 2."""


class ImageFolderError(UserInputError):
    """The image folder is missing, empty, or holds fewer than two readable images."""


class ConfigError(UserInputError):
    """A configuration file or option is invalid (unknown key, wrong type, bad value)."""


class WorkspaceError(UserInputError):
    """The workspace folder cannot be created or written."""


class MissingInputError(UserInputError):
    """A stage's input artifact does not exist yet; the message names the command that makes it."""


class SampleSceneError(UserInputError):
    """Unknown sample scene name or unusable output folder."""
