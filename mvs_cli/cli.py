"""The ``mvs`` command: thin click adapters over ``mvs_cli.stages.<stage>.run``.

A user's mistake (``UserInputError``) becomes a one-line message and exit status 2; ``-v``
adds the traceback. Nothing else happens here: the work is in the stages.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import traceback
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import click

from mvs_cli import __version__
from mvs_cli.config import PRESET_NAMES, SECTIONS, PipelineConfig, load_config
from mvs_cli.errors import UserInputError
from mvs_cli.options import add_options, overrides_from
from mvs_cli.procs import Terminated, sigterm_as_interrupt

log = logging.getLogger("mvs_cli")


class _Group(click.Group):
    """Maps library errors onto messages and exit codes, in one place."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except UserInputError as e:
            if (ctx.obj or {}).get("verbose", 0) > 0:
                traceback.print_exc()
            click.echo(f"mvs: error: {e}", err=True)
            ctx.exit(2)
        except OSError as e:  # a full disk or a forbidden folder outside any stage's work
            from mvs_cli.atomic import storage_error

            mapped = storage_error(e, Path.cwd(), writing=False)  # names e.filename if any
            if mapped is None:
                raise
            click.echo(f"mvs: error: {mapped}", err=True)
            ctx.exit(2)
        except Terminated:
            click.echo("mvs: terminated; finished artifacts are kept", err=True)
            ctx.exit(143)
        except KeyboardInterrupt:
            click.echo("mvs: interrupted; finished artifacts are kept", err=True)
            ctx.exit(130)


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 0 else logging.INFO)
    logger = logging.getLogger("mvs_cli")
    logger.setLevel(level)
    for h in [h for h in logger.handlers if getattr(h, "_mvs_cli", False)]:
        logger.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)  # the stream of this invocation
    handler.setFormatter(logging.Formatter("%(levelname).1s %(message)s"))
    handler._mvs_cli = True  # type: ignore[attr-defined]
    logger.addHandler(handler)
    logger.propagate = False


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="mvs")
@click.option("-v", "--verbose", count=True, help="More output; tracebacks for errors.")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors.")
@click.pass_context
def cli(ctx: click.Context, verbose: int, quiet: bool) -> None:
    """mvs: photogrammetry from the command line (photos in; cameras, depth, mesh out)."""
    ctx.obj = {"verbose": verbose}
    _setup_logging(verbose, quiet)


