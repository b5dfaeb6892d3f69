"""``mvs sfm --check``: every engine on one workspace, the configured engine's largest model
compared with each other engine's (the native engine's with both references: COLMAP's
incremental and global mappers)."""

from __future__ import annotations

import dataclasses
import logging

from mvs_cli.config import SfmConfig, SfmEngine
from mvs_cli.errors import ModelMismatchError, UserInputError
from mvs_cli.eval.sfm.metrics import ModelComparison, compare_models
from mvs_cli.pipeline.lifecycle import StageResult
from mvs_cli.stages import sfm
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class CheckedEngine:
    """Another engine's run, and its largest model compared with the configured engine's
    (None when the two have fewer than 2 registered images in common: ``error`` says so)."""

    engine: str
    result: StageResult | None  # None: the engine found no model (``error`` says why)
    comparison: ModelComparison | None
    error: str | None = None


def run_check(
    ws: Workspace, cfg: SfmConfig, force: bool = False
) -> tuple[StageResult, list[CheckedEngine]]:
    """Run every engine and compare their largest models with the configured engine's (the
    others first, so that the workspace's ``sfm`` record is the configured engine's). The
    comparisons are kept in the sfm record's details (``check``)."""
    checked: list[CheckedEngine] = []
    runs = []
    for engine in (e for e in SfmEngine if e is not cfg.engine):
        try:
            runs.append((engine, sfm.run(ws, dataclasses.replace(cfg, engine=engine), force=force)))
        except UserInputError as e:  # a reference that finds no model is reported, not fatal
            log.warning("sfm --check: %s: %s", engine.value, e)
            checked.append(CheckedEngine(engine.value, None, None, str(e)))
    res_main = sfm.run(ws, cfg, force=force)
    main_model = ws.load_sparse_model(cfg.engine.value)
    for engine, res in runs:
        try:
            comparison = compare_models(main_model, ws.load_sparse_model(engine.value))
            checked.append(CheckedEngine(engine.value, res, comparison))
        except ModelMismatchError as e:
            log.warning("sfm --check: %s cannot be compared: %s", engine.value, e)
            checked.append(CheckedEngine(engine.value, res, None, str(e)))
    ws.update_details(
        "sfm",
        check={
            "reference": cfg.engine.value,
            "compared": [c.engine for c in checked],
            "counts": {cfg.engine.value: res_main.counts}
            | {c.engine: c.result.counts for c in checked if c.result is not None},
            "comparisons": {
                c.engine: (c.comparison.to_dict() if c.comparison else {"error": c.error})
                for c in checked
            },
        },
    )
    return res_main, checked
