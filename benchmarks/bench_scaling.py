"""Scaling of the depth stage over workers (local pool and Dask), and peak memory per stage
against the number of views.

1. Peak memory and time per stage: ``mvs run IMAGES WS --preset fast`` with
   ``--undistort-max-image-size-px 480`` (:data:`EXTRA`: depth maps at 480x360 instead of the
   preset's 640x480, so that the benchmark stays under about 20 minutes on 2 shared cores) and
   ``--no-report``, as a subprocess, on the first 5, 10 and 20 views of the sample scene
   ``still_life`` (written with ``mvs sample still_life DIR``; the images of each size copied
   into a folder of their own), and on the 29 images of ``../shared/datasets/opensfm_lund``
   (skipped, with a line saying so, when the folder is absent). Each stage's ``peak_memory_mb``
   and ``wall_time_s`` are read from ``WS/workspace.json`` (``stages.<name>``); a stage that
   fails is named in the table with its error, and the benchmark goes on. The resident set of
   a process that has only imported the libraries (``mvs_cli.cli``, pycolmap, OpenCV, numba;
   then open3d) is measured too, in a fresh process, as the floor under every figure (the peak
   while importing them, ``mvs_cli.memory.peak_memory``). The
   stages of ``mvs run`` share one process, so fuse and mesh are also rerun alone, each in a
   fresh process (``mvs fuse WS --force``, then ``mvs mesh WS --force``).
2. Scaling of the depth stage: on the workspace of the largest sample size (features..undistort
   done once, by step 1, so numba's kernels are compiled and cached), ``mvs depth WS --force``
   with the local pool at 1 and 2 workers (``--num-workers 1`` / ``2``) and on a Dask
   LocalCluster of 1 and 2 workers (``--dask-workers N --num-workers N``: the same number of
   kernel threads per task as the local run of that size), each as a subprocess, timed from
   outside (Python's start-up and, for Dask, the cluster's start included) and by the stage
   itself (``wall_time_s``). Every run's depth maps (``Workspace.load_depth_map``: depth,
   normal and confidence) are compared bit for bit with those of the local 1-worker run.
   ``--repeats N`` runs each executor N times (ABCD, DCBA, ...). Each run's CPU seconds (the
   command and its workers) and the CPU seconds the machine's other processes used meanwhile
   (``/proc/stat``) are recorded: on a shared machine the second says how much the times
   suffered.

Writes the section ``## Scaling and memory`` of ``BENCHMARKS.md``.

Usage: python benchmarks/bench_scaling.py [--out BENCHMARKS.md] [--keep DIR] [--sizes 5,10,20]
    [--no-lund] [--no-scaling] [--repeats N]
    (with --keep, a scene already written in DIR/scene is reused; the workspaces are redone)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)

SECTION_TITLE = "## Scaling and memory"
SCENE = "still_life"
PRESET = "fast"
EXTRA = ["--undistort-max-image-size-px", "480"]  # depth maps at 480x360 (see the docstring)
SIZES = (5, 10, 20)
LUND = bh.dataset("opensfm_lund/images")
STAGES = bh.STAGES
RUNS = (  # label, options of `mvs depth WS --force`
    ("local pool, 1 worker", ["--num-workers", "1"]),
    ("local pool, 2 workers", ["--num-workers", "2"]),
    ("Dask LocalCluster, 1 worker", ["--dask-workers", "1", "--num-workers", "1"]),
    ("Dask LocalCluster, 2 workers", ["--dask-workers", "2", "--num-workers", "2"]),
)
MAPS = ("depth", "normal", "confidence")
OWN_PROCESS = ("fuse", "mesh")  # stages rerun in a fresh process (nothing runs after them)
GROWTH_MIN_MB = 25.0  # a stage "grows" when 5 -> largest size adds more than this and 10 %

BASELINE_CHILD = r"""
import json
from mvs_cli.memory import peak_memory
with peak_memory() as libs:
    import mvs_cli.cli, pycolmap, cv2, numba, numpy
