"""Sub-pixel disparity refinement by least-squares matching along the epipolar line.

SGBM's 1/16 px output is pixel-locked (biased towards integer disparities). Each pixel p is refined by a
1-D least-squares match (Gruen's adaptive least-squares correlation reduced to a shift along x plus a
radiometric offset): over the window W(p), find d and c minimising

    sum_q w_q (I_L(x_q) - I_R(x_q - d) - c)^2.

Linearising I_R around each window pixel's current disparity d_q (the right image is resampled once per
iteration at x - d_q, giving W_q and its gradient g_q, residual r_q = I_L - W_q):

    e_q = rho_q + g_q d - c,   rho_q = r_q - g_q d_q   =>   d = -cov_w(g, rho) / var_w(g),

a closed form per pixel made of weighted window means (box filters), so one pass over the image per
iteration. Weights w_q are 0 on pixels without a disparity. The a-posteriori precision is
sigma_d^2 = s0^2 / sum_q w_q (g_q - mean g)^2, s0^2 the residual variance with n - 2 degrees of freedom
(standard least-squares error propagation); it is the matching precision that triangulation propagates.
Adaptive windows (shifted_windows): the windows centred half a window left, right, above and below a pixel
also predict its disparity through their fitted plane; next to a depth step, where the centred window mixes
two surfaces and diverges, a side window lying on one surface replaces it when its sigma is half as large.
Pre-filter (prefilter_sigma_px): the iterations run on both images smoothed by a small Gaussian, which
damps the frequencies that bicubic interpolation renders wrongly (the bias of sub-pixel image matching
that DIC practice removes this way; Pan, Xie and Wang 2013). The filter correlates neighbouring pixels'
noise, so the filtered residuals understate it (full-res twin: median sigma 0.079 against 0.102 px for
about the same error, NMAD of error / sigma 1.82 against 1.45); the precision is therefore evaluated once
more on the original images at the final disparities, which keeps its calibration (1.43 against 1.45).
Iterations (issue #29.1): each one is a Gauss-Newton step clipped to 0.5 px; they run until the step of the
chunk's pixels (its 90th percentile) falls below step_tol_px, at most max_iterations (optionally, pixels still
moving more than restless_step_px then are no measurement). A fixed 3 left part of the start's offset in the result:
the reference band (start at the reference's disparity) and the pyramid band gave surfaces 2-4 cm apart, and
the bias that the pre-filter seemed to remove was mostly that (0.2 px fraction from the integer start:
0.068 px left after 3 iterations, -0.009 px converged, with or without the filter; the filter now converges
in fewer iterations and keeps the unfiltered dense form's noise from feeding back through its own warp).
The image is processed in chunks, with window moments taken about each pixel and disparities relative to
the chunk's median, so that float32 window sums stay precise and memory stays bounded.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
STEP_QUANTILE = 0.9  # the step that decides convergence: ~1 % of the pixels (depth edges, occlusions, blank
# patches) keep oscillating whatever the count, while the other 99 % have long converged
HALO_ITERATIONS = 8  # chunks overlap by this many iterations' reach (a window's influence decays beyond)
SHIFT_GAIN = np.float32(0.5)  # a side window must halve sigma to replace the centred one (0.7: NMAD worse)


@dataclass(frozen=True)
class SubpixelParams:
    """Window and iteration settings of the least-squares refinement."""

    window_px: int = 7
    # iterations run until the step falls below step_tol_px (its STEP_QUANTILE over the chunk's pixels),
    # at most max_iterations: a fixed 3 left part of a biased start in the result (issue #29.1: the
    # reference band's surface 6-7 cm up-dip of the pyramid band's on an oblique slope)
    max_iterations: int = 15
    step_tol_px: float = 0.01
    # a pixel still moving this much at the last iteration has not converged: no measurement (None: keep it).
    # Off: at 0.1 px it cost Middlebury Cones 8 % of its points (coverage 0.826 -> 0.757, bad-1 3.04 -> 3.05 %)
    # and the flank twin 2.3 % (depth RMS 1.002 -> 0.990 m) for no accuracy that counts
    restless_step_px: float | None = None
    max_step_px: float = 1.0
    chunk_rows: int = 256
    chunk_cols: int = 512
    threads: int = 2
    affine: bool = True  # also estimate the disparity's slopes along x and y in the window
    shifted_windows: bool = True  # near depth edges, take the better of the windows beside the pixel
    # Gaussian pre-filter of both images for the iterations (Pan et al. 2013: it damps the high frequencies
    # whose bicubic interpolation error biases sub-pixel matching). Full-res twin, stable pair: difference
    # RMS 2.23 -> 2.13 cm, DEM 5.93 -> 5.72 cm RMS, depth NMAD 3.84 -> 3.76 cm; 0.7 px lost 4 % of the
    # differenced cells, 1.0 px was worse everywhere. 0 = off.
    prefilter_sigma_px: float = 0.5


@dataclass(frozen=True)
class RefineQC:
    """How the iterations ended: counts over the chunks, the last step (px), chunks that converged."""

    chunks: int
    iterations_max: int
    iterations_median: float
    final_step_px: float  # the largest chunk's STEP_QUANTILE step at its last iteration
    converged_fraction: float  # chunks whose step fell below the tolerance before max_iterations

    def as_dict(self) -> dict[str, float | int]:
        """JSON-ready numbers."""
        return dict(self.__dict__)


def _x_gradient(img: F32) -> F32:
    """Horizontal intensity gradient per pixel (Sobel, scaled to grey levels per pixel)."""
    return np.asarray(cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=0.125), np.float32)


def _prefiltered(img: F32, sigma_px: float) -> F32:
    """The picture smoothed by the pre-filter's Gaussian (float32)."""
    return np.asarray(cv2.GaussianBlur(np.asarray(img, np.float32), (0, 0), sigma_px), np.float32)


