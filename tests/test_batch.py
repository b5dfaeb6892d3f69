"""`mvs batch`: two small sample scenes with ground truth and one broken folder; thresholds the
scenes meet and one they miss; the JUnit XML parsed; a rerun that skips what is done.

Tier 1 (thresholds, scene discovery, JUnit) on tiny inputs; tier 2 runs the CLI on two
eight-view subsets of the sample scene at 320 px (about a minute)."""

from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from click.testing import CliRunner

from mvs_cli.batch import (
    SceneResult,
    ThresholdError,
    find_scenes,
    junit_xml,
    parse_thresholds,
)
from mvs_cli.cli import cli

SMALL = [
    "--preset",
    "fast",
    "--features-max-image-size-px",
    "320",
    "--undistort-max-image-size-px",
    "320",
    "--num-sources",
    "3",
    "--coarse-iterations",
    "1",
    "--sfm-num-threads",
    "1",
]


def test_thresholds_parse_and_name_what_is_wrong():
    t = parse_thresholds(
        ["registered_fraction=1.0", "fscore_1pct=0.9"], ["rotation_median_deg=0.1"]
    )
    assert [(x.key, x.bound, x.is_min) for x in t] == [
        ("registered_fraction", 1.0, True),
        ("fscore_1pct", 0.9, True),
        ("rotation_median_deg", 0.1, False),
    ]
    assert t[0].missed(1.0) is None and t[0].missed(0.95) == (
        "registered_fraction = 0.95, wanted >= 1"
    )
    assert t[2].missed(0.2) == "rotation_median_deg = 0.2, wanted <= 0.1"
    assert "not measured" in t[1].missed(None)
    for bad, why in [
        (["fscore"], "KEY=VALUE"),
        (["speed=1"], "unknown key 'speed'"),
        (["faces=many"], "'many' is not a number"),
    ]:
        with pytest.raises(ThresholdError, match=why):
            parse_thresholds(bad, [])


def test_scenes_are_folders_with_images(tmp_path: Path):
    (tmp_path / "a" / "images").mkdir(parents=True)
    (tmp_path / "a" / "gt").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "x.jpg").write_bytes(b"\xff\xd8")
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "notes.txt").write_text("no images")
    (tmp_path / "loose.png").write_bytes(b"")  # not a folder: not a scene
    scenes = {s.name: s for s in find_scenes(tmp_path)}
    assert set(scenes) == {"a", "b", "c"}
    assert (
        scenes["a"].images == tmp_path / "a" / "images" and scenes["a"].gt == tmp_path / "a" / "gt"
    )
    assert scenes["b"].images == tmp_path / "b" and scenes["b"].gt is None
    assert scenes["c"].images is None and "no image" in scenes["c"].problem


def test_junit_xml_has_a_case_per_scene_and_tells_failures_from_errors():
    results = [
        SceneResult("ok", "passed", "ws/ok", {"faces": 10.0}, [], 1.5),
        SceneResult("low", "missed", "ws/low", {"faces": 1.0}, ["faces = 1, wanted >= 5"], 2.0),
        SceneResult("bad", "failed", "ws/bad", {}, ["mvs run failed (exit 2): no images"], 0.1),
    ]
    root = ET.fromstring(junit_xml(results))
    suite = root.find("testsuite")
    assert suite.get("tests") == "3" and suite.get("failures") == "1" and suite.get("errors") == "1"
    cases = {c.get("name"): c for c in suite.findall("testcase")}
    assert cases["ok"].find("failure") is None and cases["ok"].find("error") is None
    assert "wanted >= 5" in cases["low"].find("failure").get("message")
    assert "no images" in cases["bad"].find("error").text
    assert json.loads(cases["ok"].find("system-out").text) == {"faces": 10.0}