with peak_memory() as with_open3d:
    from mvs_cli.o3d import open3d  # with the libusb its wheel needs, as mvs imports it
    open3d()
print(json.dumps({"libs": libs.peak_mb, "with_open3d": with_open3d.peak_mb}))
"""


def log(msg: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} bench_scaling: {msg}", flush=True)


def mvs(args: list[str], log_file: Path) -> dict[str, Any]:
    """``mvs ARGS`` as a subprocess, its output into ``log_file``: exit status ``rc``, wall
    seconds, its CPU seconds (its worker processes included) and the CPU seconds the other
    processes of the machine spent meanwhile (``others_cpu_s``: the contention)."""
    r = bh.run_mvs(args, log_file, capture=False, append=False)
    return {
        "rc": r.returncode,
        "wall_s": r.wall_s,
        "cpu_s": r.cpu_s,
        "others_cpu_s": r.others_cpu_s,
    }


def last_error(log_file: Path) -> str:
    lines = [ln.strip() for ln in log_file.read_text(errors="replace").splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("Error")]
    text = errors[-1] if errors else (lines[-1] if lines else "no output")
    return text if len(text) <= 160 else text[:157] + "..."


def tree_mb(path: Path) -> float:
    if path.is_file():
        return path.stat().st_size / 1e6
    if not path.is_dir():
        return 0.0
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


def manifest(ws: Path) -> dict[str, Any]:
    path = ws / "workspace.json"
    return json.loads(path.read_text())["stages"] if path.is_file() else {}


def make_scene(folder: Path, log_dir: Path) -> tuple[Path, str]:
    images = folder / "images"
    if images.is_dir() and any(images.iterdir()):
        return images, "reused"
    r = mvs(["sample", SCENE, str(folder)], log_dir / "sample.log")
    if r["rc"] != 0:
        raise SystemExit(f"mvs sample failed ({r['rc']}); see {log_dir / 'sample.log'}")
    return images, f"{r['wall_s']:.0f} s"


def first_views(images: Path, n: int, folder: Path) -> Path:
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    files = sorted(p for p in images.iterdir() if p.is_file())
    if len(files) < n:
        raise SystemExit(f"{images} holds {len(files)} images, fewer than {n}")
    for p in files[:n]:
        shutil.copy2(p, folder / p.name)
    return folder


def baseline_mb() -> dict[str, float]:
    r = bh.run_command([sys.executable, "-c", BASELINE_CHILD])
    if r.returncode != 0:
        raise SystemExit(f"the baseline process failed ({r.returncode})")
    return json.loads(r.stdout.strip().splitlines()[-1])


# ---- 1. memory per stage against the number of views ----------------------------------------
def pipeline_run(label: str, images: Path, ws: Path, log_dir: Path) -> dict[str, Any]:
    shutil.rmtree(ws, ignore_errors=True)
    n_images = sum(1 for p in images.iterdir() if p.is_file())
    log_file = log_dir / f"run_{ws.name}.log"
    args = ["run", str(images), str(ws), "--preset", PRESET, "--no-report", *EXTRA]
    run = mvs(args, log_file)
    rc, wall = run["rc"], run["wall_s"]
    stages = manifest(ws)
    failed = None
    if rc != 0:
        missing = [s for s in STAGES if s not in stages]
        failed = (missing[0] if missing else "?", last_error(log_file))
    res = {
        "label": label,
        "images": n_images,
        "ws": ws,
        "rc": rc,
        "wall_s": wall,
        "others_cpu_s": run["others_cpu_s"],
        "stages": stages,
        "failed": failed,
        "database_mb": tree_mb(ws / "database.db"),
        "depth_mb": tree_mb(ws / "depth"),
        "depth_raw_mb": tree_mb(ws / "depth_raw"),
        "dense_images_mb": tree_mb(ws / "dense" / "images"),
        "fused_mb": tree_mb(ws / "fused"),
    }
    peaks = {s: stages[s].get("peak_memory_mb") for s in STAGES if s in stages}
    log(f"{label}: rc {rc}, {wall:.0f} s, peaks {peaks}" + (f", failed {failed}" if failed else ""))
    return res


def own_process(res: dict[str, Any], log_dir: Path) -> None:
    """``mvs fuse WS --force`` then ``mvs mesh WS --force``, each in a fresh process: the
    peaks of those stages without what earlier stages of ``mvs run`` left in the process."""
    res["own"] = {}
    for stage in OWN_PROCESS:
        if stage not in res["stages"]:
            return
        log_file = log_dir / f"{stage}_{res['ws'].name}.log"
        run = mvs([stage, str(res["ws"]), "--force"], log_file)
        if run["rc"] != 0:
            log(f"{res['label']}: mvs {stage} --force failed: {last_error(log_file)}")
            return
        res["own"][stage] = manifest(res["ws"])[stage]
        log(f"{res['label']}: {stage} in its own process: {res['own'][stage]['peak_memory_mb']} MB")


def cell(res: dict[str, Any], stage: str, key: str, fmt: str) -> str:
    rec = res["stages"].get(stage)
    if rec is not None and rec.get(key) is not None:
        return format(rec[key], fmt)
    if res["failed"] and res["failed"][0] == stage:
        return "failed"
    return "–"


def count(res: dict[str, Any], stage: str, key: str) -> Any:
    return res["stages"].get(stage, {}).get("counts", {}).get(key)


def growth(results: list[dict[str, Any]], peak: Any) -> str:
    """Does a stage's peak (``peak(result)``, None where absent) grow with the views?"""
    pts = [(r["images"], peak(r)) for r in results if peak(r) is not None]
    if len(pts) < 2:
        return "–"
    (n0, m0), (n1, m1) = pts[0], pts[-1]
    slope = np.polyfit([p[0] for p in pts], [p[1] for p in pts], 1)[0] if len(pts) > 2 else 0
    delta = m1 - m0
    if delta > max(GROWTH_MIN_MB, 0.1 * m0):
        per_view = slope if len(pts) > 2 else delta / (n1 - n0)
        return f"yes: +{delta:.0f} MB from {n0} to {n1} views ({per_view:.1f} MB/view)"
    return f"no: {delta:+.0f} MB from {n0} to {n1} views"


