"""Command-line options generated from the config declaration (:mod:`mvs_cli.config`).

Every setting of a section becomes ``--<key>`` (dashes for underscores) with its doc, unit,
allowed values and default in the help. Where one command takes several sections (``mvs run``)
a key that two sections share is ``--<section>-<key>`` for each of them (``--sfm-seed``,
``--depth-seed``). The values reach :func:`mvs_cli.config.load_config` as overrides, checked
there, so a bad value's message names the option.
"""

from __future__ import annotations

import enum
import typing
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import click

from mvs_cli.config import SECTIONS, Setting, settings_of, to_plain


@dataclass(frozen=True)
class Option:
    """One generated option: the setting it sets and its spelling on the command line."""

    setting: Setting
    flag: str  # "--max-image-size-px"
    param: str  # the click parameter name, "<section>__<key>"


def _help(s: Setting) -> str:
    unit = f" [{s.unit}]" if s.unit else ""
    default = to_plain(s.default)
    if isinstance(default, list):
        default = ",".join(str(v) for v in default)
    shown = "none" if default is None else default
    return f"{s.doc}{unit}; {s.rule}; default {shown}."


def _click_type(s: Setting) -> Any:
    base = s.base
    if isinstance(base, type) and issubclass(base, enum.Enum):
        return click.Choice([m.value for m in base])
    if s.choices:
        return click.Choice(list(s.choices))
    if typing.get_origin(base) is tuple:
        return click.STRING  # comma-separated, parsed by the config
    return {int: click.INT, float: click.FLOAT, str: click.STRING}[base]


def section_options(sections: Iterable[str]) -> list[Option]:
    """The options of ``sections``; keys shared between them are prefixed by the section."""
    sections = list(sections)
    all_settings = [s for name in sections for s in settings_of(SECTIONS[name])]
    shared = {k for k, n in Counter(s.key for s in all_settings).items() if n > 1}
    out = []
    for s in all_settings:
        name = f"{s.section}_{s.key}" if s.key in shared else s.key
        out.append(Option(s, "--" + name.replace("_", "-"), f"{s.section}__{s.key}"))
    return out


def add_options(sections: Iterable[str]) -> Callable[[Callable], Callable]:
    """A decorator adding the options of ``sections`` to a click command."""
    options = section_options(sections)

    def decorate(f: Callable) -> Callable:
        for o in reversed(options):
            s = o.setting
            if s.base is bool:
                flag = o.flag[2:]
                decl = click.option(f"--{flag}/--no-{flag}", o.param, default=None, help=_help(s))
            else:
                decl = click.option(
                    o.flag, o.param, type=_click_type(s), default=None, help=_help(s)
                )
            f = decl(f)
        return f

    return decorate


def overrides_from(
    kwargs: dict[str, Any], sections: Iterable[str]
) -> tuple[dict[str, dict[str, Any]], dict[tuple[str, str], str]]:
    """Pop the generated options of ``sections`` out of a command's ``kwargs``: (section ->
    key -> value of the options given, (section, key) -> the option's flag, for messages)."""
    overrides: dict[str, dict[str, Any]] = {}
    labels: dict[tuple[str, str], str] = {}
    for o in section_options(sections):
        value = kwargs.pop(o.param, None)
        if value is None:
            continue
        s = o.setting
        overrides.setdefault(s.section, {})[s.key] = value
        labels[(s.section, s.key)] = o.flag
    return overrides, labels
