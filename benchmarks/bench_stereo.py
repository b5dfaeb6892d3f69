"""Two-view stereo: the methods of ``mvs stereo`` on the Middlebury 2014 Q pairs, beside the
pipeline path ``mvs stereo-eval`` on the same pair in the same run.

Data: the 15 quarter-size pairs of ``../shared/datasets/middlebury_stereo_2014_trainingQ``
(``im0.png``, ``im1.png``, ``calib.txt``, ``disp0GT.pfm``, ``mask0nocc.png``).

Methods, each the whole command (:func:`mvs_cli.rig.twoview.run` with the pair's
``calib.txt`` and ``load_config().depth``; default :class:`StereoOptions` otherwise: the
disparity range from ``ndisp``, the left-right check at 1 px, the rejected pixels filled along
their rows and then given the colour-weighted median of their 21x21 window):

- ``block-ncc``, ``block-ssd``: window matching along the rows (9 px window) with the NCC and
  the SSD cost;
- ``sgbm``: OpenCV's semi-global matcher (5 px window);
- ``patchmatch``: our PatchMatch with the two-view settings (``two_view_config``), both views,
  the depth stage's left-right check;
- ``stereo-eval``: :func:`mvs_cli.eval.stereo.score_scene` (features, matching,
  ``sfm --known-poses gt_colmap``, undistort, depth of both views), ``force=True``.

Each method's left disparity (``OUT/disparity.pfm`` as written, inf = unknown; for stereo-eval
the depth of ``im0`` converted to disparity) is scored with
:func:`mvs_cli.eval.stereo.bad_pixels`: bad-2.0 over all pixels with a finite ground truth (a
missing value counts as bad) and over ``mask0nocc.png``. A pair that fails counts as all
pixels bad. Seconds per pair: the wall time of ``run()`` (reading, matching both views, the
check, writing the outputs); for stereo-eval its ``seconds`` (the whole pipeline) and
``depth_seconds`` (the depth stage). Before timing, every ``mvs stereo`` method runs once on
the first pair (untimed), so the numba kernels are compiled or loaded from numba's cache
before the first timed pair. Fold A: the pairs ``two_view_config`` was chosen on
(``mvs_cli.eval.stereo.TUNED_ON``); fold B: held out.

Targets (PASS/FAIL; exit 1 when one fails): patchmatch's mean bad-2.0 (all pixels) lower than
sgbm's and lower than block-ncc's; block-ncc's mean below 0.5 (sanity). Whether patchmatch is
at least as good as stereo-eval on each pair is reported, not a target.

Writes the section ``## Two-view stereo (mvs stereo)`` of ``BENCHMARKS.md`` (new: placed
before ``## Fusion and meshing``).

Usage::

    .venv/bin/python benchmarks/bench_stereo.py [--scenes A,B] [--out BENCHMARKS.md]
        [--keep DIR]
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from mvs_cli.config import load_config
from mvs_cli.eval import stereo as stereo_eval
from mvs_cli.eval.stereo import bad_pixels
from mvs_cli.io.pfm import read_pfm
from mvs_cli.rig.twoview import StereoOptions, run

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)

log = logging.getLogger("bench_stereo")

SECTION_TITLE = "## Two-view stereo (mvs stereo)"
NEXT_SECTION = "## Fusion and meshing"  # a new section goes before it
STEREO = bh.dataset("middlebury_stereo_2014_trainingQ")

# label -> the options of ``mvs stereo``
METHODS: dict[str, StereoOptions] = {
    "block-ncc": StereoOptions(method="block", cost="ncc"),
    "block-ssd": StereoOptions(method="block", cost="ssd"),
    "sgbm": StereoOptions(method="sgbm"),
    "patchmatch": StereoOptions(method="patchmatch"),
}
EVAL = "stereo-eval"
ALL = (*METHODS, EVAL)


@dataclass
class Score:
    all: float
    nonocc: float
    seconds: float
    error: str | None = None


@dataclass
class PairRow:
    scene: str
    fold: str  # "A" tuned on, "B" held out
    scores: dict[str, Score] = field(default_factory=dict)
    eval_depth_s: float = float("nan")


def _truth(scene: Path) -> tuple[np.ndarray, np.ndarray]:
    gt = read_pfm(scene / "disp0GT.pfm")
    mask = cv2.imread(str(scene / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE) == 255
    return gt, mask


def run_method(scene: Path, opts: StereoOptions, out: Path, cfg) -> tuple[np.ndarray, float]:
    """``mvs stereo`` on the pair: (its left disparity as written, NaN unknown; run()'s wall
    seconds)."""
    left, right, calib = scene / "im0.png", scene / "im1.png", scene / "calib.txt"
    seconds = bh.timed(lambda: run(left, right, out, opts, cfg.depth, calib_path=calib)).median
    disp = read_pfm(out / "disparity.pfm")
    return np.where(np.isfinite(disp), disp, np.nan), seconds


def warm_up(scene: Path, work: Path, cfg) -> float:
    """Every ``mvs stereo`` method once on ``scene``, untimed: numba's kernels compiled or
    loaded from its cache before the first timed pair. Returns the seconds it took."""
    t0 = time.perf_counter()
    for label, opts in METHODS.items():
        run_method(scene, opts, work / "warmup" / label, cfg)
    return time.perf_counter() - t0


def bench_pair(scene: Path, work: Path, cfg) -> PairRow:
    fold = "A" if scene.name in stereo_eval.TUNED_ON else "B"
    row = PairRow(scene.name, fold)
    gt, mask = _truth(scene)
    for label, opts in METHODS.items():
        t0 = time.perf_counter()
        try:
            disp, seconds = run_method(scene, opts, work / "stereo" / scene.name / label, cfg)
            row.scores[label] = Score(
                bad_pixels(disp, gt, None), bad_pixels(disp, gt, mask), seconds
            )
        except Exception as e:  # one failed method: counted as all pixels bad, the run goes on
            why = " ".join(str(e).split()) or type(e).__name__
            log.error("%s %s: failed, counted as all pixels bad: %s", scene.name, label, why)
            row.scores[label] = Score(1.0, 1.0, time.perf_counter() - t0, why)
    ev = stereo_eval.score_scene(scene, work / "eval", cfg, force=True)  # failed: all bad
    row.scores[EVAL] = Score(ev.bad2_all, ev.bad2_nonocc, ev.seconds, ev.error)
    row.eval_depth_s = ev.depth_seconds
    log.info(
        "%s (fold %s): %s",
        scene.name,
        fold,
        ", ".join(f"{k} {s.all:.3f} ({s.seconds:.1f} s)" for k, s in row.scores.items()),
    )
    return row


def _mean(rows: Sequence[PairRow], key: str, what: str) -> float:
    return float(np.mean([getattr(r.scores[key], what) for r in rows])) if rows else float("nan")


def _no_worse(pm: float, ev: float) -> bool:
    return round(pm, 3) <= round(ev, 3)


def main_table(rows: Sequence[PairRow]) -> tuple[list[str], list[list[str]]]:
    header = ["pair", "fold"]
    for label in METHODS:
        header += [f"{label} all", f"{label} s"]
    header += [f"{EVAL} all", f"{EVAL} s (depth s)", "patchmatch <= stereo-eval"]

    def line(name: str, fold: str, group: Sequence[PairRow], per_pair: PairRow | None):
        cells = [name, fold]
        for label in (*METHODS, EVAL):
            a, s = _mean(group, label, "all"), _mean(group, label, "seconds")
            if label == EVAL:
                sec = f"{s:.1f} ({np.mean([r.eval_depth_s for r in group]):.1f})"
            else:
                sec = f"{s:.1f}" if label == "patchmatch" else f"{s:.2f}"
            cells += [bh.num(a), sec]
        if per_pair is not None:
            pm, ev = per_pair.scores["patchmatch"].all, per_pair.scores[EVAL].all
            cells.append("yes" if _no_worse(pm, ev) else "no")
        else:
            n = sum(_no_worse(r.scores["patchmatch"].all, r.scores[EVAL].all) for r in group)
            cells.append(f"{n}/{len(group)}")
        return cells

    table = [line(r.scene, r.fold, [r], r) for r in rows]
    table.append(line("**mean**", "", rows, None))
    held = [r for r in rows if r.fold == "B"]
    if held:
        table.append(line("**mean fold B**", "B", held, None))
    return header, table


def nonocc_table(rows: Sequence[PairRow]) -> tuple[list[str], list[list[str]]]:
    header = ["method", "mean fold A", "mean fold B", "mean all"]
    a = [r for r in rows if r.fold == "A"]
    b = [r for r in rows if r.fold == "B"]
    table = [
        [
            label,
            bh.num(_mean(a, label, "nonocc")),
            bh.num(_mean(b, label, "nonocc")),
            bh.num(_mean(rows, label, "nonocc")),
        ]
        for label in ALL
    ]
    return header, table


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", help="comma-separated Middlebury scenes (default: all 15)")
    bh.add_common_arguments(p, keep_help="keep the outputs in DIR (default: temp, removed)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger("mvs_cli").setLevel(logging.WARNING)
    if not STEREO.is_dir():
        log.error("%s is absent", STEREO)
        return 1
    scenes = stereo_eval.find_scenes(STEREO, args.scenes.split(",") if args.scenes else None)
    cfg = load_config()
    t_start = time.perf_counter()
    with bh.work_folder(args.keep, "bench_stereo.") as work, bh.quiet_colmap(work / "logs"):
        warm_s = warm_up(scenes[0], work, cfg)
        log.info("warm-up on %s: %.1f s", scenes[0].name, warm_s)
        rows = [bench_pair(scene, work, cfg) for scene in scenes]
    total_min = (time.perf_counter() - t_start) / 60

    header, table = main_table(rows)
    print(bh.text_table(header, table))
    n_header, n_table = nonocc_table(rows)
    print(bh.text_table(n_header, n_table))

    pm, sg, ncc = (_mean(rows, k, "all") for k in ("patchmatch", "sgbm", "block-ncc"))
    verdicts = [
        ("patchmatch mean bad-2.0 (all) < sgbm's", f"{pm:.3f} vs {sg:.3f}", pm < sg),
        ("patchmatch mean bad-2.0 (all) < block-ncc's", f"{pm:.3f} vs {ncc:.3f}", pm < ncc),
        ("block-ncc mean bad-2.0 (all) < 0.5 (sanity)", f"{ncc:.3f}", ncc < 0.5),
    ]
    vt = bh.target_rows(verdicts)
    print(bh.text_table(bh.TARGET_HEADER, vt))

    worse = [r for r in rows if not _no_worse(r.scores["patchmatch"].all, r.scores[EVAL].all)]
    if worse:
        worse_text = (
            f"patchmatch (`mvs stereo`) scores worse than stereo-eval on {len(worse)} of "
            f"{len(rows)} pairs (bad-2.0 all, rounded to 3 decimals): "
            + "; ".join(
                f"{r.scene} (fold {r.fold}) {r.scores['patchmatch'].all:.3f} against "
                f"{r.scores[EVAL].all:.3f}"
                for r in worse
            )
            + "."
        )
    else:
        worse_text = (
            f"patchmatch (`mvs stereo`) scores no worse than stereo-eval on every one of the "
            f"{len(rows)} pairs (bad-2.0 all, rounded to 3 decimals)."
        )
    failed = [
        f"{r.scene} {k} FAILED (counted as all pixels bad): {s.error}"
        for r in rows
        for k, s in r.scores.items()
        if s.error is not None
    ]
    for line in failed:
        log.error(line)
    secs = {k: _mean(rows, k, "seconds") for k in ALL}
    ratio = (
        f"patchmatch / sgbm {secs['patchmatch'] / secs['sgbm']:.0f}x, "
        f"patchmatch / block-ncc {secs['patchmatch'] / secs['block-ncc']:.0f}x, "
        f"stereo-eval (whole pipeline) / patchmatch {secs[EVAL] / secs['patchmatch']:.1f}x"
    )
    given = list(argv if argv is not None else sys.argv[1:])
    cmd = " ".join(
        [".venv/bin/python benchmarks/bench_stereo.py", *given] if given else ["make bench-stereo"]
    )
    sections = [
        SECTION_TITLE,
        "",
        f"`{cmd}` — see `benchmarks/bench_stereo.py` for the protocol.",
        "",
        f"Machine: {bh.machine_info()}. Total benchmark time {total_min:.1f} min.",
        "",
        "### Middlebury 2014 Q pairs (bad-2.0 over all pixels, missing counted bad; seconds)",
        "",
        bh.md_table(header, table),
        "",
        "### Non-occluded pixels (bad-2.0 over `mask0nocc.png`)",
        "",
        bh.md_table(n_header, n_table),
        "",
        "How each method runs: `block-ncc`, `block-ssd`, `sgbm` and `patchmatch` are "
        "`mvs_cli.rig.twoview.run` (the `mvs stereo` command) on `im0.png`, `im1.png` with "
        "`--calib calib.txt` and the default depth config; default options otherwise (disparity "
        "range from `ndisp`, block 9 px window with the NCC or SSD cost, SGBM 5 px window, "
        "PatchMatch with `two_view_config`; both views matched, left-right check (1 px for "
        "block and sgbm, the depth filter's 2 px for patchmatch), rejected pixels filled along "
        "their rows, then given the colour-weighted median of their 21x21 window). Scored on "
        "the `disparity.pfm` each writes. `stereo-eval` is "
        "`mvs_cli.eval.stereo.score_scene(..., force=True)`: features, matching, "
        "`sfm --known-poses gt_colmap`, undistort and depth of both views through the pipeline. "
        "Fold A: the pairs `two_view_config` was chosen on (`stereo.TUNED_ON`); fold B: held "
        "out. Seconds: wall time of the whole `run()` (reading, matching both views, check, "
        "writing); for stereo-eval the whole pipeline, its depth stage in brackets. Before "
        f"timing, each `mvs stereo` method ran once, untimed, on {scenes[0].name} "
        f"({warm_s:.1f} s), so the first pair's times exclude compiling or loading the numba "
        "kernels (stereo-eval's depth stage starts its worker processes, which load the cached "
        "kernels, on every pair, as `mvs stereo-eval` does). The last column: patchmatch's "
        "bad-2.0 (all) no higher than stereo-eval's, both rounded to 3 decimals.",
        "",
        "Timings are on a shared 2-core machine, so quote ratios of one run: mean seconds "
        f"{ratio}.",
        "",
        worse_text,
        "",
    ]
    if failed:
        sections += ["Failures:", "", *(f"- {line}" for line in failed), ""]
    sections += bh.targets_block(vt, echo=False)
    bh.write_section(args.out, "\n".join(sections), SECTION_TITLE, before=NEXT_SECTION)
    return 0 if all(ok for _, _, ok in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
