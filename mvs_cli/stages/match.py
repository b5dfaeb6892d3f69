"""``mvs match WS``: descriptor matching and geometric verification, with pycolmap.

Strategies: ``exhaustive`` (every pair; small sets), ``sequential`` (each image with the next
``sequential_overlap`` ones in name order, for video-like sequences), ``retrieval`` (each image
with its ``retrieval_num_images`` most similar ones by a vocabulary tree, for hundreds of
images). The vocabulary tree is built offline from the workspace's own descriptors
(``WS/vocab_tree.bin``), so no download is needed.
"""

from __future__ import annotations

import logging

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


def build_vocab_tree(ws: Workspace, db_path, cfg: MatchConfig) -> tuple[int, int]:
    """Build a vocabulary tree from (a sample of) the workspace's descriptors.

    Returns (visual words, training descriptors). Descriptors are converted to float as
    COLMAP's retrieval expects (uint8 values as floats).
    """
    rng = np.random.default_rng(cfg.seed)
    with open_database(db_path) as db:
        ids = [im.image_id for im in db.read_all_images()]
        per_image = max(1, cfg.retrieval_max_train_descriptors // max(1, len(ids)))
        chunks = []
        for i in ids:
            d = np.asarray(db.read_descriptors(i).data)
            if len(d) > per_image:
                d = d[np.sort(rng.choice(len(d), per_image, replace=False))]
            chunks.append(d)
    train = np.concatenate(chunks).astype(np.float32)
    words = int(min(cfg.retrieval_num_words, max(16, len(train) // 8)))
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
        n_images = db.num_images()
    if n_images < 2:
        raise UserInputError(f"{ws.database_path} holds {n_images} image(s): nothing to match")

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
