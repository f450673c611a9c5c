"""Sub-pixel refinement's Gaussian pre-filter: less interpolation bias, and a precision that stays calibrated."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from server.pipeline.subpixel import SubpixelParams, refine_disparity_qc

INNER = (slice(12, -12), slice(12, -12))


def _waves(h: int, w: int, d: float, seed: int, noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """An exactly shifted pair (left(x) = right(x - d)) of 60 plane waves up to 0.3 cycles / px, plus noise.

    Evaluated in closed form at both positions, so that the only interpolation is the matcher's own.
    """
    rng = np.random.default_rng(seed)
    n = 60
    fx, fy = rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n)
    phase = rng.uniform(0.0, 2.0 * np.pi, n)
    amp = rng.uniform(0.5, 1.0, n) * 60.0 / np.sqrt(n)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)

    def texture(x: np.ndarray) -> np.ndarray:
        return 128.0 + sum(amp[k] * np.cos(2.0 * np.pi * (fx[k] * x + fy[k] * yy) + phase[k]) for k in range(n))

    left, right = texture(xx - d), texture(xx)
    if noise:
        left = left + rng.normal(0.0, noise, left.shape)
        right = right + rng.normal(0.0, noise, right.shape)
    return left.astype(np.float32), right.astype(np.float32)


def _refine(left: np.ndarray, right: np.ndarray, d: float, prefilter: float,
            params: SubpixelParams | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    params = params or SubpixelParams()
    start = np.full(left.shape, round(d), np.float32)
    out, sigma, qc = refine_disparity_qc(left, right, start, replace(params, prefilter_sigma_px=prefilter))
    return out[INNER] - np.float32(d), sigma[INNER], qc.iterations_max


def test_fractional_shifts_are_unbiased_once_converged_and_the_prefilter_converges_sooner():
    """A 0.2 / 0.35 px fraction started at the integer: 3 fixed iterations left 0.04-0.07 px of it (what was taken
    for bicubic interpolation bias); iterated to convergence both are within 0.015 px, the filtered sooner."""
    fixed3 = SubpixelParams(max_iterations=3, step_tol_px=1e-12, restless_step_px=None)
    for frac in (0.2, 0.35):
        left, right = _waves(80, 120, 5.0 + frac, seed=3)
        plain, _, n_plain = _refine(left, right, 5.0 + frac, 0.0)
        filtered, _, n_filtered = _refine(left, right, 5.0 + frac, 0.5)
        early, _, _ = _refine(left, right, 5.0 + frac, 0.5, fixed3)
        assert np.isfinite(filtered).all() and np.isfinite(plain).all()
        assert abs(float(np.mean(early))) > 0.03  # the bias of stopping early
        assert abs(float(np.mean(filtered))) < 0.015 and abs(float(np.mean(plain))) < 0.015
        assert float(np.std(filtered)) <= 1.05 * float(np.std(plain))
        assert n_filtered < n_plain


def test_precision_is_that_of_the_original_images_with_the_prefilter():
    """The filter smooths the noise too; sigma must still describe the error, as it does without the filter."""
    left, right = _waves(120, 160, 6.5, seed=5, noise=2.0)  # half a pixel: no interpolation bias
    plain_err, plain_sigma, _ = _refine(left, right, 6.5, 0.0)
    err, sigma, _ = _refine(left, right, 6.5, 0.5)
    assert np.isfinite(sigma).mean() > 0.99
    spread = float(np.std(err[np.isfinite(sigma)]))
    assert 0.8 * spread < float(np.nanmedian(sigma)) < 1.6 * spread
    assert abs(float(np.nanmedian(sigma)) / float(np.nanmedian(plain_sigma)) - 1.0) < 0.1
    # iterated on, the unfiltered dense form lets some pixels wander (noise feeds back through its warp)
    assert spread < 1.2 * float(np.std(plain_err[np.isfinite(plain_sigma)]))