def _box(img: F32, size: int) -> F32:
    return np.asarray(cv2.boxFilter(img, cv2.CV_32F, (size, size), normalize=True,
                                    borderType=cv2.BORDER_REFLECT), np.float32)


def _solve3(s: list[list[F32]], b: list[F32]) -> tuple[F32, F32, F32, F32]:
    """Per-pixel 3x3 symmetric solve by Cramer's rule: (theta_0, theta_1, theta_2, (S^-1)_00)."""
    a00, a01, a02 = s[0]
    a11, a12, a22 = s[1][1], s[1][2], s[2][2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    good = np.abs(det) > 1e-6 * np.maximum(np.abs(a00 * a11 * a22), 1e-30)
    inv_det = np.where(good, 1.0 / np.where(good, det, 1.0), np.nan).astype(np.float32, copy=False)
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    t0 = (c00 * b[0] + c01 * b[1] + c02 * b[2]) * inv_det
    t1 = (c01 * b[0] + c11 * b[1] + c12 * b[2]) * inv_det
    t2 = (c02 * b[0] + c12 * b[1] + c22 * b[2]) * inv_det
    f32 = np.float32
    return (np.asarray(t0, f32), np.asarray(t1, f32), np.asarray(t2, f32), np.asarray(c00 * inv_det, f32))


def _from(a: F32, dy: int, dx: int, fill: float) -> F32:
    """out[y, x] = a[y + dy, x + dx] (fill outside)."""
    h, w = a.shape
    out = np.full_like(a, fill)
    out[max(0, -dy):h - max(0, dy), max(0, -dx):w - max(0, dx)] = a[max(0, dy):h + min(0, dy),
                                                                    max(0, dx):w + min(0, dx)]
    return out


_OFFSETS = ((0, -1), (0, 1), (-1, 0), (1, 0))  # the side windows, (row, col) in units of the shift


def _shifted_windows(d: F32, t1: F32, t2: F32, sigma: F32, good: NDArray[np.bool_],
                     shift: int) -> tuple[F32, F32, NDArray[np.bool_], NDArray[np.int8]]:
    """Adaptive windows: a pixel whose window straddles a depth edge takes a neighbour's window instead.

    The windows centred shift px left, right, above and below give the pixel's disparity through their
    own plane (d(q) - a ox - b oy); one replaces the centred solution when its precision is clearly better
    (sigma < 0.5 x), so that pixels next to occlusions and depth steps are measured from the side they
    belong to instead of being blurred or lost (full-res twin: points off by > 0.2 m 4.5 -> 3.5 %).
    Returns (d, sigma, good, choice): choice is -1 for the centred window, else the index in _OFFSETS.
    """
    own = np.where(good, sigma, np.inf).astype(np.float32, copy=False)
    best = own.copy()
    d_out, s_out, g_out = d.copy(), sigma.copy(), good.copy()
    choice = np.full(d.shape, -1, np.int8)
    h, w = d.shape
    for k, (ry, rx) in enumerate(_OFFSETS):
        oy, ox = ry * shift, rx * shift
        # pixel (y, x) against the window at (y + oy, x + ox): only where both lie in the chunk (beyond it the
        # side window's sigma counts as infinite, never better), on views instead of shifted copies
        at = (slice(max(0, -oy), h - max(0, oy)), slice(max(0, -ox), w - max(0, ox)))
        src = (slice(max(0, oy), h + min(0, oy)), slice(max(0, ox), w + min(0, ox)))
        cs = own[src]
        better = cs < SHIFT_GAIN * best[at]
        if not better.any():
            continue
        plane = d[src] - t1[src] * np.float32(ox) if ox else d[src] - t2[src] * np.float32(oy)
        np.copyto(d_out[at], plane, where=better)
        np.copyto(s_out[at], cs, where=better)
        np.copyto(best[at], cs, where=better)
        choice[at][better] = k
        g_out[at] |= better
    return d_out, s_out, g_out, choice


def _chosen_sigma(sigma: F32, good: NDArray[np.bool_], choice: NDArray[np.int8], shift: int) -> F32:
    """Each pixel's precision from the window it was measured with (choice from _shifted_windows)."""
    own = np.where(good, sigma, np.nan).astype(np.float32)
    out = own.copy()
    for k, (ry, rx) in enumerate(_OFFSETS):
        sel = choice == k
        if sel.any():
            np.copyto(out, _from(own, ry * shift, rx * shift, np.nan), where=sel)
    return out


@dataclass
class _Window:
    """One chunk's fixed inputs of the window solution: the weights, the window's size and, from them once
    rather than every iteration, the weight sums, their inverse, the counts and the degrees of freedom."""

    wgt: F32
    n: int
    affine: bool
    wsum: F32 = field(init=False)
    inv: F32 = field(init=False)
    count: F32 = field(init=False)
    dof: F32 = field(init=False)

    def __post_init__(self) -> None:
        self.wsum = _box(self.wgt, self.n)
        with np.errstate(divide="ignore"):
            self.inv = np.where(self.wsum > 0, 1.0 / self.wsum, 0.0).astype(np.float32)
        self.count = self.wsum * np.float32(self.n * self.n)
        self.dof = np.maximum(self.count - np.float32(4.0 if self.affine else 2.0), 1.0)


def _moment(img: F32, n: int, px: int, py: int) -> F32:
    """Window mean of img (x_q - x_p)^px (y_q - y_p)^py about each pixel (one separable filter)."""
    u = np.arange(n, dtype=np.float32) - np.float32(n // 2)
    kx, ky = (u ** k / np.float32(n) for k in (px, py))
    return np.asarray(cv2.sepFilter2D(img, cv2.CV_32F, kx, ky, borderType=cv2.BORDER_REFLECT), np.float32)


def _solve_windows(left: F32, warped: F32, g: F32, d: F32, win: _Window) -> tuple[F32, F32, F32, F32,
                                                                                   NDArray[np.bool_]]:
    """Least-squares update of every pixel's window at the current disparities: (d_new, t1, t2, sigma, good)."""
    n = win.n
    rho = (left - warped) - g * d
    inv = win.inv
    with np.errstate(divide="ignore", invalid="ignore"):
        gw, rw = g * win.wgt, rho * win.wgt  # weights are 0 or 1: products of these are weighted too

        def mean(f: F32, px: int = 0, py: int = 0) -> F32:
            """Weighted window mean of f (x_q - x_p)^px (y_q - y_p)^py (f carries the weights)."""
            return (_box(f, n) if px == py == 0 else _moment(f, n, px, py)) * inv

        mu, mr = mean(gw), mean(rw)
        g2, gr = gw * g, gw * rho
        m1, r1 = mean(g2), mean(gr)
        suu = m1 - mu * mu
        sur = r1 - mu * mr
        srr = mean(rw * rho) - mr * mr
        count, dof = win.count, win.dof
        t1 = t2 = np.zeros_like(d)
        if win.affine:
            # the disparity may vary linearly inside the window (slanted surfaces): d + a (x_q - x_p) +
            # b (y_q - y_p); features g, g dx, g dy, centred on the window means (moments about the pixel,
            # which keeps float32 sums exact where chunk coordinates would cancel)
            fx, fy = mean(gw, 1, 0), mean(gw, 0, 1)
            s01 = mean(g2, 1, 0) - mu * fx
            s02 = mean(g2, 0, 1) - mu * fy
            s11 = mean(g2, 2, 0) - fx * fx
            s22 = mean(g2, 0, 2) - fy * fy
            s12 = mean(g2, 1, 1) - fx * fy
            b1 = mean(gr, 1, 0) - fx * mr
            b2 = mean(gr, 0, 1) - fy * mr
            t0, t1, t2, var_dd = _solve3([[suu, s01, s02], [s01, s11, s12], [s02, s12, s22]], [-sur, -b1, -b2])
            good = np.isfinite(t0) & (suu > 1e-6)
            d_new = np.where(good, t0, d)
            resid = srr + np.where(good, t0 * sur + t1 * b1 + t2 * b2, 0.0)
        else:
            good = suu > 1e-6
            d_new = np.where(good, -sur / np.where(good, suu, 1.0), d)
            resid = srr - sur * sur / np.where(good, suu, np.inf)
            var_dd = np.where(good, 1.0 / np.where(good, suu, 1.0), np.nan)
        s0 = np.maximum(resid, 0.0) * count / dof
        sigma = np.sqrt(s0 * var_dd / count).astype(np.float32, copy=False)
    return d_new.astype(np.float32, copy=False), t1, t2, sigma, good


def _warp(right: F32, grad: F32, mapx: F32, yv: F32) -> tuple[F32, F32]:
    """The right image and its x gradient resampled at the window pixels' current positions."""
    warped = np.asarray(cv2.remap(right, mapx, yv, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE), np.float32)
    g = np.asarray(cv2.remap(grad, mapx, yv, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE), np.float32)
    return warped, g


def _step_below(last: F32, ok: NDArray[np.bool_], tol_px: float) -> bool | None:
    """Whether the STEP_QUANTILE of the steps last[ok] is below tol_px, when counting steps decides it for sure.

    The quantile interpolates the sorted steps at ranks floor(q (n - 1)) and the next: it is below tol_px when
    more than that many steps are (a rank and a ulp of margin either way), and not when fewer are; counting costs
    a tenth of np.quantile's partition. None: too close to call, the caller takes np.quantile itself.
    """
    n = int(np.count_nonzero(ok))
    if n == 0:
        return True  # nothing moves: the step is 0
    lo = math.floor(STEP_QUANTILE * (n - 1))
    if np.count_nonzero(ok & (last < np.float64(tol_px * (1.0 - 1e-6)))) > min(lo + 1, n - 1) + 1:
        return True
    if np.count_nonzero(ok & (last < np.float64(tol_px * (1.0 + 1e-6)))) < lo - 1:
        return False
    return None


def _refine_chunk(left: F32, right: F32, grad: F32, d_in: F32, x0: int, p: SubpixelParams,
                  raw: tuple[F32, F32, F32] | None = None) -> tuple[F32, F32, int, float, bool]:
    """Refine one chunk: left/d_in are the chunk, right/grad the same rows at full width, x0 its first column.

    Disparities are taken relative to the chunk's median, so that float32 sums keep their precision.
    raw (left, right, grad before the pre-filter): the precision is evaluated on them at the final disparities.
    Iterates until the STEP_QUANTILE of the pixels' steps is below p.step_tol_px (or p.max_iterations); pixels
    still moving more than p.restless_step_px at the last iteration keep their start and no sigma. Returns
    (disparity, sigma, iterations, that last step in px, converged).
    """
    h, w = left.shape
    valid = np.isfinite(d_in)
    if not valid.any():
        return d_in.copy(), np.full((h, w), np.nan, np.float32), 0, 0.0, True
    d_ref = float(np.round(np.median(d_in[valid])))
    d0 = np.where(valid, d_in - d_ref, 0.0).astype(np.float32)
    d = d0.copy()
    xs = np.ascontiguousarray(np.broadcast_to(np.arange(w, dtype=np.float32)[None, :], (h, w)))
    yv = np.ascontiguousarray(np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)))
    win = _Window(valid.astype(np.float32), p.window_px, p.affine)
    x_abs = xs + np.float32(x0 - d_ref)
    shift = p.window_px // 2
    adaptive = p.affine and p.shifted_windows
    ok = valid.copy()
    sigma = np.full((h, w), np.nan, np.float32)
    choice = np.full((h, w), -1, np.int8)
    iterations, step, converged = 0, float("inf"), False
    last = np.zeros((h, w), np.float32)
    while iterations < p.max_iterations:
        iterations += 1
        warped, g = _warp(right, grad, x_abs - d, yv)
        d_new, t1, t2, sigma, good = _solve_windows(left, warped, g, d, win)
        if adaptive:
            d_new, sigma, good, choice = _shifted_windows(d_new, t1, t2, sigma, good, shift)
        d_new = np.clip(d_new, d - 0.5, d + 0.5)
        ok &= good & (np.abs(d_new - d0) <= p.max_step_px)
        last = np.abs(d_new - d)
        d = np.where(ok, d_new, d0).astype(np.float32, copy=False)
        below = _step_below(last, ok, p.step_tol_px)
        if below is None or below or iterations == p.max_iterations:  # the step itself when it is reported
            moved = last[ok]
            step = float(np.quantile(moved, STEP_QUANTILE)) if moved.size else 0.0
            below = step < p.step_tol_px
        if below:
            converged = True
            break
    if p.restless_step_px is not None:
        ok &= ~(last > np.float32(p.restless_step_px))
    if raw is not None:
        # the pre-filter correlates the noise, so the filtered residuals understate it: the precision is
        # the least-squares one of the original images at the final disparities, from the same window
        warped, g = _warp(raw[1], raw[2], x_abs - d, yv)
        _, _, _, s_raw, g_raw = _solve_windows(raw[0], warped, g, d, win)
        sigma = _chosen_sigma(s_raw, g_raw, choice, shift) if adaptive else np.where(g_raw, s_raw, np.nan)
    out = np.where(valid, np.where(ok, d, d0) + np.float32(d_ref), np.nan).astype(np.float32)
    sig = np.where(valid & ok, sigma, np.nan).astype(np.float32)
    return out, sig, iterations, step, converged


