"""Stabilisation: the box rotation between an image and its reference image (seed 002 sect. 3.1, eq. 4).

fit: `stabilise(reference, image, camera_model, mask, model, rng)` -> `Stabilisation` (frozen, serialisable);
apply: `apply(image, camera_model, result)` resamples the image to the reference attitude in the same single
remap as the undistortion.

Models (seed 002 eq. 4, x_ref = K_ref R K_img^-1 x_img):
- "rotation" (3 DoF, K fixed): RANSAC with the 2-point rotation solver on bearing vectors, then
  Gauss-Newton on all inliers in reference pixels.
- "rotation-focal" (4 DoF): the same plus a principal-distance factor (1 + s) of the image.
- "homography" (8 DoF): cv2.findHomography with USAC_MAGSAC; the rotation reported is the nearest
  rotation to K^-1 H K (seed 002 found this over-parameterised model numerically unstable).

Pipeline: SIFT on a reduced level (longest side <= max_detect_px), reference keypoints inside the stable mask
and image keypoints inside that mask grown by the largest expected rotation (`max_rotation_deg`), ratio + mutual
matching, coarse robust fit; when too few coarse inliers survive, the same at finer levels (scale doubled, only
the grown mask's bounding box searched) before refusing; the scales tried and their inlier counts are reported
(`detect_scales_tried`, `coarse_inliers_tried`; `detect_scale` is the one used). Then each inlier is
re-measured at full resolution by LK tracking from its predicted position (forward-backward checked), and the
model is re-fitted robustly and refined on the full-resolution points.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from server.pipeline.reference_features import ReferenceFeatures, array_sha256, cached
from server.pipeline.rotation_solver import kabsch, ransac_rotation, refine_rotation
from server.pipeline.stabilise_features import (
    Matches,
    detect_scale_for,
    grow_mask,
    lk_refine,
    lk_refine_patches,
    mask_box,
    sift_matches_at,
    stable_corners,
    to_gray,
)
from server.pipeline.undistort import remap, resample_maps
from shared.geometry.camera import CameraModel
from shared.geometry.rotation import matrix_to_opk

Array = NDArray[np.float64]
ModelName = Literal["rotation", "homography", "rotation-focal"]
MODELS: tuple[ModelName, ...] = ("rotation", "homography", "rotation-focal")
STABILISATION_FORMAT_VERSION = 1


class StabiliseInputError(ValueError):
    """The inputs of a stabilisation do not fit together (sizes, mask, model name)."""


@dataclass(frozen=True)
class StabiliseParams:
    """Tuning and acceptance thresholds (pixels are full-resolution pixels).

    max_rotation_deg: the largest box rotation expected between an image and its reference; the image's
    features are sought inside the stable area grown by how far such a rotation moves it (None: over the whole
    frame, as before issue #29). finer_levels: how many times the detection scale may double when too few
    coarse inliers survive, each finer level searching only the grown stable area's bounding box, in tiles when
    it is larger than the coarse level (OpenCV's SIFT needs ~250 bytes per pixel), and only while that box holds
    at most max_finer_px pixels at the level (a cap on the time a refusal costs).
    """

    max_detect_px: int = 1600
    max_features: int = 2500
    ratio: float = 0.8
    coarse_threshold_px: float = 3.0
    fine_threshold_px: float = 1.0
    lk_window_px: int = 21
    lk_fb_error_px: float = 0.1
    lk_normalise: bool = True
    refine_full_resolution: bool = True
    extra_corners: int = 1500
    min_inliers: int = 30
    min_coverage: float = 0.25
    max_residual_px: float = 0.8
    coverage_grid: tuple[int, int] = (8, 6)
    max_rotation_deg: float | None = 1.0
    finer_levels: int = 2
    max_finer_px: int = 8_000_000


@dataclass(frozen=True)
class Stabilisation:
    """Fitted attitude correction of one image against its reference, with its QC numbers and verdict."""

    verdict: Literal["ok", "rejected"]
    reason: str
    model: ModelName
    homography: Array = field(repr=False)
    rotation: Array = field(repr=False)
    rotation_deg: tuple[float, float, float]
    rotation_sigma_deg: tuple[float, float, float]
    focal_scale: float
    inliers: int
    matches: int
    residual_px: float
    coverage: float
    detect_scale: float
    frame: Literal["distorted_px", "undistorted_px"]
    contrast_ratio: float = float("nan")
    brightness_ratio: float = float("nan")
    detect_scales_tried: tuple[float, ...] = ()
    coarse_inliers_tried: tuple[int, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (the `stabilise --json` output and what the server stores)."""
        d = asdict(self)
        d["format_version"] = STABILISATION_FORMAT_VERSION
        d["homography"] = [[float(v) for v in row] for row in self.homography]
        d["rotation"] = [[float(v) for v in row] for row in self.rotation]
        o, p, k = self.rotation_deg
        d["rotation_deg"] = {"omega": o, "phi": p, "kappa": k}
        so, sp, sk = self.rotation_sigma_deg
        d["rotation_sigma_deg"] = {"omega": so, "phi": sp, "kappa": sk}
        return d


def rotation_to_opk_deg(r: Array) -> tuple[float, float, float]:
    """omega, phi, kappa (deg) of R = Rx(omega) Ry(phi) Rz(kappa) in the OpenCV camera frame."""
    o, p, k = matrix_to_opk(r)
    return math.degrees(o), math.degrees(p), math.degrees(k)


def nearest_rotation(m: Array) -> Array:
    """The rotation closest (Frobenius) to a matrix, after removing its scale."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    out: Array = u @ np.diag([1.0, 1.0, d]) @ vt
    return out


def coverage_fraction(uv: Array, shape: tuple[int, int], mask: NDArray[np.uint8] | None,
                      grid: tuple[int, int]) -> float:
    """Share of grid cells (that are mostly stable area) holding at least one inlier."""
    gx, gy = grid
    h, w = shape
    if mask is None:
        usable = np.ones((gy, gx), bool)
    else:
        small = cv2.resize((mask > 0).astype(np.float32), (gx, gy), interpolation=cv2.INTER_AREA)
        usable = small >= 0.25
        if not usable.any():
            usable = small > 0
    if not usable.any():
        return 0.0
    hit = np.zeros((gy, gx), bool)
    if len(uv):
        cx = np.clip((uv[:, 0] / w * gx).astype(int), 0, gx - 1)
        cy = np.clip((uv[:, 1] / h * gy).astype(int), 0, gy - 1)
        hit[cy, cx] = True
    return float((hit & usable).sum() / usable.sum())


def _check_inputs(reference: NDArray[np.uint8], image: NDArray[np.uint8], camera: CameraModel,
                  mask: NDArray[np.uint8] | None, model: str) -> None:
    if model not in MODELS:
        raise StabiliseInputError(f"model '{model}': expected one of {', '.join(MODELS)}")
    hr, wr = reference.shape[:2]
    hi, wi = image.shape[:2]
    if (hr, wr) != (hi, wi):
        raise StabiliseInputError(
            f"reference is {wr}x{hr} px but image is {wi}x{hi} px: images of different cameras?")
    if (camera.width_px, camera.height_px) != (wr, hr):
        raise StabiliseInputError(
            f"images are {wr}x{hr} px but the calibration is for {camera.width_px}x{camera.height_px} px")
    if mask is not None and mask.shape[:2] != (hr, wr):
        raise StabiliseInputError(
            f"mask is {mask.shape[1]}x{mask.shape[0]} px but the images are {wr}x{hr} px")


def _undistorted_px(camera: CameraModel, uv: Array) -> Array:
    return camera.normalised_to_pixels(camera.pixels_to_normalised(uv), distort=False)


def _bearings(camera: CameraModel, uv: Array) -> Array:
    xy = camera.pixels_to_normalised(uv)
    b = np.column_stack([xy, np.ones(len(xy))])
    out: Array = b / np.linalg.norm(b, axis=1, keepdims=True)
    return out


def _distorted_from_undistorted(camera: CameraModel, uv_u: Array) -> Array:
    xy = np.column_stack([(uv_u[:, 0] - camera.cx_px) / camera.fx_px, (uv_u[:, 1] - camera.cy_px) / camera.fy_px])
    return camera.normalised_to_pixels(xy, distort=True)


@dataclass(frozen=True)
class _Fit:
    homography: Array  # undistorted image px -> undistorted reference px
    rotation: Array
    focal_scale: float
    inliers: NDArray[np.bool_]
    residuals_px: Array  # per inlier
    covariance: Array


def _fit(camera: CameraModel, uv_ref: Array, uv_img: Array, model: ModelName, threshold_px: float,
         rng: np.random.Generator) -> _Fit | None:
    """Robust fit then least-squares refinement on all inliers; None when too few points."""
    n = len(uv_ref)
    k = camera.k_matrix
    f = 0.5 * (camera.fx_px + camera.fy_px)
    ur = _undistorted_px(camera, uv_ref)
    ui = _undistorted_px(camera, uv_img)
    if model == "homography":
        if n < 4:
            return None
        h, inl = cv2.findHomography(ui, ur, cv2.USAC_MAGSAC, threshold_px, maxIters=10000, confidence=0.9999)
        if h is None:
            return None
        inliers = inl.ravel().astype(bool)
        if inliers.sum() >= 8:  # least-squares (DLT + LM) on all inliers
            h2, _ = cv2.findHomography(ui[inliers], ur[inliers], 0)
            if h2 is not None:
                h = h2
        h = h / h[2, 2]
        proj = cv2.perspectiveTransform(ui.reshape(-1, 1, 2), h).reshape(-1, 2)
        err = np.linalg.norm(proj - ur, axis=1)
        inliers = err < threshold_px
        kinv = np.linalg.inv(k)
        m = kinv @ h @ k
        m = m / np.cbrt(np.linalg.det(m))
        return _Fit(h, nearest_rotation(m), 0.0, inliers, err[inliers], np.full((3, 3), np.nan))
    if n < 3:
        return None
    b_ref = _bearings(camera, uv_ref)
    b_img = _bearings(camera, uv_img)
    res = ransac_rotation(b_img, b_ref, threshold_px / f, rng)
    inliers = res.inliers
    if inliers.sum() < 3:
        return None
    r = kabsch(b_img[inliers], b_ref[inliers])
    xy_img = camera.pixels_to_normalised(uv_img)
    estimate_focal = model == "rotation-focal"
    refined = None
    for _ in range(3):  # refine, re-select inliers with the refined model, refine again
        refined = refine_rotation(xy_img[inliers], ur[inliers], k, r, estimate_focal=estimate_focal)
        r = refined.rotation
        s = refined.focal_scale
        b = np.column_stack([xy_img / (1.0 + s), np.ones(n)]) @ r.T
        proj = np.column_stack([k[0, 0] * b[:, 0] / b[:, 2] + k[0, 2], k[1, 1] * b[:, 1] / b[:, 2] + k[1, 2]])
        err = np.linalg.norm(proj - ur, axis=1)
        new = err < threshold_px
        if new.sum() < 3 or np.array_equal(new, inliers):
            inliers = new if new.sum() >= 3 else inliers
            break
        inliers = new
    assert refined is not None
    refined = refine_rotation(xy_img[inliers], ur[inliers], k, r, estimate_focal=estimate_focal)
    r, s = refined.rotation, refined.focal_scale
    scale_inv = np.diag([1.0 / (1.0 + s), 1.0 / (1.0 + s), 1.0])
    h = k @ r @ scale_inv @ np.linalg.inv(k)
    h = h / h[2, 2]
    return _Fit(h, r, s, inliers, np.linalg.norm(refined.residuals_px, axis=1), refined.covariance)


def _transform(uv: Array, h: NDArray[np.floating[Any]]) -> Array:
    """Apply a homography to points (N, 2)."""
    out: Array = np.asarray(cv2.perspectiveTransform(uv.reshape(-1, 1, 2), h), np.float64).reshape(-1, 2)
    return out


def _needs_warp(h: Array, uv_ref: Array, window_px: int, tol_px: float = 0.2) -> bool:
    """Whether the motion distorts an LK window by more than tol_px (then track on a pre-warped image)."""
    hinv = np.linalg.inv(h)
    d = 0.5 * window_px
    pts = uv_ref[:: max(1, len(uv_ref) // 50)]
    offs = np.array([[d, 0.0], [0.0, d], [-d, 0.0], [0.0, -d]])
    worst = 0.0
    for q in pts:
        ring = q + offs
        mapped = cv2.perspectiveTransform(np.vstack([q[None], ring]).reshape(-1, 1, 2), hinv).reshape(-1, 2)
        worst = max(worst, float(np.abs((mapped[1:] - mapped[0]) - offs).max()))
    return worst > tol_px


def _lk_through_warp(ref: NDArray[np.uint8], img: NDArray[np.uint8], uv_ref: Array, h: Array,
                     p: StabiliseParams) -> tuple[Array, NDArray[np.bool_]]:
    """LK between the reference and the image warped onto it by the coarse H (large or perspective motion)."""
    warped = np.asarray(cv2.warpPerspective(img, h, (ref.shape[1], ref.shape[0]), flags=cv2.INTER_CUBIC),
                        dtype=np.uint8)
    q, ok = lk_refine(ref, warped, uv_ref, uv_ref.copy(), p.lk_window_px, p.lk_fb_error_px, p.lk_normalise)
    back = _transform(q, np.linalg.inv(h))
    inside = (back[:, 0] >= 0) & (back[:, 1] >= 0) & (back[:, 0] <= img.shape[1] - 1) & (back[:, 1] <= img.shape[0] - 1)
    return back, ok & inside


def scene_condition(reference: NDArray[np.uint8], image: NDArray[np.uint8], mask: NDArray[np.uint8] | None,
                    max_px: int = 700) -> tuple[float, float]:
    """(contrast, brightness) of the image relative to the reference, over the stable area.

    Contrast is the RMS of the high-pass image (minus a 3 px Gaussian at a ~700 px level): fog and snow
    flatten it; brightness is the mean grey level: night darkens it. Used to explain rejections.
    """
    scale = min(1.0, max_px / max(reference.shape[:2]))
    size = (max(1, round(reference.shape[1] * scale)), max(1, round(reference.shape[0] * scale)))
    sel = None
    if mask is not None:
        sel = cv2.resize((mask > 0).astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0

    step = max(1, int(1.0 / scale) // 2)  # decimate cheaply first; INTER_AREA then sees <= 2x reduction

    def stats(img: NDArray[np.uint8]) -> tuple[float, float]:
        f = cv2.resize(img[::step, ::step], size, interpolation=cv2.INTER_AREA).astype(np.float32)
        hp = f - cv2.GaussianBlur(f, (0, 0), 3.0)
        if sel is not None and sel.any():
            return float(np.sqrt(np.mean(hp[sel] ** 2))), float(f[sel].mean())
        return float(np.sqrt(np.mean(hp**2))), float(f.mean())

    c_ref, b_ref = stats(reference)
    c_img, b_img = stats(image)
    return c_img / max(c_ref, 1e-6), b_img / max(b_ref, 1e-6)


def _reject_reason(p: StabiliseParams, inliers: int, coverage: float, residual: float,
                   condition: tuple[float, float] = (1.0, 1.0)) -> str:
    if inliers < p.min_inliers:
        contrast, brightness = condition
        if brightness < 0.35:
            why = f"image dark: mean brightness {brightness:.0%} of the reference (night?)"
        elif contrast < 0.5:
            why = f"low contrast: texture {contrast:.0%} of the reference's (fog, haze or snow?)"
        elif brightness > 1.3:
            why = f"image bright: mean brightness {brightness:.0%} of the reference (snow cover, overexposure?)"
        else:
            why = "the scene changed or this is another view"
        return f"too few inliers: {inliers} < {p.min_inliers}; {why}"
    if coverage < p.min_coverage:
        return f"poor coverage: inliers cover {coverage:.0%} of the stable area < {p.min_coverage:.0%}"
    if residual > p.max_residual_px:
        return f"residual too high: {residual:.2f} px RMS > {p.max_residual_px} px"
    return ""


def _rejected(model: ModelName, reason: str, matches: int, scale: float, frame: Any,
              condition: tuple[float, float], inliers: int = 0, tried: tuple[_Level, ...] = ()) -> Stabilisation:
    nan3 = (float("nan"),) * 3
    return Stabilisation("rejected", reason, model, np.eye(3), np.eye(3), nan3, nan3, 0.0, inliers, matches,
                         float("nan"), 0.0, scale, frame, condition[0], condition[1],
                         tuple(t.scale for t in tried), tuple(t.inliers for t in tried))


def rotation_reach_px(camera: CameraModel, angle_deg: float) -> float:
    """The farthest any point of the frame moves (px) when the camera turns by angle_deg about any axis.

    A bearing at angle a from the optical axis images at f tan(a); turning it by t outwards takes it to
    f tan(a + t), and no other direction of turn moves it farther, so the bound is reached at the corner
    farthest from the principal point: f (tan(a_max + t) - tan(a_max)). Ten per cent and 2 px are added for
    lens distortion and the mask's rasterisation.
    """
    f = 0.5 * (camera.fx_px + camera.fy_px)
    corners = np.array([[0.0, 0.0], [camera.width_px - 1.0, 0.0], [0.0, camera.height_px - 1.0],
                        [camera.width_px - 1.0, camera.height_px - 1.0]])
    r_max = float(np.max(np.hypot(corners[:, 0] - camera.cx_px, corners[:, 1] - camera.cy_px)))
    a_max = math.atan2(r_max, f)
    t = math.radians(abs(angle_deg))
    if a_max + t >= 0.5 * math.pi - 1e-3:
        return float(max(camera.width_px, camera.height_px))
    return 1.1 * f * (math.tan(a_max + t) - math.tan(a_max)) + 2.0


@dataclass(frozen=True)
class _Level:
    scale: float
    matches: Matches
    fit: _Fit | None
    inliers: int


def _detection_scales(shape: tuple[int, int], search: NDArray[np.uint8] | None, p: StabiliseParams) -> list[float]:
    """The coarse detection scale, then finer ones (doubling) whose searched box fits max_finer_px."""
    scales = [detect_scale_for(shape, p.max_detect_px)]
    x0, y0, x1, y1 = mask_box(search, shape)
    area = max(0, x1 - x0) * max(0, y1 - y0)
    while len(scales) <= p.finer_levels and scales[-1] < 1.0:
        nxt = min(1.0, 2.0 * scales[-1])
        if area * nxt * nxt > p.max_finer_px:
            break
        scales.append(nxt)
    return scales


def _coarse(ref_g: NDArray[np.uint8], img_g: NDArray[np.uint8], camera: CameraModel,
            mask: NDArray[np.uint8] | None, model: ModelName, p: StabiliseParams, gen: np.random.Generator,
            condition: tuple[float, float], cache: ReferenceFeatures | None = None) -> list[_Level]:
    """SIFT and a robust fit at the coarse scale, then at finer scales while too few inliers survive.

    The image's features are sought inside the stable area grown by the largest expected rotation, so they
    lie where the reference's can be found. A finer level is skipped when the image is dark or flat (night,
    fog): then the refusal is the image's, and finer detail would only cost time.
    """
    img_mask = None
    if mask is not None and p.max_rotation_deg is not None:
        radius = rotation_reach_px(camera, p.max_rotation_deg)
        # the same for every epoch: kept beside the reference's features (0.25 s at 21 MP)
        img_mask = cached(cache, "grown_mask", lambda: {"mask_sha256": array_sha256(mask), "radius_px": radius},
                          lambda: {"mask": grow_mask(mask, radius)})["mask"]
    contrast, brightness = condition
    scales = _detection_scales(ref_g.shape[:2], img_mask if img_mask is not None else mask, p)
    if p.max_rotation_deg is None or contrast < 0.5 or brightness < 0.35:
        scales = scales[:1]
    levels: list[_Level] = []
    for scale in scales:
        m = sift_matches_at(ref_g, img_g, mask, img_mask, scale, p.max_features, p.ratio, p.max_detect_px**2, cache)
        fit = _fit(camera, m.uv_ref, m.uv_img, model, p.coarse_threshold_px / scale, gen)
        got = 0 if fit is None else int(fit.inliers.sum())
        levels.append(_Level(scale, m, fit, got))
        if got >= p.min_inliers:
            break
    return levels


def stabilise(reference: NDArray[np.uint8], image: NDArray[np.uint8], camera_model: CameraModel,
              mask: NDArray[np.uint8] | None = None, model: ModelName = "rotation",
              rng: np.random.Generator | int | None = 0, params: StabiliseParams | None = None,
              reference_features: ReferenceFeatures | None = None) -> Stabilisation:
    """Fit the attitude correction taking `image` onto `reference` (same camera); see the module docstring.

    reference_features: where the reference picture's SIFT features and corners are kept between epochs (they
    are the same for every image stabilised against it); None computes them each time.
    """
    p = params or StabiliseParams()
    _check_inputs(reference, image, camera_model, mask, model)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    distorted = any(v != 0.0 for v in camera_model.dist_coeffs)
    frame: Literal["distorted_px", "undistorted_px"] = "undistorted_px" if distorted else "distorted_px"
    ref_g, img_g = to_gray(reference), to_gray(image)
    condition = scene_condition(ref_g, img_g, mask)
    levels = _coarse(ref_g, img_g, camera_model, mask, model, p, gen, condition, reference_features)
    tried = tuple(levels)
    last = levels[-1]
    m, coarse, coarse_thr = last.matches, last.fit, p.coarse_threshold_px / last.scale
    n_matches = len(m.uv_ref)
    if coarse is None or last.inliers < p.min_inliers:
        reason = _reject_reason(p, last.inliers, 0.0, 0.0, condition)
        if len(tried) > 1:
            head, _, why = reason.partition("; ")
            scales = ", ".join(f"{t.scale:.2f}" for t in tried)
            counts = ", ".join(str(t.inliers) for t in tried)
            reason = f"{head} at detection scales {scales} (coarse inliers {counts}); {why}"
        return _rejected(model, reason, n_matches, last.scale, frame, condition, last.inliers, tried)
    uv_ref, uv_img = m.uv_ref[coarse.inliers], m.uv_img[coarse.inliers]
    thr = coarse_thr
    if p.refine_full_resolution:
        start = uv_ref
        extra = stable_corners(ref_g, mask, p.max_detect_px, p.extra_corners, cache=reference_features)
        if len(extra):
            h_, w_ = ref_g.shape
            b = p.lk_window_px  # a window that reaches the frame edge sees content the other image lacks
            keep = (extra[:, 0] > b) & (extra[:, 1] > b) & (extra[:, 0] < w_ - 1 - b) & (extra[:, 1] < h_ - 1 - b)
            # corners sit on pixel centres: a random sub-pixel offset keeps LK's interpolation bias, which
            # depends on the sub-pixel phase, from adding up coherently over thousands of points
            jitter = gen.uniform(-0.5, 0.5, size=(int(keep.sum()), 2))
            start = np.vstack([uv_ref, extra[keep] + jitter])
        # predict where each reference point lies in the image, then re-measure it at full resolution
        ur = _undistorted_px(camera_model, start)
        pred_u = _transform(ur, np.linalg.inv(coarse.homography))
        pred = _distorted_from_undistorted(camera_model, pred_u)
        if not distorted and _needs_warp(coarse.homography, start, p.lk_window_px):
            tracked, ok = _lk_through_warp(ref_g, img_g, start, coarse.homography, p)
        elif len(start) * (p.lk_window_px + 24) ** 2 < ref_g.size:  # the atlas is smaller than the frame
            tracked, ok = lk_refine_patches(ref_g, img_g, start, pred, p.lk_window_px, p.lk_fb_error_px,
                                            p.lk_normalise)
        else:
            tracked, ok = lk_refine(ref_g, img_g, start, pred, p.lk_window_px, p.lk_fb_error_px, p.lk_normalise)
        if ok.sum() >= p.min_inliers:
            uv_ref, uv_img = start[ok], tracked[ok]
            thr = p.fine_threshold_px
    fine = _fit(camera_model, uv_ref, uv_img, model, thr, gen)
    if fine is None:
        return _rejected(model, _reject_reason(p, 0, 0.0, 0.0, condition), n_matches, last.scale, frame,
                         condition, 0, tried)
    n_in = int(fine.inliers.sum())
    rms = float(np.sqrt(np.mean(fine.residuals_px**2))) if n_in else float("nan")
    cov = coverage_fraction(uv_ref[fine.inliers], reference.shape[:2], mask, p.coverage_grid)
    reason = _reject_reason(p, n_in, cov, rms, condition)
    sig = np.sqrt(np.clip(np.diag(fine.covariance)[:3], 0.0, None))
    sigma_deg = (float(np.degrees(sig[0])), float(np.degrees(sig[1])), float(np.degrees(sig[2])))
    return Stabilisation(
        verdict="rejected" if reason else "ok", reason=reason, model=model, homography=fine.homography,
        rotation=fine.rotation, rotation_deg=rotation_to_opk_deg(fine.rotation), rotation_sigma_deg=sigma_deg,
        focal_scale=fine.focal_scale, inliers=n_in, matches=n_matches, residual_px=rms, coverage=cov,
        detect_scale=last.scale, frame=frame, contrast_ratio=condition[0], brightness_ratio=condition[1],
        detect_scales_tried=tuple(t.scale for t in tried), coarse_inliers_tried=tuple(t.inliers for t in tried),
    )


def apply(image: NDArray[np.uint8], camera_model: CameraModel, result: Stabilisation,
          k_new: Array | None = None) -> NDArray[np.uint8]:
    """Resample an image to the reference attitude, undistorting in the same single remap."""
    if image.shape[:2] != (camera_model.height_px, camera_model.width_px):
        raise StabiliseInputError(
            f"image is {image.shape[1]}x{image.shape[0]} px, calibration {camera_model.width_px}x"
            f"{camera_model.height_px} px")
    maps = resample_maps(camera_model, result.homography, k_new)
    return remap(image, maps)


def focal_camera(width_px: int, height_px: int, focal_px: float) -> CameraModel:
    """A distortion-free camera with the principal point at the image centre (for `--focal-px`)."""
    return CameraModel(width_px, height_px, focal_px, focal_px, (width_px - 1) / 2.0, (height_px - 1) / 2.0)
