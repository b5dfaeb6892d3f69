"""``mvs match WS``: descriptor matching and geometric verification, with pycolmap.

Strategies: ``auto`` (the default: :func:`choose_strategy`), ``exhaustive`` (every pair; small
sets), ``sequential`` (each image with the next
``sequential_overlap`` ones in name order, for video-like sequences), ``retrieval`` (each image
with its ``retrieval_num_images`` most similar ones by a vocabulary tree, for hundreds of
images). The vocabulary tree is built offline from the workspace's own descriptors
(``WS/vocab_tree.bin``), so no download is needed.
"""

from __future__ import annotations

import dataclasses
import logging
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap

from mvs_cli.config import MatchConfig, MatchStrategy
from mvs_cli.errors import UserInputError
from mvs_cli.io.database import match_summary, open_database
from mvs_cli.pipeline.lifecycle import Context, Needs, Outcome, Stage, StageResult, run_stage
from mvs_cli.procs import cores
from mvs_cli.records import MatchRecord
from mvs_cli.stages.common import colmap_log
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)

STAGE = "match"

AUTO_EXHAUSTIVE_MAX_IMAGES = 56
"""``auto`` matches every pair up to this many photos: where retrieval (its vocabulary, then
30 pairs per photo) becomes cheaper, measured by ``make bench-match`` on the sample scene at
640x480 (``BENCHMARKS.md``, "Matching strategies", 2026-12-22: retrieval took 1.10 x the time
of exhaustive matching at 48 photos and 0.73 x at 96; 56 interpolates the ratio's log
linearly in log N)."""

SEQUENCE_MIN_SHARE = 0.9
"""Photos form a sequence when at least this share of the steps between consecutive names (in
name order) go up by 1 or 2 in the names' last number under one prefix, or forward in their
EXIF capture times by at most SEQUENCE_MAX_GAP_S."""
SEQUENCE_MAX_GAP_S = 120.0

_NUMBERED = re.compile(r"^(.*?)(\d+)$")


def numbered_sequence(names: Sequence[str]) -> bool:
    """The names (in name order) are one prefix and a number going up by 1 or 2 at almost
    every step (SEQUENCE_MIN_SHARE): a camera's or a video's frames in capture order."""
    parts = [_NUMBERED.match(Path(n).with_suffix("").as_posix()) for n in sorted(names)]
    if len(parts) < 3 or any(m is None for m in parts):
        return False
    if len({m.group(1) for m in parts}) != 1:  # type: ignore[union-attr]
        return False
    steps = np.diff([int(m.group(2)) for m in parts])  # type: ignore[union-attr]
    return bool(np.mean((steps >= 1) & (steps <= 2)) >= SEQUENCE_MIN_SHARE)


def timed_sequence(times_s: Sequence[float | None]) -> bool:
    """Capture times (seconds, in name order; None: unknown) that move forward by at most
    SEQUENCE_MAX_GAP_S at almost every step (SEQUENCE_MIN_SHARE)."""
    if len(times_s) < 3 or any(t is None for t in times_s):
        return False
    steps = np.diff(np.asarray(times_s, np.float64))
    return bool(np.mean((steps >= 0) & (steps <= SEQUENCE_MAX_GAP_S)) >= SEQUENCE_MIN_SHARE)


def choose_strategy(
    names: Sequence[str], times_s: Sequence[float | None] | None = None
) -> tuple[MatchStrategy, str]:
    """What ``auto`` matches with for the photos ``names`` (``times_s``: their capture times in
    name order, read only beyond the crossover), and why (one line for the log)."""
    n = len(names)
    if n <= AUTO_EXHAUSTIVE_MAX_IMAGES:
        return MatchStrategy.EXHAUSTIVE, (
            f"{n} photos: every pair ({n * (n - 1) // 2}) is cheaper than retrieval up to "
            f"{AUTO_EXHAUSTIVE_MAX_IMAGES}"
        )
    if numbered_sequence(names):
        return MatchStrategy.SEQUENTIAL, f"{n} photos whose names are numbered in sequence"
    if times_s is not None and timed_sequence(times_s):
        return MatchStrategy.SEQUENTIAL, f"{n} photos taken in sequence (EXIF times)"
    return MatchStrategy.RETRIEVAL, f"{n} photos in no sequence: retrieval"


