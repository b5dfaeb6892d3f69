"""``mvs texture WS``: the textured model, from ``WS/mesh/mesh.ply`` and the original photos.

The mesh is decimated to ``target_faces`` (the full mesh stays in ``mesh.ply``), unwrapped into
an atlas, each face given the photo that sees it best among those that agree on its colour, the
colours levelled across the seams, and the atlas baked from the photos at full resolution
through their own (distorted) cameras (:mod:`mvs_cli.texture`). Writes ``WS/mesh/textured.obj``
with ``textured.mtl`` and the atlas ``textured.png``, and ``WS/mesh/textured.glb``.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from mvs_cli.config import TextureConfig
from mvs_cli.errors import MissingInputError
from mvs_cli.pipeline.lifecycle import Context, Needs, Outcome, Stage, StageResult, run_stage
from mvs_cli.records import NoDetails
from mvs_cli.workspace import Workspace

log = logging.getLogger(__name__)

BLUR_SIGMA_PX = 1.5  # of the small photos that give the consistency and seam colours


def _photos(ws: Workspace) -> tuple[Any, dict[str, Any]]:
    from mvs_cli.stages.common import image_infos

    _, rec = ws.load_sfm_model("texture")
    infos = image_infos(ws)
    names = [rec.images[i].name for i in rec.reg_image_ids()]
    missing = [n for n in names if n not in infos]
    if missing:
        raise MissingInputError(
            f"the photo {missing[0]} of {ws.root} is not where `mvs features` read it "
            f"({len(missing)} of {len(names)} missing): `mvs texture` bakes from the photos"
        )
    return rec, infos


def prepare(ctx: Context) -> list[Any]:
    rec, infos = _photos(ctx.ws)
    ctx.state = rec, infos  # for the action: the model is read once
    registered = {rec.images[i].name for i in rec.reg_image_ids()}
    # the photos as features read them: a photo replaced in place is a new input
    out = []
    for name, info in infos.items():
        if name in registered:
            st = info.path.stat()
            out.append((name, info.width_px, info.height_px, info.orientation, st.st_size,
                        st.st_mtime_ns))  # fmt: skip
    return sorted(out)


def _views(rec: Any, infos: dict[str, Any], cfg: TextureConfig) -> list[Any]:
    import cv2

    from mvs_cli.images import load_image
    from mvs_cli.sfm.geometry import from_rigid
    from mvs_cli.texture.views import PhotoView

    views = []
    for image_id in sorted(rec.reg_image_ids(), key=lambda i: rec.images[i].name):
        image = rec.images[image_id]
        camera = rec.cameras[image.camera_id]
        small = load_image(infos[image.name], cfg.check_max_size_px, gray=False)
        small = cv2.GaussianBlur(small, (0, 0), BLUR_SIGMA_PX)
        views.append(
            PhotoView(
                image.name, camera, from_rigid(image.cam_from_world()), small,
                small.shape[1] / camera.width,
            )
        )  # fmt: skip
    return views


def action(ctx: Context) -> Outcome:
    from mvs_cli.images import load_image
    from mvs_cli.texture.model import decimated, texture

    ws, cfg = ctx.ws, ctx.cfg
    rec, infos = ctx.state
    full = ws.load_mesh("texture")
    mesh = decimated(full, cfg.target_faces)
    log.info("texture: %d faces (of the mesh's %d)", len(mesh.faces), len(full.faces))
    del full
    views = _views(rec, infos, cfg)
    colours = getattr(mesh.visual, "vertex_colors", None)
    vertex_rgb = None if colours is None else np.asarray(colours)[:, :3].astype(np.float32)

    def load_photo(k: int) -> np.ndarray:
        return load_image(infos[views[k].name], cfg.photo_max_size_px, gray=False)

    result = texture(mesh.vertices, mesh.faces, vertex_rgb, views, load_photo, cfg)
    outputs = ws.save_textured(result)
    return Outcome(result.counts, outputs, NoDetails())


STAGE = Stage(
    "texture",
    "texture",
    action,
    requires=(
        Needs("sfm", "oriented model", "mvs sfm {ws}"),
        Needs("mesh", "mesh", "mvs mesh {ws}"),
    ),
    prepare=prepare,
    files="the photos",
    key_counts=(("faces", "faces"), ("atlas_px", "atlas"), ("views_used", "views used")),
    summary="Textured model: decimated mesh, UV atlas, baked from the photos.",
    help="Texture WS/mesh/mesh.ply into WS/mesh/textured.obj (+ .mtl, .png) and textured.glb, "
    "baked from the original photos (--target-faces, --atlas-size-px).",
)


def run(ws: Workspace, cfg: TextureConfig, force: bool = False) -> StageResult:
    """Texture the mesh of ``WS/mesh/`` (see the module docstring)."""
    return run_stage(STAGE, ws, cfg, force)
