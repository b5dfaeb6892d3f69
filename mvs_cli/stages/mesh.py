"""``mvs mesh WS``: marching cubes on the fused volume of ``WS/fused/``, cleanup, export.

Reloads the volume ``mvs fuse`` saved (so meshing can be redone with other settings without
fusing again), extracts the zero level set of the voxels with at least ``min_weight`` total
confidence weight (open3d), cleans it (:mod:`mvs_cli.fusion.meshing`) and writes
``WS/mesh/mesh.ply`` (vertex colours), plus ``mesh.obj`` / ``mesh.glb`` when asked.
"""

from __future__ import annotations

import time
from typing import Any

from mvs_cli.config import MeshConfig, MeshFormat, config_hash, to_plain
from mvs_cli.errors import MissingInputError
from mvs_cli.fusion.meshing import build_mesh, clean_mesh, export_mesh, mesh_stats
from mvs_cli.stages.common import StageResult, hash_items
from mvs_cli.workspace import StageRecord, Workspace

STAGE = "mesh"


def run(ws: Workspace, cfg: MeshConfig, force: bool = False) -> StageResult:
    """Mesh the volume of ``WS/fused`` into ``WS/mesh/``."""
    from mvs_cli.fusion.volume import TsdfVolume, VolumeFileError

    t0 = time.perf_counter()
    fp = ws.fingerprint("fuse")
    if fp is None or not (ws.fused_dir / "volume.npz").is_file():
        raise MissingInputError(
            f"no fused volume in {ws.fused_dir}: run `mvs fuse {ws.root}` before `mvs mesh`"
        )
    ws.ensure_writable()
    formats = sorted({MeshFormat(x) for x in (MeshFormat.PLY, *cfg.formats)})
    h_in = hash_items([fp, (ws.fused_dir / "volume.npz").stat().st_mtime_ns])
    h_cfg = config_hash(cfg)
    if not force and ws.is_up_to_date(STAGE, h_in, h_cfg):
        rec = ws.stage_record(STAGE) or {}
        return StageResult(STAGE, True, 0.0, rec.get("counts", {}), (ws.mesh_path,))
    try:
        volume = TsdfVolume.load(ws.fused_dir)
    except VolumeFileError as e:
        raise MissingInputError(f"{e}: rerun `mvs fuse {ws.root} --force`") from None
    t1 = time.perf_counter()
    v, f, c = volume.extract_mesh(cfg.min_weight)
    del volume
    t_extract = time.perf_counter() - t1
    if len(f) == 0:
        raise MissingInputError(
            f"the volume in {ws.fused_dir} has no surface with weight >= {cfg.min_weight} "
            "(mesh.min_weight); check the depth maps and the fusion region"
        )
    mesh = build_mesh(v, f, c)
    mesh, dropped = clean_mesh(
        mesh, cfg.min_component_fraction, cfg.smooth_iterations, cfg.target_faces
    )
    stats = mesh_stats(mesh, dropped)
    outputs = []
    for fmt in formats:
        path = ws.mesh_export_path(fmt.value)
        export_mesh(mesh, path)
        outputs.append(str(path.relative_to(ws.root)))
    wall = time.perf_counter() - t0
    counts: dict[str, Any] = {
        "vertices": stats.vertices,
        "faces": stats.faces,
        "components": stats.components,
        "dropped_components": stats.dropped_components,
        "watertight": stats.watertight,
        "extract_s": round(t_extract, 2),
    }
    ws.record_stage(StageRecord(STAGE, to_plain(cfg), h_cfg, h_in, outputs, wall, counts))
    return StageResult(STAGE, False, wall, counts, tuple(ws.root / p for p in outputs))
