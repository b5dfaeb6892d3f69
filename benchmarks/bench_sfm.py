"""Orientation: ``mvs sfm`` with the ``native`` engine against the ``pycolmap`` and ``global``
engines.

The engines (``mvs_cli.config.SfmEngine``): ``native`` (ours), ``pycolmap`` (COLMAP's incremental
mapper, a reference) and ``global`` (pycolmap's global mapper, GLOMAP's method, a second
reference). A run that finds no model (e.g. the global mapper raising ``UserInputError`` "found
no model") counts 0 registered, with the reason in the "every run" table.

For each dataset (the sample scene is generated; the others are under ``../shared/datasets``
and skipped, with the reason, when absent):

1. a workspace with the project's ``features`` + ``match`` stages (preset ``default``; fountain
   at largest side 1536), made once;
2. for each engine (native, pycolmap, global): ``mvs_cli.stages.sfm.run(..., force=True)`` 5
   times (temple and dino 9, fountain 3; ``--runs`` for all) with seeds 0, 1, ... (the same runs
   and seeds for every engine; the engines take turns: native, pycolmap, global with seed 0,
   then with seed 1, ...; each engine runs once untimed on the first dataset before, so that
   imports and first-call set-up stay out of the timings); per run the largest model's
   registered images, points, mean reprojection error and wall time, and where a ground truth
   exists ``mvs_cli.eval.sfm.compare_models(gt, model)``: alignment-free relative rotation
   errors (median and max over image pairs, degrees) and the relative pose AUC@5deg;
3. where a ground truth exists and the dataset asks for it, the same on a second workspace
   whose ``features`` stage is given the ground-truth intrinsics (PINHOLE, kept fixed by
   ``sfm``), as many runs (``--runs-known``).

Targets (PASS/FAIL; exit status 1 when one fails); "references" are pycolmap and global:

1. native registers at least as many images as the better reference on every dataset and
   intrinsics mode: native's fewest over runs >= the largest, over both references, of their
   most over runs;
2. native median relative rotation error (the table's ``rot_median_deg``: alignment-free
   relative rotation error, median over pairs, then median over runs) <= the better
   reference's (the lower of pycolmap's and global's, among references that registered at
   least 2 images in a run) + 0.05 deg, on every dataset with a ground truth, self-calibrated
   and with known intrinsics (passes when no reference qualifies and native has a value);
3. known intrinsics on fountain: native median relative rotation error < 0.1 deg;
4. native/pycolmap ratio of the median sfm wall time <= 1.0 on every dataset;
5. lund: native registers all 29 images in one model (the largest) in every run.

Reported, not a target ("like for like"): where a reference registered fewer images than
native, both once more on a workspace of only the images that reference registered, so that
their rotation errors are measured on the same images.

The results are printed and written to the section ``## Orientation (sfm)`` of
``BENCHMARKS.md`` (the rest of the file is kept).

Usage::

    .venv/bin/python benchmarks/bench_sfm.py [--datasets sample,temple,fountain] [--runs N]
        [--runs-known N] [--out BENCHMARKS.md] [--keep DIR]
"""

from __future__ import annotations

import argparse
import logging
import math
import shutil
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from mvs_cli.config import load_config
from mvs_cli.errors import UserInputError
from mvs_cli.eval.sfm import compare_models
from mvs_cli.images import scan_images
from mvs_cli.io.colmap_model import load_model
from mvs_cli.pipeline.runner import run_pipeline
from mvs_cli.sample import DEFAULT_SCENE, write_scene
from mvs_cli.stages import sfm
from mvs_cli.workspace import Workspace

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)

log = logging.getLogger("bench_sfm")

SECTION_TITLE = "## Orientation (sfm)"
ENGINES = ("native", "pycolmap", "global")
REFERENCES = ENGINES[1:]  # the engines native is measured against
AUC_DEG = 5
LUND_MIN_REGISTERED = 29  # target 5: all of lund's images
ROT_TOLERANCE_DEG = 0.05  # target 2: native <= the better reference + this
KNOWN_FOUNTAIN_MAX_DEG = 0.1  # target 3
TIME_RATIO_MAX = 1.0  # target 4: native / pycolmap


