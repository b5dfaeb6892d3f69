"""Depth maps beside OpenMVS: ``mvs depth`` and OpenMVS 2.3's ``DensifyPointCloud`` on the
same undistorted images and cameras, in the same run.

Protocol, per dataset:

1. A workspace on the ground-truth cameras (features, match, ``sfm --known-poses GT``,
   undistort: ``WS/dense``, PINHOLE, largest side 1000 px by default): the sample scene
   ``still_life`` (``mvs_cli.sample.write_scene``, 640x480, ground-truth depth) and
   ``../shared/datasets/strecha_fountain-P11`` (11 views, 3072x2048 undistorted to 1000 px).
2. Ours: ``mvs_cli.stages.depth.run`` with the default settings on all cores (``--force``),
   timed as a whole (PatchMatch, filtering, worker start-up), after one untimed run on 3 views
   in the first dataset (numba's kernels compiled or loaded); then ``fuse`` for the points.
3. OpenMVS (``../shared/tools/openmvs``, see its README): ``WS/dense/sparse`` written as text
   by pycolmap, ``WS/dense/images`` linked beside it, ``InterfaceCOLMAP``, then
   ``DensifyPointCloud scene.mvs --resolution-level 0 --max-threads <os.cpu_count()>``
   (``--process-priority`` chosen so that it runs at our niceness: left to itself it lowers
   its own priority to nice 10). Its log gives the whole densification's time (``Densifying
   point-cloud completed``) and the fusion's (``Depth-maps fused and filtered``): the depth
   maps' time is the first less the second (estimation, the geometric-consistency passes and
   the depth-map filtering: what our depth stage does).
4. Coverage of a view: the fraction of its pixels with a depth; ours from the filtered maps
   (``Workspace.load_depth_map(name).depth > 0``), OpenMVS's from the ``depth<ID>.dmap`` files
   ``DensifyPointCloud`` leaves (``--remove-dmaps`` is 0 by default: the maps after its
   filtering, which is what its fusion reads); a view without a map counts 0. The mean over
   the views is the one the targets use; the number of fused points (our ``fused.ply``
   against OpenMVS's ``scene_dense.ply``) is reported beside it and decides nothing (the two
   fusions differ: a TSDF surface sampled at its voxels against OpenMVS's merged depths).
5. Accuracy where ground truth exists (the sample scene): per view, of each side's pixels with
   a depth and a truth, the fraction within 1 % of the truth (``mvs_cli.eval.depth``), and of
   the pixels with a truth, the fraction within 1 % (missing counted wrong); means over views.

Targets (PASS/FAIL; exit 1 when one fails), per dataset: our depth stage's seconds per view at
most 0.6 x OpenMVS's depth maps' seconds per view, and our mean coverage at least OpenMVS's.
Where the OpenMVS binaries or their libraries are absent, the section says so and the script
exits 0 without measuring anything.

Writes the section ``## Depth maps beside OpenMVS`` of ``BENCHMARKS.md``.

Usage::

    .venv/bin/python benchmarks/bench_openmvs.py [--parts sample,fountain] [--out BENCHMARKS.md]
        [--keep DIR] [--views N] [--max-image-size-px PX] [--openmvs-bin DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import re
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mvs_cli.config import CameraMode, load_config
from mvs_cli.eval.depth import DepthScore, load_gt_depth, score_depth
from mvs_cli.io import ply
from mvs_cli.pipeline.lifecycle import RunInputs
from mvs_cli.pipeline.runner import run_pipeline
from mvs_cli.sample import DEFAULT_SCENE, write_scene
from mvs_cli.stages import depth, fuse
from mvs_cli.workspace import Workspace

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)

log = logging.getLogger("bench_openmvs")

SECTION_TITLE = "## Depth maps beside OpenMVS"
FOUNTAIN = bh.dataset("strecha_fountain-P11")
OPENMVS_BIN = bh.TOOLS_ROOT / "openmvs" / "bin"
TOOLS = ("InterfaceCOLMAP", "DensifyPointCloud")
TIME_RATIO_TARGET = 0.6
TOLERANCE = "1%"  # the key of mvs_cli.eval.depth's 1 % tolerance


PARTS = bh.keys("sample", "fountain")


# ---- OpenMVS: presence, logs, depth maps ---------------------------------------------------


def openmvs_problem(bin_dir: Path) -> str | None:
    """Why the OpenMVS tools in ``bin_dir`` cannot run here (a tool or a library absent), or
    None when ``DensifyPointCloud --help`` prints its options."""
    for tool in TOOLS:
        if not os.access(bin_dir / tool, os.X_OK):
            return f"{bin_dir / tool} is absent or not executable"
    with tempfile.TemporaryDirectory(prefix="openmvs_help.") as tmp:  # it writes a log here
        try:
            r = subprocess.run(
                [str(bin_dir / "DensifyPointCloud"), "--help"],
                cwd=tmp,
                capture_output=True,
                text=True,
                timeout=120,
            )
        except (OSError, subprocess.TimeoutExpired) as e:
            return f"{bin_dir / 'DensifyPointCloud'} --help failed: {e}"
    if "Densify options" in r.stdout:  # it exits 1 after --help, as upstream does
        return None
    err = (r.stderr or r.stdout).strip().splitlines()
    why = err[-1] if err else f"exit status {r.returncode}, no output"
    return (
        f"`DensifyPointCloud --help` did not run ({why}); install the runtime libraries "
        "listed in ../shared/tools/openmvs/README.md"
    )


def parse_duration_s(text: str) -> float:
    """OpenMVS's durations (``50s500ms``, ``1m2s3ms``, ``229ms``, ``1h2m``) in seconds."""
    units = {"ms": 1e-3, "s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0}
    parts = re.findall(r"(\d+(?:\.\d+)?)(ms|d|h|m|s)", text)
    if not parts or "".join(n + u for n, u in parts) != text.strip():
        raise ValueError(f"{text!r} is not an OpenMVS duration")
    return sum(float(n) * units[u] for n, u in parts)


@dataclass
class DensifyLog:
    """What ``DensifyPointCloud``'s log and console say about its run (seconds)."""

    densify_s: float | None = None  # "Densifying point-cloud completed: N points (T)"
    fusion_s: float | None = None  # "Depth-maps fused and filtered: ... (T)"
    points: int | None = None
    phases: list[tuple[str, float]] = field(default_factory=list)  # console progress, 100 %

    @property
    def depth_maps_s(self) -> float | None:
        if self.densify_s is None or self.fusion_s is None:
            return None
        return self.densify_s - self.fusion_s


def parse_densify_log(log_text: str, console: str) -> DensifyLog:
    out = DensifyLog()
    m = re.search(r"Densifying point-cloud completed: (\d+) points \(([^)]+)\)", log_text)
    if m:
        out.points, out.densify_s = int(m.group(1)), parse_duration_s(m.group(2))
    m = re.search(r"Depth-maps fused and filtered:.*\(([^()]+)\)\s*$", log_text, re.MULTILINE)
    if m:
        out.fusion_s = parse_duration_s(m.group(1))
    # the console's progress lines end with "<what> N (100%, T)", separated by \r
    for what, t in re.findall(r"([A-Z][A-Za-z -]+?) \d+ \(100%, ([^)]+)\)", console):
        out.phases.append((what.strip(), parse_duration_s(t)))
    return out


DMAP_HEADER = struct.Struct("<2sBBIIIIff")  # name, type, padding, image w h, depth w h, range
HAS_NORMAL, HAS_CONF, HAS_VIEWS = 2, 4, 8


@dataclass(frozen=True)
class Dmap:
    image_name: str  # as the scene names it (``images/view_000.png``)
    image_size: tuple[int, int]  # (w, h)
    depth: np.ndarray  # (h, w) float32, 0 where there is none


def read_dmap(path: Path) -> Dmap:
    """An OpenMVS 2.3 depth map (``DepthData::Save``, ``ExportDepthDataRaw``): the header,
    the image name, the view IDs, K, R, C (doubles), then float32 depth, float32x3 normal,
    float32 confidence and 4 uint8 views per pixel, each when its flag is set. ValueError
    when the file is not one (later versions' quantized ``D2`` maps included)."""
    b = path.read_bytes()
    if len(b) < DMAP_HEADER.size:
        raise ValueError(f"{path}: {len(b)} bytes, shorter than a dmap header")
    magic, flags, _, iw, ih, dw, dh, _, _ = DMAP_HEADER.unpack_from(b, 0)
    if magic != b"DR" or not flags & 1:
        raise ValueError(f"{path}: magic {magic!r}, flags {flags}: not an OpenMVS 2.3 depth map")
    o = DMAP_HEADER.size
    (n_name,) = struct.unpack_from("<H", b, o)
    name = b[o + 2 : o + 2 + n_name].decode("utf-8", errors="replace")
    o += 2 + n_name
    (n_ids,) = struct.unpack_from("<I", b, o)
    o += 4 + 4 * n_ids + 21 * 8  # view IDs, K, R, C
    per_px = 4 + 12 * bool(flags & HAS_NORMAL) + 4 * bool(flags & HAS_CONF)
    per_px += 4 * bool(flags & HAS_VIEWS)
    if len(b) != o + per_px * dw * dh:
        raise ValueError(
            f"{path}: {len(b)} bytes, but its header ({dw}x{dh}, flags {flags}) says "
            f"{o + per_px * dw * dh}"
        )
    d = np.frombuffer(b, np.float32, dw * dh, o).reshape(dh, dw).copy()
    return Dmap(name, (iw, ih), d)


# ---- the two sides ---------------------------------------------------------------------------


@dataclass
class Timed:
    wall_s: float
    cpu_s: float  # ours (this process and its children)
    others_cpu_s: float  # what the machine's other processes used meanwhile


class Clock:
    def __enter__(self) -> Clock:
        self.t, self.c, self.m = time.perf_counter(), bh.cpu_s(), bh.machine_busy_s()
        return self

    def __exit__(self, *exc) -> None:
        wall, cpu = time.perf_counter() - self.t, bh.cpu_s() - self.c
        self.timed = Timed(wall, cpu, max(0.0, bh.machine_busy_s() - self.m - cpu))


@dataclass
class Side:
    """One engine on one dataset."""

    depth: Timed  # ours: the depth stage; OpenMVS: DensifyPointCloud as a whole
    depth_maps_s: float  # the depth maps' seconds (OpenMVS: from its log)
    fusion_s: float | None
    points: int | None
    coverage: dict[str, float]  # per view name: the fraction of its pixels with a depth
    scores: list[DepthScore] | None = None
    note: str = ""

    def mean_coverage(self) -> float:
        return float(np.mean(list(self.coverage.values()))) if self.coverage else 0.0


@dataclass
class Result:
    dataset: str
    views: int
    size: str
    ours: Side
    openmvs: Side
    phases: list[tuple[str, float]]
    nice: str


def oriented(images: Path, gt_model: Path, root: Path, max_size_px: int | None):
    """A workspace on the ground-truth cameras (one database camera per image), undistorted
    to ``max_size_px`` (None: the default, 1000 px)."""
    cfg = load_config()
    cfg = dataclasses.replace(
        cfg, features=dataclasses.replace(cfg.features, camera_mode=CameraMode.PER_IMAGE)
    )
    if max_size_px is not None:
        cfg = dataclasses.replace(
            cfg, undistort=dataclasses.replace(cfg.undistort, max_image_size_px=max_size_px)
        )
    ws = Workspace(root)
    run_pipeline(ws, cfg, images, until="undistort", inputs=RunInputs(known_poses=gt_model))
    return ws, cfg


def first_images(images: Path, n: int | None, out: Path) -> Path:
    """``images`` itself, or a copy of its first ``n`` images (by name) in ``out``."""
    if n is None:
        return images
    out.mkdir(parents=True, exist_ok=True)
    picked = sorted(p for p in images.iterdir() if p.suffix.lower() in (".png", ".jpg"))[:n]
    for p in picked:
        shutil.copy2(p, out / p.name)
    return out


def view_names(ws: Workspace) -> list[str]:
    rec = ws.load_dense_model("bench-openmvs")
    return sorted(img.name for img in rec.images.values())


def gt_scores(depths: dict[str, np.ndarray], gt_dir: Path | None) -> list[DepthScore] | None:
    if gt_dir is None:
        return None
    scores = []
    for name, d in depths.items():
        gt = gt_dir / f"{name}.npz"
        if gt.is_file():
            scores.append(score_depth(name, d, load_gt_depth(gt)))
    return scores or None


WARM_UP_VIEWS = 3  # enough for one view to be filtered against others
_WARM: list[bool] = []


def run_ours(ws: Workspace, cfg, names: list[str], gt_dir: Path | None) -> Side:
    if not _WARM:  # numba's kernels compiled (a fresh checkout) or loaded, untimed, once
        warm = bh.timed(lambda: depth.run(ws, cfg.depth, force=True, names=names[:WARM_UP_VIEWS]))
        log.info("warm-up (%d views, untimed): %.1f s", WARM_UP_VIEWS, warm.median)
        _WARM.append(True)
    with Clock() as clock:
        depth.run(ws, cfg.depth, force=True)
    fuse_s = bh.timed(lambda: fuse.run(ws, cfg.fuse, force=True)).median
    files = ws.depth_maps()
    depths = {n: ws.load_depth_map(n, maps=()).depth for n in names if n in files}
    coverage = {n: float((depths[n] > 0).mean()) if n in depths else 0.0 for n in names}
    return Side(
        clock.timed,
        clock.timed.wall_s,
        fuse_s,
        ply.read_header(ws.fused_cloud_path).num_vertices,
        coverage,
        gt_scores(depths, gt_dir),
    )


def priority_for(nice: int) -> int:
    """``DensifyPointCloud --process-priority`` that keeps it at about ``nice``: it sets an
    absolute niceness (-1, its default: 10; 0: 0)."""
    return -1 if nice >= 5 else 0


def thread_nice(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])
    except (OSError, IndexError, ValueError):
        return None


