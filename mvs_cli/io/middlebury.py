"""Middlebury 2014 stereo calibration files (``calib.txt``)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvs_cli.errors import GroundTruthError


@dataclass(frozen=True)
class StereoCalib:
    f_px: float
    baseline: float
    doffs: float
    ndisp: int
    width_px: int
    height_px: int
    K0: np.ndarray | None = None  # cam0 and cam1, 3x3 (the file's convention)
    K1: np.ndarray | None = None


def read_calib(path: Path) -> StereoCalib:
    """Middlebury 2014 ``calib.txt``."""
    text = Path(path).read_text()
    values = dict(re.findall(r"(\w+)\s*=\s*([^\n]+)", text))

    def matrix(key: str) -> np.ndarray:
        return np.array(values[key].strip(" []").replace(";", " ").split(), float).reshape(3, 3)

    try:
        K0, K1 = matrix("cam0"), matrix("cam1")
        return StereoCalib(
            float(K0[0, 0]),
            float(values["baseline"]),
            float(values["doffs"]),
            int(float(values["ndisp"])),
            int(values["width"]),
            int(values["height"]),
            K0,
            K1,
        )
    except (KeyError, ValueError, IndexError) as e:
        raise GroundTruthError(f"{path}: not a Middlebury calib.txt ({e})") from None