def _resolved(ws: Workspace, cfg: MatchConfig, names: list[str]) -> tuple[MatchConfig, str]:
    """``cfg`` with ``auto`` replaced by the strategy it chooses (sequential with loop
    closures, since a walk around a building comes back to its start)."""
    if cfg.strategy is not MatchStrategy.AUTO:
        return cfg, f"{cfg.strategy.value} (as set)"
    times = None
    if len(names) > AUTO_EXHAUSTIVE_MAX_IMAGES and not numbered_sequence(names):
        from mvs_cli.images import capture_time_s
        from mvs_cli.stages.common import image_infos

        infos = image_infos(ws)
        times = [capture_time_s(infos[n].path) if n in infos else None for n in sorted(names)]
    strategy, why = choose_strategy(names, times)
    loops = strategy is MatchStrategy.SEQUENTIAL or cfg.sequential_loop_detection
    return dataclasses.replace(cfg, strategy=strategy, sequential_loop_detection=loops), why


def _matching_options(cfg: MatchConfig) -> pycolmap.FeatureMatchingOptions:
    o = pycolmap.FeatureMatchingOptions()
    o.use_gpu = False
    o.num_threads = cores(cfg.num_threads)
    o.max_num_matches = cfg.max_num_matches
    o.guided_matching = cfg.guided_matching
    o.sift.max_ratio = cfg.max_ratio
    o.sift.max_distance = cfg.max_distance
    o.sift.cross_check = cfg.cross_check
    return o


def _verification_options(cfg: MatchConfig) -> pycolmap.TwoViewGeometryOptions:
    o = pycolmap.TwoViewGeometryOptions()
    o.min_num_inliers = cfg.min_num_inliers
    o.ransac.max_error = cfg.max_error_px
    o.ransac.confidence = cfg.ransac_confidence
    o.ransac.max_num_trials = cfg.max_ransac_trials
    o.ransac.random_seed = cfg.seed
    return o


WORDS_PER_IMAGE = 10
"""Visual words of the vocabulary built per photo (up to ``retrieval_num_words``): k-means'
cost goes as words x training descriptors, and with 4096 words from 100k descriptors it took
5 minutes for 24 photos (``make bench-match``), twenty times exhaustive matching."""
TRAIN_PER_WORD = 40  # training descriptors per word (faiss's k-means asks for 39 or more)


