"""``mvs batch SCENES_DIR OUT_DIR``: the pipeline over every scene of a folder, each scored
against its ground truth when it has one, gated by thresholds; a table, ``summary.json`` and a
JUnit XML file at the end.

A scene is a sub-folder of ``SCENES_DIR`` with an ``images/`` folder (and then maybe ``gt/``:
``gt/sparse``, ``gt/depth``, ``gt/mesh.ply``, the layout ``mvs sample`` writes), or a
sub-folder of images. Each runs as ``mvs run IMAGES OUT_DIR/<scene> --json`` in a process of
its own (a crash or a bad scene ends that scene only; its stderr goes to
``OUT_DIR/logs/<scene>.log``), ``jobs`` at a time, with the batch's settings written once to
``OUT_DIR/batch-config.yaml``. A rerun skips what is done: every stage is skipped by its own
record, and the scores are kept in ``OUT_DIR/<scene>/scores.json`` while the report's source
hash (the workspace's records and settings) and the ground truth's files are those they were
computed from.

The metrics of a scene (the keys of ``--min`` / ``--max``; :data:`METRICS`):

- always: ``registered_images``, ``registered_fraction`` (of the images read), ``points3D``,
  ``mean_track_length``, ``mean_reprojection_error_px``, ``depth_valid_fraction``,
  ``vertices``, ``faces``, ``time_s``;
- with ``gt/sparse``: ``rotation_median_deg``, ``rotation_max_deg``, ``position_median``,
  ``position_max`` (the model aligned to the truth; the truth's units),
  ``pair_rotation_median_deg``;
- with ``gt/depth``: ``depth_within_1pct``, ``depth_completeness`` (means over the views);
- with ``gt/mesh.ply`` (and ``gt/sparse`` to align the mesh): ``fscore_0.5pct``,
  ``fscore_1pct``, ``accuracy_mean_pct``, ``completeness_mean_pct`` (% of the truth's diagonal).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mvs_cli.errors import ThresholdError, UserInputError
from mvs_cli.procs import CORES_ENV

log = logging.getLogger(__name__)

METRICS: dict[str, str] = {
    "registered_images": "images in the largest model",
    "registered_fraction": "registered images / images read",
    "points3D": "points of the largest model",
    "mean_track_length": "images per point",
    "mean_reprojection_error_px": "px",
    "depth_valid_fraction": "mean valid fraction of the depth maps",
    "vertices": "mesh vertices",
    "faces": "mesh faces",
    "time_s": "wall time of the run, s",
    "rotation_median_deg": "gt/sparse: median rotation error after alignment, deg",
    "rotation_max_deg": "gt/sparse: largest rotation error, deg",
    "position_median": "gt/sparse: median position error, the truth's units",
    "position_max": "gt/sparse: largest position error",
    "pair_rotation_median_deg": "gt/sparse: median relative rotation error of the pairs, deg",
    "depth_within_1pct": "gt/depth: fraction of true pixels within 1 % of the truth",
    "depth_completeness": "gt/depth: fraction of true pixels with a depth",
    "fscore_0.5pct": "gt/mesh.ply: F-score at 0.5 % of the diagonal",
    "fscore_1pct": "gt/mesh.ply: F-score at 1 % of the diagonal",
    "accuracy_mean_pct": "gt/mesh.ply: mean distance mesh to truth, % of the diagonal",
    "completeness_mean_pct": "gt/mesh.ply: mean distance truth to mesh, % of the diagonal",
}
"""Every metric a scene can have, with what it means (``mvs batch --help`` lists them)."""

SCORES_VERSION = 1


@dataclass(frozen=True)
class Scene:
    name: str
    folder: Path
    images: Path | None  # None: no images found (the scene fails with ``problem``)
    gt: Path | None = None
    problem: str | None = None


@dataclass(frozen=True)
class Threshold:
    key: str
    bound: float
    is_min: bool

    def missed(self, value: float | None) -> str | None:
        op = ">=" if self.is_min else "<="
        if value is None:
            return f"{self.key} not measured (needs {METRICS[self.key].split(':')[0]})"
        ok = value >= self.bound if self.is_min else value <= self.bound
        return None if ok else f"{self.key} = {value:.4g}, wanted {op} {self.bound:g}"


@dataclass
class SceneResult:
    scene: str
    status: str  # "passed", "failed" (the run or the scoring failed), "missed" (a threshold)
    workspace: str
    metrics: dict[str, float] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    wall_time_s: float = 0.0
    report: str | None = None
    log: str | None = None


def parse_thresholds(mins: Sequence[str], maxs: Sequence[str]) -> list[Threshold]:
    """``--min KEY=VALUE`` and ``--max KEY=VALUE`` as thresholds (ThresholdError otherwise)."""
    out = []
    for items, is_min in ((mins, True), (maxs, False)):
        flag = "--min" if is_min else "--max"
        for item in items:
            key, sep, text = item.partition("=")
            key = key.strip()
            if not sep:
                raise ThresholdError(f"{flag} {item!r}: give KEY=VALUE, e.g. fscore_1pct=0.9")
            if key not in METRICS:
                raise ThresholdError(
                    f"{flag} {item!r}: unknown key {key!r}; the keys: {', '.join(METRICS)}"
                )
            try:
                bound = float(text)
            except ValueError:
                raise ThresholdError(f"{flag} {item!r}: {text!r} is not a number") from None
            out.append(Threshold(key, bound, is_min))
    return out


def _has_images(folder: Path) -> bool:
    from mvs_cli.images import SUPPORTED_SUFFIXES

    return any(p.suffix.lower() in SUPPORTED_SUFFIXES for p in folder.rglob("*") if p.is_file())


def find_scenes(scenes_dir: Path) -> list[Scene]:
    """The scenes of ``scenes_dir`` by name (see the module docstring); a sub-folder with no
    image is a scene with a ``problem`` (it is reported, not skipped silently)."""
    scenes_dir = Path(scenes_dir)
    if not scenes_dir.is_dir():
        raise UserInputError(f"SCENES_DIR {scenes_dir} is not a folder")
    out = []
    for folder in sorted(p for p in scenes_dir.iterdir() if p.is_dir()):
        if folder.name.startswith("."):
            continue
        gt = folder / "gt"
        if (folder / "images").is_dir():
            images = folder / "images"
        elif _has_images(folder):
            images = folder
        else:
            out.append(Scene(folder.name, folder, None, None, "no images/ folder and no image"))
            continue
        out.append(Scene(folder.name, folder, images, gt if gt.is_dir() else None))
    if not out:
        raise UserInputError(f"SCENES_DIR {scenes_dir} has no sub-folder (a scene per folder)")
    return out


# ---- scoring -------------------------------------------------------------------------------
def _counts_metrics(ws: Any) -> dict[str, float]:
    m: dict[str, float] = {}
    sfm, feats = ws.record("sfm"), ws.record("features")
    if sfm is not None:
        c = sfm.counts
        m["registered_images"] = c.get("registered_images", 0)
        m["points3D"] = c.get("points3D", 0)
        m["mean_track_length"] = c.get("mean_track_length", 0.0)
        m["mean_reprojection_error_px"] = c.get("mean_reprojection_error_px", 0.0)
        if feats is not None and feats.counts.get("images"):
            m["registered_fraction"] = m["registered_images"] / feats.counts["images"]
    depth = ws.record("depth")
    if depth is not None and "mean_valid_fraction" in depth.counts:
        m["depth_valid_fraction"] = depth.counts["mean_valid_fraction"]
    mesh = ws.record("mesh")
    if mesh is not None:
        m["vertices"] = mesh.counts.get("vertices", 0)
        m["faces"] = mesh.counts.get("faces", 0)
    return m


def _gt_metrics(ws: Any, gt: Path) -> dict[str, float]:
    """The scores against ``gt`` (what of gt/sparse, gt/depth, gt/mesh.ply is there)."""
    m: dict[str, float] = {}
    gt_sparse = gt / "sparse"
    has_sparse = gt_sparse.is_dir()
    if has_sparse and ws.record("sfm") is not None:
        from mvs_cli.eval.sfm import compare_models
        from mvs_cli.io.colmap_model import load_model

        cmp = compare_models(load_model(gt_sparse), load_model(ws.sfm_model_dir("batch"))).to_dict()
        for key in ("rotation_median_deg", "rotation_max_deg", "position_median", "position_max"):
            if cmp.get(key) is not None:
                m[key] = cmp[key]
        if cmp["pairs"].get("rotation_median_deg") is not None:
            m["pair_rotation_median_deg"] = cmp["pairs"]["rotation_median_deg"]
    if (gt / "depth").is_dir() and ws.record("depth") is not None:
        from mvs_cli.eval.depth import evaluate_workspace, summarise

        s = summarise(evaluate_workspace(ws, gt / "depth", gt_sparse if has_sparse else None))
        m["depth_within_1pct"] = s["within"]["1%"]
        m["depth_completeness"] = s["completeness"]
    if (gt / "mesh.ply").is_file() and ws.record("mesh") is not None and has_sparse:
        from mvs_cli.eval.mesh import evaluate_mesh

        s = evaluate_mesh(
            ws.mesh_path,
            gt / "mesh.ply",
            taus=("0.5%", "1%"),
            gt_cameras=gt_sparse,
            align=ws.dense_sparse_dir,
        )
        by_tau = {t.text: t for t in s.tolerances}
        m["fscore_0.5pct"] = by_tau["0.5%"].fscore
        m["fscore_1pct"] = by_tau["1%"].fscore
        m["accuracy_mean_pct"] = 100 * s.accuracy_mean / s.gt_diagonal
        m["completeness_mean_pct"] = 100 * s.completeness_mean / s.gt_diagonal
    return m


def _gt_signature(gt: Path | None) -> list[Any]:
    if gt is None:
        return []
    return sorted(
        (p.relative_to(gt).as_posix(), p.stat().st_size, p.stat().st_mtime_ns)
        for p in gt.rglob("*")
        if p.is_file()
    )


def score_scene(ws: Any, gt: Path | None) -> dict[str, float]:
    """The metrics of a finished workspace (cached in ``WS/scores.json``, see the module
    docstring)."""
    from mvs_cli.report import source_hash

    key = hashlib.sha256(
        json.dumps([SCORES_VERSION, source_hash(ws), _gt_signature(gt)]).encode()
    ).hexdigest()[:20]
    cache = ws.batch_scores_path
    try:
        cached = json.loads(cache.read_text())
        if cached.get("key") == key:
            return dict(cached["metrics"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    metrics = _counts_metrics(ws)
    if gt is not None:
        metrics.update(_gt_metrics(ws, gt))
    from mvs_cli.atomic import atomic_write_text

    atomic_write_text(cache, json.dumps({"key": key, "metrics": metrics}, indent=1) + "\n")
    return metrics


# ---- running --------------------------------------------------------------------------------
def _run_one(
    scene: Scene,
    out_dir: Path,
    run_args: list[str],
    thresholds: list[Threshold],
    env: dict[str, str],
) -> SceneResult:
    from mvs_cli.workspace import Workspace

    ws_root = out_dir / scene.name
    res = SceneResult(scene.name, "failed", str(ws_root))
    if scene.images is None:
        res.problems.append(f"{scene.folder}: {scene.problem}")
        return res
    log_path = out_dir / "logs" / f"{scene.name}.log"
    res.log = str(log_path)
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "mvs_cli.cli", "run", str(scene.images), str(ws_root), "--json"]
    with open(log_path, "w", encoding="utf-8") as err:
        proc = subprocess.run(cmd + run_args, stdout=subprocess.PIPE, stderr=err, env=env)
    res.wall_time_s = time.perf_counter() - t0
    if proc.returncode != 0:
        lines = [ln for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()]
        errors = [ln for ln in lines if ln.startswith("mvs: ")]
        why = (errors or lines or [f"exit status {proc.returncode}"])[-1]
        res.problems.append(f"mvs run failed (exit {proc.returncode}): {why}")
        return res
    try:
        summary = json.loads(proc.stdout)
    except ValueError:
        res.problems.append("mvs run printed no summary")
        return res
    res.report = summary.get("report")
    ws = Workspace(ws_root)
    try:
        res.metrics = score_scene(ws, scene.gt)
    except UserInputError as e:
        res.problems.append(f"scoring failed: {e}")
        return res
    res.metrics["time_s"] = round(res.wall_time_s, 2)
    missed = [m for t in thresholds if (m := t.missed(res.metrics.get(t.key))) is not None]
    res.problems += missed
    res.status = "missed" if missed else "passed"
    return res


def run_batch(
    scenes_dir: Path,
    out_dir: Path,
    run_args: list[str],
    thresholds: list[Threshold],
    jobs: int = 1,
    on_result: Callable[[SceneResult], None] | None = None,
) -> list[SceneResult]:
    """Run every scene of ``scenes_dir`` into ``out_dir`` (``run_args``: the options of each
    ``mvs run``), ``jobs`` scenes at a time; a scene's failure is recorded and the batch goes
    on. Returns the results in scene order."""
    scenes = find_scenes(scenes_dir)
    out_dir = Path(out_dir)
    (out_dir / "logs").mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if jobs > 1:  # the scenes share the cores
        from mvs_cli.procs import available_cores

        env[CORES_ENV] = str(max(1, available_cores() // jobs))
    results: dict[str, SceneResult] = {}
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        futures = {pool.submit(_run_one, s, out_dir, run_args, thresholds, env): s for s in scenes}
        for fut, scene in futures.items():
            try:
                res = fut.result()
            except Exception as e:  # a bug scoring one scene: the batch goes on
                log.exception("batch: %s", scene.name)
                res = SceneResult(scene.name, "failed", str(out_dir / scene.name))
                res.problems.append(f"{type(e).__name__}: {e}")
            results[scene.name] = res
            if on_result is not None:
                on_result(res)
    return [results[s.name] for s in scenes]


# ---- the end: table, JSON, JUnit -------------------------------------------------------------
def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def format_table(results: Sequence[SceneResult]) -> str:
    from mvs_cli.pipeline.summary import _table

    rows = []
    for r in results:
        m = r.metrics
        reg = (
            f"{_fmt(m.get('registered_images'))} ({_fmt(m.get('registered_fraction'))})"
            if "registered_images" in m
            else "-"
        )
        scores = ", ".join(
            f"{k} {_fmt(m[k])}"
            for k in ("rotation_median_deg", "depth_within_1pct", "fscore_1pct")
            if k in m
        )
        rows.append(
            (
                r.scene,
                r.status,
                reg,
                _fmt(m.get("points3D")),
                _fmt(m.get("faces")),
                f"{r.wall_time_s:.1f} s",
                scores or "-",
            )
        )
    header = ("scene", "status", "registered", "points", "faces", "time", "scores")
    lines = [_table(header, rows)]
    for r in results:
        for p in r.problems:
            lines.append(f"{r.scene}: {p}")
    passed = sum(r.status == "passed" for r in results)
    lines.append(f"{passed} of {len(results)} scenes passed")
    return "\n".join(lines)


def summary_dict(results: Sequence[SceneResult], thresholds: Sequence[Threshold]) -> dict:
    return {
        "scenes": [dataclasses.asdict(r) for r in results],
        "thresholds": [{"key": t.key, "min" if t.is_min else "max": t.bound} for t in thresholds],
        "passed": sum(r.status == "passed" for r in results),
        "failed": sum(r.status == "failed" for r in results),
        "missed": sum(r.status == "missed" for r in results),
    }


def junit_xml(results: Sequence[SceneResult]) -> str:
    """The results as a JUnit XML report: a test case per scene; a scene that missed a
    threshold is a failure, one whose run failed an error (the distinction CI systems show)."""
    suite = ET.Element(
        "testsuite",
        name="mvs batch",
        tests=str(len(results)),
        failures=str(sum(r.status == "missed" for r in results)),
        errors=str(sum(r.status == "failed" for r in results)),
        time=f"{sum(r.wall_time_s for r in results):.2f}",
    )
    for r in results:
        case = ET.SubElement(
            suite, "testcase", classname="mvs.batch", name=r.scene, time=f"{r.wall_time_s:.2f}"
        )
        if r.status != "passed":
            tag = "failure" if r.status == "missed" else "error"
            node = ET.SubElement(case, tag, message="; ".join(r.problems)[:500])
            node.text = "\n".join(r.problems)
        out = ET.SubElement(case, "system-out")
        out.text = json.dumps(r.metrics, sort_keys=True)
    root = ET.Element("testsuites")
    root.append(suite)
    ET.indent(root)
    return '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
