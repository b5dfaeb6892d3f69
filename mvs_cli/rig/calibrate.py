"""Calibration from views of a planar target: one camera (``mvs calibrate``) and a stereo rig
(``mvs calibrate-stereo``).

The target is a chessboard (its inner corners, found by OpenCV and refined to a fraction of a
pixel) or a ChArUco board (a chessboard with ArUco markers in its white squares, so that each
corner is identified and a board seen only in part still counts). Each image gives the
board's corners in the image and on the board's plane (z = 0, in the units of ``square``).
Zhang's method (OpenCV's ``calibrateCamera``) then fits the intrinsics, the distortion and
one board pose per image to all of them by minimising the reprojection error.

For a rig, each camera is first calibrated alone from every image where it sees the board;
``stereoCalibrate`` then refines both cameras and the one pose between them on the pairs where
both see it, and ``stereoRectify`` gives the rotations that make the epipolar lines the image
rows. The check of that: corresponding corners, rectified, lie on the same row.

The cameras are COLMAP models (:mod:`mvs_cli.rig.cameras`); each model fixes the distortion
terms it does not have and, with one focal length, the aspect ratio.
"""

from __future__ import annotations

import logging
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mvs_cli.errors import CalibrationError
from mvs_cli.images import SUPPORTED_SUFFIXES
from mvs_cli.rig.cameras import MODELS, CalibratedCamera, Rig

log = logging.getLogger(__name__)

PATTERNS = ("chessboard", "charuco")
MIN_IMAGES = 3  # Zhang's method needs 3 views of a plane for the 5 intrinsics
MIN_CORNERS = 6  # of a ChArUco board in one image, for its pose
DEFAULT_DICTIONARY = "DICT_4X4_50"


# ---- the target -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Board:
    """A planar target. ``cols`` x ``rows``: a chessboard's inner corners, a ChArUco board's
    squares. ``square``: the side of a square, in the units the rig's translation is wanted in;
    ``marker``: a ChArUco marker's side (same units)."""

    pattern: str
    cols: int
    rows: int
    square: float = 1.0
    marker: float | None = None
    dictionary: str = DEFAULT_DICTIONARY

    def chessboard_points(self) -> np.ndarray:
        """(cols * rows, 3) corners on the board, row by row, as OpenCV lists them."""
        xs, ys = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
        return (pts * self.square).astype(np.float32)

    def charuco_board(self) -> Any:
        aruco = cv2.aruco
        dictionary = aruco.getPredefinedDictionary(getattr(aruco, self.dictionary))
        marker = self.marker if self.marker is not None else 0.75 * self.square
        return aruco.CharucoBoard((self.cols, self.rows), self.square, marker, dictionary)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "pattern": self.pattern,
            "size": f"{self.cols}x{self.rows}",
            "square": self.square,
        }
        if self.pattern == "charuco":
            out["marker"] = self.marker if self.marker is not None else 0.75 * self.square
            out["dictionary"] = self.dictionary
        return out


def parse_board(
    pattern: str,
    size: str,
    square: float = 1.0,
    marker: float | None = None,
    dictionary: str = DEFAULT_DICTIONARY,
) -> Board:
    """The board of ``--pattern``, ``--board COLSxROWS``, ``--square``, ``--marker`` and
    ``--dictionary``; raises :class:`CalibrationError` naming the bad option."""
    if pattern not in PATTERNS:
        raise CalibrationError(f"--pattern {pattern!r}: one of {', '.join(PATTERNS)}")
    m = re.fullmatch(r"\s*(\d+)\s*[xX*]\s*(\d+)\s*", size)
    if not m:
        raise CalibrationError(f"--board {size!r}: COLSxROWS expected, e.g. 9x6")
    cols, rows = int(m.group(1)), int(m.group(2))
    least = 2 if pattern == "chessboard" else 3
    if cols < least or rows < least:
        what = "inner corners" if pattern == "chessboard" else "squares"
        raise CalibrationError(f"--board {size!r}: at least {least}x{least} {what}")
    if pattern == "chessboard" and cols == rows:
        log.warning("--board %s: a square chessboard's orientation is ambiguous", size)
    if not (square > 0 and np.isfinite(square)):
        raise CalibrationError(f"--square {square!r}: must be a positive size")
    if marker is not None and not (0 < marker < square):
        raise CalibrationError(f"--marker {marker!r}: must be positive and below --square")
    if pattern == "charuco" and not hasattr(cv2.aruco, dictionary):
        raise CalibrationError(f"--dictionary {dictionary!r}: not an OpenCV ArUco dictionary")
    return Board(pattern, cols, rows, float(square), marker, dictionary)


