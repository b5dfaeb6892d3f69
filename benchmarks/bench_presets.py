"""Presets: the whole pipeline with each preset shipped in ``configs/`` (``fast``, ``default``,
``high``) on ``strecha_fountain-P11``: time, peak memory, accuracy and dense results.

Protocol, per preset, once each (the runs are long), in the order given by ``--presets``:

1. ``mvs run IMAGES WS --preset P --no-report --json`` as a subprocess in a fresh workspace
   (IMAGES: ``../shared/datasets/strecha_fountain-P11/images``, 11 JPEGs 3072x2048; the folder
   also holds ``K.txt``, which the pipeline skips with a warning). A fresh process per preset
   so that each stage's peak resident memory is its own (``mvs_cli.memory``: the kernel's
   high-water mark reset per stage, plus the depth stage's workers) and not carried over from
   the presets run before it. ``--no-report``: the report's time does not count. The numba
   kernels load from their on-disk cache; a preset run after a change of their code pays the
   compilation.
2. ``mvs info WS --json``: per stage, its wall seconds, its peak resident memory (MiB) and its
   key counts (depth: the maps' mean valid fraction; fuse: points; mesh: vertices and faces).
   Total seconds: the run's own ``total_s`` (from its JSON summary: the stages plus loading the
   settings, not Python's start-up); peak memory: the largest stage peak. (The run's
   ``ru_maxrss`` seen from outside is no check of it: the per-stage reset of the high-water
   mark resets it too; on a smoke run it gave the last stage's peak.)
3. Poses: ``mvs_cli.eval.sfm.compare_models(gt, model)`` with ``gt`` the dataset's
   ``gt_colmap`` and ``model`` the workspace's largest, ``WS/sparse/native/0`` (both read with
   ``mvs_cli.io.colmap_model.load_model``): registered images, the relative rotation error over
   image pairs (alignment-free; median and max, degrees) and the median camera position error
   after a robust similarity alignment, relative to the scene size.
4. Ratios of each preset's total seconds and peak memory to ``default``'s, measured in the same
   run (absent when ``default`` did not run or failed).

A preset whose run fails is reported in its row (with the stages it finished) and the others
still run.

Targets (PASS/FAIL; exit 1 when one fails or a preset failed; a target needs its presets in
``--presets``): ``fast``'s total time below ``default``'s; ``high``'s below 4x ``default``'s;
``high``'s relative rotation median at most ``default``'s (it costs more, so it must not be
less accurate). Nothing is tuned here: the presets are run as shipped.

Writes the section ``## Presets (fast, default, high)`` of ``BENCHMARKS.md`` (placed before
``## Report and reruns`` when it is new; the other sections are kept).

Usage::

    .venv/bin/python benchmarks/bench_presets.py [--presets fast,default,high]
        [--out BENCHMARKS.md] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)

log = logging.getLogger("bench_presets")

SECTION_TITLE = "## Presets (fast, default, high)"
BEFORE_SECTION = "## Report and reruns"  # where a new section goes
FOUNTAIN = bh.dataset("strecha_fountain-P11")
IMAGES = FOUNTAIN / "images"
GT = FOUNTAIN / "gt_colmap"
STAGES = bh.STAGES
HIGH_MAX_RATIO = 4.0


PRESETS = bh.keys("fast", "default", "high")


@dataclass
class Result:
    preset: str
    error: str | None = None
    total_s: float | None = None  # the run's own total (its JSON summary)
    stage_s: dict[str, float] = field(default_factory=dict)
    stage_mb: dict[str, float] = field(default_factory=dict)
    counts: dict[str, dict[str, Any]] = field(default_factory=dict)
    registered: int | None = None
    rot_median_deg: float | None = None
    rot_max_deg: float | None = None
    pos_median_rel: float | None = None

    @property
    def peak_mb(self) -> float | None:
        return max(self.stage_mb.values()) if self.stage_mb else None

    def count(self, stage: str, key: str) -> Any:
        return self.counts.get(stage, {}).get(key)


def last_error(log_file: Path) -> str:
    """The last line of ``log_file`` that reads like an error (else its last line)."""
    lines = [ln.strip() for ln in log_file.read_text(errors="replace").splitlines() if ln.strip()]
    for ln in reversed(lines):
        if "error" in ln.lower() or "failed" in ln.lower():
            return ln[:200]
    return lines[-1][:200] if lines else "no output"


def read_info(ws: Path, res: Result, log_file: Path) -> None:
    """Per stage seconds, peak memory and key counts from ``mvs info WS --json``."""
    r = bh.run_mvs(["info", ws, "--json"], log_file)  # stderr into the log
    if r.returncode != 0:
        return
    for st in json.loads(r.stdout)["stages"]:
        if st.get("state") != "done" or "wall_time_s" not in st:
            continue
        res.stage_s[st["stage"]] = float(st["wall_time_s"])
        res.stage_mb[st["stage"]] = float(st["peak_memory_mb"])
        res.counts[st["stage"]] = dict(st.get("counts", {}))


def score_poses(ws: Path, res: Result) -> None:
    from mvs_cli.errors import UserInputError
    from mvs_cli.eval.sfm import compare_models
    from mvs_cli.io.colmap_model import load_model
    from mvs_cli.workspace import Workspace

    try:
        model = load_model(Workspace(ws).sparse_dir("native", 0))
        res.registered = model.num_reg_images()
        cmp = compare_models(load_model(GT), model)
    except UserInputError as e:
        res.error = (res.error + "; " if res.error else "") + f"poses: {e}"
        return
    res.rot_median_deg = cmp.pairs.rotation_median_deg
    res.rot_max_deg = cmp.pairs.rotation_max_deg
    res.pos_median_rel = cmp.position_median_rel


def bench_preset(preset: str, work: Path) -> Result:
    ws = work / f"ws_{preset}"
    log_file = work / "logs" / f"{preset}.log"
    log_file.parent.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(ws, ignore_errors=True)  # a fresh workspace, also with --keep
    res = Result(preset)
    log.info("%s: mvs run (log: %s)", preset, log_file)
    run = bh.run_mvs(["run", IMAGES, ws, "--preset", preset, "--no-report", "--json"], log_file)
    if run.returncode != 0:
        res.error = f"mvs run exited {run.returncode}: {last_error(log_file)}"
        log.warning("%s: %s", preset, res.error)
    else:
        res.total_s = float(json.loads(run.stdout)["total_s"])
    if (ws / "workspace.json").is_file():
        read_info(ws, res, log_file)
    if "sfm" in res.stage_s:
        score_poses(ws, res)
    log.info(
        "%s: total %s s, peak %s MB, rotation median %s deg",
        preset,
        bh.num(res.total_s, 1),
        bh.num(res.peak_mb, 0),
        bh.num(res.rot_median_deg),
    )
    return res


# ---- tables ---------------------------------------------------------------------------------


def _name(r: Result) -> str:
    return r.preset if r.error is None else f"{r.preset} (FAILED: {r.error.replace('|', '/')})"


def time_table(results: Sequence[Result], ref: Result | None) -> tuple[list[str], list[list]]:
    header = ["preset", *STAGES, "total s", "x default"]
    rows = [
        [
            _name(r),
            *(bh.num(r.stage_s.get(s), 1) for s in STAGES),
            bh.num(r.total_s, 1),
            bh.ratio(r.total_s, ref.total_s if ref else None),
        ]
        for r in results
    ]
    return header, rows


def memory_table(results: Sequence[Result], ref: Result | None) -> tuple[list[str], list[list]]:
    header = ["preset", *STAGES, "peak MiB", "x default"]
    rows = [
        [
            r.preset,
            *(bh.num(r.stage_mb.get(s), 0) for s in STAGES),
            bh.num(r.peak_mb, 0),
            bh.ratio(r.peak_mb, ref.peak_mb if ref else None),
        ]
        for r in results
    ]
    return header, rows


def quality_table(results: Sequence[Result]) -> tuple[list[str], list[list]]:
    header = [
        "preset",
        "keypoints / image",
        "registered",
        "rot. median deg",
        "rot. max deg",
        "position median / scene",
        "depth width px",
        "depth valid",
        "fused points",
        "mesh vertices",
        "mesh faces",
    ]

    def c(r: Result, stage: str, key: str, digits: int | None = None) -> str:
        v = r.count(stage, key)
        if v is None:
            return "–"
        return bh.num(float(v), digits) if digits is not None else str(v)

    rows = [
        [
            r.preset,
            c(r, "features", "keypoints_mean", 0),
            "–" if r.registered is None else f"{r.registered} / {c(r, 'sfm', 'images')}",
            bh.num(r.rot_median_deg),
            bh.num(r.rot_max_deg),
            bh.num(r.pos_median_rel, 4),
            c(r, "undistort", "max_width_px"),
            c(r, "depth", "mean_valid_fraction", 3),
            c(r, "fuse", "points"),
            c(r, "mesh", "vertices"),
            c(r, "mesh", "faces"),
        ]
        for r in results
    ]
    return header, rows


def verdicts(by: dict[str, Result]) -> list[tuple[str, str, bool]]:
    out = []
    d = by.get("default")

    def need(*names: str) -> bool:
        return all(n in by for n in names)

    def versus(a: float | None, b: float | None) -> str:
        return f"{bh.num(a, 1)} vs {bh.num(b, 1)} s (x{bh.ratio(a, b)})"

    if need("fast", "default"):
        f = by["fast"]
        ok = f.total_s is not None and d.total_s is not None and f.total_s < d.total_s
        out.append(
            (
                "fast: total time < default's",
                versus(f.total_s, d.total_s),
                ok,
            )
        )
    if need("high", "default"):
        h = by["high"]
        ok = (
            h.total_s is not None
            and d.total_s is not None
            and h.total_s < HIGH_MAX_RATIO * d.total_s
        )
        out.append(
            (
                f"high: total time < {HIGH_MAX_RATIO:g} x default's",
                versus(h.total_s, d.total_s),
                ok,
            )
        )
        hr, dr = h.rot_median_deg, d.rot_median_deg
        ok = hr is not None and dr is not None and hr <= dr
        out.append(
            (
                "high: relative rotation median <= default's",
                f"{bh.num(hr)} vs {bh.num(dr)} deg",
                ok,
            )
        )
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bh.add_common_arguments(p, [x.key for x in PRESETS], "presets")
    args = p.parse_args(argv)
    presets = [x.key for x in bh.chosen(p, args.presets, PRESETS, "preset(s)")]
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    if not IMAGES.is_dir() or not GT.is_dir():
        print(f"{FOUNTAIN} (images/, gt_colmap/) not found: nothing to measure", file=sys.stderr)
        return 1
    log.info("machine: %s", bh.machine_info())
    t0 = time.perf_counter()
    results = []
    with bh.work_folder(args.keep, "bench_presets.") as work:
        for name in presets:
            try:
                results.append(bench_preset(name, work))
            except Exception as e:  # a bug rather than the preset's failure: keep going
                log.exception("%s raised", name)
                results.append(Result(name, error=f"{type(e).__name__}: {e}"))
    minutes = (time.perf_counter() - t0) / 60
    by = {r.preset: r for r in results}
    ref = by.get("default")
    ref = ref if ref is not None and ref.error is None else None
    tables = [
        ("Wall seconds per stage and in total", time_table(results, ref)),
        ("Peak resident memory per stage (MiB) and the largest", memory_table(results, ref)),
        ("Poses against gt_colmap, and dense results", quality_table(results)),
    ]
    vs = verdicts(by)
    vt = bh.target_rows(vs)
    for title, (header, rows) in tables:
        print(f"\n{title}:\n{bh.text_table(header, rows)}")
    if vt:
        print("\n" + bh.text_table(bh.TARGET_HEADER, vt))
    for name, value, ok in vs:
        print(f"{bh.verdict(ok)}: {name}: {value}")
    command = " ".join(["python benchmarks/bench_presets.py", *(argv or sys.argv[1:])])
    sections = [
        SECTION_TITLE,
        "",
        f"`{command}` — `mvs run IMAGES WS --preset P --no-report` on `strecha_fountain-P11` "
        "(11 images 3072x2048), each preset once in a fresh workspace and its own process, "
        "measured in the same run; the stages' seconds and peak resident memory as `mvs info "
        "WS --json` reads them from `WS/workspace.json`; total: the run's own `total_s`; "
        "peak: the largest stage peak. Ratios are to `default` in the same run. See "
        "`benchmarks/bench_presets.py` for the protocol.",
        "",
        f"Machine: {bh.machine_info()}. Total benchmark time {minutes:.1f} min.",
        "",
    ]
    for title, (header, rows) in tables:
        sections += [f"{title}:", "", bh.md_table(header, rows), ""]
    sections += [
        "Poses: `compare_models(gt, WS/sparse/native/0)`; rotation: relative rotation error "
        "over image pairs (alignment-free); position: median camera position error after a "
        "robust similarity alignment, relative to the scene size. Dense: `depth valid` is the "
        "depth maps' mean valid fraction, `depth width px` the undistorted images' largest "
        "width.",
        "",
    ]
    if vt:
        sections += bh.targets_block(vt, echo=False)
    bh.write_section(args.out, "\n".join(sections), SECTION_TITLE, before=BEFORE_SECTION)
    none_failed = all(r.error is None for r in results)
    return 0 if none_failed and all(ok for _, _, ok in vs) else 1


if __name__ == "__main__":
    sys.exit(main())