def stage_peak(stage: str, own: bool = False) -> Any:
    def peak(r: dict[str, Any]) -> float | None:
        rec = (r.get("own", {}) if own else r["stages"]).get(stage)
        return None if rec is None else rec.get("peak_memory_mb")

    return peak


# ---- 2. scaling of the depth stage ----------------------------------------------------------
def load_maps(ws_root: Path) -> dict[str, dict[str, np.ndarray]]:
    from mvs_cli.workspace import Workspace

    ws = Workspace(ws_root)
    out = {}
    for name in sorted(ws.depth_maps()):
        dm = ws.load_depth_map(name, maps=("normal", "confidence"))
        out[name] = {k: np.asarray(getattr(dm, k)) for k in MAPS}
    return out


def compare_maps(ref: dict[str, dict[str, np.ndarray]], got: dict[str, dict[str, np.ndarray]]):
    """(views bit-identical to ``ref`` in all of MAPS, views compared, largest |depth diff|)."""
    same, worst = 0, 0.0
    for name, r in ref.items():
        g = got.get(name)
        if g is None:
            worst = float("inf")
            continue
        equal = all(
            r[k].shape == g[k].shape
            and r[k].dtype == g[k].dtype
            and r[k].tobytes() == g[k].tobytes()
            for k in MAPS
        )
        same += equal
        if not equal and r["depth"].shape == g["depth"].shape:
            worst = max(worst, float(np.nanmax(np.abs(r["depth"] - g["depth"]))))
    extra = len(set(got) - set(ref))
    return same, len(ref) + extra, worst