# ---- images -----------------------------------------------------------------------------------
def image_paths(specs: list[Path] | tuple[Path, ...], option: str = "IMAGES") -> list[Path]:
    """The images of ``specs``, each a folder (its image files), a file, or a glob pattern
    (``calib/left*.jpg``, quoted); sorted by name, each once."""
    found: dict[Path, None] = {}
    for spec in specs:
        spec = Path(spec)
        if spec.is_dir():
            files = sorted(
                p for p in spec.iterdir() if p.suffix.lower() in SUPPORTED_SUFFIXES and p.is_file()
            )
            if not files:
                raise CalibrationError(f"{option}: no image files in {spec}")
        elif spec.is_file():
            files = [spec]
        elif any(c in spec.name for c in "*?["):
            files = sorted(p for p in spec.parent.glob(spec.name) if p.is_file())
            if not files:
                raise CalibrationError(f"{option}: no file matches {spec}")
        else:
            raise CalibrationError(f"{option}: {spec} does not exist")
        found.update(dict.fromkeys(files))
    if not found:
        raise CalibrationError(f"{option}: no images given")
    return sorted(found, key=lambda p: (p.name, str(p)))


@dataclass(frozen=True)
class Detection:
    """The board in one image: corner ids, their pixels (OpenCV convention) and board
    points."""

    path: Path
    size_px: tuple[int, int]
    ids: np.ndarray  # (N,) int
    image_px: np.ndarray  # (N, 2) float32
    board_xyz: np.ndarray  # (N, 3) float32

    @property
    def name(self) -> str:
        return self.path.name


def detect(path: Path, board: Board) -> Detection | str:
    """The board's corners in the image at ``path``, or the reason there are none."""
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if gray is None:
        return "not a readable image"
    size = (gray.shape[1], gray.shape[0])
    if board.pattern == "chessboard":
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags=flags)
        if not ok:
            return f"no {board.cols}x{board.rows} chessboard found"
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
        corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), criteria)
        ids = np.arange(board.cols * board.rows)
        return Detection(path, size, ids, corners.reshape(-1, 2), board.chessboard_points())
    charuco = board.charuco_board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(charuco).detectBoard(gray)
    if ids is None or len(ids) < MIN_CORNERS:
        n = 0 if ids is None else len(ids)
        return f"{n} ChArUco corners found, {MIN_CORNERS} needed"
    ids = ids.ravel().astype(int)
    xyz = np.asarray(charuco.getChessboardCorners(), np.float32)[ids]
    if np.linalg.matrix_rank(xyz[:, :2] - xyz[:, :2].mean(0), tol=1e-9 * board.square) < 2:
        return "the ChArUco corners found are on one line"
    return Detection(path, size, ids, corners.reshape(-1, 2).astype(np.float32), xyz)


def _detect_all(
    paths: list[Path], board: Board
) -> tuple[dict[str, Detection], dict[str, str], tuple[int, int] | None]:
    """Detections by file name, reasons for the others, and the image size used (the most
    common among the detections: images of another size are skipped)."""
    found: dict[str, Detection] = {}
    skipped: dict[str, str] = {}
    for p in paths:
        d = detect(p, board)
        if isinstance(d, str):
            skipped[p.name] = d
            log.debug("%s: skipped: %s", p, d)
        else:
            found[p.name] = d
    if not found:
        return found, skipped, None
    size = Counter(d.size_px for d in found.values()).most_common(1)[0][0]
    for name in [n for n, d in found.items() if d.size_px != size]:
        w, h = found.pop(name).size_px
        skipped[name] = f"{w}x{h}, not the {size[0]}x{size[1]} of the others"
    return found, skipped, size


# ---- one camera -------------------------------------------------------------------------------
def model_flags(model: str) -> int:
    """calibrateCamera's flags for a COLMAP model: the terms it lacks fixed at 0."""
    if model not in MODELS:
        raise CalibrationError(f"--model {model!r}: one of {', '.join(MODELS)}")
    focal, terms = MODELS[model]
    flags = 0
    if focal == 1:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    if "p1" not in terms:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if model == "FULL_OPENCV":
        return flags | cv2.CALIB_RATIONAL_MODEL
    for term, fix in (("k1", cv2.CALIB_FIX_K1), ("k2", cv2.CALIB_FIX_K2)):
        if term not in terms:
            flags |= fix
    return flags | cv2.CALIB_FIX_K3