class _SectionedCommand(click.Command):
    """A command whose --help lists its own options first, then the generated settings of
    each config section under that section's heading (``mvs run``, ``mvs batch``)."""

    def format_options(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        own: list[tuple[str, str]] = []
        by_section: dict[str, list[tuple[str, str]]] = {}
        for param in self.get_params(ctx):
            if not isinstance(param, click.Option):
                continue
            record = param.get_help_record(ctx)
            if record is None:
                continue
            section = param.name.split("__")[0] if param.name and "__" in param.name else None
            (own if section is None else by_section.setdefault(section, [])).append(record)
        with formatter.section("Options"):
            formatter.write_dl(own)
        for section, records in by_section.items():
            with formatter.section(f"{section} settings"):
                formatter.write_dl(records)


# ---- shared options ------------------------------------------------------------------------
def _config_options(f):
    f = click.option(
        "--config",
        "config_file",
        type=click.Path(path_type=Path, dir_okay=False),
        help="YAML file of overrides, one section per stage (features:, match:, ...).",
    )(f)
    f = click.option(
        "--preset",
        type=click.Choice(PRESET_NAMES),
        default=None,
        help="Preset shipped with mvs: fast, default or high. Without it, the settings the "
        "workspace last ran with (WS/config.yaml), else default.",
    )(f)
    return f


def _executor_options(f):
    f = click.option(
        "--dask-workers",
        type=click.IntRange(min=1),
        default=None,
        help="Per-view work on a Dask LocalCluster of N worker processes started here "
        "(needs the dask extra).",
    )(f)
    return click.option(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="Per-view work on the running Dask cluster at ADDRESS (tcp://HOST:8786); the "
        "workspace must be on storage every worker sees.",
    )(f)


@contextlib.contextmanager
def _executor(
    ws, scheduler: str | None, dask_workers: int | None, images: Path | None = None
) -> Iterator[None]:
    """The per-view work on the executor the options ask for; on Dask, every worker must see
    the workspace and (``images``) the image folder, checked with one of its files."""
    from mvs_cli import executors
    from mvs_cli.images import SUPPORTED_SUFFIXES

    with executors.from_options(scheduler, dask_workers) as ex:
        ex.check_workspace(ws.root)
        if isinstance(ex, executors.DaskExecutor) and images is not None and images.is_dir():
            sample = next(
                (p for p in sorted(images.rglob("*")) if p.suffix.lower() in SUPPORTED_SUFFIXES),
                None,
            )
            if sample is not None:
                ex.check_file(sample, "the image folder")
        yield


def _force_option(f):
    return click.option("--force", is_flag=True, help="Redo the stage even if up to date.")(f)


def _stage_options(*sections: str):
    """The generated options of ``sections`` (every setting), then --preset, --config."""

    def decorate(f):
        return add_options(sections)(_config_options(f))

    return decorate


def _resolve(
    preset: str | None,
    config_file: Path | None,
    sections: tuple[str, ...],
    flags: dict[str, Any],
    workspace: Path | None = None,
) -> PipelineConfig:
    """The settings: the workspace's own (or the preset), the --config file, the options."""
    overrides, labels = overrides_from(flags, sections)
    ws_config = None if workspace is None else _ws(workspace).config_path
    return load_config(preset, config_file, overrides, labels, workspace_config=ws_config)


@contextlib.contextmanager
def _stage_command(
    name: str,
    workspace: Path,
    preset: str | None,
    config_file: Path | None,
    flags: dict[str, Any],
    sections: tuple[str, ...] | None = None,
    create: bool = False,
) -> Iterator[tuple[Any, PipelineConfig]]:
    """What every stage command does around its stages: resolve the settings (of ``sections``,
    by default the command's own), hold the workspace's lock (``create``: make the folder),
    and when the stages succeeded keep the settings as the workspace's. Yields (workspace,
    settings)."""
    from mvs_cli.config import to_plain

    cfg = _resolve(preset, config_file, sections or (name,), flags, workspace)
    ws = _ws(workspace)
    with ws.locked(name, create=create), _workspace_log(ws, name):
        yield ws, cfg
        ws.save_settings(to_plain(cfg))
        if preset is not None or (ws.manifest_path.is_file() and ws.preset() is None):
            ws.save_preset(preset or "default")  # what the report compares the settings with


@contextlib.contextmanager
def _workspace_log(ws, command: str) -> Iterator[None]:
    """mvs's log lines (info and up) also go to ``WS/logs/mvs.log`` while ``command`` runs;
    a workspace where the log cannot be written runs without it."""
    if not ws.root.is_dir():
        yield
        return
    try:
        ws.logs_dir.mkdir(exist_ok=True)
        handler = logging.FileHandler(ws.mvs_log_path, encoding="utf-8")
    except OSError:
        log.debug("cannot write %s: running without it", ws.mvs_log_path)
        yield
        return
    handler.setLevel(logging.INFO)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logger = logging.getLogger("mvs_cli")

    def to_file(level: int, msg: str, *args: Any) -> None:  # this file only, not stderr
        handler.handle(logger.makeRecord(logger.name, level, __file__, 0, msg, args, None))

    to_file(logging.INFO, "mvs %s: %s in %s", __version__, command, ws.root)
    logger.addHandler(handler)
    try:
        yield
    except UserInputError as e:
        to_file(logging.ERROR, "%s", e)
        raise
    except KeyboardInterrupt:
        to_file(logging.ERROR, "interrupted; finished artifacts are kept")
        raise
    finally:
        logger.removeHandler(handler)
        handler.close()


def _report(result) -> None:
    if result.skipped:
        click.echo(f"{result.stage}: up to date (use --force to redo)")
        return
    counts = ", ".join(f"{k} {v}" for k, v in result.counts.items())
    click.echo(f"{result.stage}: {counts} ({result.wall_time_s:.1f} s)")


# ---- commands ----------------------------------------------------------------------------
# ---- stage commands --------------------------------------------------------------------------
def _ws(workspace: Path):
    from mvs_cli.workspace import Workspace

    return Workspace(workspace)


@cli.command(short_help="Tie points: SIFT keypoints and camera priors into WS/database.db.")
@click.argument("images", type=click.Path(path_type=Path))
@click.argument("workspace", type=click.Path(path_type=Path))
@_stage_options("features")
@_executor_options
@_force_option
def features(
    images: Path,
    workspace: Path,
    scheduler: str | None,
    dask_workers: int | None,
    preset: str,
    config_file: Path | None,
    force: bool,
    **flags: Any,
) -> None:
    """Tie points: SIFT keypoints and camera priors of the images in IMAGES into
    WS/database.db."""
    from mvs_cli.stages import features as stage

    args = (workspace, preset, config_file, flags)
    with (
        _stage_command("features", *args, create=True) as (ws, cfg),
        _executor(ws, scheduler, dask_workers, images),
    ):
        _report(stage.run(images, ws, cfg.features, force=force))


@cli.command(short_help="Match tie points and verify pairs geometrically.")
@click.argument("workspace", type=click.Path(path_type=Path))
@_stage_options("match")
@_force_option
def match(
    workspace: Path, preset: str, config_file: Path | None, force: bool, **flags: Any
) -> None:
    """Matching and geometric verification of the tie points in WS."""
    from mvs_cli.stages import match as stage

    with _stage_command("match", workspace, preset, config_file, flags) as (ws, cfg):
        _report(stage.run(ws, cfg.match, force=force))


@cli.command(short_help="Orientation: camera poses, intrinsics and sparse points.")
@click.argument("workspace", type=click.Path(path_type=Path))
@click.option(
    "--known-poses",
    type=click.Path(path_type=Path),
    help="COLMAP model (text or binary) whose cameras and poses are kept fixed; "
    "only points are triangulated.",
)
@click.option(
    "--check",
    is_flag=True,
    help="Run every engine and compare the others' largest models with this engine's.",
)
@_stage_options("sfm")
@_force_option
def sfm(
    workspace: Path,
    known_poses: Path | None,
    check: bool,
    preset: str,
    config_file: Path | None,
    force: bool,
    **flags: Any,
) -> None:
    """Orientation by incremental structure from motion into WS/sparse/<engine>/<k>/."""
    with _stage_command("sfm", workspace, preset, config_file, flags) as (ws, cfg):
        _sfm(ws, cfg, known_poses, check, force)


def _sfm(ws, cfg: PipelineConfig, known_poses: Path | None, check: bool, force: bool) -> None:
    from mvs_cli.stages import sfm as stage

    if not check:
        _report(stage.run(ws, cfg.sfm, force=force, known_poses=known_poses))
        return
    if known_poses is not None:
        raise click.UsageError("--check and --known-poses cannot be combined")
    from mvs_cli.eval.sfm import format_comparison
    from mvs_cli.eval.sfm.check import run_check

    main_res, checked = run_check(ws, cfg.sfm, force=force)
    main = cfg.sfm.engine.value
    for c in checked:
        click.echo(f"[{c.engine}] ", nl=False)
        if c.result is None:
            click.echo(f"no model: {c.error}")
        else:
            _report(c.result)
    click.echo(f"[{main}] ", nl=False)
    _report(main_res)
    for c in checked:
        if c.result is None:
            continue
        if c.comparison is None:
            click.echo(f"{main} against {c.engine}: not comparable: {c.error}")
        else:
            click.echo(format_comparison(c.comparison, main, c.engine, per_image=False))


def _comparison_command(
    model_a: Path,
    models: list[Path],
    as_json: bool,
    max_rotation_deg: float | None,
    max_position: float | None,
    labels: tuple[str, ...],
) -> None:
    """Each of ``models`` against ``model_a`` (``labels``: A's, then one per model); JSON: one
    comparison, or a list of them (with ``model``) for several; exit 1 when one exceeds."""
    import json

    from mvs_cli.eval.sfm import compare_models, exceeds, format_comparison
    from mvs_cli.io.colmap_model import load_model

    reference = load_model(model_a)
    rows, failed = [], False
    for path, label in zip(models, labels[1:], strict=True):
        comparison = compare_models(reference, load_model(path))
        reasons = exceeds(comparison, max_rotation_deg, max_position)
        failed |= bool(reasons)
        rows.append({"model": str(path), **comparison.to_dict(), "exceeded": reasons})
        if not as_json:
            click.echo(format_comparison(comparison, labels[0], label))
            for r in reasons:
                click.echo(f"exceeded: {r}")
    if as_json:
        if len(rows) == 1:
            rows[0].pop("model")
        click.echo(json.dumps(rows[0] if len(rows) == 1 else rows, indent=2))
    if failed:
        click.get_current_context().exit(1)


def _threshold_options(units: str):
    def decorate(f):
        return _thresholds(f, units)

    return decorate


def _thresholds(f, units: str):
    f = click.option(
        "--max-position",
        type=float,
        help=f"Exit 1 when an image's position error exceeds this ({units}).",
    )(f)
    f = click.option(
        "--max-rotation-deg",
        type=float,
        help="Exit 1 when an image's rotation error exceeds this, deg.",
    )(f)
    return click.option("--json", "as_json", is_flag=True, help="Print JSON.")(f)


@cli.command("sfm-compare", short_help="Compare models (images matched by name).")
@click.argument("model_a", type=click.Path(path_type=Path))
@click.argument("models", nargs=-1, required=True, type=click.Path(path_type=Path))
@_threshold_options("MODEL_A's units")
def sfm_compare(
    model_a: Path,
    models: tuple[Path, ...],
    as_json: bool,
    max_rotation_deg: float | None,
    max_position: float | None,
) -> None:
    """Align MODEL_B (and each further model, e.g. WS/sparse/pycolmap/0 and
    WS/sparse/global/0) to MODEL_A (robust similarity) and report per-image and relative pose
    errors; exit 1 when the thresholds are exceeded."""
    labels = ("A", *(chr(ord("B") + k) for k in range(len(models))))
    _comparison_command(model_a, list(models), as_json, max_rotation_deg, max_position, labels)


@cli.command("sfm-eval", short_help="Score a model against ground-truth cameras.")
@click.argument("model", type=click.Path(path_type=Path))
@click.option(
    "--gt",
    "gt_model",
    required=True,
    type=click.Path(path_type=Path),
    help="Ground-truth COLMAP model (e.g. a dataset's gt_colmap).",
)
@_threshold_options("the ground truth's units")
def sfm_eval(
    model: Path,
    gt_model: Path,
    as_json: bool,
    max_rotation_deg: float | None,
    max_position: float | None,
) -> None:
    """Errors of MODEL against the ground truth: aligned rotation/position per image, and
    alignment-free relative rotation and translation-direction errors with their AUC."""
    _comparison_command(
        gt_model, [model], as_json, max_rotation_deg, max_position, ("truth", "model")
    )


@cli.command(short_help="Undistort the registered images into WS/dense/.")
@click.argument("workspace", type=click.Path(path_type=Path))
@_stage_options("undistort")
@_force_option
def undistort(
    workspace: Path, preset: str, config_file: Path | None, force: bool, **flags: Any
) -> None:
    """Pinhole images of the largest model's views into WS/dense/ (images and model)."""
    from mvs_cli.stages import undistort as stage

    with _stage_command("undistort", workspace, preset, config_file, flags) as (ws, cfg):
        _report(stage.run(ws, cfg.undistort, force=force))


@cli.command(short_help="Depth, normal and confidence maps by multi-view PatchMatch.")
@click.argument("workspace", type=click.Path(path_type=Path))
@click.option(
    "--image",
    "images",
    multiple=True,
    help="Only this view (repeatable); its sources are computed too.",
)
@_stage_options("depth")
@_executor_options
@_force_option
def depth(
    workspace: Path,
    images: tuple[str, ...],
    scheduler: str | None,
    dask_workers: int | None,
    preset: str,
    config_file: Path | None,
    force: bool,
    **flags: Any,
) -> None:
    """Per-view depth maps into WS/depth/<image>.npz (+ preview PNG, COLMAP layout)."""
    from mvs_cli.stages import depth as stage

    with (
        _stage_command("depth", workspace, preset, config_file, flags) as (ws, cfg),
        _executor(ws, scheduler, dask_workers),
    ):
        _report(stage.run(ws, cfg.depth, force=force, names=list(images) or None))


@cli.command("depth-eval", short_help="Score depth maps against ground-truth depth.")
@click.argument("workspace", type=click.Path(path_type=Path))
@click.option(
    "--gt-depth",
    required=True,
    type=click.Path(path_type=Path),
    help="Folder of ground-truth depth maps <image name>.npz (key 'depth').",
)
@click.option(
    "--gt-cameras",
    type=click.Path(path_type=Path),
    help="The ground truth's COLMAP model: a self-calibrated workspace is aligned to its "
    "cameras (its scale) first.",
)
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def depth_eval(workspace: Path, gt_depth: Path, gt_cameras: Path | None, as_json: bool) -> None:
    """Per view and mean: fraction of ground-truth pixels within 0.5/1/2 % of the truth,
    completeness, accuracy of the estimated pixels, median relative error, in the ground
    truth's units (a self-calibrated workspace needs --gt-cameras)."""
    import json

    from mvs_cli.eval.depth import evaluate_workspace, format_scores, scores_to_dict

    scores = evaluate_workspace(_ws(workspace), gt_depth, gt_cameras)
    if as_json:
        click.echo(json.dumps(scores_to_dict(scores), indent=2))
    else:
        click.echo(format_scores(scores))


@cli.command("stereo-eval", short_help="Score two-view depth on Middlebury 2014 pairs.")
@click.argument("dataset_dir", type=click.Path(path_type=Path))
@click.option(
    "--work",
    required=True,
    type=click.Path(path_type=Path),
    help="Folder for the workspaces, one per scene (DIR/<scene>/).",
)
@click.option("--scene", "scenes", multiple=True, help="Only this scene (repeatable).")
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@_config_options
@_force_option
def stereo_eval(
    dataset_dir: Path,
    work: Path,
    scenes: tuple[str, ...],
    as_json: bool,
    preset: str,
    config_file: Path | None,
    force: bool,
) -> None:
    """Orient each pair from its gt_colmap, compute the depth of im0.png with im1.png as its
    source, and score bad-2.0 (all pixels and non-occluded; missing counts as bad). A pair that
    fails is reported and counted as all pixels bad, the others are still scored, and the exit
    status is then 1."""
    import json

    from mvs_cli.eval import stereo

    cfg = load_config(preset, config_file)
    results = stereo.evaluate(dataset_dir, work, cfg, scenes=list(scenes) or None, force=force)
    if as_json:
        click.echo(json.dumps([r.to_dict() for r in results], indent=2))
    else:
        click.echo(stereo.format_results(results))
    failed = [r.scene for r in results if r.error is not None]
    if failed:
        click.echo(
            f"mvs: {len(failed)} of {len(results)} pairs failed: {', '.join(failed)}", err=True
        )
        click.get_current_context().exit(1)


def _report_fuse(res) -> None:
    _report(res)
    c = res.counts
    if "ours_to_colmap_median" in c:
        click.echo(
            f"fuse: our surface to COLMAP's points: median {c['ours_to_colmap_median']:.4g} "
            f"({c['ours_to_colmap_median_voxels']:.2f} voxels), 90 % within "
            f"{c['ours_to_colmap_p90']:.4g}; COLMAP's points to ours: median "
            f"{c.get('colmap_to_ours_median', float('nan')):.4g}"
        )


# ---- calibrated cameras and rigs -----------------------------------------------------------
def _board_options(f):
    from mvs_cli.rig.calibrate import DEFAULT_DICTIONARY, PATTERNS
    from mvs_cli.rig.cameras import MODELS

    for decl in reversed(
        [
            click.option(
                "--pattern",
                type=click.Choice(PATTERNS),
                default="chessboard",
                show_default=True,
                help="The target: a chessboard, or a ChArUco board (seen in part too).",
            ),
            click.option(
                "--board",
                "board_size",
                required=True,
                help="COLSxROWS: a chessboard's inner corners (9x6), a ChArUco board's squares.",
            ),
            click.option(
                "--square",
                type=float,
                default=1.0,
                show_default=True,
                help="Side of a square, in the units wanted for the rig's baseline (e.g. m).",
            ),
            click.option(
                "--marker",
                type=float,
                default=None,
                help="ChArUco: side of a marker (same units); default 0.75 of --square.",
            ),
            click.option(
                "--dictionary",
                default=DEFAULT_DICTIONARY,
                show_default=True,
                help="ChArUco: OpenCV's ArUco dictionary of the markers.",
            ),
            click.option(
                "--model",
                type=click.Choice(list(MODELS)),
                default="OPENCV",
                show_default=True,
                help="COLMAP camera model fitted (its distortion terms; one or two focals).",
            ),
            click.option("--json", "as_json", is_flag=True, help="Print JSON."),
        ]
    ):
        f = decl(f)
    return f


def _board(pattern: str, board_size: str, square: float, marker, dictionary: str):
    from mvs_cli.rig.calibrate import parse_board

    return parse_board(pattern, board_size, square, marker, dictionary)


def _echo_json(data: Any) -> None:
    import json

    click.echo(json.dumps(data, indent=2))


@cli.command(short_help="Camera intrinsics and distortion from views of a planar target.")
@click.argument("images", nargs=-1, required=True, type=click.Path(path_type=Path))
@_board_options
@click.option(
    "--output",
    "-o",
    type=click.Path(path_type=Path, dir_okay=False),
    help="Write the camera file (JSON) that `mvs features --camera FILE` reads.",
)
def calibrate(
    images: tuple[Path, ...],
    pattern: str,
    board_size: str,
    square: float,
    marker: float | None,
    dictionary: str,
    model: str,
    as_json: bool,
    output: Path | None,
) -> None:
    """Calibrate a camera from IMAGES (folders, files or quoted glob patterns) of a chessboard
    or ChArUco board: Zhang's method with subpixel corners. Images where the board is not found
    are listed and skipped. Parameters in COLMAP's order and pixel convention."""
    from mvs_cli.rig import calibrate as rig_calibrate

    board = _board(pattern, board_size, square, marker, dictionary)
    result = rig_calibrate.run(list(images), board, model, output)
    if as_json:
        _echo_json(result)
        return
    for name, err in result["per_image_rms_px"].items():
        click.echo(f"{name}: {err:.3f} px")
    for name, why in result["skipped_reasons"].items():
        click.echo(f"{name}: skipped: {why}")
    params = ", ".join(f"{v:.6g}" for v in result["params"])
    click.echo(
        f"calibrate: {result['model']} {result['width']}x{result['height']} [{params}], "
        f"RMS {result['rms_px']:.3f} px over {len(result['images_used'])} images"
    )
    if output is not None:
        click.echo(f"camera file: {output}")


@cli.command("calibrate-stereo", short_help="A stereo rig: both cameras, R and t, rectification.")
@click.argument("left", type=click.Path(path_type=Path))
@click.argument("right", type=click.Path(path_type=Path))
@_board_options
@click.option(
    "--alpha",
    type=float,
    default=0.0,
    show_default=True,
    help="Rectification crop: 0 keeps only valid pixels, 1 every pixel of the images.",
)
@click.option(
    "--output",
    "-o",
    type=click.Path(path_type=Path, dir_okay=False),
    help="Write the rig file (JSON) that `mvs stereo --rig FILE` reads.",
)
def calibrate_stereo(
    left: Path,
    right: Path,
    pattern: str,
    board_size: str,
    square: float,
    marker: float | None,
    dictionary: str,
    model: str,
    as_json: bool,
    alpha: float,
    output: Path | None,
) -> None:
    """Calibrate a stereo rig from pairs of target views: LEFT and RIGHT are folders or quoted
    glob patterns ('calib/left*.jpg'), paired by the number in their names (left03 with
    right03). Each camera alone, then stereoCalibrate (R, t: right from left, in --square
    units) and stereoRectify."""
    from mvs_cli.rig import calibrate as rig_calibrate

    board = _board(pattern, board_size, square, marker, dictionary)
    result = rig_calibrate.run_stereo([left], [right], board, model, alpha, output)
    if as_json:
        _echo_json(result)
        return
    for side in ("left", "right"):
        cam = result[side]
        params = ", ".join(f"{v:.6g}" for v in cam["params"])
        click.echo(f"{side}: {cam['model']} [{params}], RMS {cam['rms_px']:.3f} px")
    for name, why in result["pairs_skipped"].items():
        click.echo(f"{name}: skipped: {why}")
    rows = result["rectified_row_error_px"]
    click.echo(
        f"calibrate-stereo: {len(result['pairs_used'])} pairs, RMS {result['rms_px']:.3f} px, "
        f"baseline {result['baseline']:.6g}, rectified rows apart by {rows['median']:.3f} px "
        f"(median), {rows['p95']:.3f} px (95 %)"
    )
    if output is not None:
        click.echo(f"rig file: {output}")


@cli.command(short_help="A camera from 6 or more known 3D-2D correspondences (DLT).")
@click.argument("points", type=click.Path(path_type=Path))
@click.option("--no-refine", is_flag=True, help="The DLT's camera, without refinement.")
@click.option("--skew", is_flag=True, help="Refine the skew too (else it is fixed at 0).")
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def resection(points: Path, no_refine: bool, skew: bool, as_json: bool) -> None:
    """Resect a camera from POINTS, a text file of lines 'X Y Z u v' (world point, its pixel;
    COLMAP's convention: the centre of the top-left pixel is (0.5, 0.5)): the direct linear
    transform with Hartley normalisation, RQ decomposition into K, R and t, then the
    reprojection error minimised."""
    import numpy as np

    from mvs_cli.rig.resection import read_correspondences, resect

    world, px = read_correspondences(points)
    r = resect(world, px, refine=not no_refine, zero_skew=not skew).to_dict()
    if as_json:
        _echo_json(r)
        return
    np.set_printoptions(precision=6, suppress=True)
    click.echo(f"K =\n{np.asarray(r['K'])}\nR =\n{np.asarray(r['R'])}")
    click.echo(f"t = {np.asarray(r['t'])}\ncentre = {np.asarray(r['center'])}")
    click.echo(
        f"resection: {r['num_points']} points, RMS {r['rms_px']:.4g} px "
        f"(DLT {r['dlt_rms_px']:.4g} px)"
    )


@cli.command(short_help="Depth from one calibrated pair: rectify, disparity, depth, cloud.")
@click.argument("left", type=click.Path(path_type=Path))
@click.argument("right", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path, file_okay=False))
@click.option(
    "--rig",
    "rig_file",
    type=click.Path(path_type=Path, dir_okay=False),
    help="Rig file of `mvs calibrate-stereo`: the pair is rectified with it.",
)
@click.option(
    "--calib",
    "calib_file",
    type=click.Path(path_type=Path, dir_okay=False),
    help="Middlebury's calib.txt of a rectified pair.",
)
@click.option(
    "--method",
    type=click.Choice(["patchmatch", "sgbm", "block"]),
    default="patchmatch",
    show_default=True,
    help="Our PatchMatch (two-view), OpenCV's SGBM, or window matching along the rows.",
)
@click.option(
    "--cost",
    type=click.Choice(["ncc", "ssd", "sad"]),
    default="ncc",
    show_default=True,
    help="block: the window cost.",
)
@click.option(
    "--window-px",
    type=int,
    default=None,
    help="block and sgbm: window side, odd [px]; default 9 (block), 5 (sgbm).",
)
@click.option("--min-disparity", type=int, default=None, help="Smallest disparity [px]; default 0.")
@click.option(
    "--num-disparities",
    type=int,
    default=None,
    help="Disparities searched [px]; default calib.txt's ndisp, or a quarter of the width.",
)
@click.option(
    "--max-diff-px",
    type=float,
    default=1.0,
    show_default=True,
    help="block and sgbm: left-right check tolerance [px].",
)
@click.option(
    "--fill/--no-fill",
    default=True,
    show_default=True,
    help="Fill the pixels the left-right check rejects from their farther row neighbour, "
    "then give them the colour-weighted median of their 21x21 window.",
)
@click.option(
    "--alpha",
    type=float,
    default=0.0,
    show_default=True,
    help="--rig: rectification crop, 0 only valid pixels, 1 every pixel.",
)
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@_config_options
def stereo(
    left: Path,
    right: Path,
    out: Path,
    rig_file: Path | None,
    calib_file: Path | None,
    method: str,
    cost: str,
    window_px: int | None,
    min_disparity: int | None,
    num_disparities: int | None,
    max_diff_px: float,
    fill: bool,
    alpha: float,
    as_json: bool,
    preset: str | None,
    config_file: Path | None,
) -> None:
    """Depth of the pair LEFT, RIGHT into the folder OUT: disparity.pfm, depth.npz, cloud.ply,
    preview.png, stereo.json (and the rectified images with --rig). patchmatch takes the depth
    settings of --preset/--config (their two-view form)."""
    from mvs_cli.rig.cameras import read_rig_file
    from mvs_cli.rig.twoview import StereoOptions, run

    opts = StereoOptions(
        method=method,
        cost=cost,
        window_px=window_px,
        min_disparity=min_disparity,
        num_disparities=num_disparities,
        max_diff_px=max_diff_px,
        fill=fill,
        alpha=alpha,
    )
    cfg = load_config(preset, config_file)
    rig = read_rig_file(rig_file) if rig_file is not None else None
    result = run(left, right, out, opts, cfg.depth, rig=rig, calib_path=calib_file)
    if as_json:
        _echo_json(result.to_dict())
        return
    click.echo(
        f"stereo: {method}, {100 * result.valid_fraction:.0f} % of pixels with a disparity "
        f"({100 * result.measured_fraction:.0f} % measured), {result.seconds:.1f} s; "
        f"written to {out}"
    )


