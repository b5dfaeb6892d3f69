"""The camera and rig commands: ``mvs calibrate``, ``calibrate-stereo``, ``resection`` and
``stereo`` (depth from one calibrated pair)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import click

from mvs_cli.cli.app import cli
from mvs_cli.cli.common import config_options
from mvs_cli.config import load_config
from mvs_cli.rig.options import StereoOptions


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


def stereo_options(f: Any) -> Any:
    """The options of :class:`~mvs_cli.rig.options.StereoOptions`, one per field
    (``--<field>``, booleans ``--<field>/--no-<field>``), with the help its metadata gives."""
    for fld in reversed(dataclasses.fields(StereoOptions)):
        flag = "--" + fld.name.replace("_", "-")
        help_text, choices = fld.metadata["help"], fld.metadata["choices"]
        if fld.default is True or fld.default is False:
            decl = click.option(
                f"{flag}/--no-{flag[2:]}", default=fld.default, show_default=True, help=help_text
            )
        elif choices:
            decl = click.option(
                flag, type=click.Choice(choices), default=fld.default, show_default=True,
                help=help_text,
            )  # fmt: skip
        else:
            kind = {"int | None": int, "float": float, "int": int}[str(fld.type)]
            shown = fld.default is not None
            decl = click.option(
                flag, type=kind, default=fld.default, show_default=shown, help=help_text
            )
        f = decl(f)
    return f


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
@stereo_options
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@config_options
def stereo(
    left: Path,
    right: Path,
    out: Path,
    rig_file: Path | None,
    calib_file: Path | None,
    as_json: bool,
    preset: str | None,
    config_file: Path | None,
    **options: Any,
) -> None:
    """Depth of the pair LEFT, RIGHT into the folder OUT: disparity.pfm, depth.npz, cloud.ply,
    preview.png, stereo.json (and the rectified images with --rig). patchmatch takes the depth
    settings of --preset/--config (their two-view form)."""
    from mvs_cli.rig.cameras import read_rig_file
    from mvs_cli.rig.twoview import run

    opts = StereoOptions(**options)
    cfg = load_config(preset, config_file)
    rig = read_rig_file(rig_file) if rig_file is not None else None
    result = run(left, right, out, opts, cfg.depth, rig=rig, calib_path=calib_file)
    if as_json:
        _echo_json(result.to_dict())
        return
    click.echo(
        f"stereo: {opts.method}, {100 * result.valid_fraction:.0f} % of pixels with a disparity "
        f"({100 * result.measured_fraction:.0f} % measured), {result.seconds:.1f} s; "
        f"written to {out}"
    )
