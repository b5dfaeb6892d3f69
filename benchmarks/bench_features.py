"""Tie points and matching: ``mvs features`` + ``mvs match`` against COLMAP's own defaults.

For each dataset under ``../shared/datasets`` (skipped, with the reason, when absent):

1. OURS: the pipeline's ``features`` and ``match`` stages with the ``default`` preset;
2. COLMAP: ``pycolmap.extract_features`` (default options) then ``pycolmap.match_exhaustive``
   (default options), on the same images and at the same largest image side;
3. both databases: verified pairs (>= 15 inliers) and mean inliers per verified pair;
4. where the dataset asks for it, ``pycolmap.incremental_mapping`` ``--runs`` times on each
   database: images registered in the largest model, per run and best of the runs.

Targets: our best-of-runs registered >= COLMAP's, and our verified pairs >= 0.9 x COLMAP's.
The results are printed and written to the section ``## Tie points and matching (features +
match)`` of ``BENCHMARKS.md`` (the rest of the file is kept).

Usage::

    .venv/bin/python benchmarks/bench_features.py [--datasets temple,fountain] [--runs 3]
        [--out BENCHMARKS.md] [--keep DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import logging
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pycolmap

from mvs_cli.config import load_config
from mvs_cli.images import scan_images
from mvs_cli.pipeline.runner import run_pipeline
from mvs_cli.workspace import Workspace

log = logging.getLogger("bench_features")

REPO_ROOT = Path(__file__).resolve().parent.parent
DATASETS_ROOT = REPO_ROOT.parent / "shared" / "datasets"
SECTION_TITLE = "## Tie points and matching (features + match)"
MIN_INLIERS = 15
PAIRS_TARGET_RATIO = 0.9

PipelineRuns = tuple[list[int], list[float]]  # registered images, wall seconds per run


@dataclass(frozen=True)
class DatasetSpec:
    """One benchmark dataset: where its images are and how it is run."""

    key: str  # short name used on the command line
    rel_dir: str  # image folder, relative to DATASETS_ROOT
    description: str
    max_image_size_px: int | None  # largest side for both pipelines; None = project default
    mapping: bool  # run incremental mapping and check registered images


DATASETS: tuple[DatasetSpec, ...] = (
    DatasetSpec(
        "temple", "middlebury_mview_templeSparseRing", "16 PNG 640x480", None, mapping=True
    ),
    DatasetSpec(
        "fountain", "strecha_fountain-P11/images", "11 JPG 3072x2048 @1536", 1536, mapping=True
    ),
    DatasetSpec("lund", "opensfm_lund/images", "29 JPG 1024x768", None, mapping=False),
)


@dataclass
class PipelineResult:
    """What one pipeline (ours or COLMAP's) gave on one dataset."""

    extract_s: float
    match_s: float
    keypoints_per_image: dict[str, int]
    verified_pairs: int
    mean_inliers: float
    registered: list[int] = field(default_factory=list)  # largest model, per mapping run
    mapping_s: list[float] = field(default_factory=list)

    @property
    def best_registered(self) -> int | None:
        return max(self.registered) if self.registered else None

    @property
    def mean_keypoints(self) -> float:
        return statistics.fmean(self.keypoints_per_image.values())


@dataclass
class DatasetResult:
    spec: DatasetSpec
    num_images: int
    ours: PipelineResult
    colmap: PipelineResult

    @property
    def pairs_ok(self) -> bool:
        return self.ours.verified_pairs >= PAIRS_TARGET_RATIO * self.colmap.verified_pairs

    @property
    def registered_ok(self) -> bool | None:
        if not self.spec.mapping:
            return None
        return (self.ours.best_registered or 0) >= (self.colmap.best_registered or 0)

    @property
    def passed(self) -> bool:
        return self.pairs_ok and self.registered_ok is not False


# ---- COLMAP plumbing ------------------------------------------------------------------------


@contextlib.contextmanager
def quiet_colmap(log_dir: Path) -> Iterator[None]:
    """Send COLMAP's glog messages to files in ``log_dir``; only errors reach stderr."""
    L = pycolmap.logging
    old = (L.logtostderr, L.alsologtostderr, L.stderrthreshold)
    log_dir.mkdir(parents=True, exist_ok=True)
    L.logtostderr = False
    L.alsologtostderr = False
    L.stderrthreshold = int(L.ERROR)
    L.set_log_destination(L.INFO, str(log_dir / "colmap.log."))
    try:
        yield
    finally:
        L.logtostderr, L.alsologtostderr, L.stderrthreshold = old


def pair_stats(db_path: Path, min_inliers: int = MIN_INLIERS) -> tuple[int, float]:
    """(verified pairs with >= ``min_inliers`` inliers, mean inliers per such pair)."""
    db = pycolmap.Database.open(str(db_path))
    try:
        _, geometries = db.read_two_view_geometries()
    finally:
        db.close()
    inliers = [len(g.inlier_matches) for g in geometries]
    verified = [n for n in inliers if n >= min_inliers]
    return len(verified), (statistics.fmean(verified) if verified else 0.0)


def keypoint_counts(db_path: Path) -> dict[str, int]:
    db = pycolmap.Database.open(str(db_path))
    try:
        return {im.name: db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()}
    finally:
        db.close()


def map_once(db_path: Path, image_dir: Path, out_dir: Path) -> tuple[int, float]:
    """One incremental mapping run: (images registered in the largest model, seconds)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with quiet_colmap(out_dir / "logs"):
        models = pycolmap.incremental_mapping(str(db_path), str(image_dir), str(out_dir))
    wall = time.perf_counter() - t0
    best = max((m.num_reg_images() for m in models.values()), default=0)
    return best, wall


def map_runs(db_path: Path, image_dir: Path, out_root: Path, runs: int, label: str) -> PipelineRuns:
    registered: list[int] = []
    walls: list[float] = []
    for k in range(runs):
        n, wall = map_once(db_path, image_dir, out_root / f"run{k}")
        log.info("  %s mapping run %d/%d: %d registered (%.1f s)", label, k + 1, runs, n, wall)
        registered.append(n)
        walls.append(wall)
    return registered, walls


# ---- the two pipelines ----------------------------------------------------------------------


def run_ours(spec: DatasetSpec, image_dir: Path, ws_dir: Path) -> tuple[Path, float, float]:
    """The project's features + match stages; (database, extraction s, matching s)."""
    overrides = (
        {"features": {"max_image_size_px": spec.max_image_size_px}}
        if spec.max_image_size_px
        else None
    )
    cfg = load_config("default", None, overrides)
    ws = Workspace(ws_dir)
    f, m = run_pipeline(ws, cfg, image_dir, until="match", force=True)
    return ws.database_path, f.wall_time_s, m.wall_time_s


def run_colmap(
    spec: DatasetSpec, image_dir: Path, image_names: Sequence[str], work_dir: Path
) -> tuple[Path, float, float]:
    """COLMAP's extractor and exhaustive matcher with defaults; (database, extract s, match s)."""
    work_dir.mkdir(parents=True, exist_ok=True)
    db_path = work_dir / "database.db"
    opts = pycolmap.FeatureExtractionOptions()
    if spec.max_image_size_px:
        opts.max_image_size = spec.max_image_size_px
    with quiet_colmap(work_dir / "logs"):
        t0 = time.perf_counter()
        pycolmap.extract_features(
            str(db_path), str(image_dir), image_names=list(image_names), extraction_options=opts
        )
        t1 = time.perf_counter()
        pycolmap.match_exhaustive(str(db_path))
        t2 = time.perf_counter()
    return db_path, t1 - t0, t2 - t1


def evaluate(
    db_path: Path,
    extract_s: float,
    match_s: float,
    image_dir: Path,
    map_dir: Path | None,
    runs: int,
    label: str,
) -> PipelineResult:
    verified, mean_inliers = pair_stats(db_path)
    res = PipelineResult(extract_s, match_s, keypoint_counts(db_path), verified, mean_inliers)
    log.info(
        "  %s: %.0f keypoints/image, %d verified pairs, %.1f inliers/pair "
        "(extract %.1f s, match %.1f s)",
        label,
        res.mean_keypoints,
        verified,
        mean_inliers,
        extract_s,
        match_s,
    )
    if map_dir is not None:
        res.registered, res.mapping_s = map_runs(db_path, image_dir, map_dir, runs, label)
    return res


def bench_dataset(spec: DatasetSpec, work_root: Path, runs: int) -> DatasetResult | None:
    image_dir = DATASETS_ROOT / spec.rel_dir
    if not image_dir.is_dir():
        print(f"skipping {spec.key}: {image_dir} not found", file=sys.stderr)
        return None
    # Both pipelines get exactly the images our scanner accepts (temple: the PNGs only).
    names = [im.name for im in scan_images(image_dir).images]
    log.info("%s: %d images in %s", spec.key, len(names), image_dir)
    work = work_root / spec.key

    ours_db, ours_ex, ours_m = run_ours(spec, image_dir, work / "ours")
    colmap_db, col_ex, col_m = run_colmap(spec, image_dir, names, work / "colmap")

    maps = spec.mapping and runs > 0
    ours = evaluate(
        ours_db, ours_ex, ours_m, image_dir, work / "ours_sparse" if maps else None, runs, "ours"
    )
    colmap = evaluate(
        colmap_db,
        col_ex,
        col_m,
        image_dir,
        work / "colmap_sparse" if maps else None,
        runs,
        "colmap",
    )
    return DatasetResult(spec, len(names), ours, colmap)


# ---- reporting ------------------------------------------------------------------------------


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}" if b > 0 else "n/a"


