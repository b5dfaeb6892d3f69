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
import logging
import statistics
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pycolmap

from mvs_cli.config import load_config
from mvs_cli.images import scan_images
from mvs_cli.pipeline.runner import run_pipeline
from mvs_cli.workspace import Workspace

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)

log = logging.getLogger("bench_features")

SECTION_TITLE = "## Tie points and matching (features + match)"
MIN_INLIERS = 15
PAIRS_TARGET_RATIO = 0.9

PipelineRuns = tuple[list[int], list[float]]  # registered images, wall seconds per run


@dataclass(frozen=True)
class DatasetSpec:
    """One benchmark dataset: where its images are and how it is run."""

    key: str  # short name used on the command line
    rel_dir: str  # image folder, relative to harness.DATASETS_ROOT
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
    with bh.quiet_colmap(out_dir / "logs"):
        t = bh.timed(
            lambda: pycolmap.incremental_mapping(str(db_path), str(image_dir), str(out_dir))
        )
    best = max((m.num_reg_images() for m in t.result.values()), default=0)
    return best, t.median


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
    with bh.quiet_colmap(work_dir / "logs"):
        extract = bh.timed(
            lambda: pycolmap.extract_features(
                str(db_path), str(image_dir), image_names=list(image_names), extraction_options=opts
            )
        )
        match = bh.timed(lambda: pycolmap.match_exhaustive(str(db_path)))
    return db_path, extract.median, match.median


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
    image_dir = bh.dataset(spec.rel_dir)
    if why := bh.not_found(image_dir):
        print(f"skipping {spec.key}: {why}", file=sys.stderr)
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
            f"{o.best_registered} vs {c.best_registered}: {bh.verdict(r.registered_ok)}"
            if r.spec.mapping and o.registered
            else "n/a"
        )
        pairs = (
            f"{o.verified_pairs} vs {PAIRS_TARGET_RATIO} x {c.verified_pairs}: "
            f"{bh.verdict(r.pairs_ok)}"
        )
        rows.append(
            (
                r.spec.key,
                reg,
                pairs,
                bh.ratio(o.extract_s, c.extract_s, missing="n/a"),
                bh.ratio(o.match_s, c.match_s, missing="n/a"),
                bh.verdict(r.passed),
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
        f"Machine: {bh.machine_info()}.",
        "",
        bh.md_table(HEADER, table_rows(results)),
        "",
        "Targets:",
        "",
        bh.md_table(VERDICT_HEADER, verdict_rows(results)),
        "",
    ]
    return "\n".join(parts)


# ---- command line ---------------------------------------------------------------------------


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bh.add_common_arguments(p, [d.key for d in DATASETS], "datasets")
    p.add_argument("--runs", type=int, default=3, help="mapping runs per database (default 3)")
    args = p.parse_args(argv)
    args.datasets = bh.chosen(p, args.datasets, DATASETS, "dataset(s)")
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
    log.info("machine: %s", bh.machine_info())

    with bh.work_folder(args.keep, "bench_features.") as work_root:
        results = [r for spec in args.datasets if (r := bench_dataset(spec, work_root, args.runs))]

    if not results:
        print("no dataset found: nothing to report", file=sys.stderr)
        return 1
    print()
    print(bh.text_table(HEADER, table_rows(results)))
    print()
    print(bh.text_table(VERDICT_HEADER, verdict_rows(results)))
    bh.write_section(args.out, markdown_section(results, args.runs, command.strip()), SECTION_TITLE)
    return 0 if all(r.passed for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
