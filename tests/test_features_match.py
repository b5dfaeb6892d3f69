"""features + match on seeded synthetic planar views (ground truth: a plane, homographies)."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from mvs_cli.config import Extractor, MatchStrategy, load_config
from mvs_cli.errors import ImageFolderError
from mvs_cli.io.database import open_database, verified_pairs
from mvs_cli.sift import descriptors_to_u8, root_sift
from mvs_cli.stages import features, match
from mvs_cli.workspace import Workspace

from conftest import planar_views, write_views

CFG = load_config()


def test_root_sift_is_unit_norm_and_u8_conversion():
    d = np.random.default_rng(0).random((5, 128)).astype(np.float32) * 10
    r = root_sift(d)
    assert np.allclose(np.linalg.norm(r, axis=1), 1.0, atol=1e-5)
    assert np.allclose(r**2 * np.abs(d).sum(1, keepdims=True), d, rtol=1e-4)
    u8 = descriptors_to_u8(r)
    assert u8.dtype == np.uint8 and u8.max() <= 255
    assert descriptors_to_u8(np.array([[0.1, 0.6]])).tolist() == [[51, 255]]


@pytest.fixture(scope="module")
def matched_ws(tmp_path_factory) -> tuple[Path, Workspace]:
    root = tmp_path_factory.mktemp("fm")
    images = root / "images"
    write_views(images, planar_views(5))
    ws = Workspace(root / "ws")
    features.run(images, ws, CFG.features)
    match.run(ws, CFG.match)
    return images, ws


def test_database_contents(matched_ws):
    _, ws = matched_ws
    with open_database(ws.database_path) as db:
        assert db.num_images() == 5 and db.num_cameras() == 1
        assert db.num_frames() == 5 and db.num_rigs() == 1
        kp = db.read_keypoints(1)
        assert kp.shape[1] == 4 and len(kp) > 300
        assert kp[:, 0].min() >= 0 and kp[:, 0].max() <= 480 and kp[:, 1].max() <= 360
        cam = db.read_camera(1)
        assert (cam.width, cam.height) == (480, 360)
        assert cam.params[0] == pytest.approx(1.2 * 480)


def test_all_neighbouring_pairs_verified(matched_ws):
    _, ws = matched_ws
    pairs = verified_pairs(ws.database_path)
    for i in range(4):
        key = (f"view_{i:02d}.png", f"view_{i + 1:02d}.png")
        assert pairs.get(key, pairs.get(key[::-1], 0)) >= 100, key
    rec = json.loads(ws.manifest_path.read_text())["stages"]
    assert rec["match"]["counts"]["verified_pairs"] == len(pairs) >= 8
    assert rec["features"]["counts"]["images"] == 5


def test_verified_geometry_is_the_plane(matched_ws):
    """Inlier matches of a planar scene obey the homography: the planar configuration."""
    _, ws = matched_ws
    with open_database(ws.database_path) as db:
        g = db.read_two_view_geometry(1, 2)
        k1, k2 = db.read_keypoints(1)[:, :2], db.read_keypoints(2)[:, :2]
    m = g.inlier_matches
    H = np.asarray(g.H)
    p = np.c_[k1[m[:, 0]], np.ones(len(m))] @ H.T
    err = np.linalg.norm(p[:, :2] / p[:, 2:] - k2[m[:, 1]], axis=1)
    assert np.median(err) < 1.0
    assert g.config in (
        pycolmap.TwoViewGeometryConfiguration.PLANAR,
        pycolmap.TwoViewGeometryConfiguration.PLANAR_OR_PANORAMIC,
        pycolmap.TwoViewGeometryConfiguration.PANORAMIC,
    )


def test_rerun_is_skipped_unless_inputs_or_settings_change(tmp_path: Path):
    import os

    import cv2

    images = tmp_path / "images"
    views = planar_views(4, (240, 180))
    paths = write_views(images, views[:3])
    ws = Workspace(tmp_path / "ws")
    one = dataclasses.replace(CFG.features, num_threads=1)  # no process pool: faster here

    def rerun(features_cfg=one, match_cfg=CFG.match) -> tuple[bool, bool]:
        """Whether features, then match, were skipped as up to date."""
        f = features.run(images, ws, features_cfg)
        return f.skipped, match.run(ws, match_cfg).skipped

    assert rerun() == (False, False)
    assert rerun() == (True, True)
    # the inputs: an image replaced by another, an image's time alone, an image added or
    # removed; each redoes the features and, as they changed, the matches
    cv2.imwrite(str(paths[1]), cv2.cvtColor(views[3], cv2.COLOR_RGB2BGR))
    assert rerun() == (False, False)
    assert rerun() == (True, True)
    st = paths[0].stat()
    os.utime(paths[0], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert rerun() == (False, False)
    assert rerun() == (True, True)
    (added,) = write_views(tmp_path / "more", views[3:])
    added.rename(images / "view_09.png")
    assert rerun() == (False, False) and ws.record("features").counts["images"] == 4
    (images / "view_09.png").unlink()
    assert rerun() == (False, False) and ws.record("features").counts["images"] == 3
    assert rerun() == (True, True)
    # the settings: a stage's own redo it and the stages after it, not those before
    stricter = dataclasses.replace(CFG.match, max_ratio=0.7)
    assert rerun(match_cfg=stricter) == (True, False)
    assert rerun(match_cfg=stricter) == (True, True)
    assert rerun() == (True, False)  # back to the old settings: redo
    fewer = dataclasses.replace(one, max_num_features=1000)
    assert rerun(fewer) == (False, False)
    assert rerun(fewer) == (True, True)
    assert not match.run(ws, CFG.match, force=True).skipped


def test_downscaled_keypoints_are_in_original_pixels(tmp_path: Path):
    images = tmp_path / "images"
    write_views(images, planar_views(2, (960, 720)))
    small = dataclasses.replace(CFG.features, max_image_size_px=480)
    ws_s, ws_f = Workspace(tmp_path / "s"), Workspace(tmp_path / "f")
    features.run(images, ws_s, small)
    features.run(images, ws_f, CFG.features)
    with open_database(ws_s.database_path) as a, open_database(ws_f.database_path) as b:
        ks, kf = a.read_keypoints(1), b.read_keypoints(1)
        assert (a.read_camera(1).width, a.read_camera(1).height) == (960, 720)
    assert ks[:, 0].max() > 900 and ks[:, 1].max() > 650
    # every coarse keypoint lies near a full-resolution one (same image, same frame)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(kf[:, :2]).query(ks[:, :2])
    assert np.median(d) < 1.0


@pytest.mark.parametrize("strategy", [MatchStrategy.SEQUENTIAL, MatchStrategy.RETRIEVAL])
def test_other_strategies(tmp_path: Path, strategy: MatchStrategy):
    images = tmp_path / "images"
    write_views(images, planar_views(6, (320, 240)))
    ws = Workspace(tmp_path / "ws")
    features.run(images, ws, CFG.features)
    cfg = dataclasses.replace(
        CFG.match, strategy=strategy, sequential_overlap=2, retrieval_num_images=2
    )
    res = match.run(ws, cfg)
    pairs = verified_pairs(ws.database_path)
    assert res.counts["verified_pairs"] == len(pairs)
    # at most 2 neighbours per image (+ quadratic overlap for sequential), neighbours found
    assert 5 <= len(pairs) <= 12
    if strategy is MatchStrategy.RETRIEVAL:
        assert ws.vocab_tree_path.is_file()


def test_opencv_extractor(tmp_path: Path):
    images = tmp_path / "images"
    write_views(images, planar_views(2, (320, 240)))
    ws = Workspace(tmp_path / "ws")
    cfg = dataclasses.replace(CFG.features, extractor=Extractor.OPENCV)
    res = features.run(images, ws, cfg)
    assert res.counts["keypoints_min"] > 200
    match.run(ws, CFG.match)
    assert max(verified_pairs(ws.database_path).values()) > 100


def test_failed_rerun_keeps_the_database(tmp_path: Path, matched_ws):
    images, ws = matched_ws
    before = ws.database_path.read_bytes()
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ImageFolderError):
        features.run(empty, ws, CFG.features)
    assert ws.database_path.read_bytes() == before
    assert ws.record("match") is not None


def test_undecodable_images_leave_too_few(tmp_path: Path):
    """Two files pass the header check but one is truncated: fewer than 2 decodable."""
    images = tmp_path / "images"
    (p0, p1) = write_views(images, planar_views(2, (320, 240)), suffix=".jpg")
    data = p1.read_bytes()
    p1.write_bytes(data[: len(data) // 4])
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(ImageFolderError, match="1 decodable image"):
        features.run(images, ws, CFG.features)
    assert not ws.database_path.exists()
    assert [p.name for p in ws.root.iterdir() if p.name.endswith(".tmp")] == []


def test_a_new_image_folder_is_named_in_a_warning(tmp_path: Path, caplog):
    import logging
    import shutil

    first, second = tmp_path / "first", tmp_path / "second"
    write_views(first, planar_views(3))
    shutil.copytree(first, second)
    ws = Workspace(tmp_path / "ws")
    cfg = load_config().features
    features.run(first, ws, cfg)
    with caplog.at_level(logging.WARNING):
        features.run(second, ws, cfg)
    (warning,) = [r.getMessage() for r in caplog.records if "was made from" in r.getMessage()]
    assert str(first.resolve()) in warning and str(second.resolve()) in warning


# ---- the automatic strategy ------------------------------------------------------------------
def test_numbered_and_timed_sequences_are_recognised():
    from mvs_cli.stages.match import numbered_sequence, timed_sequence

    names = [f"walk/IMG_{i:04d}.JPG" for i in range(100, 160)]
    assert numbered_sequence(names) and numbered_sequence(names[::-1])  # name order counts
    assert numbered_sequence(names[::2])  # every second photo kept: steps of 2
    assert not numbered_sequence(names[::3])
    assert not numbered_sequence([f"a{i}.jpg" for i in range(10)] + ["b10.jpg", "b11.jpg"])
    assert not numbered_sequence(["north.jpg", "south.jpg", "east.jpg", "west.jpg"])
    t = [1000.0 + 2.5 * i for i in range(40)]
    assert timed_sequence(t)
    assert not timed_sequence(t[:20] + [None] + t[21:])
    rng = np.random.default_rng(1)
    assert not timed_sequence(list(rng.permutation(t)))  # photos of several cameras, shuffled
    assert not timed_sequence([1000.0 + 3600 * i for i in range(10)])  # an hour apart


def test_auto_matches_every_pair_of_a_small_set_and_picks_by_order_beyond(monkeypatch):
    from mvs_cli.config import MatchConfig, settings_of
    from mvs_cli.stages import match as m

    doc = next(x.doc for x in settings_of(MatchConfig) if x.key == "strategy")
    assert f"up to {m.AUTO_EXHAUSTIVE_MAX_IMAGES} photos" in doc  # the help says the number
    few = [f"view_{i:03d}.png" for i in range(m.AUTO_EXHAUSTIVE_MAX_IMAGES)]
    assert m.choose_strategy(few)[0] is MatchStrategy.EXHAUSTIVE
    n = m.AUTO_EXHAUSTIVE_MAX_IMAGES + 1
    numbered = [f"view_{i:03d}.png" for i in range(n)]
    assert m.choose_strategy(numbered)[0] is MatchStrategy.SEQUENTIAL
    names = [
        f"{chr(97 + i % 26)}{chr(97 + i // 26 % 26)}{chr(97 + i // 676)}.jpg" for i in range(n)
    ]
    assert m.choose_strategy(names)[0] is MatchStrategy.RETRIEVAL
    assert m.choose_strategy(names, [10.0 * i for i in range(n)])[0] is MatchStrategy.SEQUENTIAL


def test_capture_times_are_read_from_exif(tmp_path: Path):
    from PIL import Image

    from mvs_cli.images import capture_time_s

    image = Image.new("RGB", (8, 8))
    exif = Image.Exif()
    exif.get_ifd(0x8769)[36867] = "2026:12:22 10:00:01"
    exif.get_ifd(0x8769)[37521] = "25"
    image.save(tmp_path / "a.jpg", exif=exif)
    image.save(tmp_path / "b.jpg")
    assert capture_time_s(tmp_path / "a.jpg") == pytest.approx(1797933601.25)
    assert capture_time_s(tmp_path / "b.jpg") is None
    assert capture_time_s(tmp_path / "missing.jpg") is None


def test_auto_beyond_the_crossover_matches_a_numbered_walk_in_sequence(tmp_path: Path, monkeypatch):
    from mvs_cli.records import MatchRecord
    from mvs_cli.stages import match as m

    images = tmp_path / "images"
    write_views(images, planar_views(6, (320, 240)))
    ws = Workspace(tmp_path / "ws")
    features.run(images, ws, CFG.features)
    assert CFG.match.strategy is MatchStrategy.AUTO
    match.run(ws, CFG.match)
    assert ws.details("match").strategy == "exhaustive"  # 6 photos: every pair
    assert len(verified_pairs(ws.database_path)) == 15
    monkeypatch.setattr(m, "AUTO_EXHAUSTIVE_MAX_IMAGES", 4)
    cfg = dataclasses.replace(CFG.match, sequential_overlap=1, sequential_quadratic_overlap=False,
                              retrieval_num_images=1)  # fmt: skip
    match.run(ws, cfg, force=True)
    rec = ws.details("match")
    assert isinstance(rec, MatchRecord) and rec.strategy == "sequential"
    assert rec.vocab_words is not None  # with loop closures by retrieval
    assert 5 <= len(verified_pairs(ws.database_path)) < 15
