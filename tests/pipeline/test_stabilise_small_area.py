"""Stabilisation on a real fixed camera whose stable area is a small part of the frame (issue #29 part 4).

Belvedere cam1 (tests/data/icepy4d-cam1-half, see its SOURCE.txt): stable rock and moraine only in the upper
right of the frame; below it the glacier, snow and the ice cliff change between the May 2022 epochs. The image of
each epoch is also turned by a known rotation, so the surveyed targets (outside the mask, held out) show whether
an accepted correction is right: turned, they sit ~4 px from their epoch-0 positions; corrected, they must be back
to within their own measurement noise and real sub-pixel drift.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from server.pipeline.stabilise import Stabilisation, StabiliseParams, rotation_reach_px, stabilise
from server.pipeline.stabilise_features import grow_mask, mask_box, sift_matches_at
from shared.geometry.camera import CameraModel
from shared.geometry.rotation import small_rotation_cam

DATA = Path(__file__).resolve().parents[1] / "data"
HALF = DATA / "icepy4d-cam1-half"
TARGETS = DATA / "icepy4d-targets"
FACTOR = 600 / 6012  # the images are 600 x 400 px; calibration and target coordinates are 6012 x 4008 px
EPOCHS = {0: "IMG_2637", 1: "IMG_2658", 3: "IMG_2687"}
# bench/data/belvedere_masks.json cam1 "moraine_and_mountainside" (1200 x 800 px) halved: the upper right 22 %
STABLE = [[172, 150], [240, 116], [280, 86], [320, 56], [378, 21], [392, 0], [599, 0], [599, 150], [550, 161],
          [500, 171], [325, 174], [172, 165]]
TURN_DEG = (0.3, -0.18, 0.12)


def _camera() -> CameraModel:
    v = [float(x) for x in (TARGETS / "cam1.txt").read_text().split()]
    k = np.array(v[2:11]).reshape(3, 3)
    return CameraModel(int(v[0]), int(v[1]), k[0, 0], k[1, 1], k[0, 2], k[1, 2], *v[11:16]).scaled(FACTOR)


CAM = _camera()


def _targets(epoch: int) -> dict[str, np.ndarray]:
    rows = (TARGETS / f"{EPOCHS[epoch]}.csv").read_text().splitlines()[1:]
    return {r.split(",")[0]: (np.array([float(x) for x in r.split(",")[1:]]) + 0.5) * FACTOR - 0.5 for r in rows}


def _image(epoch: int) -> np.ndarray:
    img = cv2.imread(str(HALF / f"{EPOCHS[epoch]}.jpg"), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape == (400, 600)
    return np.asarray(img, np.uint8)


def _mask() -> np.ndarray:
    m = np.zeros((400, 600), np.uint8)
    cv2.fillPoly(m, [np.array(STABLE, np.int32)], 255)
    for uv in _targets(0).values():  # no target pixel is fitted on: every target is an independent check
        cv2.circle(m, (round(float(uv[0])), round(float(uv[1]))), 20, 0, -1)
    return m


def _turn() -> np.ndarray:
    return small_rotation_cam(*(math.radians(a) for a in TURN_DEG))


def _turned(img: np.ndarray) -> np.ndarray:
    """The picture the camera takes after turning by R (reference bearings b = R b_img), lens included."""
    r = _turn()
    h, w = img.shape
    v, u = np.mgrid[0:h, 0:w].astype(float)
    xy = CAM.pixels_to_normalised(np.stack([u.ravel(), v.ravel()], axis=-1))
    b = np.column_stack([xy, np.ones(len(xy))]) @ r.T
    src = CAM.normalised_to_pixels(b[:, :2] / b[:, 2:3]).astype(np.float32)
    out = cv2.remap(img, src[:, 0].reshape(h, w), src[:, 1].reshape(h, w), cv2.INTER_CUBIC,
                    borderMode=cv2.BORDER_REFLECT)
    return np.asarray(out, np.uint8)


def _corrected(res: Stabilisation, uv: np.ndarray) -> np.ndarray:
    """Image pixels (distorted) through the fitted correction to reference pixels (distorted)."""
    und = CAM.normalised_to_pixels(CAM.pixels_to_normalised(uv), distort=False)
    m = cv2.perspectiveTransform(und.reshape(-1, 1, 2), res.homography).reshape(-1, 2)
    return CAM.normalised_to_pixels(np.column_stack([(m[:, 0] - CAM.cx_px) / CAM.fx_px,
                                                     (m[:, 1] - CAM.cy_px) / CAM.fy_px]))


def _target_offsets(res: Stabilisation | None, epoch: int) -> np.ndarray:
    """Distance (px) of each target of the turned epoch image from its epoch-0 position, after the correction."""
    t0, te = _targets(0), _targets(epoch)
    labels = sorted(set(t0) & set(te))
    xy = CAM.pixels_to_normalised(np.array([te[k] for k in labels]))
    b = np.column_stack([xy, np.ones(len(xy))]) @ _turn()  # bearing in the turned camera: R^T b
    uv = CAM.normalised_to_pixels(b[:, :2] / b[:, 2:3])
    moved = uv if res is None else _corrected(res, uv)
    out: np.ndarray = np.linalg.norm(moved - np.array([t0[k] for k in labels]), axis=1)
    return out


def test_small_stable_area_real_camera_is_stabilised() -> None:
    """Before #29: the image's 2500 features came from the whole frame, 10 matches, 'too few inliers: 10 < 30'."""
    ref, img, mask = _image(0), _turned(_image(3)), _mask()
    whole_frame = StabiliseParams(max_rotation_deg=None, finer_levels=0)  # the image searched as before #29
    old = stabilise(ref, img, CAM, mask, "rotation", rng=0, params=whole_frame)
    assert old.verdict == "rejected" and old.reason.startswith("too few inliers")
    res = stabilise(ref, img, CAM, mask, "rotation", rng=0)
    assert res.verdict == "ok", res.reason
    assert res.detect_scale == 1.0 and res.detect_scales_tried == (1.0,)
    assert res.coarse_inliers_tried[0] >= 30
    assert _target_offsets(None, 3).min() > 3.0  # the turn the correction must undo
    # targets far from the stable area (bottom left) land where they were, within their noise and drift
    # (0.33 px max between these epochs without the turn; 0.5 px here = 5 full-resolution px)
    assert _target_offsets(res, 3).max() < 0.5, _target_offsets(res, 3)
    assert np.abs(np.array(res.rotation_deg) - TURN_DEG).max() < 0.03  # the cameras drift ~0.02 deg


