"""The manifest, ``WS/workspace.json``: per stage its record (settings, fingerprints, outputs
and their signature, counts, typed details), the preset the settings started from; and the
resolved configuration, ``WS/config.yaml``.

:class:`Manifest` is a part of :class:`mvs_cli.workspace.Workspace`; it uses the workspace's
``root``, ``manifest_path``, ``config_path`` and ``relative``.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import logging
import os
from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path
from typing import Any

import yaml

from mvs_cli.atomic import atomic_write_text
from mvs_cli.errors import DamagedFileError, MissingInputError
from mvs_cli.records import StageRecord, record_from_json, record_to_json

log = logging.getLogger(__name__)

MANIFEST_VERSION = 3  # 3: records name their details type ("details_type")


def file_signature(paths: Iterable[Path], root: Path) -> list[tuple[str, int, int] | None]:
    """(path relative to ``root``, size, mtime) of each file; None for a missing one."""
    out: list[tuple[str, int, int] | None] = []
    for p in paths:
        try:
            st = Path(p).stat()
        except FileNotFoundError:
            out.append(None)
            continue
        out.append((Path(p).relative_to(root).as_posix(), st.st_size, st.st_mtime_ns))
    return out


class Manifest:
    """The stage records of a workspace and its resolved configuration."""

    root: Path
    manifest_path: Path
    config_path: Path
    _digests: dict[tuple[str, int, int, int], str | None]

    def require(self, stage: str, for_command: str, what: str, how: str) -> StageRecord:
        """The record of ``stage``, or a MissingInputError: "no ``what`` in WS: run ``how``
        before ``mvs for_command``"."""
        rec = self.record(stage)
        if rec is None:
            raise MissingInputError(
                f"no {what} in {self.root}: run `{how}` before `mvs {for_command}`"
            )
        return rec

    def load_manifest(self) -> dict[str, Any]:
        if not self.manifest_path.is_file():
            return {"version": MANIFEST_VERSION, "stages": {}}
        try:
            data = json.loads(self.manifest_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DamagedFileError(
                self.manifest_path, f"is unreadable ({e})", f"mvs run IMAGES {self.root}"
            ) from None
        if not isinstance(data, dict) or not isinstance(data.get("stages", {}), dict):
            raise DamagedFileError(
                self.manifest_path, "is not a manifest", f"mvs run IMAGES {self.root}"
            )
        data.setdefault("stages", {})
        return data

    def recover_manifest(self) -> None:
        """Set a damaged manifest aside (``workspace.json.damaged``) with a warning, so that
        the stages run again instead of failing on it: what `mvs run` does."""
        try:
            self.load_manifest()
        except DamagedFileError as e:
            aside = self.manifest_path.with_name(self.manifest_path.name + ".damaged")
            os.replace(self.manifest_path, aside)
            log.warning(
                "%s %s: set aside as %s; every stage runs again", e.path, e.problem, aside.name
            )

    def record(self, stage: str) -> StageRecord | None:
        """The typed record of a finished stage, or None."""
        entry = self.load_manifest()["stages"].get(stage)
        if not isinstance(entry, dict) or entry.get("status") != "done":
            return None
        return record_from_json(stage, entry)

    def details(self, stage: str) -> Any:
        """The typed details of a finished stage's record, or None."""
        rec = self.record(stage)
        return None if rec is None else rec.details

    def outputs_present(self, rec: StageRecord) -> bool:
        return all((self.root / p).exists() for p in rec.outputs)

    def output_signature(self, outputs: Iterable[str]) -> str:
        """Size and modification time of every file of ``outputs`` (paths relative to the
        workspace; folders with all the files below them), hashed: a deleted, truncated or
        replaced output changes it."""
        files: list[Path] = []
        for rel in outputs:
            path = self.root / rel
            if path.is_dir():
                files.extend(sorted(p for p in path.rglob("*") if p.is_file()))
            else:
                files.append(path)
        # SQLite databases change (bytes and time) whenever pycolmap opens them, even to read:
        # for them what they hold
        dbs = [p for p in files if p.suffix == ".db"]
        sig = [
            file_signature([p for p in files if p.suffix != ".db"], self.root),
            [(self.relative(p), self._database_digest(p)) for p in dbs],
        ]
        return hashlib.sha256(repr(sig).encode()).hexdigest()[:16]

    def _database_digest(self, path: Path) -> str | None:
        """:func:`database.database_digest`, kept while the file's size and time stay."""
        from mvs_cli.io.database import database_digest

        try:
            st = path.stat()
        except OSError:
            return None
        key = (str(path), st.st_ino, st.st_size, st.st_mtime_ns)
        if key not in self._digests:
            self._digests[key] = database_digest(path)
        return self._digests[key]

    def outputs_intact(self, rec: StageRecord) -> bool:
        """The record's outputs are all there, as the stage left them."""
        return self.outputs_present(rec) and (
            rec.output_signature == self.output_signature(rec.outputs)
        )

    def refresh_shared_outputs(self, stage: str) -> None:
        """Other stages' records that list an output ``stage`` just rewrote (the database
        `mvs features` makes and `mvs match` adds to) take its new signature."""
        rec = self.record(stage)
        if rec is None:
            return
        data = self.load_manifest()
        changed = False
        for name, entry in data["stages"].items():
            other = record_from_json(name, entry) if name != stage else None
            if other is None or not set(other.outputs) & set(rec.outputs):
                continue
            entry["output_signature"] = self.output_signature(other.outputs)
            changed = True
        if changed:
            self.write_manifest(data)

    def write_manifest(self, data: dict[str, Any]) -> None:
        data["version"] = MANIFEST_VERSION
        atomic_write_text(self.manifest_path, json.dumps(data, indent=2, sort_keys=False) + "\n")

    def save_record(self, record: StageRecord, section: str | None = None) -> None:
        """Record a finished stage (and, given its config ``section``, its settings in
        ``WS/config.yaml``)."""
        if not record.finished_at:
            now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            record = replace(record, finished_at=now)
        data = self.load_manifest()
        data["stages"][record.stage] = record_to_json(record)
        self.write_manifest(data)
        if record.config and section is not None:
            self.save_config_section(section, record.config)

    def update_details(self, stage: str, **changes: Any) -> None:
        """Change fields of a finished stage's details (``mvs sfm --check`` adds its result)."""
        rec = self.record(stage)
        if rec is None:
            raise MissingInputError(f"no {stage} record in {self.root} to update")
        self.save_record(replace(rec, details=replace(rec.details, **changes)))

    def forget_readers(self, stage: str) -> None:
        """Forget the records that name ``stage`` among their inputs, and those that name
        them, and so on: ``stage`` just ran again, so what they were made from is gone."""
        data = self.load_manifest()
        gone = {stage}
        changed = True
        while changed:
            changed = False
            for name, entry in list(data["stages"].items()):
                inputs = entry.get("inputs") if isinstance(entry, dict) else None
                if name not in gone and isinstance(inputs, dict) and gone & set(inputs):
                    gone.add(name)
                    changed = True
        self.invalidate(*(gone - {stage}))

    def invalidate(self, *stages: str) -> None:
        """Forget stages whose inputs were just replaced (their outputs are now stale)."""
        data = self.load_manifest()
        changed = False
        for s in stages:
            if data["stages"].pop(s, None) is not None:
                changed = True
        if changed:
            self.write_manifest(data)

    def preset(self) -> str | None:
        """The preset the workspace's settings started from (None: not recorded)."""
        value = self.load_manifest().get("preset")
        return value if isinstance(value, str) else None

    def save_preset(self, name: str) -> None:
        data = self.load_manifest()
        if data.get("preset") != name:
            data["preset"] = name
            self.write_manifest(data)

    def save_settings(self, plain: dict[str, Any]) -> None:
        """The whole resolved configuration (``config.to_plain``) as ``WS/config.yaml``: what a
        rerun without options uses."""
        atomic_write_text(self.config_path, yaml.safe_dump(plain, sort_keys=False))

    def save_config_section(self, section: str, values: dict[str, Any]) -> None:
        """The settings of one config section into ``WS/config.yaml``, the others kept."""
        cfg: dict[str, Any] = {}
        if self.config_path.is_file():
            with contextlib.suppress(yaml.YAMLError, OSError):
                cfg = yaml.safe_load(self.config_path.read_text()) or {}
        if not isinstance(cfg, dict):
            cfg = {}
        cfg[section] = values
        atomic_write_text(self.config_path, yaml.safe_dump(cfg, sort_keys=False))
