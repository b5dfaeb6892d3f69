"""Two-view settings chosen without peeking: 2-fold cross-validation over the Middlebury 2014 Q
pairs.

The 15 pairs, sorted by name, are split into fold A (the 1st, 3rd, 5th, ...: 8 pairs) and fold
B (the others: 7). Every candidate setting of the two-view depth (a small grid over the pyramid
levels, the matching window and the bilateral colour sigma, around ``two_view_config``) scores
every pair once (bad-2.0 over all pixels, a missing value counted bad; a pair that fails counts
1.0). For each fold the candidate with the lowest mean on the *other* fold is taken, and its
scores on this fold are its held-out figures: no pair is scored by settings chosen on it. The
in-fold figures (each fold's best candidate scored on the same fold) are shown beside them:
the gap is what tuning on the scored pairs would have flattered. OpenCV's StereoSGBM (the
settings of ``bench_depth.py``) scores the same pairs in the same run.

The shipped ``two_view_config`` is the candidate chosen on fold A
(``mvs_cli.eval.stereo.TUNED_ON``); tests score fold B pairs only.

Writes the section ``## Two-view settings, cross-validated`` of ``BENCHMARKS.md``.

Usage: python benchmarks/cv_stereo.py [--scenes A,B] [--out BENCHMARKS.md] [--keep DIR]
"""

from __future__ import annotations

import argparse
import itertools
import logging
import sys
from pathlib import Path

import numpy as np

from mvs_cli.config import load_config
from mvs_cli.eval import stereo as stereo_eval

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_depth as bd  # noqa: E402  (SGBM and the dataset's path)
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)

log = logging.getLogger("cv_stereo")
SECTION_TITLE = "## Two-view settings, cross-validated"

GRID = {
    "num_levels": (2, 3),
    "window": ((5, 2), (6, 3)),  # (window_radius_px, window_step_px)
    "sigma_color": (0.05, 0.1),
    "fine_iterations": (1, 2),
}
KEYS = ("num_levels", "window_radius_px", "window_step_px", "sigma_color", "fine_iterations")


def candidates() -> list[dict]:
    out = []
    for levels, (radius, step), sigma, fine in itertools.product(*GRID.values()):
        out.append(dict(zip(KEYS, (levels, radius, step, sigma, fine), strict=True)))
    return out


def label(c: dict) -> str:
    return (
        f"levels {c['num_levels']}, window {2 * c['window_radius_px'] + 1} px step "
        f"{c['window_step_px']}, sigma {c['sigma_color']:g}, fine iterations "
        f"{c['fine_iterations']}"
    )