@pytest.fixture(scope="module")
def scenes(still_life: Path, tmp_path_factory) -> Path:
    """Two eight-view scenes (views 0-7 and 6-13 of the sample, with its ground truth) and a
    broken one (images that are not images)."""
    root = tmp_path_factory.mktemp("scenes")
    views = sorted((still_life / "images").iterdir())
    for name, part in (("left", views[:8]), ("right", views[6:14])):
        (root / name / "images").mkdir(parents=True)
        for p in part:
            shutil.copy2(p, root / name / "images" / p.name)
        shutil.copytree(still_life / "gt", root / name / "gt")
    (root / "broken" / "images").mkdir(parents=True)
    for i in range(3):
        (root / "broken" / "images" / f"v{i}.png").write_text("not a png")
    return root


@pytest.mark.slow
def test_batch_runs_the_scenes_reports_the_broken_one_and_gates(scenes: Path, tmp_path: Path):
    out, junit = tmp_path / "out", tmp_path / "junit.xml"
    runner = CliRunner()
    res = runner.invoke(
        cli, ["batch", str(scenes), str(out), "--junit", str(junit), "--min", "faces=1000", *SMALL]
    )
    assert res.exit_code == 1, res.output  # the broken scene
    summary = json.loads((out / "summary.json").read_text())
    by_name = {s["scene"]: s for s in summary["scenes"]}
    assert [s["scene"] for s in summary["scenes"]] == ["broken", "left", "right"]
    assert by_name["broken"]["status"] == "failed"
    assert "readable image" in by_name["broken"]["problems"][0]
    for name in ("left", "right"):
        m = by_name[name]["metrics"]
        assert by_name[name]["status"] == "passed", by_name[name]
        assert m["registered_fraction"] == 1.0 and m["registered_images"] == 8
        assert m["rotation_median_deg"] < 1.0  # scored against gt/sparse
        assert 0.0 < m["depth_within_1pct"] <= 1.0 and 0.0 < m["fscore_1pct"] <= 1.0
        assert Path(by_name[name]["report"]).is_file()
    suite = ET.parse(junit).getroot().find("testsuite")
    assert suite.get("tests") == "3" and suite.get("errors") == "1" and suite.get("failures") == "0"
    assert "broken" in res.output and "2 of 3 scenes passed" in res.output

    # the two good scenes only, thresholds they meet: exit 0; the rerun does no work
    good = tmp_path / "good"
    good.mkdir()
    for name in ("left", "right"):
        (good / name).symlink_to(scenes / name)
    shutil.copytree(out / "left", tmp_path / "out2" / "left")
    shutil.copytree(out / "right", tmp_path / "out2" / "right")
    meet = ["--min", "registered_fraction=1.0", "--min", "fscore_1pct=0.01"]
    meet += ["--max", "rotation_median_deg=1.0"]
    res = runner.invoke(cli, ["batch", str(good), str(tmp_path / "out2"), *meet, *SMALL, "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["passed"] == 2
    assert all(s["wall_time_s"] < 60 for s in summary["scenes"])  # every stage up to date
    manifest = json.loads((tmp_path / "out2" / "left" / "workspace.json").read_text())
    old = json.loads((out / "left" / "workspace.json").read_text())
    assert manifest["stages"]["depth"]["finished_at"] == old["stages"]["depth"]["finished_at"]

    # a threshold they miss: exit 1, naming the key
    res = runner.invoke(
        cli, ["batch", str(good), str(tmp_path / "out2"), "--min", "fscore_1pct=0.999", *SMALL]
    )
    assert res.exit_code == 1
    assert "fscore_1pct = " in res.output and "wanted >= 0.999" in res.output


def test_bad_batch_options_exit_2(tmp_path: Path):
    runner = CliRunner()
    res = runner.invoke(cli, ["batch", str(tmp_path / "none"), str(tmp_path / "out")])
    assert res.exit_code == 2 and "is not a folder" in res.output
    (tmp_path / "s" / "a" / "images").mkdir(parents=True)
    res = runner.invoke(cli, ["batch", str(tmp_path / "s"), str(tmp_path / "o"), "--min", "x=1"])
    assert res.exit_code == 2 and "unknown key 'x'" in res.output
    assert not (tmp_path / "o").exists()  # nothing written