@dataclass(frozen=True)
class DatasetSpec:
    """One benchmark dataset: where its images and ground truth are and how it is run."""

    key: str  # short name used on the command line
    image_rel: str | None  # image folder relative to harness.DATASETS_ROOT; None = generated sample
    gt_rel: str | None  # ground-truth COLMAP model relative to harness.DATASETS_ROOT; None = none
    max_image_size_px: int | None = None  # features' largest side; None = preset default
    known: bool = False  # also run with the ground-truth intrinsics
    min_registered: int | None = None  # target 5: native registers >= this in every run
    # sfm runs per engine (``--runs`` overrides): 5, so that the short runs of the small
    # datasets give their time ratio from more samples of a noisy machine; temple and dino,
    # whose runs take 0.3 to 2 s and vary by +-25 % from run to run here, 9; fountain, whose
    # runs take 7 to 40 s each, 3
    runs: int = 5


DATASETS: tuple[DatasetSpec, ...] = (
    DatasetSpec("sample", None, None, known=True),
    DatasetSpec(
        "temple",
        "middlebury_mview_templeSparseRing",
        "middlebury_mview_templeSparseRing/gt_colmap",
        known=True,
        runs=9,
    ),
    DatasetSpec(
        "dino",
        "middlebury_mview_dinoSparseRing",
        "middlebury_mview_dinoSparseRing/gt_colmap",
        runs=9,
    ),
    DatasetSpec(
        "fountain",
        "strecha_fountain-P11/images",
        "strecha_fountain-P11/gt_colmap",
        max_image_size_px=1536,
        known=True,
        runs=3,
    ),
    DatasetSpec("lund", "opensfm_lund/images", None, min_registered=LUND_MIN_REGISTERED),
)


# ---- results --------------------------------------------------------------------------------


@dataclass
class RunResult:
    """One sfm run of one engine: the largest model, compared with the ground truth."""

    seed: int
    registered: int = 0
    models: int = 0
    points: int = 0
    reproj_px: float = math.nan
    wall_s: float = math.nan
    rot_median_deg: float = math.nan  # relative rotation error over image pairs vs GT
    rot_max_deg: float = math.nan
    auc5: float = math.nan
    error: str | None = None  # why there is no model / no comparison
    images: frozenset[str] = frozenset()  # the largest model's registered images


@dataclass
class EngineResult:
    engine: str
    runs: list[RunResult] = field(default_factory=list)

    @property
    def registered(self) -> list[int]:
        return [r.registered for r in self.runs]

    def median(self, attr: str) -> float:
        """Median over runs of ``attr``, ignoring runs without a value (nan when none)."""
        vals = [v for r in self.runs if not math.isnan(v := getattr(r, attr))]
        return statistics.median(vals) if vals else math.nan


@dataclass
class VariantResult:
    """One dataset with one intrinsics mode ("self": self-calibrated, "known": GT given)."""

    spec: DatasetSpec
    intrinsics: str
    num_images: int
    image_size: str
    has_gt: bool
    features_s: float
    match_s: float
    engines: dict[str, EngineResult]
    like_for_like: list[LikeForLike] = field(default_factory=list)

    @property
    def native(self) -> EngineResult:
        return self.engines["native"]

    @property
    def pycolmap(self) -> EngineResult:
        return self.engines["pycolmap"]

    def time_ratio(self, reference: str) -> float:
        """native / ``reference`` of the median sfm wall time (nan when not measured)."""
        n, p = self.native.median("wall_s"), self.engines[reference].median("wall_s")
        return n / p if p > 0 else math.nan

    @property
    def label(self) -> str:
        return f"{self.spec.key} ({self.intrinsics})"


