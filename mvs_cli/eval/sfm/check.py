"""``mvs sfm --check``: both engines on one workspace, their largest models compared."""

from __future__ import annotations

import dataclasses

from mvs_cli.config import SfmConfig, SfmEngine
from mvs_cli.eval.sfm.metrics import ModelComparison, compare_models
from mvs_cli.stages import sfm
from mvs_cli.stages.lifecycle import StageResult
from mvs_cli.workspace import Workspace


def run_check(
    ws: Workspace, cfg: SfmConfig, force: bool = False
) -> tuple[StageResult, StageResult, ModelComparison]:
    """Run both engines and compare their largest models (the other engine first, so that
    the workspace's ``sfm`` record is the configured engine's). Returns (configured engine's
    result, other engine's result, comparison of the other's model against the configured);
    the comparison is kept in the sfm record's details (``check``)."""
    other = SfmEngine.PYCOLMAP if cfg.engine is SfmEngine.NATIVE else SfmEngine.NATIVE
    res_other = sfm.run(ws, dataclasses.replace(cfg, engine=other), force=force)
    res_main = sfm.run(ws, cfg, force=force)
    comparison = compare_models(
        ws.load_sparse_model(cfg.engine.value), ws.load_sparse_model(other.value)
    )
    ws.update_details(
        "sfm",
        check={
            "reference": cfg.engine.value,
            "compared": other.value,
            "counts": {cfg.engine.value: res_main.counts, other.value: res_other.counts},
            "comparison": comparison.to_dict(),
        },
    )
    return res_main, res_other, comparison