@dataclass(frozen=True)
class Calibration:
    """One camera's calibration and its figures."""

    camera: CalibratedCamera
    rms_px: float  # over every corner of every image used
    per_image_rms_px: dict[str, float]
    images_used: list[str]
    images_skipped: dict[str, str]  # name -> reason
    detections: dict[str, Detection] = field(repr=False)
    board_from_camera: dict[str, tuple[np.ndarray, np.ndarray]] = field(repr=False)

    def to_dict(self, board: Board) -> dict[str, Any]:
        return {
            **self.camera.to_dict(),
            "rms_px": self.rms_px,
            "images_used": self.images_used,
            "images_skipped": sorted(self.images_skipped),
            "skipped_reasons": dict(sorted(self.images_skipped.items())),
            "per_image_rms_px": self.per_image_rms_px,
            "board": board.to_dict(),
        }


def _rms(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(err**2, axis=-1))))


def _calibrate(
    detections: dict[str, Detection],
    size: tuple[int, int],
    model: str,
    skipped: dict[str, str],
) -> Calibration:
    names = sorted(detections)
    obj = [detections[n].board_xyz for n in names]
    img = [detections[n].image_px for n in names]
    K0 = np.eye(3)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-12)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        obj, img, size, K0, np.zeros(8), flags=model_flags(model), criteria=criteria
    )
    per_image = {}
    poses = {}
    for n, o, i, r, t in zip(names, obj, img, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        per_image[n] = round(_rms(proj.reshape(-1, 2) - i), 4)
        poses[n] = (np.asarray(r).ravel(), np.asarray(t).ravel())
    camera = CalibratedCamera.from_opencv(model, K, dist, size)
    return Calibration(camera, float(rms), per_image, names, dict(skipped), dict(detections), poses)


def calibrate_camera(paths: list[Path], board: Board, model: str = "OPENCV") -> Calibration:
    """Calibrate one camera from the images at ``paths``; those where the board is not found
    (or of another size) are skipped and listed with the reason."""
    model_flags(model)
    found, skipped, size = _detect_all(paths, board)
    if len(found) < MIN_IMAGES or size is None:
        raise CalibrationError(_too_few(len(found), len(paths), board, skipped))
    cal = _calibrate(found, size, model, skipped)
    log.info(
        "calibrate: %d of %d images, RMS %.3f px, %s %s",
        len(cal.images_used),
        len(paths),
        cal.rms_px,
        model,
        np.round(cal.camera.params, 3).tolist(),
    )
    return cal


def _too_few(found: int, total: int, board: Board, skipped: dict[str, str]) -> str:
    first = next(iter(sorted(skipped.items())), None)
    example = f"; e.g. {first[0]}: {first[1]}" if first else ""
    return (
        f"the {board.pattern} {board.cols}x{board.rows} was found in {found} of {total} images, "
        f"{MIN_IMAGES} are needed{example} (check --board: a chessboard's inner corners)"
    )


# ---- a stereo rig -----------------------------------------------------------------------------
def pair_images(left: list[Path], right: list[Path]) -> tuple[list[tuple[Path, Path]], list[str]]:
    """Left and right images paired by the number in their names (``left03`` with
    ``right03``), else, when the two lists are as long, in order of name; also the names left
    without a partner."""

    def key(p: Path) -> str:
        return "-".join(re.findall(r"\d+", p.stem))

    lk, rk = {key(p): p for p in left}, {key(p): p for p in right}
    if len(lk) == len(left) and len(rk) == len(right) and set(lk) & set(rk):
        common = sorted(set(lk) & set(rk), key=lambda k: (len(k), k))
        pairs = [(lk[k], rk[k]) for k in common]
        alone = [lk[k].name for k in lk if k not in rk] + [rk[k].name for k in rk if k not in lk]
        return pairs, sorted(alone)
    if len(left) != len(right):
        raise CalibrationError(
            f"{len(left)} left and {len(right)} right images, and their names do not pair "
            "them (left03 with right03): give as many of each"
        )
    return list(zip(left, right, strict=True)), []


@dataclass(frozen=True)
class Rectification:
    """``stereoRectify``'s rotations and projections (OpenCV convention), for images of
    ``size_px``; ``alpha`` 0 keeps only valid pixels, 1 keeps every source pixel."""

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    size_px: tuple[int, int]
    alpha: float

    @property
    def f_px(self) -> float:
        return float(self.P1[0, 0])

    @property
    def baseline(self) -> float:
        """The rectified baseline (the rig's, in the board's units)."""
        return float(-self.P2[0, 3] / self.P2[0, 0])

    def to_dict(self) -> dict[str, Any]:
        return {
            "R1": self.R1.tolist(),
            "R2": self.R2.tolist(),
            "P1": self.P1.tolist(),
            "P2": self.P2.tolist(),
            "Q": self.Q.tolist(),
            "width": self.size_px[0],
            "height": self.size_px[1],
            "alpha": self.alpha,
            "pixel_convention": "opencv: the centre of the top-left pixel is (0, 0)",
        }


def rectify(rig: Rig, alpha: float = 0.0) -> Rectification:
    """The rectification of a rig (both images of the left camera's size)."""
    K1, D1 = rig.left.opencv()
    K2, D2 = rig.right.opencv()
    size = rig.left.size_px
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        K1,
        D1,
        K2,
        D2,
        size,
        rig.right_from_left_rotation,
        rig.right_from_left_translation.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=float(alpha),
    )
    return Rectification(R1, R2, P1, P2, Q, size, float(alpha))


