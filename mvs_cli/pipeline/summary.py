"""What a user reads at the end of a command: the key counts of each stage, the summary table
of ``mvs run`` and the state table of ``mvs info``, as text and as JSON-able data.

Each stage's key counts, declared with it (:attr:`Stage.key_counts`, read through the pipeline
table), serve the summary, ``mvs info`` and the report, so the three name the same numbers.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from mvs_cli.pipeline.lifecycle import StageResult, StageStatus


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"
    return str(value)


def _labels(stage: str) -> tuple[tuple[str, str], ...]:
    from mvs_cli.pipeline.runner import stage_named

    s = stage_named(stage)
    return () if s is None else s.key_counts


def key_counts(stage: str, counts: dict[str, Any]) -> dict[str, Any]:
    """The key counts of ``stage`` present in ``counts``, by count key."""
    return {k: counts[k] for k, _ in _labels(stage) if k in counts}


def format_counts(stage: str, counts: dict[str, Any]) -> str:
    """``registered 16, of 16, points 5210, ...``: the key counts of ``stage`` as text."""
    labels = dict(_labels(stage))
    return ", ".join(f"{labels[k]} {_fmt(v)}" for k, v in key_counts(stage, counts).items())


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    rows = [list(header), *[list(r) for r in rows]]
    widths = [max(len(r[i]) for r in rows) for i in range(len(header) - 1)]
    lines = []
    for r in rows:
        cells = [c.ljust(w) for c, w in zip(r[:-1], widths, strict=True)] + [r[-1]]
        lines.append("  ".join(cells).rstrip())
    return "\n".join(lines)


class WarningCollector(logging.Handler):
    """Keeps the warnings mvs logs while it is attached (``mvs run`` recaps them); each is
    given to the stage that finishes next (:meth:`assign`)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self._pending: list[str] = []
        self.by_stage: dict[str, list[str]] = {}

    def emit(self, record: logging.LogRecord) -> None:
        self._pending.append(record.getMessage())

    def assign(self, stage: str) -> None:
        if self._pending:
            self.by_stage.setdefault(stage, []).extend(self._pending)
            self._pending = []

    def unassigned(self) -> list[str]:
        return list(self._pending)


@dataclass
class RunSummary:
    """The end of ``mvs run``: per stage, whether it ran, its time, peak memory, key counts and
    warnings; the workspace, the mesh, the textured model and the report."""

    workspace: str
    stages: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # not tied to a stage
    mesh: str | None = None
    textured: str | None = None
    report: str | None = None
    total_s: float = 0.0

    def add(self, res: StageResult, warnings: Sequence[str] = ()) -> None:
        self.stages.append(
            {
                "stage": res.stage,
                "ran": not res.skipped,
                "wall_time_s": round(res.wall_time_s, 2),
                "peak_memory_mb": res.peak_memory_mb,
                "counts": key_counts(res.stage, res.counts),
                "warnings": list(dict.fromkeys([*res.warnings, *warnings])),
            }
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "workspace": self.workspace,
            "total_s": round(self.total_s, 2),
            "stages": self.stages,
            "warnings": self.warnings,
            "mesh": self.mesh,
            "textured": self.textured,
            "report": self.report,
        }

    def format(self) -> str:
        rows = []
        for s in self.stages:
            time_s = f"{s['wall_time_s']:.1f} s" if s["ran"] else "up to date"
            mem = f"{s['peak_memory_mb']:.0f} MB" if s["peak_memory_mb"] else "-"
            nwarn = str(len(s["warnings"])) if s["warnings"] else ""
            rows.append((s["stage"], time_s, mem, nwarn, format_counts(s["stage"], s["counts"])))
        lines = [_table(("stage", "time", "memory", "warnings", "key counts"), rows)]
        recap = [(s["stage"], w) for s in self.stages for w in s["warnings"]]
        recap += [("run", w) for w in self.warnings]
        if recap:
            lines.append(f"{len(recap)} warning(s):")
            lines += [f"  {stage}: {w}" for stage, w in recap[:20]]
            if len(recap) > 20:
                lines.append(f"  ... and {len(recap) - 20} more (WS/logs/mvs.log)")
        lines.append(f"total {self.total_s:.1f} s in {self.workspace}")
        if self.mesh:
            lines.append(f"mesh: {self.mesh}")
        if self.textured:
            lines.append(f"textured model: {self.textured}")
        if self.report:
            lines.append(f"report: {self.report}")
        return "\n".join(lines)


def status_to_dict(st: StageStatus) -> dict[str, Any]:
    rec = st.record
    out: dict[str, Any] = {"stage": st.stage, "state": st.state, "reasons": list(st.reasons)}
    if rec is not None:
        out.update(
            finished_at=rec.finished_at,
            wall_time_s=round(rec.wall_time_s, 2),
            peak_memory_mb=rec.peak_memory_mb,
            counts=key_counts(st.stage, rec.counts),
        )
    return out


def format_info(workspace: str, statuses: Sequence[StageStatus]) -> str:
    """The table of ``mvs info``: a row per stage, then the reasons of the stale ones."""
    rows = []
    for st in statuses:
        rec = st.record
        when = rec.finished_at.replace("T", " ").split("+")[0] if rec else ""
        took = f"{rec.wall_time_s:.1f} s" if rec else ""
        counts = format_counts(st.stage, rec.counts) if rec else ""
        rows.append((st.stage, st.state, when, took, counts))
    lines = [f"workspace {workspace}"]
    lines.append(_table(("stage", "state", "finished (UTC)", "time", "key counts"), rows))
    for st in statuses:
        for r in st.reasons:
            lines.append(f"{st.stage} is stale: {r}")
    return "\n".join(lines)
