"""The scoring commands: ``mvs sfm-compare``, ``sfm-eval``, ``depth-eval``, ``stereo-eval``,
``mesh-eval`` (against another model or ground truth; exit 1 when a threshold is exceeded)."""

from __future__ import annotations

from pathlib import Path

import click

from mvs_cli.cli.app import cli
from mvs_cli.cli.common import config_options, force_option, open_workspace
from mvs_cli.config import load_config
from mvs_cli.errors import UserInputError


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

    scores = evaluate_workspace(open_workspace(workspace), gt_depth, gt_cameras)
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
@config_options
@force_option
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


@cli.command("render-eval", short_help="Render the mesh into every photo: PSNR and coverage.")
@click.argument("workspace", type=click.Path(path_type=Path))
@click.option(
    "--mesh",
    "mesh_file",
    type=click.Path(path_type=Path, dir_okay=False),
    help="This mesh (PLY, OBJ with its textures, GLB) instead of WS/mesh/mesh.ply.",
)
@click.option(
    "--max-size-px",
    type=click.IntRange(min=16),
    default=None,
    help="Render and compare at this largest side [px]; default the photos' full size.",
)
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def render_eval(
    workspace: Path, mesh_file: Path | None, max_size_px: int | None, as_json: bool
) -> None:
    """Render the mesh into every registered photo through its own camera (lens distortion
    included) and report per view the PSNR over the pixels the mesh covers and the share it
    covers; no ground truth needed. Kept in WS/render_eval.json, which the report shows."""
    import json

    from mvs_cli.eval.render import format_scores
    from mvs_cli.eval.render import render_eval as run_render_eval

    ws = open_workspace(workspace)
    if not ws.manifest_path.is_file():
        raise UserInputError(f"{workspace} is not an mvs workspace (no {ws.manifest_path.name})")
    with ws.locked("render-eval"):
        scores = run_render_eval(ws, mesh_file, max_size_px)
        data = scores.to_dict()
        ws.save_render_scores(data)
    if as_json:
        click.echo(json.dumps(data, indent=2))
    else:
        click.echo(format_scores(scores))
