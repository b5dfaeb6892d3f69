"""Upright models: how far the oriented model's +z lies from the true or the cameras' up.

Protocol, per dataset, in a fresh workspace with the default settings (``mvs features``,
``match``, ``sfm``: our engine, its upright step on, as ``mvs run`` does):

- the sample scenes ``still_life`` and ``yard`` (``mvs_cli.sample.write_scene``; their world
  is z up): oriented from the photos alone, the model's frame is the engine's own; the true up
  (+z of the scene) is carried into it image by image (``R_model,i^T R_gt,i z``, averaged over
  the registered images) and its angle to the model's +z is the error;
- OpenSfM's ``lund`` street sequence (29 photos, no ground truth of gravity): the angle between
  the model's +z and the cameras' mean up (each camera's -y axis, averaged), and, beside it,
  the angle between +z and the normal of the sparse points' dominant plane
  (``mvs_cli.sfm.upright.dominant_plane``, the inlier share given) where that plane is the
  ground (a facade's normal lies near 90 deg).

Target: every dataset within 5 deg (the true up for the sample scenes, the cameras' up for
Lund). Writes the section ``## Upright models`` of ``BENCHMARKS.md``.

Usage: python benchmarks/bench_upright.py [--datasets still_life,yard,lund] [--out F] [--keep DIR]
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402

SECTION_TITLE = "## Upright models"
DATASETS = bh.keys("still_life", "yard", "lund")
MAX_DEG = 5.0


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _orient(images: Path, ws_root: Path) -> tuple[object, dict]:
    from mvs_cli.config import load_config
    from mvs_cli.pipeline.runner import run_pipeline
    from mvs_cli.workspace import Workspace

    ws = Workspace(ws_root)
    results = run_pipeline(ws, load_config(), images, until="sfm")
    _, rec = ws.load_sfm_model("bench-upright")
    return rec, results[-1].counts


def measure(name: str, work: Path) -> list[str] | None:
    from mvs_cli.io.colmap_model import load_model
    from mvs_cli.sample import write_scene
    from mvs_cli.sfm.geometry import from_rigid
    from mvs_cli.sfm.upright import PLANE_TOLERANCE_REL, dominant_plane

    z = np.array([0.0, 0.0, 1.0])
    if name == "lund":
        images = bh.dataset("opensfm_lund/images")
        if bh.not_found(images):
            return [name, "skipped: " + str(bh.not_found(images)), "", "", "", "", ""]
        rec, counts = _orient(images, work / "lund_ws")
        true_up = None
    else:
        scene = work / name
        if not scene.is_dir():
            write_scene(name, scene)
        rec, counts = _orient(scene / "images", work / f"{name}_ws")
        gt = load_model(scene / "gt" / "sparse")
        gt_R = {im.name: from_rigid(im.cam_from_world())[:, :3] for im in gt.images.values()}
        ups = [
            from_rigid(im.cam_from_world())[:, :3].T @ gt_R[im.name] @ z
            for im in (rec.images[i] for i in rec.reg_image_ids())
        ]
        true_up = np.mean(ups, axis=0)
    images = [rec.images[i] for i in rec.reg_image_ids()]
    cam_up = np.mean([-from_rigid(im.cam_from_world())[1, :3] for im in images], axis=0)
    xyz = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    lo, hi = np.percentile(xyz, [1, 99], axis=0)
    plane = dominant_plane(xyz, PLANE_TOLERANCE_REL * float(np.max(hi - lo)))
    plane_deg = _angle_deg(plane[0], z) if plane is not None else float("nan")
    plane_deg = min(plane_deg, 180.0 - plane_deg)  # a plane's normal has no sign
    return [
        name,
        f"{len(images)}/{rec.num_images()}",
        str(counts.get("up_from")),
        bh.num(counts.get("up_turned_deg"), 1),
        bh.num(_angle_deg(true_up, z), 2) if true_up is not None else "–",
        bh.num(_angle_deg(cam_up, z), 2),
        f"{bh.num(plane_deg, 1)} ({bh.num(plane[2], 2) if plane is not None else '–'})",
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bh.add_common_arguments(p, [d.key for d in DATASETS], "datasets")
    args = p.parse_args(argv)
    chosen = bh.chosen(p, args.datasets, DATASETS, "dataset(s)")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger("mvs_cli").setLevel(logging.WARNING)
    rows, verdicts = [], []
    with bh.work_folder(args.keep, "bench_upright.") as work, bh.quiet_colmap(work / "logs"):
        for d in chosen:
            try:
                row = measure(d.key, work)
            except Exception as e:  # a failure on one input is reported; the next one runs
                logging.exception("%s failed", d.key)
                row = [d.key, f"failed: {type(e).__name__}: {e}", "", "", "", "", ""]
            rows.append(row)
            shown = row[4] if row[4] not in ("", "–") else row[5]
            try:
                value = float(shown)
            except ValueError:
                continue
            what = "true up" if row[4] not in ("", "–") else "cameras' up"
            verdicts.append((f"{d.key}: +z within {MAX_DEG:g} deg of the {what}",
                             f"{value:.2f} deg", value <= MAX_DEG))  # fmt: skip
        header = ["dataset", "registered", "up from", "turned deg", "z to true up deg",
                  "z to cameras' up deg", "z to dominant plane normal deg (inliers)"]  # fmt: skip
        lines = [
            SECTION_TITLE,
            "",
            "`python benchmarks/bench_upright.py` — see the script for the protocol.",
            "",
            f"Machine: {bh.machine_info()}.",
            "",
            bh.table(header, rows),
            "",
            *bh.targets_block(bh.target_rows(verdicts)),
        ]
        bh.write_section(args.out, "\n".join(lines) + "\n", SECTION_TITLE)
        if args.keep is None:
            shutil.rmtree(work / "lund_ws", ignore_errors=True)
    return 0 if all(ok for _, _, ok in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
