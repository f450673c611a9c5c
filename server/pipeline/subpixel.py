"""Sub-pixel disparity refinement by least-squares matching along the epipolar line.

SGBM's 1/16 px output is pixel-locked (biased towards integer disparities). Each pixel is refined with a
1-D least-squares match (Gruen's adaptive least-squares correlation reduced to a shift along x, with a
radiometric offset): in a window W around the pixel, with the right image resampled at x - d,

    r(x) = I_L(x) - I_R(x - d),   g(x) = dI_R/dx (x - d),
    delta = - sum_W (g - mean g)(r - mean r) / sum_W (g - mean g)^2,   d <- d + delta,

iterated a few times. The zero-mean sums make the estimate invariant to a brightness offset between the
images. The a-posteriori precision of the shift is sigma_d^2 = sigma_0^2 / sum_W (g - mean g)^2 with
sigma_0^2 the window's residual variance (standard least-squares error propagation); it is the matching
precision that triangulation propagates to object space.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class SubpixelParams:
    """Window and iteration settings of the least-squares refinement."""

    window_px: int = 7
    iterations: int = 3
    max_step_px: float = 1.0


def _box(img: F32, size: int) -> F32:
    return np.asarray(cv2.boxFilter(img, cv2.CV_32F, (size, size), normalize=True,
                                    borderType=cv2.BORDER_REFLECT), np.float32)


def refine_disparity(left: F32, right: F32, disparity_px: F32,
                     params: SubpixelParams = SubpixelParams()) -> tuple[F32, F32]:
    """Refine a left-image disparity (NaN = invalid) on grayscale float images; returns (disparity, sigma_px).

    Pixels whose refinement diverges (total change > max_step_px or flat texture) keep their input value and
    get sigma = NaN.
    """
    left = np.asarray(left, np.float32)
    right = np.asarray(right, np.float32)
    h, w = left.shape
    valid = np.isfinite(disparity_px)
    d0 = np.where(valid, disparity_px, 0.0).astype(np.float32)
    d = d0.copy()
    grad = np.asarray(cv2.Sobel(right, cv2.CV_32F, 1, 0, ksize=3, scale=0.125), np.float32)
    xs = np.broadcast_to(np.arange(w, dtype=np.float32)[None, :], (h, w))
    ys = np.ascontiguousarray(np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)))
    n = params.window_px
    sigma = np.full((h, w), np.nan, np.float32)
    ok = valid.copy()
    for _ in range(params.iterations):
        mapx = np.ascontiguousarray(xs - d)
        warped = np.asarray(cv2.remap(right, mapx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE),
                            np.float32)
        g = np.asarray(cv2.remap(grad, mapx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE), np.float32)
        r = left - warped
        mg, mr = _box(g, n), _box(r, n)
        sgg = _box(g * g, n) - mg * mg
        sgr = _box(g * r, n) - mg * mr
        srr = _box(r * r, n) - mr * mr
        with np.errstate(divide="ignore", invalid="ignore"):
            delta = np.where(sgg > 1e-6, -sgr / sgg, 0.0).astype(np.float32)
            # residual variance after the step, per pixel, scaled to the window's degrees of freedom
            dof = max(n * n - 2, 1)
            s0 = np.maximum(srr - sgr * sgr / np.where(sgg > 1e-6, sgg, np.inf), 0.0) * (n * n) / dof
            sigma = np.sqrt(s0 / (np.where(sgg > 1e-6, sgg, np.nan) * n * n)).astype(np.float32)
        delta = np.clip(delta, -0.5, 0.5)
        d = d + delta
        ok &= np.abs(d - d0) <= params.max_step_px
        ok &= sgg > 1e-6
    out = np.where(valid, np.where(ok, d, d0), np.nan).astype(np.float32)
    sigma = np.where(valid & ok, sigma, np.nan).astype(np.float32)
    return out, sigma


def refine_disparity_reference(left: F32, right: F32, disparity_px: F32,
                               params: SubpixelParams = SubpixelParams()) -> F32:
    """Plain per-pixel least-squares match (textbook form: the whole window warped by the centre's disparity).

    The fast path warps every window pixel by its own current disparity (a coupled, dense form); both agree
    where the disparity is locally constant, which is what the tests check.
    """
    h, w = left.shape
    half = params.window_px // 2
    out = np.full((h, w), np.nan, np.float32)
    grad = np.asarray(cv2.Sobel(np.asarray(right, np.float32), cv2.CV_32F, 1, 0, ksize=3, scale=0.125),
                      np.float32)

    def sample(img: F32, x: float, y: int) -> float:
        """Bicubic (Keys, a = -0.75 as OpenCV) interpolation along the row."""
        x0 = int(np.floor(x))
        t = x - x0
        total = 0.0
        for k in range(-1, 3):
            s = abs(t - k)
            wk = (1.25 * s - 2.25) * s * s + 1 if s <= 1 else ((-0.75 * s + 3.75) * s - 6) * s + 3
            total += wk * float(img[y, min(max(x0 + k, 0), w - 1)])
        return total

    for y in range(half, h - half):
        for x in range(half, w - half):
            d0 = float(disparity_px[y, x])
            if not np.isfinite(d0):
                continue
            d = d0
            good = True
            for _ in range(params.iterations):
                gs, rs = [], []
                for yy in range(y - half, y + half + 1):
                    for xx in range(x - half, x + half + 1):
                        gs.append(sample(grad, xx - d, yy))
                        rs.append(float(left[yy, xx]) - sample(right, xx - d, yy))
                g, r = np.array(gs), np.array(rs)
                g -= g.mean()
                r -= r.mean()
                sgg = float((g * g).mean())
                if sgg <= 1e-6:
                    good = False
                    break
                d += float(np.clip(-(g * r).mean() / sgg, -0.5, 0.5))
                if abs(d - d0) > params.max_step_px:
                    good = False
            out[y, x] = d if good else d0
    return out