def build_vocab_tree(ws: Workspace, db_path, cfg: MatchConfig) -> tuple[int, int]:
    """Build a vocabulary tree from (a sample of) the workspace's descriptors: WORDS_PER_IMAGE
    words per photo, from TRAIN_PER_WORD descriptors per word.

    Returns (visual words, training descriptors). Descriptors are converted to float as
    COLMAP's retrieval expects (uint8 values as floats).
    """
    rng = np.random.default_rng(cfg.seed)
    with open_database(db_path) as db:
        ids = [im.image_id for im in db.read_all_images()]
        words = int(min(cfg.retrieval_num_words, max(64, WORDS_PER_IMAGE * len(ids))))
        budget = min(cfg.retrieval_max_train_descriptors, TRAIN_PER_WORD * words)
        per_image = max(1, budget // max(1, len(ids)))
        chunks = []
        for i in ids:
            d = np.asarray(db.read_descriptors(i).data)
            if len(d) > per_image:
                d = d[np.sort(rng.choice(len(d), per_image, replace=False))]
            chunks.append(d)
    train = np.concatenate(chunks).astype(np.float32)
    words = int(min(words, max(16, len(train) // 8)))
    index = pycolmap.VisualIndex.create(128, 64)
    opts = pycolmap.VisualIndex.BuildOptions()
    opts.num_visual_words = words
    opts.num_threads = cores(cfg.num_threads)
    pycolmap.set_random_seed(cfg.seed)
    index.build(opts, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, train))
    with ws.new_vocab_tree() as tmp:
        index.write(str(tmp))
    return words, len(train)


def action(ctx: Context) -> Outcome:
    """Match the images of the database and write verified two-view geometries."""
    ws, cfg = ctx.ws, ctx.cfg
    with open_database(ws.database_path) as db:
        names = [im.name for im in db.read_all_images()]
    n_images = len(names)
    if n_images < 2:
        raise UserInputError(f"{ws.database_path} holds {n_images} image(s): nothing to match")
    cfg, why = _resolved(ws, cfg, names)
    log.info("match: %s", why)

    pycolmap.set_random_seed(cfg.seed)
    mopts, vopts = _matching_options(cfg), _verification_options(cfg)
    vocab: tuple[int | None, int | None] = (None, None)
    ws.invalidate(ctx.stage)
    with ws.updating_database() as tmp_db, colmap_log(ws, ctx.stage):
        with open_database(tmp_db) as db:  # a rerun matches afresh
            db.clear_matches()
            db.clear_two_view_geometries()
        if cfg.strategy is MatchStrategy.EXHAUSTIVE:
            pycolmap.match_exhaustive(
                str(tmp_db), mopts, pycolmap.ExhaustivePairingOptions(), vopts, pycolmap.Device.cpu
            )
        elif cfg.strategy is MatchStrategy.SEQUENTIAL:
            popts = pycolmap.SequentialPairingOptions()
            popts.overlap = cfg.sequential_overlap
            popts.quadratic_overlap = cfg.sequential_quadratic_overlap
            if cfg.sequential_loop_detection:
                vocab = build_vocab_tree(ws, tmp_db, cfg)
                popts.loop_detection = True
                popts.vocab_tree_path = ws.vocab_tree_path
            pycolmap.match_sequential(str(tmp_db), mopts, popts, vopts, pycolmap.Device.cpu)
        else:
            vocab = build_vocab_tree(ws, tmp_db, cfg)
            popts = pycolmap.VocabTreePairingOptions()
            popts.num_images = min(cfg.retrieval_num_images + 1, n_images)
            popts.vocab_tree_path = ws.vocab_tree_path
            popts.num_threads = cores(cfg.num_threads)
            pycolmap.match_vocabtree(str(tmp_db), mopts, popts, vopts, pycolmap.Device.cpu)
        summary = match_summary(tmp_db, cfg.min_num_inliers)

    counts = {
        "images": summary.num_images,
        "matched_pairs": summary.num_matched_pairs,
        "verified_pairs": summary.num_verified_pairs,
        "inliers_total": summary.num_inliers_total,
        "images_without_verified_pair": len(summary.images_without_verified_pair),
    }
    if summary.images_without_verified_pair:
        names = ", ".join(summary.images_without_verified_pair[:10])
        log.warning(
            "match: no verified pair for %d image(s): %s",
            len(summary.images_without_verified_pair),
            names,
        )
    details = MatchRecord(
        strategy=cfg.strategy.value,
        unmatched_images=list(summary.images_without_verified_pair),
        vocab_words=vocab[0],
        vocab_train_descriptors=vocab[1],
    )
    log.debug(
        "match (%s): %d verified pairs of %d matched",
        cfg.strategy.value,
        counts["verified_pairs"],
        counts["matched_pairs"],
    )
    return Outcome(counts, [ws.database_path], details)


STAGE = Stage(
    "match",
    "match",
    action,
    requires=(Needs("features", "feature database", "mvs features IMAGES {ws}"),),
    details=MatchRecord,
    key_counts=(
        ("verified_pairs", "verified pairs"),
        ("images_without_verified_pair", "unpaired"),
    ),
    summary="Match tie points and verify pairs geometrically.",
    help="Matching and geometric verification of the tie points in WS.",
)


def run(ws: Workspace, cfg: MatchConfig, force: bool = False) -> StageResult:
    """Match the images of ``ws``'s database and write verified two-view geometries."""
    return run_stage(STAGE, ws, cfg, force)
