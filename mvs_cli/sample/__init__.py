"""Deterministic synthetic sample scenes with ground truth (images, cameras, depth, mesh).

Usage::

    from mvs_cli.sample import DEFAULT_SCENE, list_scenes, write_scene

    summary = write_scene(DEFAULT_SCENE, Path("sample_data/still_life"))

See :mod:`mvs_cli.sample.writer` for the output layout and :mod:`mvs_cli.sample.scenes` for
the frames and units. Nothing heavy is imported here (open3d is loaded only when rendering).
"""

from __future__ import annotations

from mvs_cli.sample.scenes import DEFAULT_SCENE, get_scene, scene_names
from mvs_cli.sample.writer import SceneSummary, write_scene

__all__ = ["DEFAULT_SCENE", "SceneSummary", "list_scenes", "write_scene"]


def list_scenes() -> list[tuple[str, str]]:
    """``(name, one-line description)`` of every sample scene, the default first."""
    return [(name, get_scene(name).description) for name in scene_names()]