@dataclass(frozen=True)
class LikeForLike:
    """Native and a reference on a workspace of only the images that reference registered
    (its first run with the most), when that is fewer than native registers: the rotation
    errors of the two on the same images. Reported, not a target."""

    reference: str
    num_images: int
    native: RunResult
    ref: RunResult


@dataclass(frozen=True)
class Target:
    number: int
    text: str
    where: str
    measured: str
    ok: bool


# ---- ground truth ---------------------------------------------------------------------------


def gt_intrinsics(gt_dir: Path) -> tuple[int, int, tuple[float, ...]] | str:
    """(width, height, (fx, fy, cx, cy)) shared by every camera of ``gt_dir/cameras.txt``, or
    the reason why there is no such single PINHOLE camera."""
    path = gt_dir / "cameras.txt"
    if not path.is_file():
        return f"{path} not found"
    cams = set()
    for line in path.read_text().splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 4:
            return f"{path}: cannot parse {line!r}"
        if parts[1] != "PINHOLE" or len(parts) != 8:
            return f"{path}: camera {parts[0]} is {parts[1]}, not PINHOLE fx fy cx cy"
        cams.add((int(parts[2]), int(parts[3]), tuple(float(v) for v in parts[4:8])))
    if not cams:
        return f"{path} lists no camera"
    if len(cams) > 1:
        return f"{path}: the cameras do not share one set of intrinsics ({len(cams)} distinct)"
    return cams.pop()


# ---- running --------------------------------------------------------------------------------


def make_workspace(
    image_dir: Path, ws_dir: Path, features_overrides: dict
) -> tuple[Workspace, float, float]:
    """Features + match with the default preset; (workspace, features s, match s)."""
    cfg = load_config("default", None, {"features": features_overrides})
    ws = Workspace(ws_dir)
    f, m = run_pipeline(ws, cfg, image_dir, until="match", force=True)
    return ws, f.wall_time_s, m.wall_time_s


_WARMED: set[str] = set()  # engines that have run once, untimed, in this process


def sfm_once(
    ws: Workspace,
    features_overrides: dict,
    engine: str,
    seed: int,
    gt,  # pycolmap.Reconstruction | None
) -> RunResult:
    cfg = load_config(
        "default", None, {"features": features_overrides, "sfm": {"engine": engine, "seed": seed}}
    )
    out = RunResult(seed)
    t0 = time.perf_counter()
    try:
        res = sfm.run(ws, cfg.sfm, force=True)
    except UserInputError as e:
        out.wall_s = time.perf_counter() - t0
        out.error = f"{type(e).__name__}: {e}"
        return out
    except Exception as e:  # a bug rather than a property of the data: keep going, say so
        log.exception("  %s seed %d raised", engine, seed)
        out.wall_s = time.perf_counter() - t0
        out.error = f"{type(e).__name__}: {e}"
        return out
    c = res.counts
    out.wall_s = res.wall_time_s
    out.registered = int(c.get("registered_images", 0))
    out.models = int(c.get("models", 0))
    out.points = int(c.get("points3D", 0))
    out.reproj_px = float(c.get("mean_reprojection_error_px", math.nan))
    try:
        model = load_model(ws.sparse_dir(engine, 0))
    except UserInputError as e:
        out.error = f"model: {e}"
        return out
    out.images = frozenset(im.name for im in model.images.values() if im.has_pose)
    if gt is not None:
        try:
            cmp = compare_models(gt, model)
        except UserInputError as e:
            out.error = f"comparison: {e}"
        else:
            out.rot_median_deg = cmp.pairs.rotation_median_deg
            out.rot_max_deg = cmp.pairs.rotation_max_deg
            out.auc5 = cmp.pairs.auc.get(AUC_DEG, math.nan)
    return out


