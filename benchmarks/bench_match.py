"""Matching strategies against the number of photos: where retrieval becomes cheaper than
exhaustive matching, and what it loses.

Protocol: the sample scene ``still_life`` rendered from N views on its ring (``mvs sample
still_life DIR --views N``, 640x480; ``--size`` changes it), for each N of ``--views``; ``mvs
features`` once with the default settings; then, each in a copy of that workspace, ``mvs match``
with ``--strategy exhaustive``, ``--strategy retrieval`` (default settings otherwise: 30 nearest
images per image, a vocabulary of 10 words per photo built from the scene's own descriptors) and
``--strategy sequential`` with loop closures (as ``auto`` runs it for numbered photos: the 10
next photos, 2^k further, and retrieval's loops), timed in this process (wall and CPU seconds),
and ``mvs sfm`` after each (our engine, default settings): images registered. Per N: the pairs
each strategy matched and verified, its recall of the pairs exhaustive verified (and of the
strong ones, 100 or more inliers), and the ratio of the times. Lund (OpenSfM's 29-photo street
sequence, from ``../shared/datasets``) the same, where present.

The crossover is read off the times: ``mvs_cli.stages.match.AUTO_EXHAUSTIVE_MAX_IMAGES`` (the
strategy ``auto`` matches exhaustively up to that many photos) is set from this table, on the
sample scene only; Lund is reported, not used.

Writes the section ``## Matching strategies`` of ``BENCHMARKS.md``.

Usage: python benchmarks/bench_match.py [--views 24,48,96] [--size 640x480] [--no-lund]
       [--out BENCHMARKS.md] [--keep DIR [--reuse]]

Times: the match stage's own wall time as its record keeps it; CPU seconds where measured in
this run ("n/a" for runs read back with ``--reuse``).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402

SECTION_TITLE = "## Matching strategies"
STRATEGIES = ("exhaustive", "retrieval", "sequential")
STRONG_INLIERS = 100
log = logging.getLogger("bench_match")


@dataclasses.dataclass
class Row:
    dataset: str
    views: int
    strategy: str
    wall_s: float
    cpu_s: float
    matched_pairs: int
    verified: dict
    registered: int
    sfm_s: float


def _reused(root: Path, strategy: str, name: str, n: int) -> Row | None:
    """The row of a workspace this script left (``--keep DIR --reuse``), or None."""
    from mvs_cli.config import load_config
    from mvs_cli.io.database import match_summary, verified_pairs
    from mvs_cli.workspace import Workspace

    ws = Workspace(root)
    if not ws.manifest_path.is_file():
        return None
    m, f = ws.record("match"), ws.record("sfm")
    if m is None or f is None or ws.details("match").strategy != strategy:
        return None
    min_inliers = load_config().match.min_num_inliers
    pairs = verified_pairs(ws.database_path, min_inliers)
    return Row(name, n, strategy, m.wall_time_s, float("nan"),
               match_summary(ws.database_path, min_inliers).num_matched_pairs, dict(pairs),
               int(f.counts.get("registered_images", 0)), f.wall_time_s)  # fmt: skip


def _measure_strategy(
    base: Path, root: Path, strategy: str, name: str, n: int, reuse: bool = False
) -> Row:
    from mvs_cli.config import MatchStrategy, load_config
    from mvs_cli.io.database import match_summary, verified_pairs
    from mvs_cli.stages import match, sfm
    from mvs_cli.workspace import Workspace

    if reuse and (row := _reused(root, strategy, name, n)) is not None:
        log.info("%s %d views, %s: read back from %s", name, n, strategy, root)
        return row
    if root.exists():
        shutil.rmtree(root)
    shutil.copytree(base, root)
    ws = Workspace(root)
    cfg = load_config()
    mcfg = dataclasses.replace(cfg.match, strategy=MatchStrategy(strategy))
    if strategy == "sequential":  # as `auto` runs it: with loop closures by retrieval
        mcfg = dataclasses.replace(mcfg, sequential_loop_detection=True)
    cpu0 = bh.cpu_s()
    wall = match.run(ws, mcfg, force=True).wall_time_s  # the stage's own, as --reuse reads
    cpu = bh.cpu_s() - cpu0
    summary = match_summary(ws.database_path, mcfg.min_num_inliers)
    pairs = verified_pairs(ws.database_path, mcfg.min_num_inliers)
    t1 = time.perf_counter()
    res = sfm.run(ws, cfg.sfm, force=True)
    sfm_s = time.perf_counter() - t1
    registered = int(res.counts.get("registered_images", res.counts.get("registered", 0)))
    log.info(
        "%s %d views, %s: %.1f s, %d verified pairs, %d registered",
        name, n, strategy, wall, len(pairs), registered,
    )  # fmt: skip
    return Row(name, n, strategy, wall, cpu, summary.num_matched_pairs, dict(pairs), registered,
               sfm_s)  # fmt: skip


def _features(images: Path, root: Path) -> int:
    from mvs_cli.config import load_config
    from mvs_cli.stages import features
    from mvs_cli.workspace import Workspace

    ws = Workspace(root)
    res = features.run(images, ws, load_config().features)
    return int(res.counts.get("images", 0))


def measure(name: str, images: Path, work: Path, reuse: bool = False) -> list[Row]:
    base = work / f"{name}_features"
    n = _features(images, base)
    return [_measure_strategy(base, work / f"{name}_{s}", s, name, n, reuse) for s in STRATEGIES]


def rows_of(rows: list[Row]) -> list[list[str]]:
    out = []
    by = {(r.dataset, r.views, r.strategy): r for r in rows}
    for (dataset, views, strategy), r in by.items():
        if strategy != "exhaustive":
            continue
        e = r
        ex = set(e.verified)
        strong = {p for p, k in e.verified.items() if k >= STRONG_INLIERS}
        for row in [by[(dataset, views, s)] for s in STRATEGIES if (dataset, views, s) in by]:
            got = set(row.verified)
            recall = 1.0 if row is e else (len(got & ex) / len(ex) if ex else float("nan"))
            srecall = 1.0 if row is e else (len(got & strong) / len(strong) if strong else 1.0)
            out.append(
                [
                    dataset, str(row.views), row.strategy, str(row.matched_pairs),
                    str(len(row.verified)), bh.num(recall, 3), bh.num(srecall, 3),
                    f"{row.wall_s:.1f}", bh.num(row.cpu_s, 1),
                    bh.ratio(row.wall_s, e.wall_s), f"{row.registered}/{row.views}",
                    f"{row.sfm_s:.1f}",
                ]
            )  # fmt: skip
    return out


HEADER = [
    "dataset", "views", "strategy", "pairs matched", "pairs verified",
    "recall of exhaustive's verified", f"recall of its strong (>= {STRONG_INLIERS} inliers)",
    "match wall s", "match CPU s", "time vs exhaustive", "registered", "sfm s",
]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--views", default="24,48,96")
    p.add_argument("--size", default="640x480")
    p.add_argument("--no-lund", action="store_true")
    p.add_argument("--out", type=Path, default=Path("BENCHMARKS.md"))
    p.add_argument("--keep", type=Path, default=None)
    p.add_argument("--reuse", action="store_true", help="with --keep: read back kept runs")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    from mvs_cli.sample import write_scene

    w, h = (int(x) for x in args.size.lower().split("x"))
    t_start = time.strftime("%Y-%m-%d %H:%M")
    rows: list[Row] = []
    notes: list[str] = []
    with bh.work_folder(args.keep, "bench-match-") as work, bh.quiet_colmap(work):
        for n in (int(v) for v in args.views.split(",")):
            scene = work / f"still_life_{n}"
            write_scene("still_life", scene, num_views=n, size_px=(w, h))
            try:
                rows += measure(
                    f"still_life ({w}x{h})", scene / "images", work / f"s{n}", args.reuse
                )
            except Exception as e:  # one failure is reported; the run goes on
                notes.append(f"still_life {n} views: failed: {type(e).__name__}: {e}")
                log.exception("still_life %d views failed", n)
        lund = bh.dataset("opensfm_lund/images")
        problem = bh.not_found(lund)
        if args.no_lund:
            notes.append("Lund: not run (--no-lund)")
        elif problem:
            notes.append(f"Lund: skipped: {problem}")
        else:
            try:
                rows += measure("lund", lund, work / "lund", args.reuse)
            except Exception as e:
                notes.append(f"Lund: failed: {type(e).__name__}: {e}")
    table = bh.table(HEADER, rows_of(rows))
    by = {(r.dataset, r.views, r.strategy): r for r in rows}
    verdicts = [
        (f"{d} {n} views: retrieval registers as many as exhaustive",
         f"{r.registered}/{n} vs {by[(d, n, 'exhaustive')].registered}/{n}",
         r.registered >= by[(d, n, "exhaustive")].registered)
        for (d, n, s), r in by.items()
        if s == "retrieval" and (d, n, "exhaustive") in by
    ]  # fmt: skip
    lines = [
        SECTION_TITLE,
        "",
        f"`make bench-match` ({Path(__file__).name}), {t_start}, {bh.machine_info()}.",
        "",
        (__doc__ or "").split("\n\n")[1].replace("\n", " "),
        "",
        table,
        "",
        *bh.targets_block(bh.target_rows(verdicts)),
        *[f"- {n}" for n in notes],
    ]
    bh.write_section(args.out, "\n".join(lines) + "\n", SECTION_TITLE)
    return 0 if all(ok for _, _, ok in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
