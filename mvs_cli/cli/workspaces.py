"""The commands over a whole workspace or folder: ``mvs run`` (every step, then the report),
``batch``, ``info``, ``report``, ``sample``, ``export`` and ``config``."""

from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import click

from mvs_cli.cli.app import cli
from mvs_cli.cli.common import (
    RUN_SECTIONS,
    SectionedCommand,
    config_options,
    executor,
    executor_options,
    force_option,
    open_workspace,
    report_result,
    resolve,
    stage_command,
    stage_options,
    workspace_log,
)
from mvs_cli.config import SECTIONS, load_config
from mvs_cli.errors import UserInputError

log = logging.getLogger("mvs_cli")


class _StepChoice(click.Choice):
    """The steps of ``mvs run`` (:data:`mvs_cli.pipeline.runner.STAGE_NAMES`), read from the
    table when first needed: importing the table imports every stage, which a command that
    runs none (``mvs sample``, ``mvs config``) should not wait for."""

    def __init__(self) -> None:
        super().__init__((), case_sensitive=True)

    @property
    def choices(self) -> tuple[str, ...]:  # type: ignore[override]
        from mvs_cli.pipeline.runner import STAGE_NAMES

        return STAGE_NAMES

    @choices.setter
    def choices(self, value: Any) -> None:  # click's __init__ sets it; the table decides
        pass


def _steps() -> tuple[str, ...]:
    from mvs_cli.pipeline.runner import STAGE_NAMES

    return STAGE_NAMES


def _last_step() -> str:
    return _steps()[-1]


@cli.command(cls=SectionedCommand, short_help="Run the whole pipeline on an image folder.")
@click.argument("images", type=click.Path(path_type=Path))
@click.argument("workspace", type=click.Path(path_type=Path))
@click.option(
    "--until",
    type=_StepChoice(),
    default=None,
    help="Last stage to run  [default: the last stage]",
)
@click.option(
    "--report/--no-report",
    "make_report",
    default=True,
    show_default=True,
    help="End with the report, WS/report/index.html (see `mvs report`).",
)
@click.option(
    "--json", "as_json", is_flag=True, help="Print the summary as JSON (stage lines to stderr)."
)
@stage_options(*RUN_SECTIONS)
@executor_options
@force_option
def run(
    images: Path,
    workspace: Path,
    until: str | None,
    make_report: bool,
    as_json: bool,
    scheduler: str | None,
    dask_workers: int | None,
    preset: str,
    config_file: Path | None,
    force: bool,
    **flags: Any,
) -> None:
    """The whole pipeline on an image folder: features, matching, orientation,
    undistortion, depth maps, fusion and mesh, each stage skipped when up to date; then the
    report. Ends with a summary table (or JSON). Every setting of every stage is an option; a
    key that two stages share is spelled with its stage (--sfm-seed, --depth-seed)."""
    import json
    import time

    from mvs_cli.pipeline.runner import run_pipeline
    from mvs_cli.pipeline.summary import RunSummary, WarningCollector

    t0 = time.perf_counter()
    until = until or _last_step()
    args = (workspace, preset, config_file, flags, RUN_SECTIONS)
    collector = WarningCollector()
    logger = logging.getLogger("mvs_cli")
    summary = RunSummary(str(workspace))

    def on_result(res) -> None:
        if as_json:
            with _stdout_to_stderr():
                report_result(res)
        else:
            report_result(res)
        collector.assign(res.stage)
        summary.add(res, collector.by_stage.get(res.stage, ()))

    logger.addHandler(collector)
    try:
        with (
            stage_command("run", *args, create=True) as (ws, cfg),
            executor(ws, scheduler, dask_workers, images),
        ):
            run_pipeline(ws, cfg, images, until=until, force=force, on_result=on_result)
        if make_report:  # once the settings are saved: the report is made from them too
            from mvs_cli.report import write_report

            with ws.locked("run"), workspace_log(ws, "report"):
                summary.report = str(write_report(ws).index_path)
    finally:
        logger.removeHandler(collector)
    summary.warnings = collector.unassigned()
    steps = _steps()
    if steps.index(until) >= steps.index("mesh"):
        summary.mesh = str(ws.mesh_path)
    if until == "texture":
        summary.textured = str(ws.textured_path("obj"))
    summary.total_s = time.perf_counter() - t0
    if as_json:
        click.echo(json.dumps(summary.to_dict(), indent=2))
    else:
        click.echo(summary.format())


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    with contextlib.redirect_stdout(sys.stderr):
        yield