def bench_variant(
    spec: DatasetSpec,
    intrinsics: str,
    image_dir: Path,
    gt_dir: Path | None,
    ws_dir: Path,
    features_overrides: dict,
    runs: int,
) -> VariantResult:
    infos = scan_images(image_dir).images
    sizes = sorted({(im.width_px, im.height_px) for im in infos})
    size = ", ".join(f"{w}x{h}" for w, h in sizes)
    log.info(
        "%s (%s intrinsics): %d images %s in %s", spec.key, intrinsics, len(infos), size, image_dir
    )
    ws, feat_s, match_s = make_workspace(image_dir, ws_dir, features_overrides)
    log.info("  features %.1f s, match %.1f s", feat_s, match_s)
    gt = load_model(gt_dir) if gt_dir is not None else None
    engines = {engine: EngineResult(engine) for engine in ENGINES}
    for engine in ENGINES:
        if engine not in _WARMED:  # imports and first-call set-up stay out of the timings
            sfm_once(ws, features_overrides, engine, 0, None)
            _WARMED.add(engine)
    # the engines take turns (seed 0 of each, then seed 1, ...), so that a change in the
    # machine's load falls on all of them rather than on one engine's runs
    for seed in range(runs):
        for engine in ENGINES:
            er = engines[engine]
            r = sfm_once(ws, features_overrides, engine, seed, gt)
            er.runs.append(r)
            log.info(
                "  %-8s seed %d: %2d/%d registered (%d models), %d points, reproj %.3f px, "
                "rot median %.3f max %.3f deg, AUC@5 %.3f, %.1f s%s",
                engine,
                seed,
                r.registered,
                len(infos),
                r.models,
                r.points,
                r.reproj_px,
                r.rot_median_deg,
                r.rot_max_deg,
                r.auc5,
                r.wall_s,
                f"  [{r.error}]" if r.error else "",
            )
    v = VariantResult(spec, intrinsics, len(infos), size, gt is not None, feat_s, match_s, engines)
    if gt is not None:
        v.like_for_like = like_for_like(v, image_dir, ws_dir, features_overrides, gt)
    return v


def like_for_like(
    v: VariantResult, image_dir: Path, ws_dir: Path, features_overrides: dict, gt
) -> list[LikeForLike]:
    """For each reference that registered fewer images than native's fewest (at least 3):
    features, match and one sfm run of native and of that reference (seed 0) on a workspace
    of the reference's images only."""
    out = []
    native_min = min(v.native.registered)
    for ref in REFERENCES:
        best = max(v.engines[ref].runs, key=lambda r: r.registered)
        if not 3 <= best.registered < native_min:
            continue
        subset = ws_dir.parent / f"{ws_dir.name}-{ref}-images"
        shutil.rmtree(subset, ignore_errors=True)
        subset.mkdir(parents=True)
        for name in sorted(best.images):
            (subset / name).parent.mkdir(parents=True, exist_ok=True)
            (subset / name).symlink_to((image_dir / name).resolve())
        ws, _, _ = make_workspace(
            subset, ws_dir.parent / f"{ws_dir.name}-{ref}-ws", features_overrides
        )
        runs = {e: sfm_once(ws, features_overrides, e, 0, gt) for e in ("native", ref)}
        log.info(
            "  like for like on %s's %d images: native %s deg, %s %s deg",
            ref,
            best.registered,
            _deg(runs["native"].rot_median_deg),
            ref,
            _deg(runs[ref].rot_median_deg),
        )
        out.append(LikeForLike(ref, best.registered, runs["native"], runs[ref]))
    return out


def dataset_dirs(spec: DatasetSpec, work: Path) -> tuple[Path, Path | None] | str:
    """(image folder, ground-truth model folder or None), or the reason to skip."""
    if spec.image_rel is None:
        scene = work / "scene"
        try:
            summary = write_scene(DEFAULT_SCENE, scene)
        except Exception as e:  # SampleSceneError, or open3d missing
            return f"cannot generate the sample scene {DEFAULT_SCENE!r}: {e}"
        log.info(
            "sample: scene %r written to %s (%.1f s)", DEFAULT_SCENE, scene, summary.wall_time_s
        )
        return scene / "images", scene / "gt" / "sparse"
    image_dir = bh.dataset(spec.image_rel)
    if why := bh.not_found(image_dir):
        return why
    gt_dir = bh.dataset(spec.gt_rel) if spec.gt_rel else None
    if gt_dir is not None and not gt_dir.is_dir():
        log.warning("%s: ground truth %s not found: no errors measured", spec.key, gt_dir)
        gt_dir = None
    return image_dir, gt_dir