def _verdict(ok: bool | None) -> str:
    return "n/a" if ok is None else ("PASS" if ok else "FAIL")


def _registered(p: PipelineResult, n: int) -> str:
    if not p.registered:
        return "-"
    return f"{p.best_registered}/{n} ({', '.join(map(str, p.registered))})"


HEADER = (
    "dataset",
    "pipeline",
    "kp/img",
    "verified pairs",
    "inliers/pair",
    "registered best (runs)",
    "extract s",
    "match s",
)


def table_rows(results: Sequence[DatasetResult]) -> list[tuple[str, ...]]:
    rows = []
    for r in results:
        for label, p in (("ours", r.ours), ("COLMAP", r.colmap)):
            rows.append(
                (
                    f"{r.spec.key} ({r.spec.description})",
                    label,
                    f"{p.mean_keypoints:.0f}",
                    str(p.verified_pairs),
                    f"{p.mean_inliers:.1f}",
                    _registered(p, r.num_images),
                    f"{p.extract_s:.1f}",
                    f"{p.match_s:.1f}",
                )
            )
    return rows


def verdict_rows(results: Sequence[DatasetResult]) -> list[tuple[str, ...]]:
    rows = []
    for r in results:
        o, c = r.ours, r.colmap
        reg = (
            f"{o.best_registered} vs {c.best_registered}: {_verdict(r.registered_ok)}"
            if r.spec.mapping and o.registered
            else "n/a"
        )
        pairs = (
            f"{o.verified_pairs} vs {PAIRS_TARGET_RATIO} x {c.verified_pairs}: "
            f"{_verdict(r.pairs_ok)}"
        )
        rows.append(
            (
                r.spec.key,
                reg,
                pairs,
                _ratio(o.extract_s, c.extract_s),
                _ratio(o.match_s, c.match_s),
                "PASS" if r.passed else "FAIL",
            )
        )
    return rows