def folds(names: list[str]) -> dict[str, list[str]]:
    ordered = sorted(names)
    return {"A": ordered[0::2], "B": ordered[1::2]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", help="comma-separated Middlebury scenes (default: all 15)")
    bh.add_common_arguments(p, keep_help="keep the workspaces in this folder")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger("mvs_cli").setLevel(logging.WARNING)
    if not bd.STEREO.is_dir():
        log.error("%s is absent: nothing to cross-validate", bd.STEREO)
        return 2
    scenes = stereo_eval.find_scenes(bd.STEREO, args.scenes.split(",") if args.scenes else None)
    names = [s.name for s in scenes]
    split = folds(names)
    cfg = load_config()
    cands = candidates()
    bad = np.zeros((len(cands), len(scenes)))  # bad-2.0 (all pixels) per candidate and pair
    with bh.work_folder(args.keep, "cv_stereo.") as work, bh.quiet_colmap(work / "logs"):
        sgbm = {s.name: bd.sgbm(s)[0] for s in scenes}
        for i, c in enumerate(cands):
            for j, scene in enumerate(scenes):
                # one workspace per pair: orientation and undistortion are done once
                r = stereo_eval.score_scene(scene, work, cfg, two_view=c)
                bad[i, j] = r.bad2_all
            log.info("%s: mean %.3f", label(c), bad[i].mean())
    col = {n: j for j, n in enumerate(names)}
    idx = {f: [col[n] for n in split[f]] for f in split}
    other = {"A": "B", "B": "A"}
    chosen = {f: int(np.argmin(bad[:, idx[other[f]]].mean(1))) for f in split}  # on the other
    in_fold = {f: int(np.argmin(bad[:, idx[f]].mean(1))) for f in split}
    held = np.array([bad[chosen[f], col[n]] for n in names for f in split if n in split[f]])
    held_names = [n for n in names for f in split if n in split[f]]
    tuned = np.array([bad[in_fold[f], col[n]] for n in names for f in split if n in split[f]])
    ref = np.array([sgbm[n] for n in held_names])
    shipped = chosen["B"]  # chosen on fold A: what two_view_config must hold
    if cands[shipped] != _shipped():
        log.warning(
            "two_view_config (%s) is not the candidate chosen on fold A (%s): update it",
            label(_shipped()),
            label(cands[shipped]),
        )

    header = ["candidate", "fold A mean", "fold B mean", "all 15 mean"]
    rows = [
        [
            label(c) + (" (shipped)" if i == shipped else ""),
            f"{bad[i, idx['A']].mean():.3f}",
            f"{bad[i, idx['B']].mean():.3f}",
            f"{bad[i].mean():.3f}",
        ]
        for i, c in enumerate(cands)
    ]
    per_pair_header = ["pair", "fold", "held-out", "in-fold", "SGBM", "held-out / SGBM"]
    per_pair = [
        [
            n,
            next(f for f in split if n in split[f]),
            f"{h:.3f}",
            f"{t:.3f}",
            f"{s:.3f}",
            f"{h / s:.2f}",
        ]
        for n, h, t, s in zip(held_names, held, tuned, ref, strict=True)
    ]
    worse = [n for n, h, s in zip(held_names, held, ref, strict=True) if h > s]
    summary = [
        ["held-out (settings chosen on the other fold)", f"{held.mean():.3f}",
         f"{held.mean() / ref.mean():.2f}"],
        ["in-fold (chosen on the scored fold)", f"{tuned.mean():.3f}",
         f"{tuned.mean() / ref.mean():.2f}"],
        ["chosen on fold A (two_view_config), all pairs", f"{bad[shipped].mean():.3f}",
         f"{bad[shipped].mean() / ref.mean():.2f}"],
        ["SGBM", f"{ref.mean():.3f}", "1.00"],
    ]  # fmt: skip
    print(bh.text_table(header, rows))
    print(bh.text_table(per_pair_header, per_pair))
    print(bh.text_table(["scores", "mean bad-2.0", "x SGBM"], summary))
    section = "\n".join(
        [
            SECTION_TITLE,
            "",
            "`python benchmarks/cv_stereo.py` — 2-fold cross-validation of the two-view depth "
            "settings over the Middlebury 2014 Q pairs (fold A: the 1st, 3rd, ... pair by "
            f"name, {len(split['A'])} pairs; fold B: the other {len(split['B'])}); see the "
            "script for the protocol. bad-2.0 over all pixels, missing counted bad.",
            "",
            f"Machine: {bh.machine_info()}.",
            "",
            f"Chosen on fold B, scored on A: {label(cands[chosen['A']])}. Chosen on fold A, "
            f"scored on B: {label(cands[chosen['B']])}.",
            "",
            bh.md_table(["scores", "mean bad-2.0", "x SGBM"], summary),
            "",
            f"Pairs worse than SGBM with held-out settings: {', '.join(worse) or 'none'}.",
            "",
            bh.md_table(per_pair_header, per_pair),
            "",
            "Every candidate:",
            "",
            bh.md_table(header, rows),
            "",
        ]
    )
    bh.write_section(args.out, section, SECTION_TITLE)
    return 0


def _shipped() -> dict:
    d = stereo_eval.two_view_config(load_config().depth)
    return {k: getattr(d, k) for k in KEYS}


if __name__ == "__main__":
    sys.exit(main())