@cli.command(short_help="Fuse the depth maps into a TSDF volume and a coloured point cloud.")
@click.argument("workspace", type=click.Path(path_type=Path))
@_stage_options("fuse")
@_force_option
def fuse(workspace: Path, preset: str, config_file: Path | None, force: bool, **flags: Any) -> None:
    """TSDF fusion of WS/depth into WS/fused/ (volume.npz, fused.ply); with --engine colmap
    also pycolmap's fusion (colmap_fused.ply) and the distances between the two."""
    from mvs_cli.stages import fuse as stage

    with _stage_command("fuse", workspace, preset, config_file, flags) as (ws, cfg):
        _report_fuse(stage.run(ws, cfg.fuse, force=force))


@cli.command(short_help="Marching-cubes mesh of the fused volume, cleaned and exported.")
@click.argument("workspace", type=click.Path(path_type=Path))
@_stage_options("mesh")
@_force_option
def mesh(workspace: Path, preset: str, config_file: Path | None, force: bool, **flags: Any) -> None:
    """Mesh WS/fused/ into WS/mesh/mesh.ply (vertex colours; --formats ply,obj,glb)."""
    from mvs_cli.stages import mesh as stage

    with _stage_command("mesh", workspace, preset, config_file, flags) as (ws, cfg):
        _report(stage.run(ws, cfg.mesh, force=force))