def test_too_few_at_the_coarse_scale_goes_finer() -> None:
    coarse_only = StabiliseParams(max_detect_px=200, finer_levels=0)
    ref, img, mask = _image(0), _turned(_image(1)), _mask()
    refused = stabilise(ref, img, CAM, mask, "rotation", rng=0, params=coarse_only)
    assert refused.verdict == "rejected" and refused.reason.startswith("too few inliers")
    res = stabilise(ref, img, CAM, mask, "rotation", rng=0, params=StabiliseParams(max_detect_px=200))
    assert res.verdict == "ok", res.reason
    assert res.detect_scales_tried[0] == pytest.approx(1 / 3) and res.detect_scale > 1 / 3
    assert res.coarse_inliers_tried[0] < 30 <= res.coarse_inliers_tried[-1]
    assert _target_offsets(res, 1).max() < 0.5, _target_offsets(res, 1)


def test_wrong_pair_is_still_refused_after_trying_finer_scales() -> None:
    """A wide-baseline pair (not a rotation) with a small mask: every scale is tried, none is accepted."""
    a = np.asarray(cv2.imread(str(DATA / "leuven/leuvenA.jpg"), cv2.IMREAD_GRAYSCALE), np.uint8)
    b = np.asarray(cv2.imread(str(DATA / "leuven/leuvenB.jpg"), cv2.IMREAD_GRAYSCALE), np.uint8)
    cam = CameraModel(751, 563, 651.45, 653.73, 376.28, 280.11)
    mask = np.zeros((563, 751), np.uint8)
    mask[40:300, 380:740] = 255
    res = stabilise(a, b, cam, mask, "rotation", rng=0, params=StabiliseParams(max_detect_px=250))
    assert res.verdict == "rejected"
    assert len(res.detect_scales_tried) == 3 and res.detect_scales_tried[-1] == 1.0
    assert "detection scales" in res.reason


def test_rotation_reach_bounds_the_motion_of_every_pixel() -> None:
    rng = np.random.default_rng(3)
    reach = rotation_reach_px(CAM, 1.0)
    v, u = np.mgrid[0:400:20, 0:600:20]
    uv = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    worst = 0.0
    for _ in range(50):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        r, _ = cv2.Rodrigues(axis * math.radians(1.0))
        xy = CAM.pixels_to_normalised(uv)
        b = np.column_stack([xy, np.ones(len(xy))]) @ r.T
        moved = CAM.normalised_to_pixels(b[:, :2] / b[:, 2:3])
        worst = max(worst, float(np.linalg.norm(moved - uv, axis=1).max()))
    assert worst <= reach < 1.5 * worst + 3.0, (worst, reach)


def test_grow_mask_and_box() -> None:
    m = np.zeros((50, 80), np.uint8)
    m[20:25, 30:40] = 255
    g = grow_mask(m, 5.0)
    assert mask_box(g, m.shape) == (25, 15, 45, 30)
    assert g[22, 26] and not g[22, 24] and g[16, 35] and not g[14, 35]
    assert mask_box(None, m.shape) == (0, 0, 80, 50)
    assert mask_box(np.zeros_like(m), m.shape) == (0, 0, 0, 0)


def _turned_points(uv: np.ndarray) -> np.ndarray:
    xy = CAM.pixels_to_normalised(uv)
    b = np.column_stack([xy, np.ones(len(xy))]) @ _turn()
    out: np.ndarray = CAM.normalised_to_pixels(b[:, :2] / b[:, 2:3])
    return out


def test_tiled_detection_finds_the_same_correspondences() -> None:
    """A finer level larger than the coarse one is searched in tiles (SIFT's memory); the matches stay right."""
    ref, img, mask = _image(0), _turned(_image(1)), _mask()
    grown = grow_mask(mask, rotation_reach_px(CAM, 1.0))
    whole = sift_matches_at(ref, img, mask, grown, 1.0, 2500, 0.8, tile_px=10**9)
    tiled = sift_matches_at(ref, img, mask, grown, 1.0, 2500, 0.8, tile_px=20_000)  # tiles of ~115 x 115 px
    assert len(tiled.uv_ref) > 0.5 * len(whole.uv_ref) > 20
    for m in (whole, tiled):
        r = np.round(m.uv_ref).astype(int)
        q = np.round(m.uv_img).astype(int)
        assert mask[r[:, 1], r[:, 0]].all() and grown[q[:, 1], q[:, 0]].all()
        err = np.linalg.norm(_turned_points(m.uv_ref) - m.uv_img, axis=1)
        assert np.median(err) < 0.5, np.median(err)
