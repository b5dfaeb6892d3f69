"""Depth maps: ``mvs depth`` on Middlebury 2014 pairs against OpenCV's StereoSGBM, and on
multi-view scenes with ground-truth cameras.

1. Middlebury 2014 (``../shared/datasets/middlebury_stereo_2014_trainingQ``, 15 pairs):
   ``mvs_cli.eval.stereo`` (features, matching, ``sfm --known-poses gt_colmap``,
   undistort, depth of both views with the two-view settings) against ``cv2.StereoSGBM``
   (blockSize 5, numDisparities from ``ndisp``, MODE_HH, uniqueness 10, speckle window 100)
   on the same pair in the same run: bad-2.0 over all pixels with a finite ground truth (a
   missing value counts as bad) and over ``mask0nocc.png``; seconds per pair (ours: the depth
   stage; SGBM: its compute call).
1b. Small pairs: the same 15 pairs resized by 0.5 and 0.25
   (:func:`mvs_cli.eval.stereo.scale_scene`), ours and SGBM on each: small images with small
   disparities, where few or no sparse points survive triangulation; no pair may fail.
2. Multi-view, on ground-truth cameras (``sfm --known-poses``): the sample scene (ground-truth
   depth: within 1 % of the truth, completeness, accuracy of the estimated pixels) and
   ``middlebury_mview_templeSparseRing`` (no depth ground truth: valid fraction only); seconds
   per view (throughput of the depth stage on all cores) and per megapixel; plus one view of
   the sample scene alone (all cores on one view) for the 640x480, 5-source time.
3. Narrow baselines: the sample scene ``narrow`` (four views 0.5 deg apart: triangulation
   angles 0.5-1.5 deg) on its true cameras: every view must get a depth map; within 2 %.
4. Speed at realistic sizes: one view of ``strecha_fountain-P11`` (on its true cameras, the
   default depth settings and sources) undistorted to 640, 1000 and 2000 px on its largest
   side, PatchMatch alone on all cores in this process: seconds, seconds per megapixel, and
   the share of each phase (``patchmatch(..., timings=)``).

Targets (PASS/FAIL; exit 1 when one fails): mean bad-2.0 (all pixels) over the pairs at most
0.50 x SGBM's, the held-out pairs' at most 0.65 x, no pair worse than SGBM; the small pairs:
none fails, their mean below SGBM's and none worse; sample scene
(``still_life``, held out of ``cv_multi.py``'s choice of the multi-view settings):
completeness >= 92 % with >= 99 % of the estimated pixels within 1 %; one 640x480 view with 5
sources in under 10 s; narrow: a map for every view and >= 80 % of the pixels within 2 %;
speed: seconds per megapixel at 2000 px no worse than at 640 px.

Writes the section ``## Depth maps`` of ``BENCHMARKS.md``.

Usage::

    .venv/bin/python benchmarks/bench_depth.py [--parts stereo,small,sample,temple]
        [--scenes A,B]
        [--out BENCHMARKS.md] [--keep DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from mvs_cli.config import CameraMode, load_config
from mvs_cli.eval import stereo as stereo_eval
from mvs_cli.eval.depth import evaluate_workspace, summarise
from mvs_cli.eval.stereo import bad_pixels
from mvs_cli.io.middlebury import read_calib
from mvs_cli.io.pfm import read_pfm
from mvs_cli.pipeline.lifecycle import RunInputs
from mvs_cli.pipeline.runner import run_pipeline
from mvs_cli.sample import DEFAULT_SCENE, write_scene
from mvs_cli.stages import depth
from mvs_cli.workspace import Workspace

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)

log = logging.getLogger("bench_depth")

SECTION_TITLE = "## Depth maps"
STEREO = bh.dataset("middlebury_stereo_2014_trainingQ")
TEMPLE = bh.dataset("middlebury_mview_templeSparseRing")


PARTS = bh.keys("stereo", "small", "sample", "temple", "narrow", "speed")
SMALL_FACTORS = (0.5, 0.25)
FOUNTAIN = bh.dataset("strecha_fountain-P11")
SPEED_SIZES = (640, 1000, 2000)
SPEED_VIEW = "0005.jpg"
PHASES = ("pyramid", "weights", "initialise", "upsample", "select_views", "sweep")


@dataclass
class PairRow:
    scene: str
    ours_all: float
    ours_nonocc: float
    ours_s: float
    sgbm_all: float
    sgbm_nonocc: float
    sgbm_s: float


def sgbm(scene: Path) -> tuple[float, float, float]:
    """OpenCV's StereoSGBM as the issue sets it: (bad-2.0 all, non-occluded, seconds)."""
    calib = read_calib(scene / "calib.txt")
    left = cv2.imread(str(scene / "im0.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(scene / "im1.png"), cv2.IMREAD_GRAYSCALE)
    num = int(np.ceil(calib.ndisp / 16) * 16)
    block = 5
    matcher = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num,
        blockSize=block,
        P1=8 * block * block,
        P2=32 * block * block,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_HH,
    )
    timing = bh.timed(lambda: matcher.compute(left, right).astype(np.float32) / 16.0)
    disp, seconds = timing.result, timing.median
    disp[disp < 0] = np.nan  # SGBM's invalid pixels
    gt = read_pfm(scene / "disp0GT.pfm")
    mask = cv2.imread(str(scene / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE) == 255
    return bad_pixels(disp, gt, None), bad_pixels(disp, gt, mask), seconds


def bench_stereo(work: Path, scenes: list[str] | None, factor: float = 1.0) -> list[PairRow]:
    """Ours and SGBM on each pair; with ``factor`` < 1 on the pairs resized by it
    (:func:`mvs_cli.eval.stereo.scale_scene`: small images, small disparities)."""
    cfg = load_config()
    rows = []
    tag = "stereo" if factor == 1.0 else f"stereo_x{factor:g}"
    for scene in stereo_eval.find_scenes(STEREO, scenes):
        if factor != 1.0:
            scene = stereo_eval.scale_scene(scene, work / f"{tag}_pairs" / scene.name, factor)
        ours = stereo_eval.score_scene(scene, work / tag, cfg, force=True)  # failed: all bad
        s_all, s_nonocc, s_s = sgbm(scene)
        rows.append(
            PairRow(
                scene.name if ours.error is None else f"{scene.name} (failed)",
                ours.bad2_all,
                ours.bad2_nonocc,
                ours.depth_seconds,
                s_all,
                s_nonocc,
                s_s,
            )
        )
        log.info(
            "%s: ours %.3f / %.3f, SGBM %.3f / %.3f",
            scene.name,
            ours.bad2_all,
            ours.bad2_nonocc,
            s_all,
            s_nonocc,
        )
    return rows


@dataclass
class MultiRow:
    dataset: str
    views: int
    size: str
    within_1: float | None
    within_2: float | None
    accuracy_1: float | None
    completeness: float | None
    valid: float
    s_per_view: float
    s_per_mpix: float


def _oriented(images: Path, gt_model: Path, root: Path):
    """A workspace on the ground-truth cameras (one database camera per image, since the
    ground truth's intrinsics differ per image), undistorted."""
    cfg = load_config()
    ws = Workspace(root)
    cfg = dataclasses.replace(
        cfg, features=dataclasses.replace(cfg.features, camera_mode=CameraMode.PER_IMAGE)
    )
    run_pipeline(ws, cfg, images, until="undistort", inputs=RunInputs(known_poses=gt_model))
    return ws, cfg


def bench_multi(name: str, ws: Workspace, cfg, gt_depth: Path | None) -> MultiRow:
    res = depth.run(ws, cfg.depth, force=True)
    c = res.counts
    w, h = ws.load_depth_map(next(iter(ws.depth_maps()))).size_px
    row = MultiRow(
        name,
        c["views"],
        f"{w}x{h}",
        None,
        None,
        None,
        None,
        c["mean_valid_fraction"],
        c["s_per_view"],
        c["s_per_view_mpix"],
    )
    if gt_depth is not None:
        m = summarise(evaluate_workspace(ws, gt_depth))
        row.within_1 = m["within"]["1%"]
        row.within_2 = m["within"]["2%"]
        row.accuracy_1 = m["accuracy"]["1%"]
        row.completeness = m["completeness"]
    return row


def one_view_seconds(ws: Workspace, cfg) -> float:
    """One 640x480 view with 5 sources, all cores on it (its sources' raw maps exist)."""
    plan_cfg = dataclasses.replace(cfg.depth, num_sources=5)
    name = "view_003.png"
    return bh.timed(lambda: depth.run(ws, plan_cfg, force=True, names=[name])).median


def bench_speed(work: Path) -> list[list[str]]:
    """One fountain view at each of SPEED_SIZES: [size, MP, s, s/MP, phase shares...]."""
    from mvs_cli.dense.patchmatch import patchmatch, relative_poses
    from mvs_cli.dense.views import plan_views
    from mvs_cli.stages.depth import patchmatch_params, view_settings

    ws, cfg = _oriented(FOUNTAIN / "images", FOUNTAIN / "gt_colmap", work / "fountain_ws")
    rows = []
    for size in SPEED_SIZES:
        cfg = dataclasses.replace(
            cfg, undistort=dataclasses.replace(cfg.undistort, max_image_size_px=size)
        )
        run_pipeline(ws, cfg, start="undistort", until="undistort")
        plans, _ = plan_views(ws.load_dense_model("bench"), view_settings(cfg.depth))
        plan = next(p for p in plans if p.ref.name == SPEED_VIEW)
        ref = ws.load_undistorted_gray(plan.ref.name)
        srcs = [ws.load_undistorted_gray(s.name) for s in plan.sources]
        poses = relative_poses(plan.ref.cam_from_world, [s.cam_from_world for s in plan.sources])
        args = (ref, plan.ref.K, srcs, [s.K for s in plan.sources], poses, plan.depth_range)
        patchmatch(*args, patchmatch_params(cfg.depth))  # kernels compiled or loaded once
        timings: dict[str, float] = {}
        params = patchmatch_params(cfg.depth)
        seconds = bh.timed(
            partial(patchmatch, *args, params, plan.seeds_cam, timings=timings)
        ).median
        mpix = ref.shape[0] * ref.shape[1] / 1e6
        shares = [f"{100 * timings.get(k, 0.0) / seconds:.0f} %" for k in PHASES]
        rows.append(
            [
                f"{ref.shape[1]}x{ref.shape[0]}",
                f"{mpix:.2f}",
                str(len(srcs)),
                f"{seconds:.1f}",
                f"{seconds / mpix:.1f}",
                *shares,
            ]
        )
        log.info("fountain %s: %.1f s, %.1f s/MP", rows[-1][0], seconds, seconds / mpix)
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bh.add_common_arguments(p, [x.key for x in PARTS], "parts")
    p.add_argument("--scenes", help="comma-separated Middlebury scenes (default: all 15)")
    args = p.parse_args(argv)
    parts = {x.key for x in bh.chosen(p, args.parts, PARTS, "part(s)")}
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    for name in ("mvs_cli",):
        logging.getLogger(name).setLevel(logging.WARNING)
    verdicts = []
    sections = [
        SECTION_TITLE,
        "",
        f"`{' '.join(['make bench-depth'] + (argv or sys.argv[1:]))}`"
        " — see `benchmarks/bench_depth.py` for the protocol.",
        "",
        f"Machine: {bh.machine_info()}.",
        "",
    ]
    with bh.work_folder(args.keep, "bench_depth.") as work, bh.quiet_colmap(work / "logs"):
        if "stereo" in parts and STEREO.is_dir():
            scenes = args.scenes.split(",") if args.scenes else None
            rows = bench_stereo(work, scenes)
            header = [
                "pair",
                "ours all",
                "ours nonocc",
                "ours s",
                "SGBM all",
                "SGBM nonocc",
                "SGBM s",
            ]
            table = [
                [
                    r.scene,
                    bh.num(r.ours_all),
                    bh.num(r.ours_nonocc),
                    bh.num(r.ours_s, 1),
                    bh.num(r.sgbm_all),
                    bh.num(r.sgbm_nonocc),
                    bh.num(r.sgbm_s, 2),
                ]
                for r in rows
            ]
            m = {
                k: float(np.mean([getattr(r, k) for r in rows]))
                for k in (
                    "ours_all",
                    "ours_nonocc",
                    "ours_s",
                    "sgbm_all",
                    "sgbm_nonocc",
                    "sgbm_s",
                )
            }
            table.append(
                [
                    "**mean**",
                    bh.num(m["ours_all"]),
                    bh.num(m["ours_nonocc"]),
                    bh.num(m["ours_s"], 1),
                    bh.num(m["sgbm_all"]),
                    bh.num(m["sgbm_nonocc"]),
                    bh.num(m["sgbm_s"], 2),
                ]
            )
            held = [r for r in rows if r.scene not in stereo_eval.TUNED_ON]
            held_ratio = float(
                np.mean([r.ours_all for r in held]) / np.mean([r.sgbm_all for r in held])
            )
            ratio = m["ours_all"] / m["sgbm_all"]
            verdicts.append(
                (
                    "mean bad-2.0 (all) <= 0.50 x SGBM's",
                    f"{m['ours_all']:.3f} vs {m['sgbm_all']:.3f} (x{ratio:.2f})",
                    ratio <= 0.50,
                )
            )
            worse = [r.scene for r in rows if r.ours_all > r.sgbm_all]
            verdicts.append(("no pair worse than SGBM", ", ".join(worse) or "none", not worse))
            if held:
                verdicts.append(
                    (
                        "held-out pairs (not in two_view_config's fold): <= 0.65 x SGBM's",
                        f"{len(held)} pairs: x{held_ratio:.2f}",
                        held_ratio <= 0.65,
                    )
                )
            sections += [
                "### Middlebury 2014 pairs (bad-2.0, missing counted bad)",
                "",
                bh.table(header, table),
                "",
                '"ours s" is the whole `depth` stage for the pair (both views, PatchMatch '
                "and filtering, worker start-up); the first pair's includes loading or "
                "compiling the numba kernels. Two-view settings: "
                "`mvs_cli/rig/twoview.py: two_view_config`, the same for every pair, "
                "chosen on fold A of `benchmarks/cv_stereo.py` (`stereo.TUNED_ON`): "
                "the pairs outside it are the held-out evidence.",
                "",
            ]
        elif "stereo" in parts:
            log.warning("skipping stereo: %s is absent", STEREO)
        if "small" in parts and STEREO.is_dir():
            scenes = args.scenes.split(",") if args.scenes else None
            header = ["pair", "size", "ours all", "SGBM all", "ours s"]
            table, verdict_rows = [], []
            for factor in SMALL_FACTORS:
                rows = bench_stereo(work, scenes, factor)
                calib = [
                    read_calib(
                        work / f"stereo_x{factor:g}_pairs" / r.scene.split()[0] / "calib.txt"
                    )
                    for r in rows
                ]
                for r, c in zip(rows, calib, strict=True):
                    table.append(
                        [
                            r.scene,
                            f"{c.width_px}x{c.height_px}",
                            bh.num(r.ours_all),
                            bh.num(r.sgbm_all),
                            bh.num(r.ours_s, 1),
                        ]
                    )
                mean_o = float(np.mean([r.ours_all for r in rows]))
                mean_s = float(np.mean([r.sgbm_all for r in rows]))
                table.append([f"**mean x{factor:g}**", "", bh.num(mean_o), bh.num(mean_s), ""])
                failed = [r.scene for r in rows if r.scene.endswith("(failed)")]
                worse = [r.scene for r in rows if r.ours_all > r.sgbm_all]
                verdict_rows += [
                    (
                        f"pairs at x{factor:g}: none fails",
                        ", ".join(failed) or "none",
                        not failed,
                    ),
                    (
                        f"pairs at x{factor:g}: mean bad-2.0 below SGBM's, none worse",
                        f"{mean_o:.3f} vs {mean_s:.3f}; worse: {', '.join(worse) or 'none'}",
                        mean_o < mean_s and not worse,
                    ),
                ]
            verdicts += verdict_rows
            sections += [
                "### Small pairs: Middlebury 2014 Q resized (bad-2.0, missing counted bad)",
                "",
                bh.table(header, table),
                "",
                "The same 15 pairs resized by "
                + " and ".join(f"{f:g}" for f in SMALL_FACTORS)
                + " (`mvs_cli.eval.stereo.scale_scene`: images area-averaged, the true "
                "disparity and `calib.txt` scaled): small images with small disparities "
                "and triangulation angles, where too few sparse points survive to choose "
                "sources or a depth range from. Ours: `stereo-eval` through the pipeline "
                "as above; SGBM as above on the resized pair (its `ndisp` scaled). No "
                "setting was chosen on these.",
                "",
            ]
        multi = []
        one_view = None
        if "sample" in parts:
            scene = write_scene(DEFAULT_SCENE, work / "sample_scene")
            ws, cfg = _oriented(
                scene.out_dir / "images", scene.out_dir / "gt" / "sparse", work / "sample_ws"
            )
            row = bench_multi("sample", ws, cfg, scene.out_dir / "gt" / "depth")
            multi.append(row)
            one_view = one_view_seconds(ws, cfg)
            ok = row.accuracy_1 >= 0.99 and row.completeness >= 0.92
            verdicts.append(
                (
                    "sample (held out of cv_multi's choice): completeness >= 92 % with "
                    ">= 99 % within 1 %",
                    f"{row.completeness:.3f} at {row.accuracy_1:.3f}",
                    ok,
                )
            )
            verdicts.append(
                ("one 640x480 view, 5 sources, < 10 s", f"{one_view:.1f} s", one_view < 10)
            )
        if "temple" in parts and TEMPLE.is_dir():
            ws, cfg = _oriented(TEMPLE, TEMPLE / "gt_colmap", work / "temple_ws")
            multi.append(bench_multi("temple", ws, cfg, None))
        if "narrow" in parts:
            scene = write_scene("narrow", work / "narrow_scene")
            ws, cfg = _oriented(
                scene.out_dir / "images", scene.out_dir / "gt" / "sparse", work / "narrow_ws"
            )
            row = bench_multi("narrow (0.5-1.5 deg)", ws, cfg, scene.out_dir / "gt" / "depth")
            multi.append(row)
            every = row.views == scene.num_views
            verdicts.append(
                (
                    "narrow: a map for every view, >= 80 % within 2 %",
                    f"{row.views}/{scene.num_views} views, {row.within_2:.3f}",
                    every and row.within_2 >= 0.8,
                )
            )
        if multi:
            header = [
                "dataset",
                "views",
                "size",
                "within 1 %",
                "within 2 %",
                "accuracy 1 %",
                "completeness",
                "valid px",
                "s / view",
                "s / view / MP",
            ]
            table = [
                [
                    r.dataset,
                    str(r.views),
                    r.size,
                    bh.num(r.within_1),
                    bh.num(r.within_2),
                    bh.num(r.accuracy_1),
                    bh.num(r.completeness),
                    bh.num(r.valid),
                    bh.num(r.s_per_view, 1),
                    bh.num(r.s_per_mpix, 1),
                ]
                for r in multi
            ]
            sections += [
                "### Multi-view, ground-truth cameras",
                "",
                bh.table(header, table),
                "",
            ]
            if one_view is not None:
                sections += [
                    f"One sample view (640x480, 5 sources) alone on all cores: {one_view:.1f} s.",
                    "",
                ]
        if "speed" in parts and FOUNTAIN.is_dir():
            rows = bench_speed(work)
            header = ["size", "MP", "sources", "s", "s / MP", *PHASES]
            per_mp = {int(r[0].split("x")[0]): float(r[4]) for r in rows}
            small, large = per_mp[min(per_mp)], per_mp[max(per_mp)]
            verdicts.append(
                (
                    "speed: s / MP at 2000 px <= at 640 px",
                    f"{large:.1f} vs {small:.1f} (x{large / small:.2f})",
                    large <= small,
                )
            )
            sections += [
                "### One view at realistic sizes (fountain-P11, PatchMatch alone)",
                "",
                f"View {SPEED_VIEW}, the default depth settings, all cores on the one "
                "view, measured in the same run; the phases' shares of its time.",
                "",
                bh.table(header, rows),
                "",
            ]
        elif "speed" in parts:
            log.warning("skipping speed: %s is absent", FOUNTAIN)
    vt = bh.target_rows(verdicts)
    sections += bh.targets_block(vt)
    bh.write_section(args.out, "\n".join(sections), SECTION_TITLE)
    return 0 if all(ok for _, _, ok in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
