"""Interior orientation from chessboard or ChArUco images: corners, single-camera and stereo calibration.

Seed 002 sect. 2.3 calibrates each box (camera behind its protective glass) with a bundle over ~20 images;
here the same Brown model (k1 k2 k3 p1 p2) is estimated with OpenCV from a planar chessboard.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.geometry.camera import CameraModel

Array = NDArray[np.float64]


def board_object_points(cols: int, rows: int, square_m: float) -> NDArray[np.float32]:
    """Inner-corner coordinates of a chessboard in its own plane (Z = 0), metres, row-major."""
    grid = np.zeros((rows * cols, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_m
    return grid


def find_board_corners(gray: NDArray[np.uint8], cols: int, rows: int) -> NDArray[np.float32] | None:
    """Sub-pixel inner corners (cols*rows, 2) of a chessboard in an image, or None when not all are found."""
    found, corners = cv2.findChessboardCorners(
        gray, (cols, rows), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    refined = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), crit)
    out: NDArray[np.float32] = np.asarray(refined, np.float32).reshape(-1, 2)
    return out


def charuco_board(squares: tuple[int, int], square_m: float, marker_m: float,
                  dictionary: str = "DICT_5X5_100") -> cv2.aruco.CharucoBoard:
    """A ChArUco board: squares (COLS, ROWS), square and marker sides in metres, an OpenCV ArUco dictionary."""
    code = getattr(cv2.aruco, dictionary, None) if dictionary.startswith("DICT_") else None
    if not isinstance(code, int):
        raise ValueError(f"unknown ArUco dictionary '{dictionary}' (e.g. DICT_5X5_100, DICT_4X4_50)")
    if not 0 < marker_m < square_m:
        raise ValueError(f"marker side {marker_m} m must be positive and smaller than the square {square_m} m")
    return cv2.aruco.CharucoBoard(squares, square_m, marker_m, cv2.aruco.getPredefinedDictionary(code))


def find_charuco_corners(gray: NDArray[np.uint8], board: cv2.aruco.CharucoBoard, min_corners: int = 6,
                         ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.int32]] | None:
    """ChArUco corners seen in an image: board points (N, 3) m, image points (N, 2), corner ids (N,).

    A partly hidden board still gives its identified corners; None when fewer than min_corners are seen.
    """
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    if ids is None or len(ids) < min_corners:
        return None
    obj, img = board.matchImagePoints(corners, ids)  # type: ignore[call-overload]  # (N,1,2) array
    return (np.asarray(obj, np.float32).reshape(-1, 3), np.asarray(img, np.float32).reshape(-1, 2),
            np.asarray(ids, np.int32).ravel())


@dataclass(frozen=True)
class IntrinsicCalibration:
    """A calibrated camera and how well it fits its views."""

    model: CameraModel
    rms_px: float
    per_view_rms_px: tuple[float, ...]
    views: int


@dataclass(frozen=True)
class CalibrationOptions:
    """Which parameters are held fixed (OpenCV calibrateCamera flags in plain words)."""

    fix_aspect_ratio: bool = True
    zero_tangential: bool = False
    fix_k3: bool = False
    fix_principal_point: bool = False

    def flags(self) -> int:
        """The OpenCV flag word."""
        f = 0
        if self.fix_aspect_ratio:
            f |= cv2.CALIB_FIX_ASPECT_RATIO
        if self.zero_tangential:
            f |= cv2.CALIB_ZERO_TANGENT_DIST
        if self.fix_k3:
            f |= cv2.CALIB_FIX_K3
        if self.fix_principal_point:
            f |= cv2.CALIB_FIX_PRINCIPAL_POINT
        return f


def _model(k: Array, d: Array, size: tuple[int, int]) -> CameraModel:
    d = np.asarray(d, float).ravel()
    d = np.concatenate([d, np.zeros(max(0, 5 - len(d)))])
    return CameraModel(size[0], size[1], float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
                       float(d[0]), float(d[1]), float(d[2]), float(d[3]), float(d[4]))


def _per_view_rms(obj: list[NDArray[np.float32]], img: list[NDArray[np.float32]], rvecs: list[Array],
                  tvecs: list[Array], k: Array, d: Array) -> tuple[float, ...]:
    out = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, r, t, k, d)
        out.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - i) ** 2, axis=1)))))
    return tuple(out)


def calibrate_intrinsics(object_points: list[NDArray[np.float32]], image_points: list[NDArray[np.float32]],
                         size: tuple[int, int], options: CalibrationOptions | None = None) -> IntrinsicCalibration:
    """K and Brown distortion from several views of a planar target (size = (width, height) px)."""
    if len(object_points) < 3:
        raise ValueError(f"{len(object_points)} usable views: at least 3 are needed")
    opts = options or CalibrationOptions()
    k0 = np.eye(3)
    rms, k, d, rvecs, tvecs = cv2.calibrateCamera(object_points, image_points, size, k0, None,
                                                  flags=opts.flags())
    kk, dd = np.asarray(k, float), np.asarray(d, float)
    per_view = _per_view_rms(object_points, image_points, [np.asarray(r, float) for r in rvecs],
                             [np.asarray(t, float) for t in tvecs], kk, dd)
    return IntrinsicCalibration(_model(kk, dd, size), float(rms), per_view, len(object_points))


@dataclass(frozen=True)
class StereoCalibration:
    """Both cameras and the right camera's pose in the left camera frame: x_right = R x_left + T."""

    left: CameraModel
    right: CameraModel
    rotation: Array = field(repr=False)
    translation_m: Array = field(repr=False)
    rms_px: float
    views: int

    @property
    def baseline_m(self) -> float:
        """Distance between the projection centres."""
        return float(np.linalg.norm(self.translation_m))


def stereo_calibrate(object_points: list[NDArray[np.float32]], left_points: list[NDArray[np.float32]],
                     right_points: list[NDArray[np.float32]], size: tuple[int, int], left: CameraModel,
                     right: CameraModel, refine_intrinsics: bool = False) -> StereoCalibration:
    """Relative orientation of a stereo pair from simultaneous board views (intrinsics as a start or fixed)."""
    if len(object_points) < 3:
        raise ValueError(f"{len(object_points)} usable stereo views: at least 3 are needed")
    flags = cv2.CALIB_USE_INTRINSIC_GUESS if refine_intrinsics else cv2.CALIB_FIX_INTRINSIC
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-6)
    rms, k1, d1, k2, d2, r, t, _, _ = cv2.stereoCalibrate(
        object_points, left_points, right_points, left.k_matrix, left.dist_coeffs, right.k_matrix,
        right.dist_coeffs, size, criteria=crit, flags=flags)
    return StereoCalibration(_model(np.asarray(k1, float), np.asarray(d1, float), size),
                             _model(np.asarray(k2, float), np.asarray(d2, float), size), np.asarray(r, float),
                             np.asarray(t, float).ravel(), float(rms), len(object_points))
