"""Rendered views of a planar target with known cameras: a chessboard or a ChArUco board seen
by one camera or by a stereo rig, with lens distortion, for the calibration tests.

The board's texture is mapped into each view by the plane's homography (OpenCV's convention:
pixel centres at integers), at 4x the resolution and then reduced (anti-aliased), and the
distortion is applied by sampling the undistorted render where each distorted pixel looks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

SIZE = (640, 480)
SS = 4  # supersampling


@dataclass(frozen=True)
class SynthCamera:
    K: np.ndarray  # OpenCV convention
    dist: np.ndarray  # k1, k2, p1, p2


def default_camera(fx: float = 600.0, k1: float = -0.12) -> SynthCamera:
    K = np.array([[fx, 0, 322.3], [0, fx * 1.002, 236.8], [0, 0, 1.0]])
    return SynthCamera(K, np.array([k1, 0.03, 0.0005, -0.0003]))


def _texture(pattern: str, cols: int, rows: int, px_per_square: int):
    """(texture image, texture px -> board units (square = 1) affine 3x3)."""
    if pattern == "chessboard":  # cols x rows inner corners: (cols + 1) x (rows + 1) squares
        nx, ny = cols + 1, rows + 1
        yy, xx = np.mgrid[0 : ny * px_per_square, 0 : nx * px_per_square] // px_per_square
        board = np.where((xx + yy) % 2 == 0, 0, 255).astype(np.uint8)
        margin = px_per_square
        tex = cv2.copyMakeBorder(
            board, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255
        )
        # the first inner corner is one square into the board
        off = margin + px_per_square
    else:
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
        b = cv2.aruco.CharucoBoard((cols, rows), 1.0, 0.75, dictionary)
        board = b.generateImage((cols * px_per_square, rows * px_per_square), marginSize=0)
        margin = px_per_square // 2
        tex = cv2.copyMakeBorder(
            board, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255
        )
        off = margin
    s = 1.0 / px_per_square
    # texture pixel centre (u, v) -> board (x, y): ((u + 0.5 - off) s, ...)
    A = np.array([[s, 0, (0.5 - off) * s], [0, s, (0.5 - off) * s], [0, 0, 1]])
    return tex, A


def render(
    cam: SynthCamera,
    board_from_world_R: np.ndarray,
    cam_from_board_t: np.ndarray,
    pattern: str,
    cols: int,
    rows: int,
    square: float,
    seed: int = 0,
) -> np.ndarray:
    """A grey 640x480 view of the board whose frame is at ``cam_from_board`` (R, t, board
    units ``square``)."""
    tex, A = _texture(pattern, cols, rows, 48)
    R = board_from_world_R
    # board (x, y) in squares -> camera: R [x s, y s, 0] + t
    Kss = cam.K.copy()
    Kss[:2] *= SS
    Kss[0, 2] = cam.K[0, 2] * SS + (SS - 1) / 2  # pixel centres of the supersampled grid
    Kss[1, 2] = cam.K[1, 2] * SS + (SS - 1) / 2
    H = Kss @ np.column_stack([R[:, 0] * square, R[:, 1] * square, cam_from_board_t]) @ A
    big = cv2.warpPerspective(
        tex, H, (SIZE[0] * SS, SIZE[1] * SS), flags=cv2.INTER_LINEAR, borderValue=170
    )
    ideal = cv2.resize(big, SIZE, interpolation=cv2.INTER_AREA).astype(np.float32)
    # distortion: the distorted pixel p shows the ideal pixel undistort(p)
    ys, xs = np.mgrid[0 : SIZE[1], 0 : SIZE[0]].astype(np.float64)
    pts = np.stack([xs.ravel(), ys.ravel()], 1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, cam.K, cam.dist, P=cam.K).reshape(SIZE[1], SIZE[0], 2)
    img = cv2.remap(
        ideal,
        und[..., 0].astype(np.float32),
        und[..., 1].astype(np.float32),
        cv2.INTER_LINEAR,
        borderValue=170,
    )
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(img, (0, 0), 0.6) + rng.normal(0, 1.5, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def board_poses(n: int, seed: int, distance: float = 0.75) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` poses (R, t) of a 0.3 m board in front of a camera, tilted up to 35 degrees."""
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n):
        tilt = rng.uniform(-35, 35, 2)
        spin = rng.uniform(-20, 20)
        R = Rotation.from_euler("xyz", [tilt[0], tilt[1], spin], degrees=True).as_matrix()
        centre = np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.04, 0.04), distance])
        centre[2] += rng.uniform(-0.1, 0.15)
        poses.append((R, centre))
    return poses


def _centred(R: np.ndarray, centre: np.ndarray, cols: int, rows: int, square: float):
    """The board's origin (first corner) placed so that its middle is at ``centre``."""
    mid = np.array([(cols - 1) / 2 * square, (rows - 1) / 2 * square, 0.0])
    return centre - R @ mid


def write_views(
    folder: Path,
    prefix: str,
    cam: SynthCamera,
    poses: list[tuple[np.ndarray, np.ndarray]],
    pattern: str = "chessboard",
    cols: int = 9,
    rows: int = 6,
    square: float = 0.03,
    rig: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[Path]:
    """PNG views ``<prefix>NN.png`` of the board at ``poses`` (in the left camera's frame);
    with ``rig`` (R, t: right from left) the views of the right camera."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for k, (R, centre) in enumerate(poses):
        t = _centred(R, centre, cols, rows, square)
        if rig is not None:
            R, t = rig[0] @ R, rig[0] @ t + rig[1]
        img = render(cam, R, t, pattern, cols, rows, square, seed=k)
        path = folder / f"{prefix}{k:02d}.png"
        cv2.imwrite(str(path), img)
        out.append(path)
    return out
