"""Stabilisation on real pictures: oxford-graf (true homography) and leuven (lighting, viewpoint)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from server.pipeline.stabilise import stabilise
from shared.geometry.camera import CameraModel
from shared.geometry.rotation import small_rotation_cam

DATA = Path(__file__).resolve().parents[1] / "data"
GRAF_H13 = np.array([[7.6285898e-01, -2.9922929e-01, 2.2567123e02],
                     [3.3443473e-01, 1.0143901e00, -7.6999973e01],
                     [3.4663091e-04, -1.4364524e-05, 1.0]])
LEUVEN_K = (651.4462353114224, 653.7348054191838, 376.27522319223914, 280.1106539526218)


def _gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, path
    return img


def _transfer(h: np.ndarray, uv: np.ndarray) -> np.ndarray:
    return cv2.perspectiveTransform(uv.reshape(-1, 1, 2).astype(float), h).reshape(-1, 2)


def test_graf_homography_model_matches_the_true_homography() -> None:
    g1, g3 = _gray(DATA / "oxford-graf/graf1.jpg"), _gray(DATA / "oxford-graf/graf3.jpg")
    cam = CameraModel(800, 640, 800.0, 800.0, 399.5, 319.5)
    res = stabilise(g3, g1, cam, None, "homography", rng=0)
    assert res.verdict == "ok", res.reason
    assert res.inliers > 150
    # compare on the part of graf1 that graf3 sees (the true H is itself good to about 1 px)
    v, u = np.mgrid[40:600:20, 40:760:20]
    grid = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    truth = _transfer(GRAF_H13, grid)
    seen = (truth[:, 0] > 0) & (truth[:, 0] < 800) & (truth[:, 1] > 0) & (truth[:, 1] < 640)
    err = np.linalg.norm(_transfer(res.homography, grid[seen]) - truth[seen], axis=1)
    assert np.median(err) < 2.5, np.median(err)
    # a camera rotation cannot explain a plane seen from two places: the 3-DoF model refuses
    rot = stabilise(g3, g1, cam, None, "rotation", rng=0)
    assert rot.verdict == "rejected"


def _leuven_cam() -> CameraModel:
    fx, fy, cx, cy = LEUVEN_K
    return CameraModel(751, 563, fx, fy, cx, cy)


def test_leuven_lighting_change_with_known_rotation() -> None:
    a = _gray(DATA / "leuven/leuvenA.jpg")
    cam = _leuven_cam()
    angles = (0.15, -0.1, 0.05)
    r = small_rotation_cam(*(math.radians(x) for x in angles))
    k = cam.k_matrix
    moved = cv2.warpPerspective(a, k @ r @ np.linalg.inv(k), (751, 563),
                                flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
    # darker, lower-contrast, gamma-changed exposure (late-afternoon light)
    lit = np.clip(255.0 * (moved / 255.0) ** 1.6 * 0.7 + 12.0, 0, 255).astype(np.uint8)
    res = stabilise(a, lit, cam, None, "rotation", rng=0)
    assert res.verdict == "ok", res.reason
    assert np.abs(np.array(res.rotation_deg) - angles).max() < 0.002


def test_leuven_wide_baseline_pair_is_not_accepted_as_a_rotation() -> None:
    a, b = _gray(DATA / "leuven/leuvenA.jpg"), _gray(DATA / "leuven/leuvenB.jpg")
    res = stabilise(a, b, _leuven_cam(), None, "rotation", rng=0)
    assert res.verdict == "rejected"
    assert res.reason