VERDICT_HEADER = (
    "dataset",
    "registered (ours >= COLMAP)",
    "verified pairs (ours >= 0.9 x COLMAP)",
    "extract time ours/COLMAP",
    "match time ours/COLMAP",
    "result",
)


def text_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    lines = [fmt.format(*header), fmt.format(*("-" * w for w in widths))]
    lines += [fmt.format(*r) for r in rows]
    return "\n".join(lines)


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def machine_info() -> str:
    return (
        f"{platform.platform()}, Python {platform.python_version()}, "
        f"{os.cpu_count()} CPUs (os.cpu_count()), pycolmap {pycolmap.__version__}, "
        f"{dt.date.today().isoformat()}"
    )


def markdown_section(results: Sequence[DatasetResult], runs: int, command: str) -> str:
    parts = [
        SECTION_TITLE,
        "",
        f"`{command}` — our `features` + `match` stages (preset `default`) against COLMAP's "
        "own defaults (`pycolmap.extract_features` + `pycolmap.match_exhaustive`) on the same "
        "images at the same largest image side. Verified pairs: two-view geometries with >= "
        f"{MIN_INLIERS} inliers. Registered: images in the largest model of "
        f"`pycolmap.incremental_mapping`, best of {runs} runs (the runs in brackets); not run on "
        "lund, where mapping is erratic. Times are wall seconds measured in the same run.",
        "",
        f"Machine: {machine_info()}.",
        "",
        md_table(HEADER, table_rows(results)),
        "",
        "Targets:",
        "",
        md_table(VERDICT_HEADER, verdict_rows(results)),
        "",
    ]
    return "\n".join(parts)