@cli.command(
    cls=SectionedCommand, short_help="The pipeline over every scene of a folder, scored and gated."
)
@click.argument("scenes_dir", type=click.Path(path_type=Path))
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option(
    "--min",
    "mins",
    multiple=True,
    metavar="KEY=VALUE",
    help="A scene fails when its KEY is below VALUE (repeatable; keys: see below).",
)
@click.option(
    "--max",
    "maxs",
    multiple=True,
    metavar="KEY=VALUE",
    help="A scene fails when its KEY is above VALUE (repeatable).",
)
@click.option(
    "--jobs",
    type=click.IntRange(min=1),
    default=None,
    help="Scenes run at once (they share the cores)  [default: 1 per 4 cores]",
)
@click.option("--junit", type=click.Path(path_type=Path, dir_okay=False), help="JUnit XML here.")
@click.option("--json", "as_json", is_flag=True, help="Print summary.json instead of the table.")
@stage_options(*RUN_SECTIONS)
def batch(
    scenes_dir: Path,
    out_dir: Path,
    mins: tuple[str, ...],
    maxs: tuple[str, ...],
    jobs: int | None,
    junit: Path | None,
    as_json: bool,
    preset: str | None,
    config_file: Path | None,
    **flags: Any,
) -> None:
    """`mvs run` for every scene of SCENES_DIR (a sub-folder with images/, or a folder of
    images) into OUT_DIR/<scene>, with the same settings and options as `mvs run`; a scene
    with ground truth (gt/sparse, gt/depth, gt/mesh.ply) is scored. Ends with a table,
    OUT_DIR/summary.json and --junit FILE; exit status 1 when a scene failed or missed a
    threshold. A rerun skips what is done."""
    import json

    import yaml

    from mvs_cli import batch as b
    from mvs_cli.atomic import atomic_write_text
    from mvs_cli.config import to_plain
    from mvs_cli.procs import available_cores

    thresholds = b.parse_thresholds(mins, maxs)
    cfg = resolve(preset, config_file, RUN_SECTIONS, flags)  # checked once, here
    scenes = b.find_scenes(scenes_dir)  # before anything is written
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserInputError(f"cannot create OUT_DIR {out_dir}: {e.strerror or e}") from None
    settings = out_dir / "batch-config.yaml"
    atomic_write_text(settings, yaml.safe_dump(to_plain(cfg), sort_keys=False))
    run_args = ["--config", str(settings)] + (["--preset", preset] if preset else [])
    jobs = jobs or max(1, available_cores() // 4)
    log.info("batch: %d scene(s) of %s, %d at a time", len(scenes), scenes_dir, jobs)

    def progress(res) -> None:
        log.info("batch: %s %s (%.1f s)", res.scene, res.status, res.wall_time_s)

    results = b.run_batch(scenes_dir, out_dir, run_args, thresholds, jobs, on_result=progress)
    summary = b.summary_dict(results, thresholds)
    atomic_write_text(out_dir / "summary.json", json.dumps(summary, indent=1) + "\n")
    if junit is not None:
        atomic_write_text(junit, b.junit_xml(results))
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        click.echo(b.format_table(results))
        click.echo(f"summary: {out_dir / 'summary.json'}" + (f", JUnit: {junit}" if junit else ""))
    if any(r.status != "passed" for r in results):
        click.get_current_context().exit(1)


def _batch_help() -> None:
    import inspect

    from mvs_cli.batch import METRICS

    keys = "\n".join(f"  {k}: {doc}" for k, doc in METRICS.items())
    batch.help = inspect.cleandoc(batch.help or "") + "\n\n\b\nKeys of --min / --max:\n" + keys


_batch_help()


@cli.command(short_help="Where each stage stands: done, stale (and why) or pending.")
@click.argument("workspace", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def info(workspace: Path, as_json: bool) -> None:
    """Each stage of WORKSPACE: done (when, how long, key counts), stale (which input or
    setting changed since it ran) or pending, against the settings its next run uses
    (WS/config.yaml). Reads the workspace; changes nothing."""
    import json

    from mvs_cli.pipeline.runner import pipeline_status
    from mvs_cli.pipeline.summary import format_info, status_to_dict

    ws = open_workspace(workspace)
    if not ws.manifest_path.is_file():
        raise UserInputError(f"{workspace} is not an mvs workspace (no {ws.manifest_path.name})")
    cfg = load_config(None, workspace_config=ws.config_path)
    statuses = pipeline_status(ws, cfg)
    if as_json:
        payload = {"workspace": str(workspace), "stages": [status_to_dict(s) for s in statuses]}
        click.echo(json.dumps(payload, indent=2))
    else:
        click.echo(format_info(str(workspace), statuses))


@cli.command(short_help="The report: WS/report/index.html and report.json.")
@click.argument("workspace", type=click.Path(path_type=Path))
@force_option
def report(workspace: Path, force: bool) -> None:
    """Write WS/report/index.html (one page that opens from disk, no network: counts,
    images, cameras, plots, the mesh) and WS/report/report.json (the same numbers); skipped
    when the workspace has not changed since."""
    from mvs_cli.report import write_report

    ws = open_workspace(workspace)
    if not ws.manifest_path.is_file():
        raise UserInputError(f"{workspace} is not an mvs workspace (no {ws.manifest_path.name})")
    with ws.locked("report"), workspace_log(ws, "report"):
        res = write_report(ws, force=force)
    how = "up to date" if res.skipped else f"{res.wall_time_s:.1f} s, {res.size_mb:.1f} MB"
    click.echo(f"report: {res.index_path} ({how})")


class _SizeType(click.ParamType):
    name = "WxH"

    def convert(self, value: Any, param: Any, ctx: Any) -> tuple[int, int]:
        if isinstance(value, tuple):
            return value
        w, sep, h = str(value).lower().partition("x")
        if not sep or not w.isdigit() or not h.isdigit() or int(w) < 16 or int(h) < 16:
            self.fail(f"{value!r} is not WIDTHxHEIGHT in pixels (16 or more each)", param, ctx)
        return int(w), int(h)


@cli.command(short_help="Write a synthetic sample scene with ground truth.")
@click.argument("name", required=False)
@click.argument("directory", required=False, type=click.Path(path_type=Path))
@click.option("--list", "list_", is_flag=True, help="List the sample scenes.")
@click.option("--force", is_flag=True, help="Write into a non-empty folder.")
@click.option(
    "--views", type=click.IntRange(2, 10_000), default=None,
    help="Render this many views (default: the scene's own).",
)  # fmt: skip
@click.option(
    "--size", "size_px", type=_SizeType(), default=None,
    help="Image size WxH in pixels, e.g. 1600x1200 (the same field of view across).",
)  # fmt: skip
@click.option(
    "--layout", type=click.Choice(["ring", "grid"]), default=None,
    help="ring: views on a walk around the scene (default); grid: a drone's survey above it.",
)  # fmt: skip
def sample(
    name: str | None,
    directory: Path | None,
    list_: bool,
    force: bool,
    views: int | None,
    size_px: tuple[int, int] | None,
    layout: str | None,
) -> None:
    """Write a synthetic sample scene with ground truth (NAME DIR), or --list them. --views,
    --size and --layout render it from any number of views at any size (scale tests)."""
    from mvs_cli.sample import DEFAULT_SCENE, list_scenes, write_scene

    if list_:
        for scene, doc in list_scenes():
            mark = " (default)" if scene == DEFAULT_SCENE else ""
            click.echo(f"{scene}{mark}: {doc}")
        return
    if name is None or directory is None:
        raise click.UsageError("give NAME and DIR (see `mvs sample --list`)")
    s = write_scene(name, directory, force=force, num_views=views, size_px=size_px, layout=layout)
    how = "already there, kept" if s.reused else f"{s.wall_time_s:.1f} s"
    click.echo(
        f"sample: {s.name}: {s.num_views} views {s.width_px}x{s.height_px} in {s.out_dir} ({how})"
    )


def _export_formats() -> tuple[str, ...]:
    from mvs_cli.export import FORMATS

    return FORMATS


@cli.command(short_help="Write the results for other tools: COLMAP, nerfstudio, PLY, OBJ, glTF.")
@click.argument("workspace", type=click.Path(path_type=Path))
@click.argument("fmt", metavar="FORMAT", type=click.Choice(_export_formats()))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--force", is_flag=True, help="Replace OUT, and everything in it, if not empty.")
def export(workspace: Path, fmt: str, out: Path, force: bool) -> None:
    """Export WORKSPACE's results as FORMAT into the folder OUT: colmap-text / colmap-bin
    (OUT/sparse: the SfM model; OUT/dense/{images,sparse}: the undistorted images and their
    PINHOLE model), nerfstudio (OUT/transforms.json, images/, sparse_pc.ply), ply (the fused
    points with normals and colours), obj / glb / mesh-ply (the mesh, vertex colours),
    textured (the textured model of `mvs texture`: OBJ + MTL + PNG, and GLB)."""
    from mvs_cli.export import export as run_export

    ws = open_workspace(workspace)
    with ws.locked("export"):
        res = run_export(ws, fmt, out, force=force)
    counts = ", ".join(f"{k} {v}" for k, v in res.counts.items())
    click.echo(
        f"export: {res.format} in {res.out}: {counts} ({len(res.files)} files, "
        f"{res.wall_time_s:.1f} s)"
    )


@cli.command("config", short_help="Show the resolved configuration and its docs.")
@click.argument("workspace", required=False, type=click.Path(path_type=Path))
@config_options
@click.option("--docs", is_flag=True, help="List every key with its unit, values and default.")
def config_cmd(workspace: Path | None, preset: str, config_file: Path | None, docs: bool) -> None:
    """Print the resolved configuration: of WORKSPACE (the settings its next run uses, from
    WS/config.yaml), else of the preset; with --docs, every key documented."""
    import yaml

    from mvs_cli.config import settings_of, to_plain

    if docs:
        for section, cls in SECTIONS.items():
            click.echo(f"{section}:")
            for s in settings_of(cls):
                unit = f" [{s.unit}]" if s.unit else ""
                click.echo(f"  {s.key} = {to_plain(s.default)!r}{unit}: {s.doc}; {s.rule}")
        return
    ws_config = None if workspace is None else open_workspace(workspace).config_path
    if ws_config is not None and not ws_config.is_file():
        raise UserInputError(f"{workspace} has no settings yet ({ws_config}): run a stage first")
    cfg = load_config(preset, config_file, workspace_config=ws_config)
    click.echo(yaml.safe_dump(to_plain(cfg), sort_keys=False), nl=False)