def bench_dataset(
    spec: DatasetSpec,
    work_root: Path,
    runs: int | None,
    runs_known: int | None,
    skipped: list[str],
) -> list[VariantResult]:
    """Both intrinsics modes of one dataset; ``runs`` / ``runs_known`` None: the dataset's
    own number of runs."""
    runs = spec.runs if runs is None else runs
    runs_known = spec.runs if runs_known is None else runs_known
    work = work_root / spec.key
    dirs = dataset_dirs(spec, work)
    if isinstance(dirs, str):
        print(f"skipping {spec.key}: {dirs}", file=sys.stderr)
        skipped.append(f"{spec.key}: {dirs}")
        return []
    image_dir, gt_dir = dirs
    base = {"max_image_size_px": spec.max_image_size_px} if spec.max_image_size_px else {}
    results = [bench_variant(spec, "self", image_dir, gt_dir, work / "self", base, runs)]
    if not spec.known or runs_known <= 0:
        return results
    reason = None
    if gt_dir is None:
        reason = "no ground truth"
    else:
        intr = gt_intrinsics(gt_dir)
        if isinstance(intr, str):
            reason = intr
        else:
            w, h, params = intr
            sizes = {(im.width_px, im.height_px) for im in scan_images(image_dir).images}
            if sizes != {(w, h)}:
                reason = f"ground-truth camera is {w}x{h}, images are {sorted(sizes)}"
    if reason:
        print(f"skipping {spec.key} with known intrinsics: {reason}", file=sys.stderr)
        skipped.append(f"{spec.key} (known intrinsics): {reason}")
        return results
    known = {**base, "camera_model": "PINHOLE", "camera_params": ",".join(map(repr, params))}
    results.append(
        bench_variant(spec, "known", image_dir, gt_dir, work / "known", known, runs_known)
    )
    return results


# ---- targets --------------------------------------------------------------------------------


def _deg(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x:.3f}"


def _best_reference_rotation(v: VariantResult) -> tuple[float, str]:
    """The lower median relative rotation error of the references that registered at least 2
    images in a run, and which reference; (nan, "") when none qualifies."""
    best = (math.nan, "")
    for ref in REFERENCES:
        e = v.engines[ref]
        m = e.median("rot_median_deg")
        if max(e.registered) < 2 or math.isnan(m):
            continue
        if math.isnan(best[0]) or m < best[0]:
            best = (m, ref)
    return best