@cli.command("mesh-eval", short_help="Score a mesh against a ground-truth mesh.")
@click.argument("mesh_file", metavar="MESH", type=click.Path(path_type=Path))
@click.option("--gt", "gt_mesh", required=True, type=click.Path(path_type=Path))
@click.option(
    "--tau",
    "taus",
    multiple=True,
    help="Tolerance: absolute (model units) or 'N%' of the ground truth's bounding-box "
    "diagonal (repeatable; default 0.5% and 1%).",
)
@click.option(
    "--gt-cameras",
    type=click.Path(path_type=Path),
    help="COLMAP model of the ground truth's cameras: completeness only where they see.",
)
@click.option(
    "--align",
    type=click.Path(path_type=Path),
    help="COLMAP model the mesh was made in: align its cameras to --gt-cameras first.",
)
@click.option("--samples", type=click.IntRange(min=100), default=200_000, show_default=True)
@click.option(
    "--error-ply",
    type=click.Path(path_type=Path),
    help="Mesh coloured by its distance to the truth (default: MESH with .error.ply).",
)
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def mesh_eval(
    mesh_file: Path,
    gt_mesh: Path,
    taus: tuple[str, ...],
    gt_cameras: Path | None,
    align: Path | None,
    samples: int,
    error_ply: Path | None,
    as_json: bool,
) -> None:
    """Accuracy, completeness (mean, median), Chamfer, and precision / recall / F-score at
    each tolerance, from points sampled uniformly on both surfaces."""
    import json

    from mvs_cli.eval.mesh import DEFAULT_TAUS, evaluate_mesh, format_scores

    if error_ply is None:
        error_ply = mesh_file.with_name(mesh_file.stem + ".error.ply")
    scores = evaluate_mesh(
        mesh_file,
        gt_mesh,
        taus or DEFAULT_TAUS,
        samples,
        gt_cameras=gt_cameras,
        align=align,
        error_ply=error_ply,
    )
    if as_json:
        click.echo(json.dumps(scores.to_dict(), indent=2))
    else:
        click.echo(format_scores(scores))
        click.echo(
            f"error-coloured mesh: {error_ply} (blue 0 to red {scores.error_colour_max:.4g} "
            f"and more; legend {scores.error_legend})"
        )


