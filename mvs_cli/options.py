"""Command-line options generated from the config declaration (:mod:`mvs_cli.config`).

Every setting of a section becomes ``--<key>`` (dashes for underscores) with its doc, unit,
allowed values and default in the help. Where one command takes several sections (``mvs run``)
a key that two sections share is ``--<section>-<key>`` for each of them (``--sfm-seed``,
``--depth-seed``). The values reach :func:`mvs_cli.config.load_config` as overrides, checked
there, so a bad value's message names the option. A list setting's option may be repeated
(``--formats obj --formats glb`` is ``--formats obj,glb``).

An option renamed since it first shipped keeps its old spelling (:data:`RENAMED`) as a hidden
alias: it sets the same setting, and warns once that the spelling has changed.
"""

from __future__ import annotations

import enum
import logging
import typing
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import click

from mvs_cli.config import SECTIONS, Setting, settings_of, to_plain
from mvs_cli.errors import ConfigError

log = logging.getLogger(__name__)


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


@dataclass(frozen=True)
class Renamed:
    """An old spelling of a setting's option, from before the options were generated from the
    settings (and their names gave the unit)."""

    section: str
    key: str
    flag: str  # "--max-image-size"


RENAMED: tuple[Renamed, ...] = (
    Renamed("features", "max_num_features", "--max-features"),
    Renamed("features", "max_image_size_px", "--max-image-size"),
    Renamed("match", "sequential_overlap", "--overlap"),
    Renamed("match", "retrieval_num_images", "--num-neighbors"),
    Renamed("match", "guided_matching", "--guided"),
    Renamed("undistort", "max_image_size_px", "--max-image-size"),
    Renamed("depth", "num_workers", "--workers"),
    Renamed("depth", "seed", "--depth-seed"),
    Renamed("mesh", "smooth_iterations", "--smooth"),
    Renamed("mesh", "formats", "--format"),
    Renamed("mesh", "target_faces", "--target-faces"),  # `mvs run`: texture has one too
)
"""Every option renamed so far, oldest spelling first. Where a command takes several sections,
an old spelling goes to the first section that declares it (``mvs run --max-image-size`` set
the features' size, as it did), and never shadows a current option."""

_warned: set[str] = set()


@dataclass(frozen=True)
class Alias:
    """A hidden old spelling of one generated option."""

    option: Option
    flag: str
    param: str  # "old__<section>__<key>"


def aliases(sections: Iterable[str]) -> list[Alias]:
    """The old spellings the command of ``sections`` still takes."""
    options = section_options(sections)
    by_setting = {(o.setting.section, o.setting.key): o for o in options}
    taken = {o.flag for o in options} | {"--no-" + o.flag[2:] for o in options}
    out = []
    for r in RENAMED:
        o = by_setting.get((r.section, r.key))
        if o is None or r.flag in taken or r.flag == o.flag:
            continue
        taken.add(r.flag)
        out.append(Alias(o, r.flag, f"old__{r.section}__{r.key}"))
    return out


def _click_option(flag: str, param: str, s: Setting, help_text: str | None) -> Any:
    hidden = help_text is None
    if s.base is bool:
        name = flag[2:]
        return click.option(
            f"--{name}/--no-{name}", param, default=None, help=help_text, hidden=hidden
        )
    multiple = typing.get_origin(s.base) is tuple
    return click.option(
        flag,
        param,
        type=_click_type(s),
        default=None,
        multiple=multiple,
        help=help_text,
        hidden=hidden,
    )


def add_options(sections: Iterable[str]) -> Callable[[Callable], Callable]:
    """A decorator adding the options of ``sections`` to a click command, and the old
    spellings of those renamed (hidden)."""
    sections = list(sections)
    options = section_options(sections)
    old = aliases(sections)

    def decorate(f: Callable) -> Callable:
        for a in reversed(old):
            f = _click_option(a.flag, a.param, a.option.setting, None)(f)
        for o in reversed(options):
            f = _click_option(o.flag, o.param, o.setting, _help(o.setting))(f)
        return f

    return decorate


def _given(value: Any) -> Any:
    """A parsed option's value; None when not given (a repeatable option gives ``()``)."""
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value) if value else None
    return value


def overrides_from(
    kwargs: dict[str, Any], sections: Iterable[str]
) -> tuple[dict[str, dict[str, Any]], dict[tuple[str, str], str]]:
    """Pop the generated options of ``sections`` out of a command's ``kwargs``: (section ->
    key -> value of the options given, (section, key) -> the option's flag, for messages)."""
    sections = list(sections)
    overrides: dict[str, dict[str, Any]] = {}
    labels: dict[tuple[str, str], str] = {}
    old = {a.option.param: a for a in aliases(sections)}
    for o in section_options(sections):
        value = _given(kwargs.pop(o.param, None))
        a = old.get(o.param)
        old_value = None if a is None else _given(kwargs.pop(a.param, None))
        if old_value is not None:
            if value is not None:
                raise ConfigError(f"{a.flag} is the old spelling of {o.flag}: give one of them")
            if a.flag not in _warned:
                _warned.add(a.flag)
                log.warning("%s is now %s: the old spelling still works, for now", a.flag, o.flag)
            value = old_value
        if value is None:
            continue
        s = o.setting
        overrides.setdefault(s.section, {})[s.key] = value
        labels[(s.section, s.key)] = o.flag if old_value is None else a.flag
    return overrides, labels
