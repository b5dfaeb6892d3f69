"""Calibrated cameras and their files: the camera file ``mvs calibrate --output`` writes and
``mvs features --camera`` reads, and the rig file of ``mvs calibrate-stereo``.

Parameters are in COLMAP's order and pixel convention: the centre of the top-left pixel is
(0.5, 0.5). OpenCV puts it at (0, 0), so its principal point is half a pixel less; the
conversion is :meth:`CalibratedCamera.from_opencv` and :meth:`CalibratedCamera.opencv`.
The distortion coefficients of COLMAP's SIMPLE_RADIAL, RADIAL, OPENCV and FULL_OPENCV are
OpenCV's ``k1, k2, p1, p2, k3, k4, k5, k6`` (those the model has), unchanged.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mvs_cli.atomic import atomic_write_text
from mvs_cli.errors import CameraFileError

CAMERA_FORMAT = "mvs-camera"
RIG_FORMAT = "mvs-rig"
FILE_VERSION = 1
PIXEL_CONVENTION = "colmap: the centre of the top-left pixel is (0.5, 0.5)"

# COLMAP model -> (focal parameters, OpenCV distortion terms it has, in order)
MODELS: dict[str, tuple[int, tuple[str, ...]]] = {
    "SIMPLE_PINHOLE": (1, ()),
    "PINHOLE": (2, ()),
    "SIMPLE_RADIAL": (1, ("k1",)),
    "RADIAL": (1, ("k1", "k2")),
    "OPENCV": (2, ("k1", "k2", "p1", "p2")),
    "FULL_OPENCV": (2, ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
}
_OPENCV_TERMS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")


def num_params(model: str) -> int:
    focal, terms = MODELS[model]
    return focal + 2 + len(terms)


@dataclass(frozen=True)
class CalibratedCamera:
    """A camera model with its parameters (COLMAP's order and convention) for images of
    ``width_px`` x ``height_px``."""

    model: str
    params: tuple[float, ...]
    width_px: int
    height_px: int

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"camera model {self.model!r} is not one of {', '.join(MODELS)}")
        if len(self.params) != num_params(self.model):
            raise ValueError(
                f"{self.model} takes {num_params(self.model)} parameters, got {len(self.params)}"
            )

    # ---- OpenCV's form ---------------------------------------------------------------------
    @classmethod
    def from_opencv(
        cls, model: str, K: np.ndarray, dist: np.ndarray, size_px: tuple[int, int]
    ) -> CalibratedCamera:
        """From OpenCV's camera matrix and distortion vector (``k1, k2, p1, p2[, k3, ...]``)
        for images of ``size_px`` (width, height)."""
        focal, terms = MODELS[model]
        d = dict(zip(_OPENCV_TERMS, np.ravel(dist).tolist(), strict=False))
        f = [float(K[0, 0])] if focal == 1 else [float(K[0, 0]), float(K[1, 1])]
        pp = [float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5]
        params = f + pp + [float(d.get(t, 0.0)) for t in terms]
        return cls(model, tuple(params), int(size_px[0]), int(size_px[1]))

    def opencv(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, dist): OpenCV's 3x3 matrix (pixel centres at integers) and its 8 distortion
        coefficients ``k1, k2, p1, p2, k3, k4, k5, k6``."""
        focal, terms = MODELS[self.model]
        p = list(self.params)
        fx = p[0]
        fy = p[1] if focal == 2 else p[0]
        cx, cy = p[focal] - 0.5, p[focal + 1] - 0.5
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        values = dict(zip(terms, p[focal + 2 :], strict=True))
        dist = np.array([values.get(t, 0.0) for t in _OPENCV_TERMS])
        return K, dist

    @property
    def size_px(self) -> tuple[int, int]:
        return self.width_px, self.height_px

    def scaled_to(self, width_px: int, height_px: int) -> CalibratedCamera:
        """The same camera for images resized to ``width_px`` x ``height_px`` (the same aspect
        ratio within 1 %): focal lengths and principal point scale, distortion (in normalised
        coordinates) does not."""
        sx, sy = width_px / self.width_px, height_px / self.height_px
        if not math.isclose(sx, sy, rel_tol=0.01):
            raise ValueError(
                f"images of {width_px}x{height_px} do not have the aspect ratio of "
                f"{self.width_px}x{self.height_px}"
            )
        focal, _ = MODELS[self.model]
        p = list(self.params)
        p[0] *= sx
        if focal == 2:
            p[1] *= sy
        p[focal] *= sx
        p[focal + 1] *= sy
        return CalibratedCamera(self.model, tuple(p), int(width_px), int(height_px))

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": self.model,
            "params": [float(v) for v in self.params],
            "width": self.width_px,
            "height": self.height_px,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str) -> CalibratedCamera:
        try:
            return cls(
                str(data["model"]),
                tuple(float(v) for v in data["params"]),
                int(data["width"]),
                int(data["height"]),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise CameraFileError(f"{where}: not a camera ({_why(e)})") from None


def _why(e: Exception) -> str:
    if isinstance(e, KeyError):
        return f"no {e.args[0]!r}"
    return " ".join(str(e).split()) or type(e).__name__


def _read_json(path: Path, kind: str) -> dict[str, Any]:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CameraFileError(f"{path}: no such {kind} file") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise CameraFileError(f"{path}: not a readable {kind} file ({_why(e)})") from None
    if not isinstance(data, dict):
        raise CameraFileError(f"{path}: not a {kind} file (JSON object expected)")
    return data


def write_camera_file(path: Path, camera: CalibratedCamera, extra: dict[str, Any]) -> None:
    """The camera file: ``format``, ``version``, the camera (``model``, ``params``, ``width``,
    ``height``), the pixel convention, and ``extra`` (the calibration's figures)."""
    _write_file(path, CAMERA_FORMAT, {**camera.to_dict(), **extra})


def _write_file(path: Path, kind: str, body: dict[str, Any]) -> None:
    """A camera or rig file: ``format``, ``version``, the pixel convention, then ``body``."""
    data = {"format": kind, "version": FILE_VERSION, "pixel_convention": PIXEL_CONVENTION}
    atomic_write_text(Path(path), json.dumps({**data, **body}, indent=2) + "\n")


def read_camera_file(path: Path) -> CalibratedCamera:
    """The camera of a camera file; a rig file gives its left camera."""
    data = _read_json(path, "camera")
    kind = data.get("format")
    if kind == RIG_FORMAT:
        return read_rig_file(path).left
    if kind not in (CAMERA_FORMAT, None):
        raise CameraFileError(f"{path}: format {kind!r} is not a camera file ({CAMERA_FORMAT})")
    return CalibratedCamera.from_dict(data, str(path))


@dataclass(frozen=True)
class Rig:
    """Two calibrated cameras and the pose of the right one: ``X_right = R X_left + t``
    (``t`` in the units of the board's squares); ``baseline`` = |t|."""

    left: CalibratedCamera
    right: CalibratedCamera
    right_from_left_rotation: np.ndarray  # (3, 3)
    right_from_left_translation: np.ndarray  # (3,)

    @property
    def baseline(self) -> float:
        return float(np.linalg.norm(self.right_from_left_translation))

    def to_dict(self) -> dict[str, Any]:
        return {
            "left": self.left.to_dict(),
            "right": self.right.to_dict(),
            "R": np.asarray(self.right_from_left_rotation, float).tolist(),
            "t": np.asarray(self.right_from_left_translation, float).tolist(),
            "baseline": self.baseline,
        }


def write_rig_file(path: Path, rig: Rig, extra: dict[str, Any]) -> None:
    _write_file(path, RIG_FORMAT, {**rig.to_dict(), **extra})


def read_rig_file(path: Path) -> Rig:
    data = _read_json(path, "rig")
    if data.get("format") != RIG_FORMAT:
        raise CameraFileError(
            f"{path}: format {data.get('format')!r} is not a rig file ({RIG_FORMAT}); "
            "make one with `mvs calibrate-stereo`"
        )
    left = CalibratedCamera.from_dict(data.get("left", {}), f"{path} (left)")
    right = CalibratedCamera.from_dict(data.get("right", {}), f"{path} (right)")
    try:
        R = np.asarray(data["R"], dtype=float).reshape(3, 3)
        t = np.asarray(data["t"], dtype=float).reshape(3)
    except (KeyError, TypeError, ValueError) as e:
        raise CameraFileError(f"{path}: no rig pose R (3x3) and t (3) ({_why(e)})") from None
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or not np.isfinite(t).all():
        raise CameraFileError(f"{path}: R is not a rotation or t is not finite")
    return Rig(left, right, R, t)