def run_openmvs(
    ws: Workspace, out: Path, bin_dir: Path, names: list[str], gt_dir: Path | None
) -> tuple[Side, list[tuple[str, float]], str]:
    import pycolmap

    if out.exists():
        shutil.rmtree(out)
    (out / "sparse").mkdir(parents=True)
    pycolmap.Reconstruction(str(ws.dense_sparse_dir)).write_text(str(out / "sparse"))
    (out / "images").symlink_to(ws.dense_images_dir.resolve(), target_is_directory=True)
    interface = [str(bin_dir / "InterfaceCOLMAP"), "-i", ".", "-o", "scene.mvs"]
    with open(out / "InterfaceCOLMAP.out", "w") as f:
        subprocess.run(
            [*interface, "--image-folder", "images"], cwd=out, stdout=f, stderr=f, check=True
        )
    our_nice = os.getpriority(os.PRIO_PROCESS, 0)
    cmd = [
        str(bin_dir / "DensifyPointCloud"),
        "scene.mvs",
        "--resolution-level",
        "0",
        "--max-threads",
        str(os.cpu_count() or 1),
        "--process-priority",
        str(priority_for(our_nice)),
    ]
    log.info("%s: %s", out, " ".join(cmd[1:]))
    their_nice = None
    with open(out / "DensifyPointCloud.out", "w") as f, Clock() as clock:
        proc = subprocess.Popen(cmd, cwd=out, stdout=f, stderr=subprocess.STDOUT)
        try:
            proc.wait(timeout=3)
        except subprocess.TimeoutExpired:
            their_nice = thread_nice(proc.pid)
        if proc.wait() != 0:
            raise RuntimeError(f"DensifyPointCloud exited {proc.returncode}: see {out}")
    logs = sorted(out.glob("DensifyPointCloud-*.log"), key=lambda p: p.stat().st_mtime)
    parsed = parse_densify_log(
        logs[-1].read_text(errors="replace") if logs else "",
        (out / "DensifyPointCloud.out").read_text(errors="replace"),
    )
    note = ""
    depth_maps_s = parsed.depth_maps_s
    if depth_maps_s is None:
        note = "its log gave no phase times: DensifyPointCloud's whole wall time"
        depth_maps_s = clock.timed.wall_s
    depths = {}
    for p in sorted(out.glob("depth*.dmap")):
        dm = read_dmap(p)
        depths[Path(dm.image_name).name] = dm.depth
    coverage = {n: float((depths[n] > 0).mean()) if n in depths else 0.0 for n in names}
    cloud = out / "scene_dense.ply"
    points = ply.read_header(cloud).num_vertices if cloud.is_file() else parsed.points
    side = Side(
        clock.timed,
        depth_maps_s,
        parsed.fusion_s,
        points,
        coverage,
        gt_scores({n: d for n, d in depths.items() if n in names}, gt_dir),
        note,
    )
    nice = f"ours {our_nice}, DensifyPointCloud {their_nice if their_nice is not None else '?'}"
    return side, parsed.phases, nice


