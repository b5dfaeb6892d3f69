"""Point clouds as binary PLY: positions, colours and optionally normals, with the property
names open3d, trimesh, COLMAP and nerfstudio read (``x y z [nx ny nz] red green blue``).

Positions and normals are float32, colours uchar. :func:`read_header` reads back how many
points a file holds and which properties they have, without loading them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["PlyHeader", "read_header", "write_points"]


@dataclass(frozen=True)
class PlyHeader:
    """What a PLY file's header says about its vertices."""

    format: str  # binary_little_endian, binary_big_endian or ascii
    num_vertices: int
    vertex_properties: tuple[str, ...]
    num_faces: int = 0

    @property
    def has_normals(self) -> bool:
        return {"nx", "ny", "nz"} <= set(self.vertex_properties)


def write_points(
    path: Path, xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray | None = None
) -> None:
    """Write ``xyz`` (N, 3), ``rgb`` (N, 3) uint8 and ``normals`` (N, 3) or None to ``path``
    as binary little-endian PLY (the caller makes the write atomic)."""
    xyz = np.asarray(xyz)
    rgb = np.asarray(rgb)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"{xyz.shape=} but expected (N, 3).")
    if rgb.shape != xyz.shape:
        raise ValueError(f"{rgb.shape=} but expected {xyz.shape} (one colour per point).")
    if normals is not None and np.shape(normals) != xyz.shape:
        raise ValueError(f"{np.shape(normals)=} but expected {xyz.shape} (one per point).")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rows = np.empty(len(xyz), dtype=fields)
    for i, axis in enumerate("xyz"):
        rows[axis] = xyz[:, i]
        if normals is not None:
            rows[f"n{axis}"] = np.asarray(normals)[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        rows[channel] = rgb[:, i]
    types = {"<f4": "float", "u1": "uchar"}
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment written by mvs",
        f"element vertex {len(rows)}",
        *(f"property {types[t]} {name}" for name, t in fields),
        "end_header",
    ]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(rows.tobytes())


def read_header(path: Path) -> PlyHeader:
    """The header of the PLY file ``path``; ValueError when it is not one (OSError when it
    cannot be read)."""
    fmt, elements, element = "", {}, None
    props: list[str] = []
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ValueError("not a PLY file (no 'ply' magic)")
        for _ in range(10_000):
            raw = f.readline()
            if not raw:
                raise ValueError("the header has no end_header")
            words = raw.decode("ascii", errors="replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "end_header":
                break
            if words[0] == "format" and len(words) >= 2:
                fmt = words[1]
            elif words[0] == "element" and len(words) == 3:
                element = words[1]
                elements[element] = int(words[2])
            elif words[0] == "property" and element == "vertex":
                props.append(words[-1])
        else:
            raise ValueError("the header has no end_header")
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise ValueError(f"unknown PLY format {fmt!r}")
    return PlyHeader(fmt, elements.get("vertex", 0), tuple(props), elements.get("face", 0))
