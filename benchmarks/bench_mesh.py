"""Fusion and meshing: ``mvs fuse`` + ``mvs mesh`` scored by ``mesh-eval`` against ground truth.

1. sample scene, ground-truth depth maps (``mvs_cli.eval.ground_truth``) on the true
   cameras: the fusion's own error;
2. sample scene, the whole pipeline from the images (features, match, native sfm, undistort,
   depth, fuse, mesh, default preset); the mesh is moved into the ground truth's frame by the
   similarity aligning its cameras to the true ones (``mesh-eval --align``);
3. peak memory of ``fuse`` (a fresh process per run, the stage's own ``peak_memory_mb``:
   ``mvs_cli.memory``, the process's high-water mark reset when the stage starts) on the
   ground-truth depth maps of the first 5, 10 and 20 views, at one voxel size and region;
4. the same chain on ``middlebury_mview_templeSparseRing`` and ``strecha_fountain-P11``
   (images at 1000 px, undistorted at 640 px): vertices, faces and times (no ground-truth mesh);
5. ``templeSparseRing`` and ``dinoSparseRing`` on their true cameras (``sfm --known-poses``,
   undistorted at 640 px): the share of the mesh's area (faces by their centroid) inside the
   object's bounding box from the dataset's ``README.txt`` grown by 5 % of its size on every
   side; the rest is backdrop and shadow made into surface.

Scores: F-score at tau = 0.5 % and 1 % of the diagonal of the visible ground truth's bounding
box, accuracy and completeness (means, % of the diagonal), completeness only where the true
cameras see. Targets (PASS/FAIL; exit 1 when one fails): ground-truth depth F@0.5 % >= 0.97;
ours (from our own SfM) F@1 % >= 0.95 and accuracy <= 1 % of the diagonal; temple and dino:
>= 98 % of the mesh area inside the grown box.

Writes the section ``## Fusion and meshing`` of ``BENCHMARKS.md``.

Usage::

    .venv/bin/python benchmarks/bench_mesh.py [--parts gt,ours,memory,temple,fountain,inside]
        [--out BENCHMARKS.md] [--keep DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvs_cli.config import CameraMode, load_config
from mvs_cli.eval.ground_truth import write_ground_truth_views
from mvs_cli.eval.mesh import evaluate_mesh
from mvs_cli.pipeline.lifecycle import RunInputs
from mvs_cli.pipeline.runner import run_pipeline
from mvs_cli.sample import DEFAULT_SCENE, write_scene
from mvs_cli.workspace import Workspace

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)

log = logging.getLogger("bench_mesh")

SECTION_TITLE = "## Fusion and meshing"
TEMPLE = bh.dataset("middlebury_mview_templeSparseRing")
FOUNTAIN = bh.dataset("strecha_fountain-P11")


PARTS = bh.keys("gt", "ours", "memory", "temple", "fountain", "inside")
DINO = bh.dataset("middlebury_mview_dinoSparseRing")


@dataclass
class Row:
    name: str
    f05: float | None
    f1: float | None
    acc: float | None
    comp: float | None
    vertices: int
    faces: int
    times: dict[str, float]


def _score(row: Row, mesh_path: Path, scene: Path, align: Path | None) -> Row:
    s = evaluate_mesh(
        mesh_path,
        scene / "gt" / "mesh.ply",
        ("0.5%", "1%"),
        gt_cameras=scene / "gt" / "sparse",
        align=align,
    )
    row.f05, row.f1 = s.tolerances[0].fscore, s.tolerances[1].fscore
    row.acc = 100 * s.accuracy_mean / s.gt_diagonal
    row.comp = 100 * s.completeness_mean / s.gt_diagonal
    return row


def bench_gt(scene: Path, work: Path) -> Row:
    cfg = load_config()
    ws = Workspace(work / "gt_ws")
    write_ground_truth_views(ws, scene / "gt" / "sparse", scene / "gt" / "depth", scene / "images")
    results = run_pipeline(ws, cfg, start="fuse", force=True)
    times = {r.stage: r.wall_time_s for r in results}
    res = results[-1]
    row = Row("sample, ground-truth depth", None, None, None, None, 0, 0, times)
    row.vertices, row.faces = res.counts["vertices"], res.counts["faces"]
    return _score(row, ws.mesh_path, scene, None)


def chain(images: Path, ws: Workspace, cfg, per_image: bool = False) -> tuple[dict, dict]:
    if per_image:
        features = dataclasses.replace(cfg.features, camera_mode=CameraMode.PER_IMAGE)
        cfg = dataclasses.replace(cfg, features=features)
    results = run_pipeline(ws, cfg, images, force=True)
    times = {r.stage: r.wall_time_s for r in results}
    return times, results[-1].counts


def bench_ours(scene: Path, work: Path) -> Row:
    ws = Workspace(work / "ours_ws")
    times, counts = chain(scene / "images", ws, load_config())
    row = Row("sample, our depth maps", None, None, None, None, 0, 0, times)
    row.vertices, row.faces = counts["vertices"], counts["faces"]
    return _score(row, ws.mesh_path, scene, ws.dense_sparse_dir)


def bench_real(name: str, images: Path, work: Path) -> Row:
    cfg = load_config(
        overrides={"features": {"max_image_size_px": 1000}, "undistort": {"max_image_size_px": 640}}
    )
    times, counts = chain(images, Workspace(work / f"{name}_ws"), cfg)
    return Row(name, None, None, None, None, counts["vertices"], counts["faces"], times)


def readme_box(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """The object's bounding box from a Middlebury multi-view README.txt: two "(x y z)" lines."""
    import re

    text = (folder / "README.txt").read_text()
    corners = re.findall(r"\(\s*(-?[\d.]+)\s+(-?[\d.]+)\s+(-?[\d.]+)\s*\)", text)
    lo, hi = (np.array([float(v) for v in c]) for c in corners[:2])
    return np.minimum(lo, hi), np.maximum(lo, hi)


