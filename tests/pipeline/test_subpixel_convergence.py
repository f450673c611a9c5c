"""Sub-pixel refinement iterates to convergence: the surface does not depend on where the band starts."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from server.pipeline.subpixel import SubpixelParams, refine_disparity, refine_disparity_qc

# the quarter-scale twin's rectified geometry: f 1950 px, baseline 150 m, ground ~600 m away (d ~ 490 px);
# the synthetic pair carries the part of the disparity above D_OFFSET (a right image cropped by D_OFFSET px)
FOCAL_PX, BASELINE_M, D_OFFSET = 1950.0, 150.0, 470.0


def _slanted_pair(seed: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A textured pair of a slanted surface (disparity changing along x and y), with sensor noise."""
    h, w, pad = 120, 200, 40
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    true_d = (8.3 + 0.04 * xx + 0.06 * yy).astype(np.float32)
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (h, w + 2 * pad)).astype(np.float32), (0, 0), 1.2)
    left = cv2.remap(base, (xx + pad - true_d).astype(np.float32), yy, cv2.INTER_CUBIC)
    right = base[:, pad:pad + w]
    noisy = [np.clip(im, 0, 255).astype(np.uint8).astype(np.float32) + rng.normal(0, 2, (h, w)).astype(np.float32)
             for im in (left, right)]
    return noisy[0], noisy[1], true_d


def _depth_m(d: np.ndarray) -> np.ndarray:
    return FOCAL_PX * BASELINE_M / (D_OFFSET + d)


@pytest.mark.parametrize("offset_px", [0.75, 0.4])
def test_starts_differing_by_up_to_1_5_px_give_the_same_surface(offset_px: float) -> None:
    """Two bands starting 2 x offset apart (as the pyramid and the reference band do) -> surfaces within 0.5 cm.

    With a fixed 3 iterations (each clipped to 0.5 px) the two surfaces stayed ~4 cm apart along the ray.
    """
    left, right, true_d = _slanted_pair()
    inner = (slice(15, -15), slice(15, -15))
    low, s_low = refine_disparity(left, right, true_d - offset_px)
    high, s_high = refine_disparity(left, right, true_d + offset_px)
    both = np.isfinite(s_low) & np.isfinite(s_high)
    assert both[inner].mean() > 0.95
    diff_m = (_depth_m(low) - _depth_m(high))[inner][both[inner]]
    assert abs(float(np.median(diff_m))) < 0.005
    assert abs(float(np.mean(diff_m))) < 0.005
    assert float(np.quantile(np.abs(diff_m), 0.9)) < 0.02
    truth_m = (_depth_m(low) - _depth_m(true_d))[inner][both[inner]]
    assert abs(float(np.median(truth_m))) < 0.01  # and both are on the true surface


def test_iterations_stop_at_the_step_tolerance_and_report_it() -> None:
    left, right, true_d = _slanted_pair(seed=5)
    _, _, qc = refine_disparity_qc(left, right, true_d + 0.6)
    p = SubpixelParams()
    assert qc.chunks == 1 and qc.converged_fraction == 1.0
    assert 3 < qc.iterations_max < p.max_iterations
    assert 0.0 < qc.final_step_px < p.step_tol_px
    # a near-perfect start converges in fewer iterations; a capped run says it did not converge
    _, _, quick = refine_disparity_qc(left, right, true_d + 0.02)
    assert quick.iterations_max < qc.iterations_max
    _, _, capped = refine_disparity_qc(left, right, true_d + 0.6, SubpixelParams(max_iterations=2))
    assert capped.iterations_max == 2 and capped.converged_fraction == 0.0
    assert capped.final_step_px > p.step_tol_px
    with pytest.raises(ValueError, match="max_iterations 0"):
        refine_disparity_qc(left, right, true_d, SubpixelParams(max_iterations=0))