def rectify_points(
    points_px: np.ndarray, camera: CalibratedCamera, R: np.ndarray, P: np.ndarray
) -> np.ndarray:
    """(N, 2) pixels of a camera's image (OpenCV convention) in its rectified image."""
    K, D = camera.opencv()
    pts = np.asarray(points_px, np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(pts, K, D, R=R, P=P).reshape(-1, 2)


def rectification_maps(
    camera: CalibratedCamera, R: np.ndarray, P: np.ndarray, size_px: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps from a camera's image to its rectified image."""
    K, D = camera.opencv()
    return cv2.initUndistortRectifyMap(K, D, R, P, size_px, cv2.CV_32FC1)


@dataclass(frozen=True)
class StereoCalibration:
    rig: Rig
    rectification: Rectification
    rms_px: float  # stereoCalibrate's, over both images of every pair used
    left: Calibration  # each camera alone
    right: Calibration
    left_rms_px: float  # each camera's reprojection error with the rig's final intrinsics
    right_rms_px: float
    pairs_used: list[tuple[str, str]]
    pairs_skipped: dict[str, str]  # "left | right" or a lone name -> reason
    row_error_px: dict[str, float]  # rectified corners' row differences: mean, median, max

    def to_dict(self, board: Board) -> dict[str, Any]:
        return {
            "left": {**self.rig.left.to_dict(), "rms_px": self.left_rms_px},
            "right": {**self.rig.right.to_dict(), "rms_px": self.right_rms_px},
            "R": self.rig.right_from_left_rotation.tolist(),
            "t": self.rig.right_from_left_translation.tolist(),
            "baseline": self.rig.baseline,
            "rms_px": self.rms_px,
            "pairs_used": [list(p) for p in self.pairs_used],
            "pairs_skipped": dict(sorted(self.pairs_skipped.items())),
            "rectified_row_error_px": self.row_error_px,
            "rectification": self.rectification.to_dict(),
            "board": board.to_dict(),
        }


def calibrate_stereo(
    left_paths: list[Path],
    right_paths: list[Path],
    board: Board,
    model: str = "OPENCV",
    alpha: float = 0.0,
) -> StereoCalibration:
    """Calibrate a rig from pairs of images taken at once by its left and right cameras."""
    model_flags(model)
    pairs, alone = pair_images(left_paths, right_paths)
    skipped: dict[str, str] = {name: "no partner image" for name in alone}
    lpaths, rpaths = [p for p, _ in pairs], [q for _, q in pairs]
    lfound, lskip, lsize = _detect_all(lpaths, board)
    rfound, rskip, rsize = _detect_all(rpaths, board)
    for side, found, skip, paths in (
        ("left", lfound, lskip, lpaths),
        ("right", rfound, rskip, rpaths),
    ):
        if len(found) < MIN_IMAGES:
            raise CalibrationError(f"{side}: " + _too_few(len(found), len(paths), board, skip))
    if lsize != rsize:
        raise CalibrationError(f"the left images are {lsize} and the right ones {rsize}")
    assert lsize is not None and rsize is not None
    left = _calibrate(lfound, lsize, model, lskip)
    right = _calibrate(rfound, rsize, model, rskip)

    used: list[tuple[str, str]] = []
    obj, img_l, img_r = [], [], []
    for lp, rp in pairs:
        dl, dr = lfound.get(lp.name), rfound.get(rp.name)
        if dl is None or dr is None:
            why = lskip.get(lp.name) or rskip.get(rp.name) or "not found"
            skipped[f"{lp.name} | {rp.name}"] = why
            continue
        common, il, ir = np.intersect1d(dl.ids, dr.ids, return_indices=True)
        if len(common) < MIN_CORNERS:
            skipped[f"{lp.name} | {rp.name}"] = f"{len(common)} corners seen by both"
            continue
        used.append((lp.name, rp.name))
        obj.append(dl.board_xyz[il])
        img_l.append(dl.image_px[il])
        img_r.append(dr.image_px[ir])
    if len(used) < MIN_IMAGES:
        raise CalibrationError(
            f"the board was found in both images of {len(used)} pairs, {MIN_IMAGES} are needed"
        )
    K1, D1 = left.camera.opencv()
    K2, D2 = right.camera.opencv()
    flags = model_flags(model) | cv2.CALIB_USE_INTRINSIC_GUESS
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-12)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(
        obj, img_l, img_r, K1, D1, K2, D2, lsize, flags=flags, criteria=criteria
    )
    cam_l = CalibratedCamera.from_opencv(model, K1, D1, lsize)
    cam_r = CalibratedCamera.from_opencv(model, K2, D2, rsize)
    rig = Rig(cam_l, cam_r, np.asarray(R, float), np.asarray(T, float).ravel())
    rect = rectify(rig, alpha)

    # each camera's error with the rig's intrinsics (board poses refitted)
    def rms_with(cam: CalibratedCamera, dets: list[np.ndarray], objs: list[np.ndarray]) -> float:
        K, D = cam.opencv()
        errs = []
        for o, i in zip(objs, dets, strict=True):
            _, r, t = cv2.solvePnP(o, i, K, D, flags=cv2.SOLVEPNP_ITERATIVE)
            proj, _ = cv2.projectPoints(o, r, t, K, D)
            errs.append(proj.reshape(-1, 2) - i)
        return _rms(np.concatenate(errs))

    rows = [
        rectify_points(il, cam_l, rect.R1, rect.P1)[:, 1]
        - rectify_points(ir, cam_r, rect.R2, rect.P2)[:, 1]
        for il, ir in zip(img_l, img_r, strict=True)
    ]
    dy = np.abs(np.concatenate(rows))
    row_error = {
        "mean": round(float(dy.mean()), 4),
        "median": round(float(np.median(dy)), 4),
        "p95": round(float(np.percentile(dy, 95)), 4),
        "max": round(float(dy.max()), 4),
    }
    result = StereoCalibration(
        rig,
        rect,
        float(rms),
        left,
        right,
        rms_with(cam_l, img_l, obj),
        rms_with(cam_r, img_r, obj),
        used,
        skipped,
        row_error,
    )
    log.info(
        "calibrate-stereo: %d pairs, RMS %.3f px, baseline %.5g, rectified rows within %.3f px "
        "(mean)",
        len(used),
        result.rms_px,
        rig.baseline,
        row_error["mean"],
    )
    return result


# ---- the commands -----------------------------------------------------------------------------
def run(
    images: list[Path],
    board: Board,
    model: str = "OPENCV",
    output: Path | None = None,
) -> dict[str, Any]:
    """``mvs calibrate``: calibrate, write the camera file to ``output`` when given, and return
    what ``--json`` prints."""
    from mvs_cli.rig.cameras import write_camera_file

    cal = calibrate_camera(image_paths(images), board, model)
    result = cal.to_dict(board)
    if output is not None:
        write_camera_file(
            output,
            cal.camera,
            {k: v for k, v in result.items() if k not in ("model", "params", "width", "height")},
        )
        result["output"] = str(output)
    return result


def run_stereo(
    left: list[Path],
    right: list[Path],
    board: Board,
    model: str = "OPENCV",
    alpha: float = 0.0,
    output: Path | None = None,
) -> dict[str, Any]:
    """``mvs calibrate-stereo``: calibrate the rig, write the rig file to ``output`` when given,
    and return what ``--json`` prints."""
    from mvs_cli.rig.cameras import write_rig_file

    if not 0 <= alpha <= 1:
        raise CalibrationError(f"--alpha {alpha}: must be in [0, 1]")
    cal = calibrate_stereo(
        image_paths(left, "LEFT"), image_paths(right, "RIGHT"), board, model, alpha
    )
    result = cal.to_dict(board)
    if output is not None:
        write_rig_file(output, cal.rig, result)  # with each camera's RMS
        result["output"] = str(output)
    return result
