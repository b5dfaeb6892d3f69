"""The pipeline table is the one list of stages: a stage added to it is run, recorded,
summarised, shown by `mvs info` and offered by `mvs run --until`, with nothing else to edit."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
from click.testing import CliRunner

from mvs_cli.cli import cli
from mvs_cli.config import load_config
from mvs_cli.pipeline import runner
from mvs_cli.pipeline.lifecycle import Outcome, RunInputs, Stage
from mvs_cli.pipeline.summary import format_counts, format_info
from mvs_cli.records import Details
from mvs_cli.workspace import Workspace


@dataclass(frozen=True)
class TallyRecord(Details):
    """The extra stage's own details (a Details class: the record names it)."""

    names: list[str]


def _tally(ctx) -> Outcome:
    out = ctx.ws.root / "tally.txt"
    names = list(ctx.inputs.names or ())
    out.write_text(f"{len(names)} {ctx.cfg.smooth_iterations}\n")
    return Outcome({"views": len(names), "other": 1}, [out], TallyRecord(names))


EXTRA = Stage(
    "tally",
    "mesh",
    _tally,
    details=TallyRecord,
    key_counts=(("views", "views tallied"),),
    takes=("names",),
    summary="Count the views asked for.",
    help="Write WS/tally.txt: the number of views given with --image.",
)


@pytest.fixture
def table_with_extra(monkeypatch):
    stages = (*runner.STAGES, EXTRA)
    monkeypatch.setattr(runner, "STAGES", stages)
    monkeypatch.setattr(runner, "STAGE_NAMES", (*runner.STAGE_NAMES, "tally"))
    return stages


def test_a_stage_added_to_the_table_is_run_recorded_and_shown(table_with_extra, tmp_path: Path):
    ws = Workspace(tmp_path / "ws")
    cfg = load_config()
    inputs = RunInputs(names=("a.png", "b.png"), known_poses=tmp_path / "not for it")
    (res,) = runner.run_pipeline(ws, cfg, start="tally", until="tally", inputs=inputs)
    assert res.stage == "tally" and not res.skipped and res.counts["views"] == 2
    assert (ws.root / "tally.txt").read_text() == f"2 {cfg.mesh.smooth_iterations}\n"
    # typed details back from the manifest; the summary's key counts; up to date on a rerun
    assert ws.details("tally") == TallyRecord(["a.png", "b.png"])
    assert format_counts("tally", res.counts) == "views tallied 2"
    again = runner.run_pipeline(ws, cfg, start="tally", until="tally", inputs=inputs)
    assert again[0].skipped
    statuses = runner.pipeline_status(ws, cfg)
    assert statuses[-1].stage == "tally" and statuses[-1].state == "done"
    assert "tally" in format_info(str(ws.root), statuses)
    # `mvs run --until` offers it (the choices are read from the table when needed)
    res = CliRunner().invoke(cli, ["run", "--help"])
    assert "|texture|tally]" in res.output
    # and it has its command, made from its declaration: help, run inputs, its section's settings
    res = CliRunner().invoke(cli, ["--help"])
    assert "tally" in res.output and "Count the views asked for." in res.output
    res = CliRunner().invoke(cli, ["tally", "--help"])
    assert "--image" in res.output and "--smooth-iterations" in res.output
    assert "--known-poses" not in res.output and "--dask-workers" not in res.output
    args = ["tally", str(ws.root), "--image", "c.png", "--smooth-iterations", "3"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    assert "tally: views 1, other 1" in res.output
    assert (ws.root / "tally.txt").read_text() == "1 3\n"


def test_a_stage_s_declaration_is_checked():
    with pytest.raises(ValueError, match="no run input 'image_folder'"):
        Stage("x", "mesh", _tally, takes=("image_folder",))
    with pytest.raises(ValueError, match="is not a Details class"):
        Stage("x", "mesh", _tally, details=dict)
    from mvs_cli.cli.stages import stage_command_for

    with pytest.raises(ValueError, match="needs a summary and a help text"):
        stage_command_for(Stage("x", "mesh", _tally))


def test_every_stage_of_the_table_is_declared_whole():
    from mvs_cli.config import SECTIONS

    names = [s.name for s in runner.STAGES]
    assert len(set(names)) == len(names)
    for i, s in enumerate(runner.STAGES):
        assert s.section in SECTIONS, s.name
        assert s.key_counts, s.name  # the summary has something to show
        assert set(s.after) <= set(names[:i]), s.name  # it reads stages before it
        assert s.step in runner.STAGE_NAMES
        assert s.part_of is not None or (s.summary and s.help), s.name  # its command's help
    assert tuple(s.name for s in runner.STAGES if s.part_of is None) == runner.STAGE_NAMES