def refine_disparity(left: F32, right: F32, disparity_px: F32, params: SubpixelParams = SubpixelParams(),
                     col0: int = 0) -> tuple[F32, F32]:
    """Refine a left-image disparity (NaN = invalid) on grayscale float images; returns (disparity, sigma_px).

    Pixels whose refinement diverges (total change > max_step_px or flat texture) keep their input value and
    get sigma = NaN. Works in chunks (with a halo covering the iterations' reach) to bound memory. left (and
    the disparity) may be a window of columns starting at right's column col0, with the same rows.
    """
    d, sigma, _ = refine_disparity_qc(left, right, disparity_px, params, col0)
    return d, sigma


def refine_disparity_qc(left: F32, right: F32, disparity_px: F32, params: SubpixelParams = SubpixelParams(),
                        col0: int = 0) -> tuple[F32, F32, RefineQC]:
    """refine_disparity with how its iterations ended (RefineQC: iteration counts, final step, convergence)."""
    left = np.asarray(left, np.float32)
    right = np.asarray(right, np.float32)
    h, w = left.shape
    if right.shape[0] != h or right.shape[1] < col0 + w:
        raise ValueError(f"left {left.shape} and right {right.shape} do not share rows (col0 {col0})")
    if params.max_iterations < 1 or not params.step_tol_px > 0:
        raise ValueError(f"max_iterations {params.max_iterations} must be >= 1 and step_tol_px "
                         f"{params.step_tol_px} > 0")
    grad = _x_gradient(right)
    raw: tuple[F32, F32, F32] | None = None
    if params.prefilter_sigma_px > 0:
        raw = (left, right, grad)
        left, right = _prefiltered(left, params.prefilter_sigma_px), _prefiltered(right, params.prefilter_sigma_px)
        grad = _x_gradient(right)
    out = np.full((h, w), np.nan, np.float32)
    sigma = np.full((h, w), np.nan, np.float32)
    halo = (params.window_px // 2 + 1) * min(params.max_iterations, HALO_ITERATIONS)
    jobs = []
    for r0 in range(0, h, params.chunk_rows):
        r1 = min(h, r0 + params.chunk_rows)
        a0, a1 = max(0, r0 - halo), min(h, r1 + halo)
        for c0 in range(0, w, params.chunk_cols):
            c1 = min(w, c0 + params.chunk_cols)
            if not np.isfinite(disparity_px[r0:r1, c0:c1]).any():
                continue  # nothing to refine: the outputs stay NaN
            b0, b1 = max(0, c0 - halo), min(w, c1 + halo)
            jobs.append((r0, r1, a0, a1, c0, c1, b0, b1))

    def work(job: tuple[int, ...]) -> tuple[int, float, bool]:
        r0, r1, a0, a1, c0, c1, b0, b1 = job
        chunk_raw = None if raw is None else (raw[0][a0:a1, b0:b1], raw[1][a0:a1], raw[2][a0:a1])
        d, s, its, step, conv = _refine_chunk(left[a0:a1, b0:b1], right[a0:a1], grad[a0:a1],
                                              disparity_px[a0:a1, b0:b1], b0 + col0, params, chunk_raw)
        out[r0:r1, c0:c1] = d[r0 - a0:r1 - a0, c0 - b0:c1 - b0]
        sigma[r0:r1, c0:c1] = s[r0 - a0:r1 - a0, c0 - b0:c1 - b0]
        return its, step, conv

    # chunks write disjoint parts of the outputs; numpy and OpenCV release the GIL on large arrays
    with ThreadPoolExecutor(max_workers=max(1, params.threads)) as pool:
        ends = list(pool.map(work, jobs))
    qc = RefineQC(chunks=len(ends), iterations_max=max((e[0] for e in ends), default=0),
                  iterations_median=float(np.median([e[0] for e in ends])) if ends else 0.0,
                  final_step_px=max((e[1] for e in ends), default=0.0),
                  converged_fraction=float(np.mean([e[2] for e in ends])) if ends else 1.0)
    return out, sigma, qc


def refine_disparity_reference(left: F32, right: F32, disparity_px: F32,
                               params: SubpixelParams = SubpixelParams()) -> F32:
    """Plain per-pixel least-squares match (textbook form: the whole window warped by the centre's disparity).

    The fast path warps every window pixel by its own current disparity (a coupled, dense form); both agree
    where the disparity is locally constant, which is what the tests check.
    """
    h, w = left.shape
    half = params.window_px // 2
    if params.prefilter_sigma_px > 0:
        left, right = _prefiltered(left, params.prefilter_sigma_px), _prefiltered(right, params.prefilter_sigma_px)
    out = np.full((h, w), np.nan, np.float32)
    grad = _x_gradient(np.asarray(right, np.float32))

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
            for _ in range(params.max_iterations):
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
                step = float(np.clip(-(g * r).mean() / sgg, -0.5, 0.5))
                d += step
                if abs(d - d0) > params.max_step_px:
                    good = False
                if abs(step) < params.step_tol_px:
                    break
            out[y, x] = d if good else d0
    return out
