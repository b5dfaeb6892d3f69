"""The one stage lifecycle: check inputs, fingerprint, skip, run, record, invalidate downstream.

A stage is declared once as a :class:`Stage`: its name, its config section, the stages it reads
(``requires``), its record's details type, its key counts, the run inputs it takes, and two
functions, ``prepare`` (check the inputs before anything is written, and
say what besides the upstream records the result depends on) and ``action`` (the work; it
returns an :class:`Outcome`). :func:`run_stage` does the rest for every stage alike:

1. each upstream stage must have a record whose outputs are as it left them, else a
   MissingInputError naming the command that makes them;
2. ``prepare``; the workspace must be writable;
3. the fingerprint: the upstream records' run ids and what ``prepare`` returned (the input
   hash), and the hash of the section's settings that change outputs (the config hash);
4. skip when the stage's record has both hashes and its outputs are as it left them (every
   file there, with the size and time recorded), unless ``force``;
5. otherwise ``action``, then the record (settings, hashes, outputs, wall time, counts,
   details), and every record that names it among its inputs forgotten, and those that name
   them, and so on (their inputs just changed). The records say what they read, so this
   module needs no table of the stages: that is :mod:`mvs_cli.pipeline.runner`'s.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mvs_cli.atomic import free_bytes, storage_error
from mvs_cli.config import config_hash, to_plain
from mvs_cli.errors import MissingInputError, StorageError
from mvs_cli.memory import peak_memory
from mvs_cli.records import Details, NoDetails, StageRecord
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)


def _disk_full(message: str, root: Path) -> bool:
    """Whether a native library's error means the disk is full (SQLite says "disk I/O error"
    for other faults too: then only when the disk has under 64 MB left)."""
    text = message.lower()
    if "disk is full" in text or "no space left" in text:
        return True
    if "disk i/o error" not in text:
        return False
    free = free_bytes(root)
    return free is not None and free < 64 << 20


def hash_items(items: Iterable[Any]) -> str:
    h = hashlib.sha256()
    for item in items:
        h.update(repr(item).encode())
        h.update(b"\0")
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class StageResult:
    """What running a stage returns: whether it was skipped as up to date, its counts."""

    stage: str
    skipped: bool
    wall_time_s: float
    counts: dict[str, Any] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    peak_memory_mb: float = 0.0  # resident, MiB; a skipped stage reports its recorded run's


@dataclass
class Context:
    """What a stage's ``prepare`` and ``action`` see: the workspace, the section's settings,
    the run's inputs the stage takes (:class:`RunInputs`), and ``state``, what
    ``prepare`` left for ``action``."""

    ws: Workspace
    cfg: Any
    inputs: RunInputs
    stage: str
    force: bool = False  # per-view stages redo every view too
    state: Any = None
    checking: bool = False  # `mvs info`: prepare only fingerprints, and logs nothing


@dataclass(frozen=True)
class Outcome:
    """What a stage's action produced: counts, the files or folders it wrote (recorded; a later
    run is up to date only while they are all there), its typed details, warnings."""

    counts: dict[str, Any]
    outputs: list[Path]
    details: Any = field(default_factory=NoDetails)
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class Needs:
    """An upstream stage whose record must exist: "no ``what`` in WS: run ``how`` first"
    (``how`` may hold ``{ws}``)."""

    stage: str
    what: str
    how: str


@dataclass(frozen=True)
class RunInputs:
    """What a run reads besides the workspace and the settings, typed. Each stage declares
    the fields it takes (:attr:`Stage.takes`) and sees only those; the others are None."""

    image_dir: Path | None = None  # features: the folder of photos (None: the one last read)
    known_poses: Path | None = None  # sfm: a COLMAP model whose poses are kept
    names: tuple[str, ...] | None = None  # depth, fuse: these views only (None: every view)

    def only(self, fields: Iterable[str]) -> RunInputs:
        """These inputs with every field but ``fields`` cleared."""
        return RunInputs(**{f: getattr(self, f) for f in fields})


def _always(cfg: Any) -> bool:
    return True


@dataclass(frozen=True)
class Stage:
    """One stage of the pipeline table (:mod:`mvs_cli.pipeline.runner`): everything the runner, the
    manifest, the summary, ``mvs info`` and the report need to know about it, declared once,
    beside its functions."""

    name: str
    section: str  # its config section (a field of PipelineConfig)
    action: Callable[[Context], Outcome]
    requires: tuple[Needs, ...] = ()  # the stages whose outputs it reads (record must exist)
    prepare: Callable[[Context], list[Any]] | None = None
    # what ``prepare`` fingerprints, for `mvs info`: "... changed since it ran"
    files: str = "its input files"
    details: type = NoDetails  # the typed details its record holds
    # (count key, label) of the counts a summary, `mvs info` and the report show, in order
    key_counts: tuple[tuple[str, str], ...] = ()
    takes: tuple[str, ...] = ()  # the RunInputs fields it reads
    # given the whole PipelineConfig: whether `mvs run` runs it (fuse-colmap: engine colmap)
    enabled: Callable[[Any], bool] = _always
    # a step of `mvs run` it runs within, after that step's own stage (None: a step itself)
    part_of: str | None = None
    # a step's command (`mvs <name>`): its line in `mvs --help`, and its own --help text
    summary: str = ""
    help: str = ""
    # its work per image runs on the executor --scheduler / --dask-workers choose
    per_view: bool = False

    def __post_init__(self) -> None:
        unknown = set(self.takes) - {f.name for f in dataclasses.fields(RunInputs)}
        if unknown:
            raise ValueError(f"stage {self.name}: no run input {sorted(unknown)[0]!r}")
        if not (isinstance(self.details, type) and issubclass(self.details, Details)):
            raise ValueError(f"stage {self.name}: details {self.details!r} is not a Details class")

    @property
    def after(self) -> tuple[str, ...]:
        """The stages whose outputs it uses: it is stale when they run again."""
        return tuple(n.stage for n in self.requires)

    @property
    def step(self) -> str:
        """The step of `mvs run` (``--until``, ``--start``) that runs it."""
        return self.part_of or self.name


@dataclass(frozen=True)
class Fingerprint:
    """What a stage's result would be made of now: the upstream records' run ids (by stage),
    the hash of what ``prepare`` returned, and the input and config hashes recorded."""

    upstream: dict[str, str]
    files_hash: str
    input_hash: str
    config_hash: str

    @property
    def inputs(self) -> dict[str, str]:
        return {**self.upstream, "files": self.files_hash}


def _fingerprint(stage: Stage, ws: Workspace, ctx: Context) -> Fingerprint:
    """Check the upstream records (each must exist with its outputs intact, else a
    MissingInputError naming the command), run ``prepare``, and hash (the module docstring's
    steps 1 to 3, less the writability check)."""
    upstream: dict[str, str] = {}
    for need in stage.requires:
        how = need.how.format(ws=ws.root)
        rec = ws.require(need.stage, stage.name, need.what, how)
        if not ws.outputs_intact(rec):
            why = (
                "were recorded by an older mvs, without their files' sizes and times"
                if not rec.output_signature
                else f"changed since `mvs {need.stage}` made them (a file deleted, truncated "
                "or replaced)"
            )
            raise MissingInputError(
                f"the {need.what} in {ws.root} {why}: run `{how}` before `mvs {stage.name}`"
            )
        upstream[need.stage] = rec.run_id
    extra = stage.prepare(ctx) if stage.prepare is not None else []
    return Fingerprint(
        upstream,
        hash_items(extra),
        hash_items([*upstream.values(), *extra]),
        config_hash(ctx.cfg),
    )


def run_stage(
    stage: Stage,
    ws: Workspace,
    cfg: Any,
    force: bool = False,
    inputs: RunInputs | None = None,
) -> StageResult:
    """Run ``stage`` on ``ws`` with the settings ``cfg`` (its section) and the ``inputs`` it
    takes, or skip it when its record says it is up to date (see the module docstring)."""
    t0 = time.perf_counter()
    ctx = Context(ws, cfg, (inputs or RunInputs()).only(stage.takes), stage.name, force)
    fp = _fingerprint(stage, ws, ctx)
    ws.ensure_writable()
    h_in, h_cfg = fp.input_hash, fp.config_hash
    old = ws.record(stage.name)
    if old is not None and not force:
        if not ws.outputs_intact(old):  # one walk over the outputs
            log.info("%s: its outputs changed since it ran: running it again", stage.name)
        elif (old.input_hash, old.config_hash) == (h_in, h_cfg):
            log.debug("%s: up to date in %s (use --force to redo)", stage.name, ws.root)
            return StageResult(stage.name, True, 0.0, old.counts, peak_memory_mb=old.peak_memory_mb)
    try:
        with peak_memory() as meter:
            outcome = stage.action(ctx)
    except OSError as e:
        mapped = storage_error(e, ws.root, writing=False)  # names e.filename when it has one
        if mapped is None:
            raise
        raise mapped from None
    except RuntimeError as e:  # SQLite through pycolmap: "database or disk is full", ...
        if not _disk_full(str(e), ws.root):
            raise
        raise StorageError(
            ws.root, f"no space left on the device ({str(e).strip()[:80]})", free_bytes(ws.root)
        ) from None
    if not isinstance(outcome.details, stage.details):
        raise TypeError(
            f"stage {stage.name} returned details {type(outcome.details).__name__}, "
            f"declared {stage.details.__name__}"
        )
    wall = time.perf_counter() - t0
    outputs = [ws.relative(p) for p in outcome.outputs]
    ws.save_record(
        StageRecord(
            stage=stage.name,
            config=to_plain(cfg),
            config_hash=h_cfg,
            input_hash=h_in,
            outputs=outputs,
            wall_time_s=wall,
            counts=outcome.counts,
            details=outcome.details,
            output_signature=ws.output_signature(outputs),
            peak_memory_mb=meter.peak_mb,
            inputs=fp.inputs,
        ),
        section=stage.section,
    )
    ws.refresh_shared_outputs(stage.name)
    ws.forget_readers(stage.name)  # their records name this stage's last run among their inputs
    return StageResult(
        stage.name, False, wall, outcome.counts, tuple(outcome.warnings), meter.peak_mb
    )


@dataclass(frozen=True)
class StageStatus:
    """Where a stage stands, without running it: ``done`` (its record is current),
    ``stale`` (it would run again; ``reasons`` say why) or ``pending`` (never run, or its
    record was forgotten because a stage before it ran again)."""

    stage: str
    state: str
    reasons: tuple[str, ...] = ()
    record: StageRecord | None = None


def _changed_settings(section: str, old: dict[str, Any], cfg: Any) -> list[str]:
    """The settings that change outputs and differ between the record and ``cfg``."""
    from mvs_cli.config import settings_of

    new = to_plain(cfg)
    keys = sorted(set(old) | set(new))
    if dataclasses.is_dataclass(cfg):
        hashed = {s.key for s in settings_of(type(cfg)) if s.hashed}
        keys = [k for k in keys if k in hashed]
    return [
        f"{section}.{k} {old.get(k)!r} -> {new.get(k)!r}" for k in keys if old.get(k) != new.get(k)
    ]


def stage_status(
    stage: Stage, ws: Workspace, cfg: Any, inputs: RunInputs | None = None
) -> StageStatus:
    """The check :func:`run_stage` makes before it runs ``stage``, reported instead of acted
    on. Reads the workspace; writes nothing."""
    from mvs_cli.errors import UserInputError

    old = ws.record(stage.name)
    if old is None:
        return StageStatus(stage.name, "pending")
    try:
        fp = _fingerprint(
            stage,
            ws,
            Context(ws, cfg, (inputs or RunInputs()).only(stage.takes), stage.name, checking=True),
        )
    except UserInputError as e:  # an input gone, a record damaged, the image folder moved
        return StageStatus(stage.name, "stale", (str(e),), old)
    reasons: list[str] = []
    if not ws.outputs_intact(old):
        reasons.append("its outputs changed since it ran (a file deleted, truncated or replaced)")
    if old.input_hash != fp.input_hash:
        if not old.inputs:
            reasons.append("its inputs changed")
        for name, run_id in fp.upstream.items():
            if old.inputs and old.inputs.get(name) != run_id:
                reasons.append(f"`mvs {name}` ran again since")
        if old.inputs and old.inputs.get("files") != fp.files_hash:
            reasons.append(f"{stage.files} changed since it ran")
    if old.config_hash != fp.config_hash:
        changed = _changed_settings(stage.section, old.config, cfg)
        reasons.append("settings changed: " + ("; ".join(changed) or "(hashed settings)"))
    return StageStatus(stage.name, "stale" if reasons else "done", tuple(reasons), old)