def targets(results: Sequence[VariantResult]) -> list[Target]:
    out: list[Target] = []
    for v in results:  # 1
        n_min = min(v.native.registered)
        ref_max = {ref: max(v.engines[ref].registered) for ref in REFERENCES}
        out.append(
            Target(
                1,
                "native registered (fewest) >= references (most)",
                v.label,
                f"{n_min} vs "
                + " / ".join(f"{ref} {k}" for ref, k in ref_max.items())
                + f" of {v.num_images}",
                n_min >= max(ref_max.values()),
            )
        )
    for v in results:  # 2
        if not v.has_gt:
            continue
        n = v.native.median("rot_median_deg")
        best, ref = _best_reference_rotation(v)
        ok = not math.isnan(n) and (math.isnan(best) or n <= best + ROT_TOLERANCE_DEG)
        others = ", ".join(f"{r} {_deg(v.engines[r].median('rot_median_deg'))}" for r in REFERENCES)
        out.append(
            Target(
                2,
                f"native rot. error <= better reference + {ROT_TOLERANCE_DEG} deg",
                v.label,
                f"{_deg(n)} vs {_deg(best)} deg ({ref or 'no reference'}; {others})",
                ok,
            )
        )
    for v in results:  # 3
        if v.spec.key != "fountain" or v.intrinsics != "known":
            continue
        n = v.native.median("rot_median_deg")
        out.append(
            Target(
                3,
                f"native rot. error < {KNOWN_FOUNTAIN_MAX_DEG} deg",
                v.label,
                f"{_deg(n)} deg",
                not math.isnan(n) and n < KNOWN_FOUNTAIN_MAX_DEG,
            )
        )
    for v in results:  # 4
        r = v.time_ratio("pycolmap")
        out.append(
            Target(
                4,
                f"sfm time native/pycolmap <= {TIME_RATIO_MAX}",
                v.label,
                f"{v.native.median('wall_s'):.1f} / {v.pycolmap.median('wall_s'):.1f} s = "
                + ("n/a" if math.isnan(r) else f"{r:.2f}"),
                not math.isnan(r) and r <= TIME_RATIO_MAX,
            )
        )
    for v in results:  # 5
        if v.spec.min_registered is None or v.intrinsics != "self":
            continue
        regs = v.native.registered
        want = v.spec.min_registered
        text = (
            f"native registers all {v.num_images} in one model in every run"
            if want >= v.num_images
            else f"native registers >= {want} of {v.num_images} in one model in every run"
        )
        out.append(
            Target(
                5,
                text,
                v.label,
                ", ".join(map(str, regs)) + f" of {v.num_images}",
                min(regs) >= want,
            )
        )
    return out


# ---- reporting ------------------------------------------------------------------------------


HEADER = (
    "dataset",
    "intrinsics",
    "engine",
    "registered min (runs)",
    "rot. err. median deg",
    "rot. err. max deg",
    f"AUC@{AUC_DEG}deg",
    "reproj. px",
    "sfm s",
    "time native/pycolmap",
    "time native/global",
)


def table_rows(results: Sequence[VariantResult]) -> list[tuple[str, ...]]:
    rows = []
    for v in results:
        for engine in ENGINES:
            e = v.engines[engine]
            regs = e.registered
            rows.append(
                (
                    f"{v.spec.key} ({v.num_images} x {v.image_size})",
                    v.intrinsics,
                    engine,
                    f"{min(regs)}/{v.num_images} ({', '.join(map(str, regs))})",
                    bh.num(e.median("rot_median_deg"), 3, "-"),
                    bh.num(e.median("rot_max_deg"), 3, "-"),
                    bh.num(e.median("auc5"), 3, "-"),
                    bh.num(e.median("reproj_px"), 3, "-"),
                    bh.num(e.median("wall_s"), 1, "-"),
                    bh.num(v.time_ratio("pycolmap"), 2, "-") if engine == "native" else "",
                    bh.num(v.time_ratio("global"), 2, "-") if engine == "native" else "",
                )
            )
    return rows


RUNS_HEADER = (
    "dataset",
    "intrinsics",
    "engine",
    "seed",
    "registered",
    "models",
    "points",
    "rot. median deg",
    "rot. max deg",
    f"AUC@{AUC_DEG}deg",
    "reproj. px",
    "sfm s",
    "note",
)


def runs_rows(results: Sequence[VariantResult]) -> list[tuple[str, ...]]:
    rows = []
    for v in results:
        for engine in ENGINES:
            for r in v.engines[engine].runs:
                rows.append(
                    (
                        v.spec.key,
                        v.intrinsics,
                        engine,
                        str(r.seed),
                        f"{r.registered}/{v.num_images}",
                        str(r.models),
                        str(r.points),
                        bh.num(r.rot_median_deg, 3, "-"),
                        bh.num(r.rot_max_deg, 3, "-"),
                        bh.num(r.auc5, 3, "-"),
                        bh.num(r.reproj_px, 3, "-"),
                        bh.num(r.wall_s, 1, "-"),
                        (r.error or "").replace("|", "/").splitlines()[0] if r.error else "",
                    )
                )
    return rows


