"""What the commands share: the generated settings options, --preset and --config, the
executor options, and what every stage command does around its stages (resolve the settings,
hold the lock, log into the workspace, keep the settings)."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import click

from mvs_cli import __version__
from mvs_cli.config import PRESET_NAMES, SECTIONS, PipelineConfig, load_config
from mvs_cli.errors import UserInputError
from mvs_cli.options import add_options, overrides_from

log = logging.getLogger("mvs_cli")

RUN_SECTIONS: tuple[str, ...] = tuple(SECTIONS)
"""The config sections whose settings ``mvs run`` and ``mvs batch`` take as options: all."""


class SectionedCommand(click.Command):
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
def config_options(f):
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


def executor_options(f):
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
def executor(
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


def force_option(f):
    return click.option("--force", is_flag=True, help="Redo the stage even if up to date.")(f)


def stage_options(*sections: str):
    """The generated options of ``sections`` (every setting), then --preset, --config."""

    def decorate(f):
        return add_options(sections)(config_options(f))

    return decorate


def resolve(
    preset: str | None,
    config_file: Path | None,
    sections: tuple[str, ...],
    flags: dict[str, Any],
    workspace: Path | None = None,
) -> PipelineConfig:
    """The settings: the workspace's own (or the preset), the --config file, the options."""
    overrides, labels = overrides_from(flags, sections)
    ws_config = None if workspace is None else open_workspace(workspace).config_path
    return load_config(preset, config_file, overrides, labels, workspace_config=ws_config)


@contextlib.contextmanager
def stage_command(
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

    cfg = resolve(preset, config_file, sections or (name,), flags, workspace)
    ws = open_workspace(workspace)
    with ws.locked(name, create=create), workspace_log(ws, name):
        yield ws, cfg
        ws.save_settings(to_plain(cfg))
        if preset is not None or (ws.manifest_path.is_file() and ws.preset() is None):
            ws.save_preset(preset or "default")  # what the report compares the settings with


@contextlib.contextmanager
def workspace_log(ws, command: str) -> Iterator[None]:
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


def open_workspace(workspace: Path) -> Any:
    """The :class:`mvs_cli.workspace.Workspace` at ``workspace`` (imported when needed)."""
    from mvs_cli.workspace import Workspace

    return Workspace(workspace)


def report_result(res) -> None:
    """A stage's line: skipped as up to date, or its counts and time; fusion's comparison
    with COLMAP's points where it made one."""
    if res.skipped:
        click.echo(f"{res.stage}: up to date (use --force to redo)")
    else:
        counts = ", ".join(f"{k} {v}" for k, v in res.counts.items())
        click.echo(f"{res.stage}: {counts} ({res.wall_time_s:.1f} s)")
    c = res.counts
    if "ours_to_colmap_median" in c:
        click.echo(
            f"fuse: our surface to COLMAP's points: median {c['ours_to_colmap_median']:.4g} "
            f"({c['ours_to_colmap_median_voxels']:.2f} voxels), 90 % within "
            f"{c['ours_to_colmap_p90']:.4g}; COLMAP's points to ours: median "
            f"{c.get('colmap_to_ours_median', float('nan')):.4g}"
        )
