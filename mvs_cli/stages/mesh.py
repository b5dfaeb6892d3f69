"""``mvs mesh WS``: marching cubes on the fused volume of ``WS/fused/``, cleanup, export.

Reloads the volume ``mvs fuse`` saved (so meshing can be redone with other settings without
fusing again), extracts the zero level set of the voxels with at least ``min_weight`` total
confidence weight (open3d), cleans it (:mod:`mvs_cli.fusion.meshing`; last, non-manifold
vertices are split, one vertex per fan, so that texturing tools can take the mesh) and writes
``WS/mesh/mesh.ply`` (vertex colours), plus ``mesh.obj`` / ``mesh.glb`` when asked.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from mvs_cli.config import MeshConfig, MeshFormat
from mvs_cli.errors import MissingInputError
from mvs_cli.fusion.meshing import build_mesh, clean_mesh, mesh_stats, split_nonmanifold_vertices
from mvs_cli.pipeline.lifecycle import Context, Needs, Outcome, Stage, StageResult, run_stage
from mvs_cli.records import NoDetails
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)


def prepare(ctx: Context) -> list[Any]:
    return [ctx.ws.volume_signature()]


def action(ctx: Context) -> Outcome:
    ws, cfg = ctx.ws, ctx.cfg
    formats = sorted({MeshFormat(x) for x in (MeshFormat.PLY, *cfg.formats)})
    from mvs_cli.fusion.volume import merge_meshes

    t1 = time.perf_counter()
    volume = ws.load_volume()
    chunks = volume.spec.chunks
    parts = [volume.extract_mesh(cfg.min_weight)]
    del volume
    for k in range(1, chunks):  # a chunked volume: one chunk in memory at a time
        volume = ws.load_volume(k)
        parts.append(volume.extract_mesh(cfg.min_weight))
        del volume
    v, f, c = parts[0] if chunks == 1 else merge_meshes(parts)
    del parts
    t_extract = time.perf_counter() - t1
    if len(f) == 0:
        raise MissingInputError(
            f"the volume in {ws.fused_dir} has no surface with weight >= {cfg.min_weight} "
            "(mesh.min_weight); check the depth maps and the fusion region"
        )
    mesh, dropped = clean_mesh(
        build_mesh(v, f, c), cfg.min_component_fraction, cfg.smooth_iterations, cfg.target_faces
    )
    # last: smoothing or decimation would pull a split vertex's copies apart
    mesh, split = split_nonmanifold_vertices(mesh)
    stats = mesh_stats(mesh, dropped)
    outputs = [ws.save_mesh(mesh, fmt.value) for fmt in formats]
    for stale in ws.remove_stale_meshes(outputs):  # of an earlier run with other formats
        log.info("mesh: removed %s (not one of this run's formats)", stale)
    counts: dict[str, Any] = {
        "vertices": stats.vertices,
        "faces": stats.faces,
        "components": stats.components,
        "dropped_components": stats.dropped_components,
        "split_vertices": split,
        "watertight": stats.watertight,
        "extract_s": round(t_extract, 2),
    }
    return Outcome(counts, outputs, NoDetails())


STAGE = Stage(
    "mesh",
    "mesh",
    action,
    requires=(Needs("fuse", "fused volume", "mvs fuse {ws}"),),
    prepare=prepare,
    files="the fused volume",
    key_counts=(("vertices", "vertices"), ("faces", "faces")),
    summary="Marching-cubes mesh of the fused volume, cleaned and exported.",
    help="Mesh WS/fused/ into WS/mesh/mesh.ply (vertex colours; --formats ply,obj,glb).",
)


def run(ws: Workspace, cfg: MeshConfig, force: bool = False) -> StageResult:
    """Mesh the volume of ``WS/fused`` into ``WS/mesh/``."""
    return run_stage(STAGE, ws, cfg, force)