LIKE_HEADER = (
    "dataset",
    "intrinsics",
    "images (the reference's)",
    "engine",
    "registered",
    "rot. err. median deg",
    "rot. err. max deg",
    "reproj. px",
)


def like_rows(results: Sequence[VariantResult]) -> list[tuple[str, ...]]:
    rows = []
    for v in results:
        for lf in v.like_for_like:
            for engine, r in (("native", lf.native), (lf.reference, lf.ref)):
                rows.append(
                    (
                        v.spec.key,
                        v.intrinsics,
                        f"{lf.num_images} ({lf.reference}'s)",
                        engine,
                        f"{r.registered}/{lf.num_images}",
                        bh.num(r.rot_median_deg, 3, "-"),
                        bh.num(r.rot_max_deg, 3, "-"),
                        bh.num(r.reproj_px, 3, "-"),
                    )
                )
    return rows


TARGET_HEADER = ("#", "target", "dataset", "measured", "result")


def target_rows(ts: Sequence[Target]) -> list[tuple[str, ...]]:
    return [(str(t.number), t.text, t.where, t.measured, bh.verdict(t.ok)) for t in ts]


def runs_text(results: Sequence[VariantResult]) -> str:
    """The number of runs per engine of each dataset and mode, e.g. "temple 5 (known 5)"."""
    per: dict[str, list[str]] = {}
    for v in results:
        n = len(v.native.runs)
        per.setdefault(v.spec.key, []).append(str(n) if v.intrinsics == "self" else f"(known {n})")
    return ", ".join(f"{key} {' '.join(ns)}" for key, ns in per.items())


def markdown_section(
    results: Sequence[VariantResult],
    ts: Sequence[Target],
    skipped: Sequence[str],
    command: str,
    total_s: float,
) -> str:
    overall = bh.verdict(all(t.ok for t in ts))
    parts = [
        SECTION_TITLE,
        "",
        f"`{command}` — the `sfm` stage with `engine: native` (ours) against two references, "
        "`engine: pycolmap` (COLMAP's incremental mapper) and `engine: global` (pycolmap's "
        "global mapper, GLOMAP's method), on the same workspace: `features` + `match` once "
        "(preset `default`; fountain at largest side 1536), then `sfm --force` "
        f"runs per engine with seeds 0, 1, ...: {runs_text(results)} (the same for every "
        "engine, the engines taking turns run by run, each engine run once untimed on the "
        "first dataset before; the smaller datasets get more runs than fountain, whose runs take "
        "7 to 40 s, and temple and dino, whose runs of 0.3 to 2 s vary most, the most). "
        "Intrinsics `self`: self-calibrated "
        "(SIMPLE_RADIAL, preset default); `known`: "
        "the ground truth's PINHOLE intrinsics given to `features` and kept fixed by `sfm`. "
        "Registered: images in the largest model, the fewest over runs (every run in "
        "brackets). Rotation errors: alignment-free relative rotation errors over all pairs "
        "of images registered in both the ground truth and the largest model "
        f"(`mvs_cli.eval.sfm.compare_models(gt, model).pairs`), median and max over pairs; "
        f"AUC@{AUC_DEG}deg: relative pose AUC (error = max(rotation, translation "
        "direction)); reprojection error: the model's mean. Rotation errors, AUC, "
        "reprojection error and sfm wall seconds are medians over runs (runs without a model "
        'left out); a run without a model (e.g. the global mapper\'s "found no model") counts '
        "0 registered, its reason in the last table. Time ratios: native / pycolmap and native "
        "/ global of the median sfm wall time (a failed run's time is the time until it "
        "failed), all measured in this run.",
        "",
        "Targets (references: pycolmap and global): "
        "(1) native's fewest registered over runs >= the most over runs of either reference, "
        "on every dataset and intrinsics mode; "
        "(2) native's median relative rotation error <= the better reference's (the lower "
        "median of the references that registered at least 2 images) + "
        f"{ROT_TOLERANCE_DEG} deg, on every dataset with a ground truth, self-calibrated and "
        "known intrinsics; "
        f"(3) fountain with known intrinsics: native's median < {KNOWN_FOUNTAIN_MAX_DEG} deg; "
        f"(4) native / pycolmap sfm time <= {TIME_RATIO_MAX} on every dataset; "
        f"(5) lund: native registers all {LUND_MIN_REGISTERED} images in one model in every "
        "run.",
        "",
        f"Machine: {bh.machine_info()}. Total benchmark time {total_s / 60:.1f} min.",
        "",
        bh.md_table(HEADER, table_rows(results)),
        "",
        f"Targets ({overall}):",
        "",
        bh.md_table(TARGET_HEADER, target_rows(ts)),
        "",
    ]
    lfl = like_rows(results)
    if lfl:
        parts += [
            "Like for like (reported, not a target): where a reference registered fewer "
            "images than native, native and that reference once more (seed 0) on a workspace "
            "of only the images the reference registered (its run with the most), "
            "`features` + `match` made again for it; the rotation errors of the two on the "
            "same images.",
            "",
            bh.md_table(LIKE_HEADER, lfl),
            "",
        ]
    if skipped:
        parts += ["Skipped:", ""] + [f"- {s}" for s in skipped] + [""]
    parts += [
        "Every run:",
        "",
        bh.md_table(RUNS_HEADER, runs_rows(results)),
        "",
    ]
    return "\n".join(parts)


