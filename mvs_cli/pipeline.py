"""The pipeline table: every stage in order, with what it reads, and the one way to run them.

``mvs run``, the benchmarks, the Middlebury harness and the test fixtures all run stages through
:func:`run_pipeline`; each stage is skipped when its record says it is up to date
(:mod:`mvs_cli.stages.lifecycle`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from mvs_cli.config import PipelineConfig
from mvs_cli.stages import depth, features, fuse, match, mesh, sfm, undistort
from mvs_cli.stages.lifecycle import Stage, StageResult, run_stage
from mvs_cli.workspace import Workspace

PIPELINE: tuple[Stage, ...] = (
    features.STAGE,
    match.STAGE,
    sfm.STAGE,
    undistort.STAGE,
    depth.STAGE,
    fuse.STAGE,
    mesh.STAGE,
)
"""The stages of ``mvs run``, in order; each reads the files of those before it."""

ALL_STAGES: tuple[Stage, ...] = PIPELINE + (fuse.COLMAP_STAGE,)
"""Every stage that records to the manifest (``fuse-colmap`` runs on request only)."""

STAGE_NAMES: tuple[str, ...] = tuple(s.name for s in PIPELINE)


def run_pipeline(
    ws: Workspace,
    cfg: PipelineConfig,
    image_dir: Path | None = None,
    *,
    until: str = STAGE_NAMES[-1],
    start: str = STAGE_NAMES[0],
    force: bool = False,
    params: dict[str, dict[str, Any]] | None = None,
    on_result: Callable[[StageResult], None] | None = None,
) -> list[StageResult]:
    """Run the stages from ``start`` to ``until`` on ``ws`` with their sections of ``cfg``.

    ``image_dir`` is the features stage's input; ``params`` gives other stages theirs by name
    (``{"sfm": {"known_poses": MODEL}, "depth": {"names": [...]}}``). ``on_result`` sees each
    stage's result as soon as it is done (for progress lines).
    """
    params = {k: dict(v) for k, v in (params or {}).items()}
    if image_dir is not None:
        params.setdefault("features", {})["image_dir"] = image_dir
    i, j = STAGE_NAMES.index(start), STAGE_NAMES.index(until)
    results = []
    for s in PIPELINE[i : j + 1]:
        section = getattr(cfg, s.section)
        if s is fuse.STAGE:
            res = fuse.run(ws, section, force=force, **params.get(s.name, {}))
        else:
            res = run_stage(s, ws, section, force, **params.get(s.name, {}))
        results.append(res)
        if on_result is not None:
            on_result(res)
    return results