def bench_dataset(
    key: str,
    images: Path,
    gt_model: Path,
    gt_dir: Path | None,
    work: Path,
    args: argparse.Namespace,
) -> Result:
    images = first_images(images, args.views, work / f"{key}_images")
    ws, cfg = oriented(images, gt_model, work / f"{key}_ws", args.max_image_size_px)
    names = view_names(ws)
    w, h = ws.load_undistorted_gray(names[0]).shape[::-1]
    log.info("%s: %d views, %dx%d; ours", key, len(names), w, h)
    ours = run_ours(ws, cfg, names, gt_dir)
    log.info("%s: ours %.1f s; OpenMVS", key, ours.depth.wall_s)
    theirs, phases, nice = run_openmvs(ws, work / f"{key}_openmvs", args.openmvs_bin, names, gt_dir)
    log.info("%s: OpenMVS %.1f s", key, theirs.depth.wall_s)
    return Result(key, len(names), f"{w}x{h}", ours, theirs, phases, nice)


def code_version() -> str:
    """Which mvs was measured: the checkout's commit, and whether ``mvs_cli/`` or ``configs/``
    held uncommitted changes (untracked files aside)."""
    try:
        head = subprocess.run(
            ["git", "-C", str(bh.REPO_ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        status = subprocess.run(
            ["git", "-C", str(bh.REPO_ROOT), "status", "--porcelain", "--", "mvs_cli", "configs"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.splitlines()
    except (OSError, subprocess.CalledProcessError):
        return "mvs from a folder that is not a git checkout"
    changed = [line for line in status if not line.startswith("??")]
    dirty = f", with uncommitted changes to {len(changed)} file(s)" if changed else ""
    return f"mvs at commit {head}{dirty}"


# ---- tables ----------------------------------------------------------------------------------


def _mean(scores: list[DepthScore] | None, what: str) -> float | None:
    if not scores:
        return None
    return float(np.mean([getattr(s, what)[TOLERANCE] for s in scores]))


MAIN_HEADER = [
    "dataset",
    "views",
    "size",
    "ours s / view",
    "OpenMVS s / view",
    "ratio",
    "ours coverage",
    "OpenMVS coverage",
    "ours acc 1 %",
    "OpenMVS acc 1 %",
    "ours within 1 %",
    "OpenMVS within 1 %",
    "ours fused pts",
    "OpenMVS fused pts",
]


def main_rows(results: Sequence[Result]) -> list[list[str]]:
    rows = []
    for r in results:
        o, t = r.ours, r.openmvs
        o_pv, t_pv = o.depth_maps_s / r.views, t.depth_maps_s / r.views
        rows.append(
            [
                r.dataset,
                str(r.views),
                r.size,
                bh.num(o_pv, 1),
                bh.num(t_pv, 1),
                bh.num(o_pv / t_pv, 2),
                bh.num(o.mean_coverage()),
                bh.num(t.mean_coverage()),
                bh.num(_mean(o.scores, "accuracy")),
                bh.num(_mean(t.scores, "accuracy")),
                bh.num(_mean(o.scores, "within")),
                bh.num(_mean(t.scores, "within")),
                str(o.points),
                str(t.points),
            ]
        )
    return rows


TIME_HEADER = [
    "dataset",
    "ours depth s",
    "ours CPU s",
    "ours fuse s",
    "OpenMVS depth maps s",
    "OpenMVS fusion s",
    "DensifyPointCloud wall s",
    "OpenMVS CPU s",
    "others' CPU s (ours / OpenMVS)",
    "coverage min / median / max (ours)",
    "(OpenMVS)",
]


def _spread(c: dict[str, float]) -> str:
    v = np.array(list(c.values()))
    return f"{v.min():.3f} / {np.median(v):.3f} / {v.max():.3f}"


def time_rows(results: Sequence[Result]) -> list[list[str]]:
    return [
        [
            r.dataset,
            bh.num(r.ours.depth.wall_s, 1),
            bh.num(r.ours.depth.cpu_s, 0),
            bh.num(r.ours.fusion_s, 1),
            bh.num(r.openmvs.depth_maps_s, 1),
            bh.num(r.openmvs.fusion_s, 1),
            bh.num(r.openmvs.depth.wall_s, 1),
            bh.num(r.openmvs.depth.cpu_s, 0),
            f"{r.ours.depth.others_cpu_s:.0f} / {r.openmvs.depth.others_cpu_s:.0f}",
            _spread(r.ours.coverage),
            _spread(r.openmvs.coverage),
        ]
        for r in results
    ]


def contention_text(r: Result) -> str:
    """How busy the machine was around each side, and the sides' CPU seconds compared (a
    figure that contention changes less than the wall time)."""
    o, t = r.ours.depth, r.openmvs.depth
    return (
        f"{r.dataset}: the machine's other processes used {o.others_cpu_s / o.wall_s:.1f} "
        f"cores on average during our depth stage, {t.others_cpu_s / t.wall_s:.1f} during "
        f"DensifyPointCloud; CPU seconds, ours / DensifyPointCloud's (its fusion included): "
        f"x{o.cpu_s / t.cpu_s:.2f}."
    )


def phase_text(r: Result) -> str:
    if not r.phases:
        return ""
    parts = ", ".join(f"{what} {s:.1f} s" for what, s in r.phases)
    return f"{r.dataset}: {parts}."


def verdicts(results: Sequence[Result]) -> list[tuple[str, str, bool]]:
    out = []
    for r in results:
        o_pv, t_pv = r.ours.depth_maps_s / r.views, r.openmvs.depth_maps_s / r.views
        ratio = o_pv / t_pv
        out.append(
            (
                f"{r.dataset}: depth stage s / view <= {TIME_RATIO_TARGET} x OpenMVS's",
                f"{o_pv:.1f} vs {t_pv:.1f} (x{ratio:.2f})",
                ratio <= TIME_RATIO_TARGET,
            )
        )
        oc, tc = r.ours.mean_coverage(), r.openmvs.mean_coverage()
        out.append(
            (
                f"{r.dataset}: mean per-view pixel coverage >= OpenMVS's",
                f"{oc:.3f} vs {tc:.3f}",
                oc >= tc,
            )
        )
    return out


# ---- command line ----------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bh.add_common_arguments(p, [x.key for x in PARTS], "parts")
    p.add_argument("--views", type=int, help="only the first N images of each dataset")
    p.add_argument("--max-image-size-px", type=int, help="undistorted largest side (default: 1000)")
    p.add_argument("--openmvs-bin", type=Path, default=OPENMVS_BIN, help="OpenMVS's bin/")
    args = p.parse_args(argv)
    parts = {x.key for x in bh.chosen(p, args.parts, PARTS, "part(s)")}
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger("mvs_cli").setLevel(logging.WARNING)
    t_start = time.perf_counter()
    load_start = os.getloadavg()[0]
    command = " ".join(["make bench-openmvs"] + list(argv if argv is not None else sys.argv[1:]))
    sections = [
        SECTION_TITLE,
        "",
        f"`{command}` — see `benchmarks/bench_openmvs.py` for the protocol.",
        "",
    ]
    problem = openmvs_problem(args.openmvs_bin)
    if problem is not None:
        log.warning("skipping the OpenMVS comparison: %s", problem)
        sections += [
            f"Machine: {bh.machine_info()}.",
            "",
            f"**Skipped**: {problem}. Nothing was measured.",
            "",
        ]
        bh.write_section(args.out, "\n".join(sections), SECTION_TITLE)
        return 0
    results: list[Result] = []
    skipped = []
    with bh.work_folder(args.keep, "bench_openmvs.") as work, bh.quiet_colmap(work / "logs"):
        if "sample" in parts:
            scene = write_scene(DEFAULT_SCENE, work / "sample_scene")
            results.append(
                bench_dataset(
                    DEFAULT_SCENE,
                    scene.out_dir / "images",
                    scene.out_dir / "gt" / "sparse",
                    scene.out_dir / "gt" / "depth",
                    work,
                    args,
                )
            )
        if "fountain" in parts and FOUNTAIN.is_dir():
            results.append(
                bench_dataset(
                    "fountain-P11",
                    FOUNTAIN / "images",
                    FOUNTAIN / "gt_colmap",
                    None,
                    work,
                    args,
                )
            )
        elif "fountain" in parts:
            log.warning("skipping fountain: %s is absent", FOUNTAIN)
            skipped.append(f"fountain-P11 skipped: {FOUNTAIN} is absent.")
    minutes = (time.perf_counter() - t_start) / 60
    sections += [
        f"Machine: {bh.machine_info()}; load average {load_start:.1f} at the start, "
        f"{os.getloadavg()[0]:.1f} at the end; {code_version()}; OpenMVS: "
        f"`{os.path.relpath(args.openmvs_bin, bh.REPO_ROOT)}`. "
        f"Total benchmark time {minutes:.1f} min.",
        "",
        *[s + "\n" for s in skipped],
    ]
    if results:
        rows = main_rows(results)
        trows = time_rows(results)
        notes = [f"{r.dataset}: {r.openmvs.note}" for r in results if r.openmvs.note]
        sections += [
            "Both engines on the same undistorted images and cameras (`WS/dense`, ground-truth "
            "poses), one after the other in the same run, each on all cores. Ours: the whole "
            "`depth` stage, default settings. OpenMVS: `DensifyPointCloud --resolution-level "
            "0`, its depth maps' time (estimation, geometric-consistency passes, depth-map "
            "filtering: the densification's time less the fusion's, from its log). Coverage "
            "(what the targets use): per view, the fraction of its pixels with a depth in the "
            "filtered maps (ours: `WS/depth/*.npz`; OpenMVS: the `depth*.dmap` it leaves), "
            "mean over views. Accuracy (ground truth only): of the pixels with a depth and a "
            "truth, the fraction within 1 % of it; within 1 %: of the pixels with a truth "
            "(missing counted wrong). Fused points: our `fused.ply` (TSDF surface) against "
            "`scene_dense.ply`; reported, not a target.",
            "",
            bh.table(MAIN_HEADER, rows),
            "",
            "Times (wall seconds unless said; CPU s: user + system of the engine's processes; "
            "others' CPU s: what the machine's other processes used meanwhile, the contention "
            "each side suffered):",
            "",
            bh.table(TIME_HEADER, trows),
            "",
            "Niceness: " + "; ".join(f"{r.dataset}: {r.nice}" for r in results) + ".",
            "",
            "Contention: " + " ".join(contention_text(r) for r in results),
            "",
        ]
        phases = [t for t in (phase_text(r) for r in results) if t]
        if phases:
            sections += [
                "DensifyPointCloud's phases (its console): " + " ".join(phases),
                "",
            ]
        if notes:
            sections += ["Notes: " + "; ".join(notes) + ".", ""]
    vt = bh.target_rows(verdicts(results))
    sections += bh.targets_block(vt)
    bh.write_section(args.out, "\n".join(sections), SECTION_TITLE)
    log.info("total %.1f min", minutes)
    return 0 if all(r[2] == "PASS" for r in vt) else 1


if __name__ == "__main__":
    sys.exit(main())
