"""Known-answer tests of stabilisation: images warped by K R K^-1 with a known R (seed 002 eq. 4)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from server.pipeline.rotation_solver import kabsch, ransac_rotation, refine_rotation, two_point_rotations
from server.pipeline.stabilise import (
    StabiliseInputError,
    StabiliseParams,
    apply,
    focal_camera,
    rotation_to_opk_deg,
    stabilise,
)
from server.pipeline.undistort import resample_maps
from shared.geometry.camera import CameraModel
from shared.geometry.rotation import small_rotation_cam


def texture(h: int, w: int, seed: int) -> np.ndarray:
    """Multi-scale random texture, like rock and scree at several scales."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for s in (2, 4, 8, 16, 32, 64):
        n = rng.standard_normal((h // s + 2, w // s + 2)).astype(np.float32)
        img += cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC) * s**0.5
    img = (img - img.mean()) / img.std()
    out: np.ndarray = np.clip(128 + 45 * img, 0, 255).astype(np.uint8)
    return out


def rotate_view(ref: np.ndarray, cam: CameraModel, r: np.ndarray) -> np.ndarray:
    """The picture the camera takes after rotating by R (image bearings b_ref = R b_img), exact bicubic."""
    h, w = ref.shape
    v, u = np.mgrid[0:h, 0:w].astype(float)
    uv = np.stack([u.ravel(), v.ravel()], axis=-1)
    xy = cam.pixels_to_normalised(uv)
    b = np.column_stack([xy, np.ones(len(xy))]) @ r.T
    src = cam.normalised_to_pixels(b[:, :2] / b[:, 2:3])
    out = map_coordinates(ref.astype(float), [src[:, 1], src[:, 0]], order=3, mode="reflect")
    img: np.ndarray = np.clip(np.rint(out), 0, 255).astype(np.uint8).reshape(h, w)
    return img


def opk(deg: tuple[float, float, float]) -> np.ndarray:
    return small_rotation_cam(*(math.radians(a) for a in deg))


H, W = 600, 900
CAM = focal_camera(W, H, 2000.0)
REF = texture(H, W, 1)


@pytest.mark.parametrize("angles", [(0.004, 0.0022, 0.007), (0.2, -0.2, 0.1), (-0.05, 0.3, -0.4)])
def test_rotation_model_recovers_known_rotation(angles: tuple[float, float, float]) -> None:
    img = rotate_view(REF, CAM, opk(angles))
    res = stabilise(REF, img, CAM, None, "rotation", rng=1)
    assert res.verdict == "ok", res.reason
    err = np.abs(np.array(res.rotation_deg) - np.array(angles))
    # 0.0002 deg is 0.007 px at f = 2000 px, well below the 0.001 deg the issue asks for (kappa is the
    # weakest axis on a small frame)
    assert err[:2].max() < 1e-4 and err[2] < 2e-4, err
    assert res.residual_px < 0.1
    assert res.coverage > 0.9
    assert res.inliers > 500
    # the homography is K R K^-1 and maps image pixels to reference pixels
    k = CAM.k_matrix
    expect = k @ opk(angles) @ np.linalg.inv(k)
    np.testing.assert_allclose(res.homography, expect / expect[2, 2], atol=2e-6 * 2000)


def test_rotation_with_lens_distortion_recovered() -> None:
    cam = CameraModel(W, H, 2000.0, 2000.0, 453.0, 295.0, k1=-0.12, k2=0.05, p1=2e-4, p2=-3e-4)
    angles = (0.6, -0.4, 0.3)  # large enough that ignoring the distortion shows in the residuals
    img = rotate_view(REF, cam, opk(angles))
    res = stabilise(REF, img, cam, None, "rotation", rng=2)
    assert res.verdict == "ok"
    assert res.frame == "undistorted_px"
    assert np.abs(np.array(res.rotation_deg) - angles).max() < 2e-4
    # the same pair read without the distortion model cannot be a pure rotation to this precision
    wrong = stabilise(REF, img, focal_camera(W, H, 2000.0), None, "rotation", rng=2)
    assert wrong.verdict == "rejected" or wrong.residual_px > 3 * res.residual_px


def test_focal_model_recovers_principal_distance_drift() -> None:
    angles = (0.05, 0.02, -0.03)
    scale = 1.0 + 4e-4  # image taken with f (1 + 4e-4)
    cam_img = CameraModel(W, H, 2000.0 * scale, 2000.0 * scale, CAM.cx_px, CAM.cy_px)
    h, w = REF.shape
    v, u = np.mgrid[0:h, 0:w].astype(float)
    xy = cam_img.pixels_to_normalised(np.stack([u.ravel(), v.ravel()], -1))
    b = np.column_stack([xy, np.ones(len(xy))]) @ opk(angles).T
    src = CAM.normalised_to_pixels(b[:, :2] / b[:, 2:3])
    img = np.clip(np.rint(map_coordinates(REF.astype(float), [src[:, 1], src[:, 0]], order=3)), 0, 255)
    img = img.astype(np.uint8).reshape(h, w)
    four = stabilise(REF, img, CAM, None, "rotation-focal", rng=3)
    three = stabilise(REF, img, CAM, None, "rotation", rng=3)
    assert four.verdict == "ok"
    assert four.focal_scale == pytest.approx(4e-4, abs=2e-5)
    assert np.abs(np.array(four.rotation_deg) - angles).max() < 2e-4
    assert four.residual_px < three.residual_px


def test_homography_model_runs_and_is_less_precise_than_rotation() -> None:
    angles = (0.2, -0.1, 0.15)
    img = rotate_view(REF, CAM, opk(angles))
    eight = stabilise(REF, img, CAM, None, "homography", rng=4)
    three = stabilise(REF, img, CAM, None, "rotation", rng=4)
    assert eight.verdict == "ok"
    e8 = np.abs(np.array(eight.rotation_deg) - angles).max()
    e3 = np.abs(np.array(three.rotation_deg) - angles).max()
    assert e8 < 0.005
    assert e3 < e8


def test_fog_is_rejected_for_too_few_inliers() -> None:
    rng = np.random.default_rng(5)
    img = rotate_view(REF, CAM, opk((0.01, 0.0, 0.0))).astype(float)
    fog = 0.04 * img + 0.96 * 215.0 + rng.normal(0.0, 2.0, img.shape)
    res = stabilise(REF, np.clip(fog, 0, 255).astype(np.uint8), CAM, None, "rotation", rng=5)
    assert res.verdict == "rejected"
    assert res.reason.startswith("too few inliers") and "low contrast" in res.reason
    assert res.contrast_ratio < 0.5


def test_mask_limits_features_and_coverage_counts_only_stable_cells() -> None:
    mask = np.zeros((H, W), np.uint8)
    mask[:, : W // 2] = 255
    img = rotate_view(REF, CAM, opk((0.02, 0.01, 0.0)))
    res = stabilise(REF, img, CAM, mask, "rotation", rng=6)
    assert res.verdict == "ok"
    assert res.coverage > 0.9  # coverage of the stable half, not of the frame
    tiny = np.zeros((H, W), np.uint8)
    tiny[:60, :60] = 255
    poor = stabilise(REF, img, CAM, tiny, "rotation", rng=6)
    assert poor.verdict == "rejected"


def test_apply_restores_reference_attitude_in_one_remap() -> None:
    angles = (0.3, -0.2, 0.25)
    img = rotate_view(REF, CAM, opk(angles))
    res = stabilise(REF, img, CAM, None, "rotation", rng=7)
    back = apply(img, CAM, res)
    inner = (slice(60, H - 60), slice(60, W - 60))
    before = np.abs(img.astype(float) - REF)[inner].mean()
    after = np.abs(back.astype(float) - REF)[inner].mean()
    assert after < 0.15 * before
    assert after < 3.0


def test_resample_maps_identity_is_undistortion() -> None:
    cam = CameraModel(300, 200, 400.0, 400.0, 150.0, 100.0, k1=-0.1)
    maps = resample_maps(cam)
    # an undistorted output pixel maps back to the distorted pixel the Brown model gives
    uv = np.array([[10.0, 20.0], [250.0, 180.0]])
    xy = (uv - [150.0, 100.0]) / 400.0
    src = cam.normalised_to_pixels(xy)
    got = np.array([[maps.map_x[20, 10], maps.map_y[20, 10]], [maps.map_x[180, 250], maps.map_y[180, 250]]])
    np.testing.assert_allclose(got, src, atol=1e-3)


def test_two_point_solver_and_kabsch_are_exact_without_noise() -> None:
    rng = np.random.default_rng(8)
    r = opk((3.0, -2.0, 10.0))
    b_img = rng.normal(size=(50, 3)) + np.array([0.0, 0.0, 5.0])
    b_img /= np.linalg.norm(b_img, axis=1, keepdims=True)
    b_ref = b_img @ r.T
    rots = two_point_rotations(b_img[:5], b_img[5:10], b_ref[:5], b_ref[5:10])
    for got in rots:
        np.testing.assert_allclose(got, r, atol=1e-12)
    np.testing.assert_allclose(kabsch(b_img, b_ref), r, atol=1e-12)
    assert rotation_to_opk_deg(r) == pytest.approx((3.0, -2.0, 10.0), abs=1e-10)


def test_ransac_finds_rotation_among_outliers_and_refinement_agrees() -> None:
    rng = np.random.default_rng(9)
    r = opk((0.5, 0.2, -0.3))
    xy = rng.uniform(-0.3, 0.3, size=(400, 2))
    b_img = np.column_stack([xy, np.ones(400)])
    b_img /= np.linalg.norm(b_img, axis=1, keepdims=True)
    b_ref = b_img @ r.T
    bad = rng.random(400) < 0.6
    b_ref[bad] = np.roll(b_ref[bad], 7, axis=0)
    res = ransac_rotation(b_img, b_ref, 1e-4, rng)
    assert np.array_equal(res.inliers, ~bad)
    k = np.array([[1000.0, 0, 500], [0, 1000.0, 400], [0, 0, 1]])
    proj = b_ref[~bad] / b_ref[~bad][:, 2:3]
    uv_ref = proj[:, :2] * 1000.0 + [500.0, 400.0]
    ref = refine_rotation(xy[~bad], uv_ref, k, res.rotation)
    np.testing.assert_allclose(ref.rotation, r, atol=1e-10)


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(StabiliseInputError, match="different cameras"):
        stabilise(REF, REF[:-1], CAM)
    with pytest.raises(StabiliseInputError, match="calibration"):
        stabilise(REF, REF, focal_camera(W + 2, H, 2000.0))
    with pytest.raises(StabiliseInputError, match="mask"):
        stabilise(REF, REF, CAM, np.zeros((H // 2, W), np.uint8))
    with pytest.raises(StabiliseInputError, match="model"):
        stabilise(REF, REF, CAM, None, "affine")  # type: ignore[arg-type]


def test_same_seed_same_result_and_params_are_used() -> None:
    img = rotate_view(REF, CAM, opk((0.01, 0.02, 0.03)))
    a = stabilise(REF, img, CAM, None, "rotation", rng=11)
    b = stabilise(REF, img, CAM, None, "rotation", rng=11)
    assert a.rotation_deg == b.rotation_deg
    strict = stabilise(REF, img, CAM, None, "rotation", rng=11, params=StabiliseParams(min_inliers=100000))
    assert strict.verdict == "rejected" and "too few inliers" in strict.reason


def test_patch_atlas_lk_agrees_with_full_image_lk() -> None:
    from server.pipeline.stabilise_features import lk_refine, lk_refine_patches, sift_matches

    r = opk((0.01, 0.005, 0.02))
    img = rotate_view(REF, CAM, r)
    m = sift_matches(REF, img, None)
    k = CAM.k_matrix
    truth = cv2.perspectiveTransform(m.uv_ref.reshape(-1, 1, 2), np.linalg.inv(k @ r @ np.linalg.inv(k)))
    truth = truth.reshape(-1, 2)
    pred = truth + np.random.default_rng(12).normal(0.0, 0.7, truth.shape)
    fast, ok_fast = lk_refine_patches(REF, img, m.uv_ref, pred)
    slow, ok_slow = lk_refine(REF, img, m.uv_ref, pred)
    both = ok_fast & ok_slow
    assert both.sum() > 0.9 * len(pred)
    diff = np.linalg.norm(fast[both] - slow[both], axis=1)
    assert np.median(diff) < 0.003 and np.percentile(diff, 99) < 0.02  # edges: clamped patches differ
    assert np.sqrt(np.mean(np.sum((fast[both] - truth[both]) ** 2, axis=1))) < 0.03


def test_night_and_snow_rejections_name_the_condition() -> None:
    rng = np.random.default_rng(13)
    night = np.clip(0.05 * REF.astype(float) + rng.normal(0.0, 1.5, REF.shape), 0, 255).astype(np.uint8)
    res = stabilise(REF, night, CAM, None, "rotation", rng=13)
    assert res.verdict == "rejected" and "dark" in res.reason
    # snow: bright, with new small-scale texture that hides the rock (like fresh snow on scree)
    snow = np.clip(235.0 + 0.15 * (REF.astype(float) - 128) + texture(H, W, 99) * 0.1, 0, 255).astype(np.uint8)
    res = stabilise(REF, snow, CAM, None, "rotation", rng=13)
    assert res.verdict == "rejected" and res.brightness_ratio > 1.3


def test_apply_with_distortion_equals_undistorted_reference() -> None:
    from server.pipeline.undistort import remap, undistortion_maps

    cam = CameraModel(W, H, 2000.0, 2000.0, 453.0, 295.0, k1=-0.12, k2=0.05, p1=2e-4, p2=-3e-4)
    img = rotate_view(REF, cam, opk((0.3, -0.2, 0.2)))
    res = stabilise(REF, img, cam, None, "rotation", rng=14)
    corrected = apply(img, cam, res)  # undistortion and attitude in one remap
    ref_undistorted = remap(REF, undistortion_maps(cam))
    inner = (slice(50, H - 50), slice(50, W - 50))
    diff = np.abs(corrected.astype(float) - ref_undistorted)[inner]
    assert diff.mean() < 3.0
    assert diff.mean() < 0.2 * np.abs(img.astype(float) - REF)[inner].mean()
