"""A workspace whose depth maps are ground truth (for measuring the fusion's own error).

Writes ``WS/depth/<name>.npz`` from ground-truth depth maps (``<name>.npz``, key ``depth``)
and the ground truth's PINHOLE cameras, with confidence 1 wherever there is depth, and copies
the images into ``WS/dense/images``: everything ``mvs fuse``
reads, and a depth record that says so.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvs_cli.errors import UserInputError
from mvs_cli.eval.depth import load_gt_depth
from mvs_cli.io.depthmap import DepthMap
from mvs_cli.stages.depth import record_given_maps
from mvs_cli.workspace import Workspace


def write_ground_truth_views(
    ws: Workspace,
    gt_model: Path,
    gt_depth_dir: Path,
    images_dir: Path,
    names: list[str] | None = None,
) -> list[str]:
    """The views of ``gt_model`` (COLMAP, PINHOLE) that have a depth map; returns their
    names."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(gt_model))
    written = []
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        if names is not None and image.name not in names:
            continue
        gt_file = Path(gt_depth_dir) / f"{image.name}.npz"
        if not gt_file.is_file():
            continue
        cam = rec.cameras[image.camera_id]
        if cam.model.name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise UserInputError(f"{gt_model}: camera of {image.name} is {cam.model.name}")
        depth = load_gt_depth(gt_file).astype(np.float32)
        ws.save_depth_map(
            DepthMap(
                image.name,
                depth,
                cam.calibration_matrix(),
                image.cam_from_world().matrix(),
                confidence=(depth > 0).astype(np.float32),
            )
        )
        ws.save_undistorted_copy(Path(images_dir) / image.name, image.name)
        written.append(image.name)
    record_given_maps(ws, f"ground truth {Path(gt_depth_dir).resolve()}")
    return written