def bench_inside(name: str, folder: Path, work: Path) -> tuple[str, int, float, float]:
    """(name, faces, % of the mesh area inside the grown box, mesh seconds)."""
    import trimesh

    cfg = load_config(overrides={"undistort": {"max_image_size_px": 640}})
    cfg = dataclasses.replace(
        cfg, features=dataclasses.replace(cfg.features, camera_mode=CameraMode.PER_IMAGE)
    )
    ws = Workspace(work / f"{name}_true_ws")
    known = RunInputs(known_poses=folder / "gt_colmap")
    results = run_pipeline(ws, cfg, folder, force=True, inputs=known)
    mesh = trimesh.load(ws.mesh_path, process=False)
    lo, hi = readme_box(folder)
    grow = 0.05 * (hi - lo)
    centroids = np.asarray(mesh.triangles_center)
    inside = np.all((centroids >= lo - grow) & (centroids <= hi + grow), axis=1)
    area = np.asarray(mesh.area_faces)
    share = 100.0 * float(area[inside].sum() / max(area.sum(), 1e-300))
    return name, len(mesh.faces), share, sum(r.wall_time_s for r in results)


CHILD = """
import json, sys
from mvs_cli.config import load_config
from mvs_cli.stages import fuse
from mvs_cli.workspace import Workspace
ws, names, bbox, voxel = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3], float(sys.argv[4])
cfg = load_config(overrides={"fuse": {"bbox": bbox, "voxel_size": voxel}}).fuse
res = fuse.run(Workspace(ws), cfg, force=True, names=names)
peak = res.peak_memory_mb  # mvs_cli.memory (ru_maxrss would carry the parent's over exec)
print(json.dumps({"peak_mb": peak, "volume_mb": res.counts["volume_mb"], "s": res.wall_time_s}))
"""


