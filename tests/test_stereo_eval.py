"""`mvs stereo-eval` scores every pair: one that fails is reported, counted as all pixels bad,
and the pairs after it are still scored; the exit status is then 1."""

from __future__ import annotations

import json
from pathlib import Path

from click.testing import CliRunner

from mvs_cli.cli import cli
from mvs_cli.errors import NoDepthViewsError
from mvs_cli.eval import stereo


def _dataset(root: Path, names: list[str]) -> Path:
    for name in names:
        scene = root / name
        (scene / "gt_colmap").mkdir(parents=True)
        for f in stereo.REQUIRED[:-1]:
            (scene / f).write_bytes(b"")
    return root


def test_a_failing_pair_is_reported_and_the_others_scored(tmp_path: Path, monkeypatch):
    data = _dataset(tmp_path / "data", ["Alpha", "Beta", "Gamma"])

    def fake(scene: Path, work: Path, cfg, force=False, two_view=None) -> stereo.StereoResult:
        if scene.name == "Beta":
            raise NoDepthViewsError("no view of Beta can get a depth map (narrow baseline)")
        return stereo.StereoResult(scene.name, 0.1, 0.05, 0.9, 1.0, 0.5)

    monkeypatch.setattr(stereo, "evaluate_scene", fake)
    r = CliRunner().invoke(cli, ["stereo-eval", str(data), "--work", str(tmp_path / "w")])
    assert r.exit_code == 1
    lines = r.stdout.splitlines()
    assert [ln.split()[0] for ln in lines[1:5]] == ["Alpha", "Beta", "Gamma", "mean"]
    assert lines[2].split()[1:3] == ["1.000", "1.000"]  # Beta: every pixel bad
    assert lines[4].split()[1] == f"{(0.1 + 1.0 + 0.1) / 3:.3f}"  # in the mean
    assert "Beta FAILED: no view of Beta can get a depth map (narrow baseline)" in r.stdout
    assert "1 of 3 pairs failed: Beta" in r.stderr
    r = CliRunner().invoke(cli, ["stereo-eval", str(data), "--work", str(tmp_path / "w"), "--json"])
    rows = json.loads(r.stdout)
    assert [x["error"] is None for x in rows] == [True, False, True] and r.exit_code == 1
