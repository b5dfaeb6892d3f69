"""Textured model: ``mvs texture`` against the full vertex-coloured mesh and OpenMVS's
``TextureMesh`` on the same decimated mesh, scored by rendering into the full-size photos.

Protocol, per dataset (the sample scene ``still_life``, 20 views 640x480, and
``../shared/datasets/strecha_fountain-P11``, 11 photos 3072x2048):

1. A workspace on the ground-truth cameras, run to the mesh with the default settings
   (features with one camera per image, match, ``sfm --known-poses GT``, undistort at the
   default size, depth, fuse, mesh: ``WS/mesh/mesh.ply``, vertex colours), as
   ``bench_openmvs.py`` and ``bench_depth.py`` build it.
2. Ours: ``mvs texture WS`` as a subprocess (``harness.run_mvs``: wall time, CPU, the child's
   peak resident memory), default settings (``target_faces`` 100000, atlas at most 4096 px),
   baked from the full-resolution photos. The stage's own phase times (view choice, xatlas
   unwrap, seam levelling, bake) come from its record in the manifest.
3. OpenMVS 2.3 (``../shared/tools/openmvs``, see its README): the same decimated mesh
   (``mvs_cli.texture.model.decimated`` of ``mesh.ply`` to the same ``target_faces``, the
   geometry only, as PLY), the workspace's oriented model written as text by pycolmap with the
   original photos linked beside it (full resolution, as ours bakes from; the ground-truth
   cameras are PINHOLE, else the undistorted ``WS/dense`` is used and the section says so),
   ``InterfaceCOLMAP``, then ``TextureMesh scene.mvs --mesh-file ours.ply --close-holes 0``
   (``--close-holes 0``: the geometry stays ours; ``--export-type`` ply, its textured PLY with
   per-face UVs and PNG atlas; its other settings default), timed with the harness.
4. Scoring, one pass over the registered photos at FULL resolution (``max_size_px`` None, as
   ``mvs render-eval``): each mesh (full ``mesh.ply``; our ``textured.obj``; OpenMVS's
   textured PLY) rendered by ``mvs_cli.eval.render.MeshRenderer`` through the photo's camera,
   giving a colour and a covered mask per pixel. Per mesh: its covered share (mean over views)
   and its PSNR over its own covered pixels (what ``mvs render-eval`` reports). Per pair, and
   for all three: the PSNR of each member over the pixels ALL members cover (the squared
   errors summed over those pixels of every view, then one PSNR: 8-bit RGB, peak 255). The
   textured mesh is decimated, so its silhouette differs from the full mesh's: the
   both-covered pixels are the fair comparison. Gain: textured minus full, both-covered.
5. Face-budget sweep, on the sample scene ``yard`` ONLY (16 views 640x480, true cameras,
   default settings; still_life and fountain stay unseen by the choice):
   ``mvs texture WS --target-faces N --force`` for N = 25000, 50000, 100000, 200000, each
   scored against the full mesh over the pixels both cover; time and peak memory.

Targets (PASS/FAIL; exit 1 when one fails): on both datasets the textured mesh has at most half
the faces of the full mesh and a higher PSNR than it over the pixels both cover; on fountain-P11
by at least 2 dB. Where the OpenMVS binaries cannot run, their rows say "skipped" with the
reason and ours are still written. ``--keep DIR`` keeps (and reuses) the workspaces; with
``--reuse`` too, a dataset (or the whole sweep) already measured into ``DIR`` is read back
instead of measured again, and the section says when each dataset was measured. Peak memory:
the ``mvs texture`` process's high-water mark as the harness samples it (its xatlas child
process not included); the stage's own record (its process and the children it waited on,
xatlas's included) is given beside it. The section is rewritten after every dataset and every
sweep row, so a crash or a stop keeps what was measured.

Writes the section ``## Textured model`` of ``BENCHMARKS.md``.

Usage::

    .venv/bin/python benchmarks/bench_texture.py [--parts sample,fountain,sweep]
        [--out BENCHMARKS.md] [--keep DIR [--reuse]] [--openmvs-bin DIR] [--no-openmvs]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mvs_cli.config import CameraMode, load_config
from mvs_cli.pipeline.lifecycle import RunInputs
from mvs_cli.pipeline.runner import run_pipeline
from mvs_cli.sample import DEFAULT_SCENE, write_scene
from mvs_cli.workspace import Workspace

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)
from bench_openmvs import code_version, priority_for  # noqa: E402

log = logging.getLogger("bench_texture")

SECTION_TITLE = "## Textured model"
FOUNTAIN = bh.dataset("strecha_fountain-P11")
OPENMVS_BIN = bh.TOOLS_ROOT / "openmvs" / "bin"
SWEEP_SCENE = "yard"
SWEEP_FACES = (25_000, 50_000, 100_000, 200_000)
FACE_SHARE_TARGET = 0.5  # textured faces / full faces, at most
FOUNTAIN_GAIN_DB = 2.0
PINHOLE = ("PINHOLE", "SIMPLE_PINHOLE")
FULL, OURS, OMVS = "full", "ours", "openmvs"

PARTS = bh.keys("sample", "fountain", "sweep")


# ---- workspaces ------------------------------------------------------------------------------


def to_mesh(images: Path, gt_model: Path, root: Path) -> Workspace:
    """A workspace on the ground-truth cameras (one database camera per image), run to the mesh
    with the default settings (reused when up to date)."""
    cfg = load_config()
    cfg = dataclasses.replace(
        cfg, features=dataclasses.replace(cfg.features, camera_mode=CameraMode.PER_IMAGE)
    )
    ws = Workspace(root)
    t0 = time.perf_counter()
    run_pipeline(ws, cfg, images, until="mesh", inputs=RunInputs(known_poses=gt_model))
    log.info("%s: to the mesh in %.1f s", root.name, time.perf_counter() - t0)
    return ws


# ---- scoring ---------------------------------------------------------------------------------


@dataclass
class Scores:
    """Pooled over the views: per mesh its own covered pixels; per group of meshes the pixels
    all of them cover."""

    covered: dict[str, list[float]] = field(default_factory=dict)  # per view
    own: dict[str, list[float]] = field(default_factory=dict)  # [sse, values]
    group: dict[tuple[str, ...], dict[str, list[float]]] = field(default_factory=dict)
    seconds: float = 0.0

    def covered_share(self, k: str) -> float:
        return float(np.mean(self.covered[k]))

    def own_psnr(self, k: str) -> float:
        from mvs_cli.eval.render import psnr_from_sse

        return psnr_from_sse(*self.own[k])

    def psnr(self, group: tuple[str, ...], k: str) -> float:
        from mvs_cli.eval.render import psnr_from_sse

        g = self.group.get(group)
        return float("nan") if g is None else psnr_from_sse(*g[k])

    def group_share(self, group: tuple[str, ...]) -> float:
        """The share of the own-covered pixels of the first member that all members cover."""
        g = self.group.get(group)
        if g is None:
            return float("nan")
        return g[group[0]][1] / self.own[group[0]][1] if self.own[group[0]][1] else float("nan")


def renderer_of(path: Path):
    from mvs_cli.eval.render import MeshRenderer, read_mesh

    v, f, colours = read_mesh(path)
    if colours.texture is None and colours.vertex_rgb is None:
        log.warning("%s: no colours read", path)
    return MeshRenderer(v, f, colours), len(f)


def score(
    ws: Workspace,
    meshes: dict[str, Path],
    groups: Sequence[tuple[str, ...]],
    cache: dict | None = None,
) -> Scores:
    """Render every mesh of ``meshes`` into every registered photo of ``ws`` at full size and
    pool the squared errors (see the module docstring, step 4). ``cache`` (a dict, filled on
    the first call) keeps the renders' per-pixel errors and masks of the meshes named in it
    across calls (the sweep's full mesh)."""
    from mvs_cli.images import load_image
    from mvs_cli.sfm.geometry import from_rigid
    from mvs_cli.stages.common import image_infos

    t0 = time.perf_counter()
    _, rec = ws.load_sfm_model("bench-texture")
    infos = image_infos(ws)
    cache = {} if cache is None else cache
    renderers = {k: renderer_of(p)[0] for k, p in meshes.items() if not cache.get(k)}
    out = Scores()
    for k in meshes:
        out.covered[k] = []
        out.own[k] = [0.0, 0]
    for g in groups:
        out.group[g] = {k: [0.0, 0] for k in g}
    for image_id in sorted(rec.reg_image_ids(), key=lambda i: rec.images[i].name):
        image = rec.images[image_id]
        camera = rec.cameras[image.camera_id]
        size = (camera.width, camera.height)
        photo = None
        err: dict[str, np.ndarray] = {}
        cov: dict[str, np.ndarray] = {}
        for k in meshes:
            if k in cache and image.name in cache[k]:
                err[k], cov[k] = cache[k][image.name]
                continue
            if photo is None:
                photo = load_image(infos[image.name], None, gray=False)
                if photo.shape[1::-1] != size:
                    import cv2

                    photo = cv2.resize(photo, size, interpolation=cv2.INTER_AREA)
                photo = photo.astype(np.float64)
            rgb, c = renderers[k].render(camera, from_rigid(image.cam_from_world()), size)
            rgb -= photo
            err[k] = np.einsum("hwc,hwc->hw", rgb, rgb)  # per-pixel SSE, all channels
            cov[k] = c
            del rgb
            if k in cache:
                cache[k][image.name] = (err[k], cov[k])
        for k in meshes:
            out.covered[k].append(float(cov[k].mean()))
            out.own[k][0] += float(err[k][cov[k]].sum())
            out.own[k][1] += 3 * int(cov[k].sum())
        for g in groups:
            m = np.logical_and.reduce([cov[k] for k in g])
            n = 3 * int(m.sum())
            for k in g:
                out.group[g][k][0] += float(err[k][m].sum())
                out.group[g][k][1] += n
        log.info(
            "scored %s: %s", image.name,
            ", ".join(f"{k} {100 * out.covered[k][-1]:.1f} %" for k in meshes),
        )  # fmt: skip
    out.seconds = time.perf_counter() - t0
    return out


# ---- ours ------------------------------------------------------------------------------------


@dataclass
class Textured:
    run: bh.CommandRun | None
    faces: int | None = None
    atlas: str = bh.MISSING
    counts: dict = field(default_factory=dict)
    mesh: Path | None = None
    note: str = ""
    stage_peak_mb: float | None = None  # the stage's record: its process and ended children


def run_texture(ws: Workspace, log_file: Path, extra: Sequence[str] = ()) -> Textured:
    log.info("%s: mvs texture %s", ws.root.name, " ".join(extra))
    r = bh.run_mvs(["texture", str(ws.root), *extra], log_file)
    if r.returncode != 0:
        return Textured(r, note=f"`mvs texture` exited {r.returncode}: see {log_file}")
    rec = ws.record("texture")
    counts = dict(rec.counts) if rec is not None else {}
    log.info("%s: texture %.1f s, %s", ws.root.name, r.wall_s, counts)
    return Textured(
        r,
        counts.get("faces"),
        str(counts.get("atlas_px", bh.MISSING)),
        counts,
        ws.textured_path("obj"),
        stage_peak_mb=rec.peak_memory_mb if rec is not None else None,
    )


def mesh_faces(path: Path) -> int:
    from mvs_cli.io import ply

    return ply.read_header(path).num_faces


# ---- OpenMVS ---------------------------------------------------------------------------------


def openmvs_problem(bin_dir: Path) -> str | None:
    """Why ``InterfaceCOLMAP`` and ``TextureMesh`` cannot run here, or None."""
    for tool in ("InterfaceCOLMAP", "TextureMesh"):
        if not os.access(bin_dir / tool, os.X_OK):
            return f"{bin_dir / tool} is absent or not executable"
    with tempfile.TemporaryDirectory(prefix="openmvs_help.") as tmp:
        try:
            r = subprocess.run(
                [str(bin_dir / "TextureMesh"), "--help"],
                cwd=tmp,
                capture_output=True,
                text=True,
                timeout=120,
            )
        except (OSError, subprocess.TimeoutExpired) as e:
            return f"`TextureMesh --help` failed: {e}"
    if "Texture options" in r.stdout:
        return None
    err = (r.stderr or r.stdout).strip().splitlines()
    why = err[-1] if err else f"exit status {r.returncode}, no output"
    return f"`TextureMesh --help` did not run ({why}); see ../shared/tools/openmvs/README.md"


@dataclass
class OpenMVS:
    run: bh.CommandRun | None = None
    faces: int | None = None
    atlas: str = bh.MISSING
    mesh: Path | None = None
    images: str = ""
    note: str = ""  # why it was skipped or failed


def run_openmvs(ws: Workspace, out: Path, bin_dir: Path, target_faces: int | None) -> OpenMVS:
    import pycolmap
    import trimesh
    from PIL import Image

    from mvs_cli.stages.common import image_infos
    from mvs_cli.texture.model import decimated

    if out.exists():
        shutil.rmtree(out)
    (out / "sparse").mkdir(parents=True)
    _, rec = ws.load_sfm_model("bench-texture")
    models = {c.model.name for c in rec.cameras.values()}
    if models <= set(PINHOLE):
        rec.write_text(str(out / "sparse"))
        image_dir = Path(next(iter(image_infos(ws).values())).path).parent
        how = "the original photos at full resolution"
    else:  # distorted cameras: OpenMVS gets the undistorted images, as DensifyPointCloud does
        pycolmap.Reconstruction(str(ws.dense_sparse_dir)).write_text(str(out / "sparse"))
        image_dir = ws.dense_images_dir
        how = f"the undistorted WS/dense images (cameras {sorted(models)})"
    (out / "images").symlink_to(image_dir.resolve(), target_is_directory=True)
    t0 = time.perf_counter()
    mesh = decimated(ws.load_mesh("bench-texture"), target_faces)
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(  # geometry only
        out / "ours.ply", encoding="binary"
    )
    log.info(
        "%s: decimated to %d faces for OpenMVS in %.1f s",
        ws.root.name, len(mesh.faces), time.perf_counter() - t0,
    )  # fmt: skip
    with open(out / "InterfaceCOLMAP.out", "w") as f:
        subprocess.run(
            [str(bin_dir / "InterfaceCOLMAP"), "-i", ".", "-o", "scene.mvs",
             "--image-folder", "images"],
            cwd=out, stdout=f, stderr=f, check=True,
        )  # fmt: skip
    cmd = [
        bin_dir / "TextureMesh", "scene.mvs", "--mesh-file", "ours.ply", "-o", "textured.mvs",
        "--close-holes", "0", "--export-type", "ply",
        "--max-threads", str(os.cpu_count() or 1),
        "--process-priority", str(priority_for(os.getpriority(os.PRIO_PROCESS, 0))),
    ]  # fmt: skip
    log.info("%s: %s", out, " ".join(str(c) for c in cmd[1:]))
    r = bh.run_command(cmd, out / "TextureMesh.out", capture=False, cwd=out)
    result = OpenMVS(r, images=how)
    ply_out = out / "textured.ply"
    if r.returncode != 0 or not ply_out.is_file():
        result.note = f"TextureMesh exited {r.returncode}: see {out / 'TextureMesh.out'}"
        return result
    result.mesh = ply_out
    result.faces = mesh_faces(ply_out)
    pngs = sorted(out.glob("textured*.png"))
    sizes = [Image.open(p).size for p in pngs]
    result.atlas = " + ".join(f"{w}x{h}" for w, h in sizes) or bh.MISSING
    log.info("%s: TextureMesh %.1f s, %s faces, atlas %s", out, r.wall_s, result.faces,
             result.atlas)  # fmt: skip
    return result


# ---- one dataset -----------------------------------------------------------------------------


@dataclass
class Result:
    dataset: str
    views: int
    size: str
    full_faces: int
    ours: Textured
    openmvs: OpenMVS
    scores: Scores | None
    mesh_s: float
    measured_at: str = field(default_factory=lambda: time.strftime("%Y-%m-%d %H:%M"))


def bench_dataset(key: str, images: Path, gt_model: Path, work: Path, args) -> Result:
    t0 = time.perf_counter()
    ws = to_mesh(images, gt_model, work / f"{key}_ws")
    mesh_s = time.perf_counter() - t0
    _, rec = ws.load_sfm_model("bench-texture")
    cam = next(iter(rec.cameras.values()))
    full_faces = mesh_faces(ws.mesh_path)
    ours = run_texture(ws, work / f"{key}_texture.log", ["--force"])
    cfg = load_config()
    if args.openmvs_problem is not None:
        omvs = OpenMVS(note=f"skipped: {args.openmvs_problem}")
    else:
        try:
            omvs = run_openmvs(ws, work / f"{key}_openmvs", args.openmvs_bin,
                               cfg.texture.target_faces)  # fmt: skip
        except (OSError, subprocess.CalledProcessError, RuntimeError) as e:
            log.exception("%s: OpenMVS failed", key)
            omvs = OpenMVS(note=f"failed: {e}")
    meshes = {FULL: ws.mesh_path}
    if ours.mesh is not None:
        meshes[OURS] = ours.mesh
    if omvs.mesh is not None:
        meshes[OMVS] = omvs.mesh
    groups = [(FULL, k) for k in meshes if k != FULL]
    if OURS in meshes and OMVS in meshes:
        groups += [(OURS, OMVS), (FULL, OURS, OMVS)]
    log.info("%s: scoring %s at full size", key, ", ".join(meshes))
    scores = score(ws, meshes, groups)
    log.info("%s: scored in %.1f s", key, scores.seconds)
    return Result(
        key, rec.num_reg_images(), f"{cam.width}x{cam.height}", full_faces, ours, omvs,
        scores, mesh_s,
    )  # fmt: skip


# ---- the sweep -------------------------------------------------------------------------------


@dataclass
class SweepRow:
    target: int
    tex: Textured
    psnr_full: float
    psnr_tex: float
    own_tex: float
    covered_tex: float
    both_share: float


def bench_sweep(
    work: Path, on_row, targets: Sequence[int], done: Sequence[SweepRow] = ()
) -> tuple[int, list[SweepRow]]:
    scene = write_scene(SWEEP_SCENE, work / f"{SWEEP_SCENE}_scene")
    ws = to_mesh(scene.out_dir / "images", scene.out_dir / "gt" / "sparse",
                 work / f"{SWEEP_SCENE}_ws")  # fmt: skip
    full_faces = mesh_faces(ws.mesh_path)
    cache: dict = {FULL: {}}
    rows = list(done)
    if rows:
        on_row(full_faces, rows)
    for n in [t for t in targets if t not in {r.target for r in done}]:
        tex = run_texture(ws, work / f"{SWEEP_SCENE}_texture.log",
                          ["--target-faces", str(n), "--force"])  # fmt: skip
        if tex.mesh is None:
            rows.append(SweepRow(n, tex, *[float("nan")] * 5))
            on_row(full_faces, rows)
            continue
        s = score(ws, {FULL: ws.mesh_path, OURS: tex.mesh}, [(FULL, OURS)], cache)
        g = (FULL, OURS)
        rows.append(
            SweepRow(
                n, tex, s.psnr(g, FULL), s.psnr(g, OURS), s.own_psnr(OURS),
                s.covered_share(OURS), s.group_share(g),
            )
        )  # fmt: skip
        on_row(full_faces, rows)
    return full_faces, rows


# ---- tables ----------------------------------------------------------------------------------


def _db(x: float | None) -> str:
    return bh.num(x, 2)


def _mb(r: bh.CommandRun | None) -> str:
    return bh.num(r.peak_mb, 0) if r is not None and r.peak_mb is not None else bh.MISSING


def _s(r: bh.CommandRun | None) -> str:
    return bh.num(r.wall_s, 1) if r is not None else bh.MISSING


MAIN_HEADER = [
    "dataset",
    "views",
    "photo size",
    "full faces",
    "textured faces",
    "faces share",
    "atlas px",
    "full PSNR dB (both)",
    "textured PSNR dB (both)",
    "gain dB",
    "both covered / full covered",
    "full covered",
    "textured covered",
    "full PSNR dB (own)",
    "textured PSNR dB (own)",
    "texture s",
    "texture peak MiB",
]


def main_rows(results: Sequence[Result]) -> list[list[str]]:
    rows = []
    for r in results:
        s, o = r.scores, r.ours
        g = (FULL, OURS)
        have = s is not None and OURS in s.own
        pf = s.psnr(g, FULL) if have else None
        pt = s.psnr(g, OURS) if have else None
        rows.append(
            [
                r.dataset,
                str(r.views),
                r.size,
                str(r.full_faces),
                str(o.faces) if o.faces is not None else bh.MISSING,
                bh.ratio(o.faces, r.full_faces),
                o.atlas,
                _db(pf),
                _db(pt),
                _db(pt - pf) if have else bh.MISSING,
                bh.num(s.group_share(g)) if have else bh.MISSING,
                bh.num(s.covered_share(FULL)) if s else bh.MISSING,
                bh.num(s.covered_share(OURS)) if have else bh.MISSING,
                _db(s.own_psnr(FULL)) if s else bh.MISSING,
                _db(s.own_psnr(OURS)) if have else bh.MISSING,
                _s(o.run),
                _mb(o.run),
            ]
        )
    return rows


PHASE_HEADER = [
    "dataset",
    "views s",
    "unwrap (xatlas) s",
    "level seams s",
    "bake s",
    "stage wall s",
    "stage peak MiB (with xatlas child)",
    "CPU s",
    "others' CPU s",
    "charts",
    "views used",
    "faces unseen",
    "score s (all meshes)",
    "workspace to mesh s",
]


def phase_rows(results: Sequence[Result]) -> list[list[str]]:
    rows = []
    for r in results:
        c, run = r.ours.counts, r.ours.run
        rows.append(
            [
                r.dataset,
                bh.num(c.get("views_s"), 1),
                bh.num(c.get("unwrap_s"), 1),
                bh.num(c.get("level_s"), 1),
                bh.num(c.get("bake_s"), 1),
                _s(run),
                bh.num(r.ours.stage_peak_mb, 0),
                bh.num(run.cpu_s, 0) if run else bh.MISSING,
                bh.num(run.others_cpu_s, 0) if run else bh.MISSING,
                str(c.get("charts", bh.MISSING)),
                str(c.get("views_used", bh.MISSING)),
                str(c.get("faces_unseen", bh.MISSING)),
                bh.num(r.scores.seconds, 1) if r.scores else bh.MISSING,
                bh.num(r.mesh_s, 1),
            ]
        )
    return rows


OMVS_HEADER = [
    "dataset",
    "OpenMVS faces",
    "OpenMVS atlas px",
    "TextureMesh s",
    "TextureMesh peak MiB",
    "ours s",
    "ours peak MiB",
    "all three cover / full covered",
    "full PSNR dB (all 3)",
    "ours PSNR dB (all 3)",
    "OpenMVS PSNR dB (all 3)",
    "OpenMVS covered",
    "OpenMVS PSNR dB (own)",
    "OpenMVS PSNR dB (with full)",
    "full PSNR dB (with OpenMVS)",
]


def omvs_rows(results: Sequence[Result]) -> list[list[str]]:
    rows = []
    for r in results:
        t, s = r.openmvs, r.scores
        if t.mesh is None or s is None or OMVS not in s.own:
            rows.append([r.dataset, t.note or "skipped"] + [bh.MISSING] * (len(OMVS_HEADER) - 2))
            continue
        g3 = (FULL, OURS, OMVS)
        rows.append(
            [
                r.dataset,
                str(t.faces),
                t.atlas,
                _s(t.run),
                _mb(t.run),
                _s(r.ours.run),
                _mb(r.ours.run),
                bh.num(s.group_share(g3)),
                _db(s.psnr(g3, FULL)),
                _db(s.psnr(g3, OURS)),
                _db(s.psnr(g3, OMVS)),
                bh.num(s.covered_share(OMVS)),
                _db(s.own_psnr(OMVS)),
                _db(s.psnr((FULL, OMVS), OMVS)),
                _db(s.psnr((FULL, OMVS), FULL)),
            ]
        )
    return rows


SWEEP_HEADER = ["target_faces", "faces", "atlas px", "full PSNR dB (both)",
                "textured PSNR dB (both)", "gain dB", "both covered / full covered",
                "textured covered", "textured PSNR dB (own)", "texture s", "peak MiB",
                "unwrap s", "bake s"]  # fmt: skip


def sweep_rows(rows: Sequence[SweepRow]) -> list[list[str]]:
    out = []
    for r in rows:
        c = r.tex.counts
        out.append(
            [
                str(r.target),
                str(r.tex.faces) if r.tex.faces is not None else bh.MISSING,
                r.tex.atlas,
                _db(r.psnr_full),
                _db(r.psnr_tex),
                _db(r.psnr_tex - r.psnr_full),
                bh.num(r.both_share),
                bh.num(r.covered_tex),
                _db(r.own_tex),
                _s(r.tex.run),
                _mb(r.tex.run),
                bh.num(c.get("unwrap_s"), 1),
                bh.num(c.get("bake_s"), 1),
            ]
        )
    return out


def verdicts(results: Sequence[Result]) -> list[tuple[str, str, bool]]:
    out = []
    for r in results:
        o, s = r.ours, r.scores
        share = o.faces / r.full_faces if o.faces is not None and r.full_faces else None
        out.append(
            (
                f"{r.dataset}: textured faces <= {FACE_SHARE_TARGET} x the full mesh's",
                f"{o.faces} / {r.full_faces} (x{share:.2f})" if share is not None else o.note,
                share is not None and share <= FACE_SHARE_TARGET,
            )
        )
        have = s is not None and OURS in s.own
        pf = s.psnr((FULL, OURS), FULL) if have else float("nan")
        pt = s.psnr((FULL, OURS), OURS) if have else float("nan")
        need = FOUNTAIN_GAIN_DB if r.dataset == "fountain-P11" else 0.0
        what = f"by >= {need:g} dB" if need else "higher"
        out.append(
            (
                f"{r.dataset}: textured PSNR over both-covered pixels {what} than the full mesh's",
                f"{pt:.2f} vs {pf:.2f} dB ({pt - pf:+.2f})" if have else o.note or "not scored",
                bool(have and (pt - pf >= need if need else pt > pf)),
            )
        )
    return out


# ---- command line ----------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bh.add_common_arguments(p, [x.key for x in PARTS], "parts")
    p.add_argument("--openmvs-bin", type=Path, default=OPENMVS_BIN, help="OpenMVS's bin/")
    p.add_argument("--no-openmvs", action="store_true", help="leave OpenMVS out")
    p.add_argument(
        "--reuse",
        action="store_true",
        help="with --keep: a dataset or the whole sweep measured before "
        "(DIR/<dataset>_result.pkl, DIR/sweep_result.pkl) is not measured again; the section "
        "gives each dataset's time of measurement",
    )
    p.add_argument(
        "--sweep-faces",
        type=lambda v: [int(x) for x in v.split(",")],
        default=list(SWEEP_FACES),
        help=f"the sweep's target_faces (default: {','.join(map(str, SWEEP_FACES))})",
    )
    args = p.parse_args(argv)
    parts = {x.key for x in bh.chosen(p, args.parts, PARTS, "part(s)")}
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger("mvs_cli").setLevel(logging.WARNING)
    t_start = time.perf_counter()
    load_start = os.getloadavg()[0]
    args.openmvs_problem = "--no-openmvs" if args.no_openmvs else openmvs_problem(args.openmvs_bin)
    if args.openmvs_problem:
        log.warning("OpenMVS skipped: %s", args.openmvs_problem)
    command = " ".join(["make bench-texture"] + list(argv if argv is not None else sys.argv[1:]))
    results: list[Result] = []
    skipped: list[str] = []
    sweep: list[tuple[int, list[SweepRow]]] = []

    def write() -> list[list[str]]:  # after every part and sweep row: a crash keeps the rest
        vt = section(args, command, t_start, load_start, results, skipped, sweep)
        return vt

    def dataset_result(key: str, images: Path, gt: Path, work: Path) -> Result:
        cache = work / f"{key}_result.pkl"
        if args.reuse and cache.is_file():
            log.info("%s: reusing %s", key, cache)
            return pickle.loads(cache.read_bytes())
        r = bench_dataset(key, images, gt, work, args)
        cache.write_bytes(pickle.dumps(r))
        return r

    with bh.work_folder(args.keep, "bench_texture.") as work, bh.quiet_colmap(work / "logs"):
        if "sample" in parts:
            scene = write_scene(DEFAULT_SCENE, work / "sample_scene")
            images, gt = scene.out_dir / "images", scene.out_dir / "gt" / "sparse"
            results.append(dataset_result(DEFAULT_SCENE, images, gt, work))
            write()
        if "fountain" in parts and FOUNTAIN.is_dir():
            results.append(
                dataset_result("fountain-P11", FOUNTAIN / "images", FOUNTAIN / "gt_colmap", work)
            )
            write()
        elif "fountain" in parts:
            skipped.append(f"fountain-P11 skipped: {FOUNTAIN} is absent.")
        if "sweep" in parts:
            cache = work / "sweep_result.pkl"

            def on_row(full_faces: int, rows: list[SweepRow]) -> None:
                sweep[:] = [(full_faces, sorted(rows, key=lambda r: r.target))]
                cache.write_bytes(pickle.dumps(sweep[0]))
                write()

            done = pickle.loads(cache.read_bytes())[1] if args.reuse and cache.is_file() else []
            done = [r for r in done if r.target in args.sweep_faces]
            if done:
                log.info("sweep: reusing %s for %s", cache, [r.target for r in done])
            bench_sweep(work, on_row, args.sweep_faces, done)
    vt = write()
    log.info("total %.1f min", (time.perf_counter() - t_start) / 60)
    return 0 if all(r[2] == "PASS" for r in vt) else 1


def section(args, command, t_start, load_start, results, skipped, sweep) -> list[list[str]]:
    """Write the section with what has been measured so far; the target rows."""
    minutes = (time.perf_counter() - t_start) / 60
    reused = [f"{r.dataset}: measured {r.measured_at}" for r in results]
    sections = [
        SECTION_TITLE,
        "",
        f"`{command}` — see `benchmarks/bench_texture.py` for the protocol.",
        "",
        f"Machine: {bh.machine_info()}; load average {load_start:.1f} at the start, "
        f"{os.getloadavg()[0]:.1f} at the end; {code_version()}. "
        f"Total benchmark time {minutes:.1f} min ({'; '.join(reused) or 'no dataset'}).",
        "",
        *[s + "\n" for s in skipped],
    ]
    if results:
        sections += [
            "Workspaces on the ground-truth cameras, run to the mesh with the default "
            "settings; `mvs texture WS` with the default settings (a subprocess: wall "
            "seconds, peak resident MiB). Every mesh rendered into every registered photo at "
            "full resolution; PSNR (8-bit RGB, dB) pooled over the views. (both): over the "
            "pixels both the full vertex-coloured `mesh.ply` and `textured.obj` cover; (own): "
            "over each mesh's own covered pixels (`mvs render-eval`'s mean); covered: the "
            "mean share of a photo's pixels the mesh covers.",
            "",
            bh.table(MAIN_HEADER, main_rows(results)),
            "",
            "The texture stage's phases (from its record: view choice and photo consistency, "
            "xatlas unwrap, seam levelling, rasterise + bake), and the scoring's time:",
            "",
            bh.table(PHASE_HEADER, phase_rows(results)),
            "",
            "OpenMVS 2.3 `TextureMesh --close-holes 0` (other settings default) on our "
            "decimated mesh (the same `decimated(mesh.ply, target_faces)` geometry, as PLY), "
            "from "
            + "; ".join(f"{r.dataset}: {r.openmvs.images}" for r in results if r.openmvs.images)
            + (". " if any(r.openmvs.images for r in results) else "(nothing run). ")
            + "(all 3): over the pixels all three meshes cover; (with full): over the pixels "
            "OpenMVS's mesh and the full mesh both cover.",
            "",
            bh.table(OMVS_HEADER, omvs_rows(results)),
            "",
        ]
    if sweep:
        full_faces, rows = sweep[0]
        sections += [
            f"Face budget, on the sample scene `{SWEEP_SCENE}` only (16 views 640x480, true "
            f"cameras, default settings; full mesh {full_faces} faces): `mvs texture WS "
            "--target-faces N --force`, scored against the full mesh over the pixels both "
            "cover. This is the sweep the default `texture.target_faces` is chosen on.",
            "",
            bh.table(SWEEP_HEADER, sweep_rows(rows)),
            "",
        ]
    vt = bh.target_rows(verdicts(results))
    sections += bh.targets_block(vt)
    bh.write_section(args.out, "\n".join(sections), SECTION_TITLE)
    return vt


if __name__ == "__main__":
    sys.exit(main())