RUN_SECTIONS: tuple[str, ...] = tuple(SECTIONS)
"""The config sections whose settings ``mvs run`` and ``mvs batch`` take as options: all."""


class _StepChoice(click.Choice):
    """The steps of ``mvs run`` (:data:`mvs_cli.pipeline.runner.STAGE_NAMES`), read from the
    table when first needed: importing the table imports every stage, which a command that
    runs one stage or none (``mvs depth``, ``mvs --help``) should not wait for."""

    def __init__(self) -> None:
        super().__init__((), case_sensitive=True)

    @property
    def choices(self) -> tuple[str, ...]:  # type: ignore[override]
        from mvs_cli.pipeline.runner import STAGE_NAMES

        return STAGE_NAMES

    @choices.setter
    def choices(self, value: Any) -> None:  # click's __init__ sets it; the table decides
        pass


def _last_step() -> str:
    from mvs_cli.pipeline.runner import STAGE_NAMES

    return STAGE_NAMES[-1]


@cli.command(cls=_SectionedCommand, short_help="Run the whole pipeline on an image folder.")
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
@_stage_options(*RUN_SECTIONS)
@_executor_options
@_force_option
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
                _report_fuse(res)
        else:
            _report_fuse(res)
        collector.assign(res.stage)
        summary.add(res, collector.by_stage.get(res.stage, ()))

    logger.addHandler(collector)
    try:
        with (
            _stage_command("run", *args, create=True) as (ws, cfg),
            _executor(ws, scheduler, dask_workers, images),
        ):
            run_pipeline(ws, cfg, images, until=until, force=force, on_result=on_result)
        if make_report:  # once the settings are saved: the report is made from them too
            from mvs_cli.report import write_report

            with ws.locked("run"), _workspace_log(ws, "report"):
                summary.report = str(write_report(ws).index_path)
    finally:
        logger.removeHandler(collector)
    summary.warnings = collector.unassigned()
    if until == _last_step():
        summary.mesh = str(ws.mesh_path)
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
    cls=_SectionedCommand, short_help="The pipeline over every scene of a folder, scored and gated."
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
@_stage_options(*RUN_SECTIONS)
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
    cfg = _resolve(preset, config_file, RUN_SECTIONS, flags)  # checked once, here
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

    ws = _ws(workspace)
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
@_force_option
def report(workspace: Path, force: bool) -> None:
    """Write WS/report/index.html (one page that opens from disk, no network: counts,
    images, cameras, plots, the mesh) and WS/report/report.json (the same numbers); skipped
    when the workspace has not changed since."""
    from mvs_cli.report import write_report

    ws = _ws(workspace)
    if not ws.manifest_path.is_file():
        raise UserInputError(f"{workspace} is not an mvs workspace (no {ws.manifest_path.name})")
    with ws.locked("report"), _workspace_log(ws, "report"):
        res = write_report(ws, force=force)
    how = "up to date" if res.skipped else f"{res.wall_time_s:.1f} s, {res.size_mb:.1f} MB"
    click.echo(f"report: {res.index_path} ({how})")


