"""The ``mvs`` group: errors mapped onto messages and exit codes, logging, the entry point.

A user's mistake (``UserInputError``) becomes a one-line message and exit status 2; ``-v``
adds the traceback. The commands are in the family modules of this package; the stage
commands are made from the pipeline table when one of them, or the list of commands, is
first asked for (:mod:`mvs_cli.cli.stages`), so that ``mvs sample`` or ``mvs config`` does not
wait for every stage to import.
"""

from __future__ import annotations

import logging
import sys
import traceback
from pathlib import Path
from typing import Any

import click

from mvs_cli import __version__
from mvs_cli.errors import UserInputError
from mvs_cli.procs import Terminated, sigterm_as_interrupt


class _Group(click.Group):
    """Maps library errors onto messages and exit codes, in one place; finds the stage
    commands in the pipeline table."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        from mvs_cli.cli.stages import stage_commands

        return sorted({*super().list_commands(ctx), *stage_commands()})

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        found = super().get_command(ctx, cmd_name)
        if found is not None:
            return found
        from mvs_cli.cli.stages import stage_commands

        return stage_commands().get(cmd_name)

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


def main() -> None:
    """The ``mvs`` console script."""
    with sigterm_as_interrupt():
        cli(prog_name="mvs")