def bench_memory(scene: Path, work: Path) -> list[tuple[int, float, float, float]]:
    ws = Workspace(work / "mem_ws")
    names = write_ground_truth_views(
        ws, scene / "gt" / "sparse", scene / "gt" / "depth", scene / "images"
    )
    rows = []
    log_file = work / "logs" / "fuse_memory.log"
    log_file.parent.mkdir(parents=True, exist_ok=True)
    for n in (5, 10, 20):
        box, voxel = "-2.3,-2.3,-0.2,2.3,2.3,1.1", "0.0075"
        out = bh.run_command(
            [sys.executable, "-c", CHILD, ws.root, json.dumps(names[:n]), box, voxel], log_file
        )
        if out.returncode != 0:
            raise SystemExit(f"fuse of {n} views failed ({out.returncode}); see {log_file}")
        r = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append((n, r["peak_mb"], r["volume_mb"], r["s"]))
        log.info("memory: %d views: peak %.0f MB, volume %.0f MB", n, r["peak_mb"], r["volume_mb"])
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bh.add_common_arguments(p, [x.key for x in PARTS], "parts")
    args = p.parse_args(argv)
    parts = {x.key for x in bh.chosen(p, args.parts, PARTS, "part(s)")}
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger("mvs_cli").setLevel(logging.WARNING)
    verdicts = []
    rows: list[Row] = []
    memory = []
    inside_rows: list[tuple[str, int, float, float]] = []
    with bh.work_folder(args.keep, "bench_mesh.") as work, bh.quiet_colmap(work / "logs"):
        scene = None
        if parts & {"gt", "ours", "memory"}:
            scene = write_scene(DEFAULT_SCENE, work / "sample_scene").out_dir
        if "gt" in parts:
            r = bench_gt(scene, work)
            rows.append(r)
            verdicts.append(("ground-truth depth: F@0.5 % >= 0.97", bh.num(r.f05), r.f05 >= 0.97))
        if "ours" in parts:
            r = bench_ours(scene, work)
            rows.append(r)
            verdicts.append(("our SfM and depth: F@1 % >= 0.95", bh.num(r.f1), r.f1 >= 0.95))
            verdicts.append(
                ("our depth: accuracy <= 1 % of the diagonal", f"{r.acc:.3f} %", r.acc <= 1)
            )
        if "memory" in parts:
            memory = bench_memory(scene, work)
        for key, name, images in (
            ("temple", "templeSparseRing", TEMPLE),
            ("fountain", "fountain-P11", FOUNTAIN / "images"),
        ):
            if key in parts and images.is_dir():
                rows.append(bench_real(name, images, work))
            elif key in parts:
                log.warning("skipping %s: %s is absent", key, images)
        if "inside" in parts:
            for name, folder in (("templeSparseRing", TEMPLE), ("dinoSparseRing", DINO)):
                if not folder.is_dir():
                    log.warning("skipping %s: %s is absent", name, folder)
                    continue
                r = bench_inside(name, folder, work)
                inside_rows.append(r)
                verdicts.append(
                    (f"{name}: >= 98 % of the mesh area inside the box", f"{r[2]:.1f} %",
                     r[2] >= 98.0)
                )  # fmt: skip
    header = ["run", "F@0.5 %", "F@1 %", "accuracy % diag", "completeness % diag", "vertices"]
    header += ["faces"] + [f"{s} s" for s in bh.STAGES]
    table = [
        [
            r.name,
            bh.num(r.f05),
            bh.num(r.f1),
            bh.num(r.acc),
            bh.num(r.comp),
            str(r.vertices),
            str(r.faces),
        ]
        + [bh.num(r.times.get(s), 1) if s in r.times else "–" for s in bh.STAGES]
        for r in rows
    ]
    sections = [
        SECTION_TITLE,
        "",
        f"`{' '.join(['make bench-mesh'] + list(argv or sys.argv[1:]))}`"
        " — see `benchmarks/bench_mesh.py` for the protocol.",
        "",
        f"Machine: {bh.machine_info()}.",
        "",
    ]
    if table:
        sections += [bh.table(header, table), ""]
    if inside_rows:
        ih = ["dataset (true cameras)", "faces", "area inside the box + 5 %", "pipeline s"]
        it = [[n, str(f), f"{a:.1f} %", f"{t:.0f}"] for n, f, a, t in inside_rows]
        sections += [
            "The mesh on the true cameras against the object's bounding box (README.txt) grown "
            "by 5 % on every side: the share of its area inside.",
            "",
            bh.table(ih, it),
            "",
        ]
    if memory:
        mh = ["views", "peak RSS MB", "volume MB", "fuse s"]
        mt = [[str(n), f"{pk:.0f}", f"{vol:.0f}", f"{s:.1f}"] for n, pk, vol, s in memory]
        sections += [
            "Peak memory of `fuse` (fresh process; ground-truth depth, voxel 0.0075, fixed "
            "region) against the number of views:",
            "",
            bh.table(mh, mt),
            "",
        ]
    vt = bh.target_rows(verdicts)
    if vt:
        sections += bh.targets_block(vt)
    bh.write_section(args.out, "\n".join(sections), SECTION_TITLE)
    return 0 if all(ok for _, _, ok in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