def replace_section(text: str, section: str, title: str = SECTION_TITLE) -> str:
    """``text`` with the section titled ``title`` replaced by ``section`` (or appended)."""
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if ln.rstrip() == title), None)
    if start is None:
        head = text.rstrip("\n")
        return (head + "\n\n" if head else "# Benchmarks\n\n") + section
    end = next(
        (i for i in range(start + 1, len(lines)) if lines[i].startswith(("## ", "# "))),
        len(lines),
    )
    tail = "".join(lines[end:])
    return "".join(lines[:start]) + section + ("\n" + tail if tail else "")


def write_markdown(path: Path, section: str, title: str = SECTION_TITLE) -> None:
    """Write ``section`` (titled ``title``) into the markdown file ``path``, keeping the rest."""
    old = path.read_text() if path.is_file() else ""
    path.write_text(replace_section(old, section, title))
    log.info("wrote section %r to %s", title, path)


# ---- command line ---------------------------------------------------------------------------


def add_common_arguments(p: argparse.ArgumentParser, keys: Sequence[str], what: str) -> None:
    """``--<what>`` (a comma-separated subset of ``keys``), ``--out`` and ``--keep``: the
    arguments every benchmark script takes."""
    p.add_argument(
        f"--{what}",
        default=",".join(keys),
        help=f"comma-separated subset of {', '.join(keys)} (default: all)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=REPO_ROOT / "BENCHMARKS.md",
        help="markdown file whose section is written (default: BENCHMARKS.md)",
    )
    p.add_argument("--keep", type=Path, help="keep the work folders in DIR (default: temp)")


def chosen(p: argparse.ArgumentParser, names: str, specs: Sequence, what: str) -> list:
    """The specs (objects with a ``key``) named in the comma-separated ``names``."""
    keys = [s.key for s in specs]
    picked = [k.strip() for k in names.split(",") if k.strip()]
    unknown = sorted(set(picked) - set(keys))
    if unknown:
        p.error(f"unknown {what} {', '.join(unknown)}; known: {', '.join(keys)}")
    return [s for s in specs if s.key in picked]


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_arguments(p, [d.key for d in DATASETS], "datasets")
    p.add_argument("--runs", type=int, default=3, help="mapping runs per database (default 3)")
    args = p.parse_args(argv)
    args.datasets = chosen(p, args.datasets, DATASETS, "dataset(s)")
    if args.runs < 0:
        p.error("--runs must be >= 0")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S"
    )
    args = parse_args(argv)
    command = "python benchmarks/bench_features.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    log.info("machine: %s", machine_info())

    if args.keep:
        args.keep.mkdir(parents=True, exist_ok=True)
        work_root = args.keep
    else:
        work_root = Path(tempfile.mkdtemp(prefix="bench_features."))
    try:
        results = [r for spec in args.datasets if (r := bench_dataset(spec, work_root, args.runs))]
    finally:
        if not args.keep:
            shutil.rmtree(work_root, ignore_errors=True)

    if not results:
        print("no dataset found: nothing to report", file=sys.stderr)
        return 1
    print()
    print(text_table(HEADER, table_rows(results)))
    print()
    print(text_table(VERDICT_HEADER, verdict_rows(results)))
    write_markdown(args.out, markdown_section(results, args.runs, command.strip()))
    return 0 if all(r.passed for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
