"""Multi-view depth settings chosen without peeking: 2-fold cross-validation over two rendered
scenes with ground-truth depth.

The folds are the sample scenes ``yard`` (made for this: other objects, places, textures,
heights and lighting, 16 views) and ``still_life`` (the sample scene of the README and of the
depth targets, 20 views), both oriented on their true cameras. Every candidate of a small grid
over the source views (how many PatchMatch uses, how many of them make the cost, how many
views the filter checks against) and the filling from other views computes the depth maps of
both scenes. A candidate's score on a scene is the fraction of the ground-truth pixels whose
depth is within 1 % (a missing depth counts as a miss), among candidates whose estimates are
at least 99 % within 1 % (the accuracy the targets ask for; when none is, the most accurate).
For each scene the candidate chosen on the *other* scene gives its held-out figures; the
in-fold figures (chosen on the scored scene) stand beside them. ``plane_box``, seen by
neither fold, is scored with the shipped settings.

The shipped defaults (``DepthConfig``) are the candidate chosen on ``yard``
(:data:`TUNED_ON`): ``bench-depth``'s figures on ``still_life`` are held-out evidence for them.

Writes the section ``## Multi-view settings, cross-validated`` of ``BENCHMARKS.md``.

Usage: python benchmarks/cv_multi.py [--out BENCHMARKS.md] [--keep DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

import numpy as np

from mvs_cli.config import load_config
from mvs_cli.eval.depth import evaluate_workspace, summarise
from mvs_cli.sample import write_scene
from mvs_cli.stages import depth

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_depth as bd  # noqa: E402  (workspaces on true cameras)
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)

log = logging.getLogger("cv_multi")
SECTION_TITLE = "## Multi-view settings, cross-validated"
FOLDS = ("yard", "still_life")
TUNED_ON = "yard"  # the shipped defaults were chosen on this scene
EXTRA = "plane_box"  # in neither fold
MIN_ACCURACY = 0.99

# (num_sources, top_k, num_check_views, fill_from_views); the first is the old default
GRID = (
    (5, 3, 5, False),
    (5, 3, 10, True),
    (7, 2, 10, True),
    (8, 2, 12, True),
    (8, 2, 16, True),
)
KEYS = ("num_sources", "top_k", "num_check_views", "fill_from_views")


def candidates() -> list[dict]:
    return [dict(zip(KEYS, c, strict=True)) for c in GRID]


def label(c: dict) -> str:
    fill = ", filled from views" if c["fill_from_views"] else ""
    return (
        f"{c['num_sources']} sources, cost of the best {c['top_k']}, "
        f"{c['num_check_views']} checked{fill}"
    )


def choose(within: np.ndarray, accuracy: np.ndarray) -> int:
    """The candidate of the most pixels within 1 % among those at least MIN_ACCURACY accurate
    (the most accurate when none is)."""
    ok = accuracy >= MIN_ACCURACY
    if not ok.any():
        return int(np.argmax(accuracy))
    return int(np.argmax(np.where(ok, within, -1.0)))


def score(ws, cfg, overrides: dict, gt_depth: Path) -> tuple[float, float, float, float]:
    """(within 1 %, accuracy at 1 %, completeness, seconds) of the depth stage with
    ``overrides``."""
    seconds = bh.timed(
        lambda: depth.run(ws, dataclasses.replace(cfg.depth, **overrides), force=True)
    ).median
    m = summarise(evaluate_workspace(ws, gt_depth))
    return m["within"]["1%"], m["accuracy"]["1%"], m["completeness"], seconds


def shipped() -> dict:
    d = load_config().depth
    return {k: getattr(d, k) for k in KEYS}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bh.add_common_arguments(p, keep_help="keep the scenes and workspaces in this folder")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger("mvs_cli").setLevel(logging.WARNING)
    cands = candidates()
    ship = shipped()
    if ship not in cands:
        log.error("the shipped defaults %s are not a candidate of the grid", ship)
        return 2
    scored = (*FOLDS, EXTRA)
    res = np.full((len(cands), len(scored), 4), np.nan)
    with bh.work_folder(args.keep, "cv_multi.") as work, bh.quiet_colmap(work / "logs"):
        for j, name in enumerate(scored):
            scene = write_scene(name, work / f"{name}_scene")
            out = scene.out_dir
            ws, cfg = bd._oriented(out / "images", out / "gt" / "sparse", work / f"{name}_ws")
            for i, c in enumerate(cands):
                if name == EXTRA and c != ship:
                    continue
                res[i, j] = score(ws, cfg, c, out / "gt" / "depth")
                log.info("%s, %s: within 1 %% %.4f, accuracy %.4f", name, label(c),
                         res[i, j, 0], res[i, j, 1])  # fmt: skip
    other = {FOLDS[0]: 1, FOLDS[1]: 0}
    chosen = {f: choose(res[:, other[f], 0], res[:, other[f], 1]) for f in FOLDS}
    in_fold = {f: choose(res[:, j, 0], res[:, j, 1]) for j, f in enumerate(FOLDS)}
    i_ship = cands.index(ship)
    if chosen[FOLDS[1]] != i_ship:
        log.warning("the shipped defaults are not the candidate chosen on %s", TUNED_ON)

    def cells(i: int, j: int) -> list[str]:
        w, a, c, s = res[i, j]
        return [f"{w:.3f}", f"{a:.3f}", f"{c:.3f}", f"{s:.0f}"]

    fig_header = ["scene", "settings", "within 1 %", "accuracy 1 %", "completeness", "depth s"]
    figures = []
    for j, f in enumerate(FOLDS):
        figures.append([f, "held-out: " + label(cands[chosen[f]]), *cells(chosen[f], j)])
        figures.append([f, "in-fold: " + label(cands[in_fold[f]]), *cells(in_fold[f], j)])
        figures.append([f, "old default: " + label(cands[0]), *cells(0, j)])
    figures.append([EXTRA, "shipped (in neither fold)", *cells(i_ship, len(FOLDS))])
    grid_header = ["candidate", *(f"{f} within 1 % / accuracy" for f in FOLDS)]
    grid = [
        [label(c) + (" (shipped)" if i == i_ship else "")]
        + [f"{res[i, j, 0]:.3f} / {res[i, j, 1]:.3f}" for j in range(len(FOLDS))]
        for i, c in enumerate(cands)
    ]
    print(bh.text_table(fig_header, figures))
    print(bh.text_table(grid_header, grid))
    section = "\n".join(
        [
            SECTION_TITLE,
            "",
            "`python benchmarks/cv_multi.py` — 2-fold cross-validation of the multi-view depth "
            f"settings over the rendered scenes {FOLDS[0]} and {FOLDS[1]} on their true "
            "cameras; see the script for the protocol. Within 1 %: of the pixels with a "
            "ground-truth depth (a missing estimate is a miss); accuracy: of those with an "
            f"estimate; a candidate must be {MIN_ACCURACY:.0%} accurate to be chosen.",
            "",
            f"Machine: {bh.machine_info()}.",
            "",
            f"The shipped defaults are the candidate chosen on {TUNED_ON}: {label(cands[i_ship])}.",
            "",
            bh.md_table(fig_header, figures),
            "",
            "Every candidate:",
            "",
            bh.md_table(grid_header, grid),
            "",
        ]
    )
    bh.write_section(args.out, section, SECTION_TITLE)
    return 0


if __name__ == "__main__":
    sys.exit(main())