def scaling_runs(ws: Path, log_dir: Path, repeats: int) -> list[dict[str, Any]]:
    """Every executor of RUNS ``repeats`` times (ABCD, DCBA, ...): a row per executor with its
    runs' times; each run's maps are compared with the first local 1-worker run's."""
    rows = [{"label": label, "opts": opts, "runs": [], "failed": None} for label, opts in RUNS]
    ref = None
    for k in range(repeats):
        order = list(range(len(RUNS))) if k % 2 == 0 else list(range(len(RUNS)))[::-1]
        for i in order:
            row = rows[i]
            log_file = log_dir / f"depth_{i}_{k}.log"
            run = mvs(["depth", str(ws), "--force", *row["opts"]], log_file)
            if run["rc"] != 0:
                row["failed"] = last_error(log_file)
                log(f"{row['label']}: failed: {row['failed']}")
                continue
            rec = manifest(ws)["depth"]
            maps = load_maps(ws)
            if ref is None and i == 0:
                ref = maps
            same, total, worst = compare_maps(ref, maps) if ref is not None else (0, len(maps), 0)
            run.update(
                stage_s=rec["wall_time_s"],
                s_per_view=rec["counts"].get("s_per_view"),
                views=rec["counts"]["views"],
                peak_mb=rec.get("peak_memory_mb"),
                same=same,
                total=total,
                worst=worst,
            )
            row["runs"].append(run)
            log(
                f"{row['label']}: {run['wall_s']:.1f} s (stage {run['stage_s']:.1f} s, CPU "
                f"{run['cpu_s']:.0f} s, others' CPU {run['others_cpu_s']:.0f} s), "
                f"{same}/{total} maps identical to the local 1-worker run"
            )
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bh.add_common_arguments(ap, keep_help="keep the scene and workspaces in this folder")
    ap.add_argument(
        "--sizes",
        default=",".join(map(str, SIZES)),
        help="views of the sample scene, comma-separated (default %(default)s)",
    )
    ap.add_argument("--no-lund", action="store_true", help="leave out the Lund images")
    ap.add_argument("--no-scaling", action="store_true", help="leave out the depth scaling")
    ap.add_argument(
        "--repeats", type=int, default=1, help="runs of each executor (default %(default)s)"
    )
    args = ap.parse_args()
    sizes = sorted({int(s) for s in args.sizes.split(",") if s.strip()})
    t_start = time.perf_counter()
    load_start = os.getloadavg()
    with bh.work_folder(args.keep, "bench-scaling-") as root:
        logs = root / "logs"
        logs.mkdir(exist_ok=True)
        log(f"machine: {bh.machine_info()}; load {load_start}; work in {root}")
        base = baseline_mb()
        log(f"baseline resident set: {base}")
        images, scene_note = make_scene(root / "scene", logs)
        log(f"scene: {images} ({scene_note})")

        # 1. peak memory per stage against the number of views
        results = []
        for n in sizes:
            folder = first_views(images, n, root / f"views_{n}")
            results.append(pipeline_run(f"{n} views", folder, root / f"ws_{n}", logs))
        lund = None
        lund_note = ""
        if args.no_lund:
            lund_note = "Lund left out (`--no-lund`)."
        elif not LUND.is_dir():
            lund_note = f"Lund skipped: {LUND} is absent (it lives outside the repository)."
        else:
            lund = pipeline_run("Lund", LUND, root / "ws_lund", logs)
        if lund_note:
            log(lund_note)
        for res in results + ([lund] if lund else []):
            own_process(res, logs)

        # 2. scaling of the depth stage, on the largest sample size's workspace
        scaling: list[dict[str, Any]] = []
        scaling_ws = results[-1]["ws"]
        if not args.no_scaling:
            if results[-1]["failed"] or "undistort" not in results[-1]["stages"]:
                raise SystemExit(f"the {results[-1]['label']} run failed: no depth scaling")
            scaling = scaling_runs(scaling_ws, logs, max(1, args.repeats))
        scaling_views = results[-1]["images"]
        und = results[-1]["stages"].get("undistort", {}).get("counts", {})
    total_min = (time.perf_counter() - t_start) / 60
    load_end = os.getloadavg()

    # ---- tables
    columns = results + ([lund] if lund else [])
    head = [f"{r['label']}" for r in columns]
    mem_rows = [
        [f"`{s}`"]
        + [cell(r, s, "peak_memory_mb", ".0f") for r in columns]
        + [growth(results, stage_peak(s))]
        for s in STAGES
    ]
    for s in OWN_PROCESS:
        peaks = [stage_peak(s, own=True)(r) for r in columns]
        if any(v is not None for v in peaks):
            mem_rows.append(
                [f"`{s}`, own process (`mvs {s} WS --force`)"]
                + ["–" if v is None else f"{v:.0f}" for v in peaks]
                + [growth(results, stage_peak(s, own=True))]
            )
    time_rows = [[f"`{s}`"] + [cell(r, s, "wall_time_s", ".1f") for r in columns] for s in STAGES]
    time_rows.append(["**`mvs run`, wall**"] + [f"{r['wall_s']:.0f}" for r in columns])
    time_rows.append(
        ["other processes' CPU s meanwhile"] + [f"{r['others_cpu_s']:.0f}" for r in columns]
    )

    def c(r, stage, key, fmt="{}"):
        v = count(r, stage, key)
        return "–" if v is None else fmt.format(v)

    def mb_per(r, total_key, n_key):
        v = r[total_key]
        n = count(r, "depth", "views") if n_key == "depth" else r["images"]
        return f"{v:.1f} ({v / n:.2f}/view)" if n else f"{v:.1f}"

    def bytes_per_voxel(r):
        mbv, vox = count(r, "fuse", "volume_mb"), count(r, "fuse", "voxels")
        return "–" if not mbv or not vox else f"{mbv * 1e6 / vox:.1f}"

    count_rows = [
        ["images"] + [str(r["images"]) for r in columns],
        ["registered views / sparse points"]
        + [f"{c(r, 'sfm', 'registered_images')} / {c(r, 'sfm', 'points3D')}" for r in columns],
        ["verified pairs / matched pairs"]
        + [
            f"{c(r, 'match', 'verified_pairs')} / {c(r, 'match', 'matched_pairs')}" for r in columns
        ],
        ["keypoints (total)"] + [c(r, "features", "keypoints_total") for r in columns],
        ["depth views (size px)"]
        + [
            f"{c(r, 'depth', 'views')} ({c(r, 'undistort', 'max_width_px')}x"
            f"{c(r, 'undistort', 'max_height_px')})"
            for r in columns
        ],
        ["fuse: blocks / voxels"]
        + [f"{c(r, 'fuse', 'blocks')} / {c(r, 'fuse', 'voxels')}" for r in columns],
        ["fuse: `volume_mb` / bytes per voxel"]
        + [f"{c(r, 'fuse', 'volume_mb')} / {bytes_per_voxel(r)}" for r in columns],
        ["fuse: voxel size"] + [c(r, "fuse", "voxel_size") for r in columns],
        ["mesh: vertices / faces"]
        + [f"{c(r, 'mesh', 'vertices')} / {c(r, 'mesh', 'faces')}" for r in columns],
        ["`dense/images/` MB"] + [mb_per(r, "dense_images_mb", "images") for r in columns],
        ["`database.db` MB"] + [mb_per(r, "database_mb", "images") for r in columns],
        ["`depth/` MB (filtered maps, previews)"]
        + [mb_per(r, "depth_mb", "depth") for r in columns],
        ["`depth_raw/` MB (uncompressed raw maps)"]
        + [mb_per(r, "depth_raw_mb", "depth") for r in columns],
        ["`fused/` MB (volume, points)"] + [f"{r['fused_mb']:.1f}" for r in columns],
    ]
    failures = [
        f"{r['label']}: `{r['failed'][0]}` failed: {r['failed'][1]}" for r in columns if r["failed"]
    ]

    def each(runs: list[dict[str, Any]], key: str, fmt: str = ".1f") -> str:
        return " / ".join(format(r[key], fmt) for r in runs)

    scale_rows = []
    ref_runs = scaling[0]["runs"] if scaling else []
    ref_wall = min((r["wall_s"] for r in ref_runs), default=None)
    ref_stage = min((r["stage_s"] for r in ref_runs), default=None)
    compared = 0  # runs other than the reference
    identical_runs = 0
    for i, row in enumerate(scaling):
        cmd = f"`mvs depth WS --force {' '.join(row['opts'])}`"
        runs = row["runs"]
        if not runs or ref_wall is None:
            scale_rows.append([row["label"], cmd, "failed", *["–"] * 5, row["failed"] or "–", "–"])
            continue
        checked = runs[1:] if i == 0 else runs  # the first local 1-worker run is the reference
        compared += len(checked)
        identical_runs += sum(r["same"] == r["total"] for r in checked)
        if checked:
            same, total = sum(r["same"] for r in checked), sum(r["total"] for r in checked)
            ident = f"{same}/{total}"
            worst = max(r["worst"] for r in checked)
            if same != total:
                ident += f" (largest depth difference {worst:.3g})"
        else:
            ident = "(the reference)"
        if row["failed"]:
            ident += f"; a run failed: {row['failed']}"
        best_wall, best_stage = min(r["wall_s"] for r in runs), min(r["stage_s"] for r in runs)
        scale_rows.append(
            [
                row["label"],
                cmd,
                each(runs, "wall_s"),
                each(runs, "stage_s"),
                each(runs, "cpu_s", ".0f"),
                each(runs, "others_cpu_s", ".0f"),
                " / ".join(str(r["s_per_view"]) for r in runs),
                f"{ref_wall / best_wall:.2f} ({ref_stage / best_stage:.2f})",
                ident,
                each(runs, "peak_mb", ".0f"),
            ]
        )
    repeats = max((len(row["runs"]) for row in scaling), default=0)

    cores = os.cpu_count()
    parts = [
        SECTION_TITLE,
        "",
        "`python benchmarks/bench_scaling.py` (`make bench-scaling`) — every `mvs` command a "
        f"subprocess, preset `{PRESET}` with `{' '.join(EXTRA)}` (depth maps at 480x360 instead "
        "of the preset's 640x480, so that the benchmark stays under about 20 minutes). Times "
        f"are wall seconds on a shared {cores}-core machine (another engineer's jobs ran beside "
        f"it: load average {load_start[0]:.1f} at the start, {load_end[0]:.1f} at the end), "
        "measured in the same run; compare ratios, not absolute times.",
        "",
        f"Machine: {bh.machine_info()}. Total benchmark time {total_min:.1f} min.",
        "",
    ]
    if scaling:
        parts += [
            f"### Depth stage over workers ({scaling_views} views of `{SCENE}`, "
            f"{und.get('max_width_px')}x{und.get('max_height_px')})",
            "",
            "The workspace of the "
            f"{scaling_views}-view run below (features..undistort done once), then `mvs depth "
            f"WS --force` with each executor, {repeats} time(s) each"
            + (
                " (in the order ABCD, DCBA, ...; the figures of its runs separated by /)"
                if repeats > 1
                else ""
            )
            + ". `--num-workers N` with `--dask-workers N` gives each task the same kernel "
            f"threads as the local run of that size ({cores} // N numba threads). CPU s: "
            "user + system seconds of the command and its workers; others' CPU s: what the "
            "machine's other processes used meanwhile (`/proc/stat`), the contention the "
            "times suffered. Speed-up: the local 1-worker run's wall time over the run's "
            "(best of each; in brackets: of the stage's own `wall_time_s`, without Python's "
            "start-up or the cluster's). Identical: views whose depth, normal and confidence "
            "arrays (`Workspace.load_depth_map`) are bit for bit those of the first local "
            "1-worker run. Recorded peak: the depth stage's `peak_memory_mb`; with Dask it is "
            "the client process only (the LocalCluster's workers are still alive when the "
            "stage ends, so "
            "`RUSAGE_CHILDREN` does not see them).",
            "",
            bh.md_table(
                [
                    "executor",
                    "command",
                    "wall s",
                    "stage s",
                    "CPU s",
                    "others' CPU s",
                    "s/view (pass 1)",
                    "speed-up vs local 1",
                    "views identical to local 1",
                    "recorded peak MB",
                ],
                scale_rows,
            ),
            "",
            f"{identical_runs} of the {compared} runs compared gave depth maps bit-identical "
            "to the local 1-worker run's on every view.",
            "",
        ]
    parts += [
        "### Peak memory per stage against the number of views",
        "",
        "`mvs run IMAGES WS --preset fast "
        f"{' '.join(EXTRA)} --no-report` on the first {', '.join(map(str, sizes))} views of "
        f"`{SCENE}` (640x480 PNG; each size's images copied into a folder of their own)"
        + (" and on the 29 Lund images (1024x768 JPG)" if lund else "")
        + ", local pool (all cores). Each stage's `peak_memory_mb` from `WS/workspace.json`: "
        "the kernel's high-water mark of the `mvs` process (`VmHWM`), reset at the start of "
        "each stage by writing 5 to `/proc/self/clear_refs` (`mvs_cli/memory.py`), or the "
        "largest ended child process (`RUSAGE_CHILDREN`, the depth stage's pool workers) when "
        "that grew during the stage: the larger of the parent and its largest worker, not "
        "their sum (with 2 workers the machine holds the parent and 2 workers at once). Every "
        "figure includes the libraries a process holds: a fresh process that has imported "
        f"`mvs_cli.cli`, pycolmap, OpenCV and numba holds {base['libs']:.0f} MB, "
        f"{base['with_open3d']:.0f} MB once open3d is imported too (fuse, mesh). The stages "
        "of `mvs run` share one process, so a stage's peak starts from what the process holds "
        "when it starts (the libraries earlier stages imported, memory they left allocated): "
        "the rows `own process` rerun fuse and mesh alone, each in a fresh process (`mvs fuse "
        "WS --force`, then `mvs mesh WS --force`)"
        + (
            f"; the depth stage alone in a fresh process, in-process with {cores} kernel threads "
            f"(the local 1-worker run above, {scaling_views} views): "
            f"{scaling[0]['runs'][0]['peak_mb']:.0f} MB"
            if scaling and scaling[0]["runs"]
            else ""
        )
        + ".",
        "",
    ]
    if lund_note:
        parts += [lund_note, ""]
    parts += [
        "Peak MB:",
        "",
        bh.md_table(["stage", *head, f"grows with views ({sizes[0]} -> {sizes[-1]})?"], mem_rows),
        "",
        "Wall seconds of each stage (`wall_time_s`):",
        "",
        bh.md_table(["stage", *head], time_rows),
        "",
        "What each run held:",
        "",
        bh.md_table(["", *head], count_rows),
        "",
    ]
    if failures:
        parts += ["Failures (the table shows `failed`; later stages did not run):", ""]
        parts += [f"- {f}" for f in failures] + [""]
    section = "\n".join(parts)
    print()
    print(bh.text_table(["stage", *head, "grows?"], mem_rows))
    if scale_rows:
        print()
        print(
            bh.text_table(
                [
                    "executor",
                    "cmd",
                    "wall",
                    "stage",
                    "CPU",
                    "others",
                    "s/v",
                    "speed-up",
                    "same",
                    "MB",
                ],
                scale_rows,
            )
        )
    bh.write_section(args.out, section, SECTION_TITLE)
    return 0


if __name__ == "__main__":
    sys.exit(main())
