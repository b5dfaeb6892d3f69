"""The pipeline table: every stage in order, and the one way to run them.

``mvs run``, the benchmarks, the Middlebury harness and the test fixtures all run stages through
:func:`run_pipeline`; each stage is skipped when its record says it is up to date
(:mod:`mvs_cli.pipeline.lifecycle`).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterable
from pathlib import Path

from mvs_cli.config import PipelineConfig
from mvs_cli.errors import DamagedFileError
from mvs_cli.pipeline.lifecycle import (
    RunInputs,
    Stage,
    StageResult,
    StageStatus,
    run_stage,
    stage_status,
)
from mvs_cli.stages import depth, features, fuse, match, mesh, sfm, texture, undistort
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)

STAGES: tuple[Stage, ...] = (
    features.STAGE,
    match.STAGE,
    sfm.STAGE,
    undistort.STAGE,
    depth.STAGE,
    fuse.STAGE,
    fuse.COLMAP_STAGE,
    mesh.STAGE,
    texture.STAGE,
)
"""The pipeline table: every stage, in the order `mvs run` runs them; each reads the files of
stages before it. Everything else about a stage is in its declaration (:class:`Stage`); every
other list of stages is derived from this one. A stage with ``part_of`` runs within that step
(``fuse-colmap`` within ``fuse``, when ``enabled``)."""

STAGE_NAMES: tuple[str, ...] = tuple(s.name for s in STAGES if s.part_of is None)
"""The steps of ``mvs run`` (``--until``, ``--start``), in order."""


def stage_named(name: str) -> Stage | None:
    """The declaration of the stage ``name`` (None: no such stage)."""
    return next((s for s in STAGES if s.name == name), None)


def downstream(stage: str, stages: Iterable[Stage] = STAGES) -> list[str]:
    """Every stage that reads ``stage``'s outputs, directly or not."""
    stages = list(stages)
    out: list[str] = []
    frontier = [stage]
    while frontier:
        current = frontier.pop()
        for s in stages:
            if current in s.after and s.name not in out:
                out.append(s.name)
                frontier.append(s.name)
    return out


def run_pipeline(
    ws: Workspace,
    cfg: PipelineConfig,
    image_dir: Path | None = None,
    *,
    until: str = STAGE_NAMES[-1],
    start: str = STAGE_NAMES[0],
    force: bool = False,
    inputs: RunInputs | None = None,
    on_result: Callable[[StageResult], None] | None = None,
) -> list[StageResult]:
    """Run the steps from ``start`` to ``until`` on ``ws``, each stage with its section of
    ``cfg`` and the ``inputs`` it takes (``image_dir``, when given, is the features stage's
    image folder). Stages not ``enabled`` by ``cfg`` are left out. ``on_result`` sees each
    stage's result as soon as it is done (for progress lines). A damaged manifest is set aside
    first: every stage then runs again (views whose depth maps are current are not
    recomputed)."""
    inputs = inputs or RunInputs()
    if image_dir is not None:
        inputs = dataclasses.replace(inputs, image_dir=Path(image_dir))
    ws.recover_manifest()
    i, j = STAGE_NAMES.index(start), STAGE_NAMES.index(until)
    todo = [s for s in STAGES if i <= STAGE_NAMES.index(s.step) <= j and s.enabled(cfg)]
    results = []
    remade: set[str] = set()
    k = 0
    while k < len(todo):
        s = todo[k]
        try:
            res = run_stage(s, ws, getattr(cfg, s.section), force, inputs)
        except DamagedFileError as e:
            owner = _owner(ws, e.path, todo[:k])
            if owner is None or owner in remade:
                raise
            # damaged in a way its size and time do not show: make it again, once
            log.warning("%s %s: running %s again", e.path, e.problem, owner)
            remade.add(owner)
            ws.invalidate(owner, *downstream(owner))
            k = [t.name for t in todo].index(owner)
            continue
        results.append(res)
        if on_result is not None:
            on_result(res)
        k += 1
    return results


def _owner(ws: Workspace, path: Path, stages: Iterable[Stage]) -> str | None:
    """The stage among ``stages`` whose recorded outputs hold ``path`` (a file or folder)."""
    path = Path(path).resolve()
    if path == ws.root.resolve():
        return None
    for s in stages:
        rec = ws.record(s.name)
        for out in rec.outputs if rec is not None else ():
            out_path = (ws.root / out).resolve()
            if path == out_path or out_path in path.parents or path in out_path.parents:
                return s.name
    return None


def pipeline_status(ws: Workspace, cfg: PipelineConfig) -> list[StageStatus]:
    """Where each stage ``cfg`` enables stands with the settings ``cfg`` (``mvs info``):
    done, stale (and why) or pending. A stage whose upstream is not done is stale too, since
    the next run makes it again. The run parameters are those recorded (the image folder, the
    known poses); depth maps of a subset of views (``names``) are not recorded, so a stage run
    with them shows as stale. Writes nothing."""
    out: list[StageStatus] = []
    sfm_details = ws.details("sfm")
    inputs = RunInputs()
    if sfm_details is not None and sfm_details.known_poses:
        inputs = RunInputs(known_poses=Path(sfm_details.known_poses))
    not_done: list[str] = []
    for s in STAGES:
        if not s.enabled(cfg):
            continue
        st = stage_status(s, ws, getattr(cfg, s.section), inputs)
        waiting = [u for u in not_done if u in upstream_of(s.name)]
        if st.state == "done" and waiting:
            reason = f"{waiting[0]}, before it, is not done: it runs again after {waiting[0]}"
            st = StageStatus(st.stage, "stale", (reason,), st.record)
        if st.state != "done":
            not_done.append(s.name)
        out.append(st)
    return out


def upstream_of(stage: str) -> list[str]:
    """The stages before ``stage`` whose outputs it reads, directly or not."""
    return [s.name for s in STAGES if stage in downstream(s.name)]
