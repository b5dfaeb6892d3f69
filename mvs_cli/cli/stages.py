"""The stage commands, ``mvs features`` to ``mvs mesh``: one per step of the pipeline table
(:data:`mvs_cli.pipeline.runner.STAGES`), made from the stage's declaration.

A stage's command takes WORKSPACE (and IMAGES before it when the stage reads the photos), the
run inputs the stage takes (``--known-poses``, ``--image``), every setting of its section,
``--preset``/``--config``, the executor's options where its work is per image, and
``--force``; its help is the declaration's. It runs the step as ``mvs run`` does
(:func:`mvs_cli.pipeline.runner.run_pipeline` from and until that step, so the stages that are
part of it run too) and prints a line per stage. A stage needs nothing here to get its command;
:data:`EXTENSIONS` holds what a command does besides its stage (``mvs sfm --check``).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click

from mvs_cli.cli.common import (
    executor,
    executor_options,
    force_option,
    report_result,
    stage_command,
    stage_options,
)
from mvs_cli.pipeline.lifecycle import RunInputs, Stage


@dataclass(frozen=True)
class Extension:
    """What one stage command does besides running its stage: more ``options`` (click
    decorators, their values passed to ``run`` by name), and ``run(ws, cfg, force, inputs,
    **values)``, which returns True when it did the command's work itself."""

    options: tuple[Callable[[Any], Any], ...]
    run: Callable[..., bool]


def _sfm_check(ws: Any, cfg: Any, force: bool, inputs: RunInputs, check: bool) -> bool:
    """``mvs sfm --check``: every engine, and the others' largest models compared with this
    engine's."""
    if not check:
        return False
    if inputs.known_poses is not None:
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
            report_result(c.result)
    click.echo(f"[{main}] ", nl=False)
    report_result(main_res)
    for c in checked:
        if c.result is None:
            continue
        if c.comparison is None:
            click.echo(f"{main} against {c.engine}: not comparable: {c.error}")
        else:
            click.echo(format_comparison(c.comparison, main, c.engine, per_image=False))
    return True


EXTENSIONS: dict[str, Extension] = {
    "sfm": Extension(
        options=(
            click.option(
                "--check",
                is_flag=True,
                help="Run every engine and compare the others' largest models with this engine's.",
            ),
        ),
        run=_sfm_check,
    ),
}
"""Stage name -> what its command does besides the stage."""

# RunInputs field -> the option that gives it (image_dir is the IMAGES argument)
_INPUT_OPTIONS: dict[str, Callable[[Any], Any]] = {
    "known_poses": click.option(
        "--known-poses",
        type=click.Path(path_type=Path),
        help="COLMAP model (text or binary) whose cameras and poses are kept fixed; "
        "only points are triangulated.",
    ),
    "names": click.option(
        "--image",
        "names",
        multiple=True,
        help="Only this view (repeatable).",
    ),
}


def stage_command_for(stage: Stage) -> click.Command:
    """The command of the step ``stage``."""
    ext = EXTENSIONS.get(stage.name)
    reads_images = "image_dir" in stage.takes
    unknown = set(stage.takes) - set(_INPUT_OPTIONS) - {"image_dir"}
    if unknown:  # a new RunInputs field needs its option here
        raise ValueError(f"stage {stage.name}: no option for the run input {sorted(unknown)[0]}")
    if not (stage.summary and stage.help):
        raise ValueError(f"stage {stage.name}: a step's command needs a summary and a help text")

    def callback(workspace: Path, preset: str | None, config_file: Path | None, force: bool,
                 **kw: Any) -> None:  # fmt: skip
        image_dir = kw.pop("image_dir", None)
        inputs = RunInputs(
            image_dir=image_dir,
            known_poses=kw.pop("known_poses", None),
            names=tuple(kw.pop("names", ())) or None,
        )
        scheduler, dask_workers = kw.pop("scheduler", None), kw.pop("dask_workers", None)
        extra = {} if ext is None else {p: kw.pop(p) for p in _param_names(ext)}
        with contextlib.ExitStack() as stack:
            ws, cfg = stack.enter_context(
                stage_command(
                    stage.name,
                    workspace,
                    preset,
                    config_file,
                    kw,
                    (stage.section,),
                    create=reads_images,
                )  # fmt: skip
            )
            if stage.per_view:
                stack.enter_context(executor(ws, scheduler, dask_workers, image_dir))
            if ext is not None and ext.run(ws, cfg, force, inputs, **extra):
                return
            from mvs_cli.pipeline.runner import run_pipeline

            run_pipeline(
                ws, cfg, start=stage.name, until=stage.name, force=force, inputs=inputs,
                on_result=report_result,
            )  # fmt: skip

    f: Any = callback
    f = force_option(f)
    if stage.per_view:
        f = executor_options(f)
    f = stage_options(stage.section)(f)
    for option in reversed(ext.options if ext is not None else ()):
        f = option(f)
    for name in reversed([t for t in stage.takes if t in _INPUT_OPTIONS]):
        f = _INPUT_OPTIONS[name](f)
    f = click.argument("workspace", type=click.Path(path_type=Path))(f)
    if reads_images:
        f = click.argument("image_dir", metavar="IMAGES", type=click.Path(path_type=Path))(f)
    return click.command(stage.name, help=stage.help, short_help=stage.summary)(f)


def _param_names(ext: Extension) -> list[str]:
    probe = click.command()(lambda **kw: None)
    for option in ext.options:
        probe = option(probe)
    return [p.name for p in probe.params if p.name]


def stage_commands() -> dict[str, click.Command]:
    """Step name -> its command, every step of the pipeline table."""
    from mvs_cli.pipeline import runner

    return _commands(runner.STAGES)


@functools.cache
def _commands(stages: tuple[Stage, ...]) -> dict[str, click.Command]:
    return {s.name: stage_command_for(s) for s in stages if s.part_of is None}