@cli.command(short_help="Write a synthetic sample scene with ground truth.")
@click.argument("name", required=False)
@click.argument("directory", required=False, type=click.Path(path_type=Path))
@click.option("--list", "list_", is_flag=True, help="List the sample scenes.")
@click.option("--force", is_flag=True, help="Write into a non-empty folder.")
def sample(name: str | None, directory: Path | None, list_: bool, force: bool) -> None:
    """Write a synthetic sample scene with ground truth (NAME DIR), or --list them."""
    from mvs_cli.sample import DEFAULT_SCENE, list_scenes, write_scene

    if list_:
        for scene, doc in list_scenes():
            mark = " (default)" if scene == DEFAULT_SCENE else ""
            click.echo(f"{scene}{mark}: {doc}")
        return
    if name is None or directory is None:
        raise click.UsageError("give NAME and DIR (see `mvs sample --list`)")
    s = write_scene(name, directory, force=force)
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
    points with normals and colours), obj / glb / mesh-ply (the mesh, vertex colours)."""
    from mvs_cli.export import export as run_export

    ws = _ws(workspace)
    with ws.locked("export"):
        res = run_export(ws, fmt, out, force=force)
    counts = ", ".join(f"{k} {v}" for k, v in res.counts.items())
    click.echo(
        f"export: {res.format} in {res.out}: {counts} ({len(res.files)} files, "
        f"{res.wall_time_s:.1f} s)"
    )


@cli.command("config", short_help="Show the resolved configuration and its docs.")
@click.argument("workspace", required=False, type=click.Path(path_type=Path))
@_config_options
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
    ws_config = None if workspace is None else _ws(workspace).config_path
    if ws_config is not None and not ws_config.is_file():
        raise UserInputError(f"{workspace} has no settings yet ({ws_config}): run a stage first")
    cfg = load_config(preset, config_file, workspace_config=ws_config)
    click.echo(yaml.safe_dump(to_plain(cfg), sort_keys=False), nl=False)


def main() -> None:
    with sigterm_as_interrupt():
        cli(prog_name="mvs")


if __name__ == "__main__":
    main()
