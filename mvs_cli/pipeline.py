"""The pipeline table: every stage in order, with what it reads, and the one way to run them.

``mvs run``, the benchmarks, the Middlebury harness and the test fixtures all run stages through
:func:`run_pipeline`; each stage is skipped when its record says it is up to date
(:mod:`mvs_cli.stages.lifecycle`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mvs_cli.config import PipelineConfig
from mvs_cli.errors import DamagedFileError
from mvs_cli.stages import depth, features, fuse, match, mesh, sfm, undistort
from mvs_cli.stages.lifecycle import (
    Stage,
    StageResult,
    StageStatus,
    downstream,
    run_stage,
    stage_status,
)
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)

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
    stage's result as soon as it is done (for progress lines). A damaged manifest is set aside
    first: every stage then runs again (views whose depth maps are current are not recomputed).
    """
    params = {k: dict(v) for k, v in (params or {}).items()}
    ws.recover_manifest()
    if image_dir is not None:
        params.setdefault("features", {})["image_dir"] = image_dir
    i, j = STAGE_NAMES.index(start), STAGE_NAMES.index(until)
    results = []
    remade: set[str] = set()
    k = i
    while k <= j:
        s = PIPELINE[k]
        section = getattr(cfg, s.section)
        try:
            if s is fuse.STAGE:
                res = fuse.run(ws, section, force=force, **params.get(s.name, {}))
            else:
                res = run_stage(s, ws, section, force, **params.get(s.name, {}))
        except DamagedFileError as e:
            owner = _owner(ws, e.path, PIPELINE[i:k])
            if owner is None or owner in remade:
                raise
            # damaged in a way its size and time do not show: make it again, once
            log.warning("%s %s: running %s again", e.path, e.problem, owner)
            remade.add(owner)
            ws.invalidate(owner, *downstream(owner, ALL_STAGES))
            k = STAGE_NAMES.index(owner)
            continue
        results.append(res)
        if on_result is not None:
            on_result(res)
        k += 1
    return results


def _owner(ws: Workspace, path: Path, stages: tuple[Stage, ...]) -> str | None:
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
    """Where each stage of :data:`PIPELINE` stands with the settings ``cfg`` (``mvs info``):
    done, stale (and why) or pending. A stage whose upstream is not done is stale too, since
    the next run makes it again. The run parameters are those recorded (the image folder, the
    known poses); depth maps of a subset of views (``names``) are not recorded, so a stage run
    with them shows as stale. Writes nothing."""
    out: list[StageStatus] = []
    sfm_details = ws.details("sfm")
    params: dict[str, dict[str, Any]] = {}
    if sfm_details is not None and sfm_details.known_poses:
        params["sfm"] = {"known_poses": Path(sfm_details.known_poses)}
    not_done: list[str] = []
    for s in PIPELINE:
        st = stage_status(s, ws, getattr(cfg, s.section), **params.get(s.name, {}))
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
    return [s.name for s in PIPELINE if stage in downstream(s.name, PIPELINE)]