# ---- command line ---------------------------------------------------------------------------


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bh.add_common_arguments(p, [d.key for d in DATASETS], "datasets")
    p.add_argument(
        "--runs",
        type=int,
        default=None,
        help="sfm runs per engine on every dataset (default: 5, fountain 3)",
    )
    p.add_argument(
        "--runs-known",
        type=int,
        default=None,
        help="sfm runs per engine with the ground-truth intrinsics (default: as --runs; 0 = skip)",
    )
    args = p.parse_args(argv)
    args.datasets = bh.chosen(p, args.datasets, DATASETS, "dataset(s)")
    if args.runs is not None and args.runs < 1:
        p.error("--runs must be >= 1")
    if args.runs_known is not None and args.runs_known < 0:
        p.error("--runs-known must be >= 0")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S"
    )
    logging.getLogger("mvs_cli").setLevel(logging.WARNING)  # our progress lines only
    args = parse_args(argv)
    command = "python benchmarks/bench_sfm.py " + " ".join(sys.argv[1:] if argv is None else argv)
    log.info("machine: %s", bh.machine_info())

    t0 = time.perf_counter()
    skipped: list[str] = []
    results: list[VariantResult] = []
    with bh.work_folder(args.keep, "bench_sfm.") as work_root:
        for spec in args.datasets:
            results += bench_dataset(spec, work_root, args.runs, args.runs_known, skipped)
    total_s = time.perf_counter() - t0

    if not results:
        print("no dataset found: nothing to report", file=sys.stderr)
        return 1
    ts = targets(results)
    print()
    print(bh.text_table(HEADER, table_rows(results)))
    print()
    print(bh.text_table(TARGET_HEADER, target_rows(ts)))
    print()
    lfl = like_rows(results)
    if lfl:
        print(bh.text_table(LIKE_HEADER, lfl))
        print()
    print(bh.text_table(RUNS_HEADER, runs_rows(results)))
    if skipped:
        print("\nskipped:\n" + "\n".join(f"  {s}" for s in skipped))
    section = markdown_section(results, ts, skipped, command.strip(), total_s)
    bh.write_section(args.out, section, SECTION_TITLE)
    failed = [t for t in ts if not t.ok]
    for t in failed:
        log.error("target %d FAILED on %s: %s (%s)", t.number, t.where, t.text, t.measured)
    log.info("total %.1f min: %s", total_s / 60, "FAIL" if failed else "PASS")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
