"""Similarity of an image patch with every position of a search window: NCC, variance term, sub-pixel peaks.

R = rho + q Var (seed 000 eq. 12): rho is the normalised cross-correlation clipped to [0, 1]; Var is the
variance similarity 2 s1 s2 / (s1^2 + s2^2) of the two patches' standard deviations (1 when the texture
contrast agrees, towards 0 when one patch is flat or saturated), so q Var is in [0, q] and R in [0, 1 + q].
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def similarity_map(template: NDArray[np.float32], window: NDArray[np.float32], q: float) -> tuple[
        FloatArray, FloatArray]:
    """(R, rho) for every placement of template inside window (shape window - template + 1)."""
    rho = cv2.matchTemplate(window, template, cv2.TM_CCOEFF_NORMED).astype(np.float64)
    th, tw = template.shape
    s1 = float(template.std())
    mean = cv2.boxFilter(window, cv2.CV_64F, (tw, th), normalize=True, borderType=cv2.BORDER_CONSTANT)
    sq = cv2.boxFilter(window.astype(np.float64) ** 2, cv2.CV_64F, (tw, th), normalize=True,
                       borderType=cv2.BORDER_CONSTANT)
    var2 = np.maximum(sq - mean * mean, 0.0)
    oy, ox = th // 2, tw // 2
    s2 = np.sqrt(var2[oy : oy + rho.shape[0], ox : ox + rho.shape[1]])
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.where(s1 * s1 + s2 * s2 > 0, 2 * s1 * s2 / (s1 * s1 + s2 * s2), 0.0)
    rho = np.where(np.isfinite(rho), rho, -1.0)
    return np.clip(rho, 0.0, 1.0) + q * v, rho


def subpixel_peak(surface: FloatArray, row: int, col: int) -> tuple[float, float]:
    """Sub-pixel (col, row) of a peak by separable parabolas through the 3 x 3 neighbourhood."""
    h, w = surface.shape
    dc = dr = 0.0
    if 0 < col < w - 1:
        left, mid, right = surface[row, col - 1], surface[row, col], surface[row, col + 1]
        den = left - 2 * mid + right
        if den < 0:
            dc = float(np.clip(0.5 * (left - right) / den, -0.5, 0.5))
    if 0 < row < h - 1:
        up, mid, down = surface[row - 1, col], surface[row, col], surface[row + 1, col]
        den = up - 2 * mid + down
        if den < 0:
            dr = float(np.clip(0.5 * (up - down) / den, -0.5, 0.5))
    return col + dc, row + dr


def top_peaks(surface: FloatArray, n: int, min_separation_px: int = 2) -> list[tuple[int, int]]:
    """(row, col) of up to n strongest local maxima (3 x 3), at least min_separation_px apart.

    Only finite values are maxima: a caller blanks placements that must never be candidates with -inf.
    """
    h, w = surface.shape
    padded = np.pad(surface, 1, constant_values=-np.inf)
    is_max = np.isfinite(surface)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                is_max &= surface >= padded[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
    rows, cols = np.nonzero(is_max)
    order = np.argsort(-surface[rows, cols], kind="stable")
    out: list[tuple[int, int]] = []
    for i in order:
        r, c = int(rows[i]), int(cols[i])
        if all(max(abs(r - r2), abs(c - c2)) >= min_separation_px for r2, c2 in out):
            out.append((r, c))
            if len(out) == n:
                break
    return out


def refine_translation(template: NDArray[np.float32], image: NDArray[np.float32], col: float, row: float,
                       iterations: int = 12, tolerance_px: float = 0.002) -> tuple[float, float, bool]:
    """Sub-pixel (col, row) of the template centre in image by Lucas-Kanade on brightness-normalised patches.

    Starts from a correlation peak; each step solves the linearised least-squares translation (inverse
    compositional: template gradients fixed). Returns the start when it does not converge within 1 px.
    """
    th, tw = template.shape
    t = (template - template.mean()) / max(float(template.std()), 1e-6)
    gy, gx = np.gradient(t.astype(np.float64))
    jac = np.stack([gx.ravel(), gy.ravel()], axis=1)
    hess = jac.T @ jac
    if np.linalg.cond(hess) > 1e6:
        return col, row, False
    hinv = np.linalg.inv(hess)
    c, r = col, row
    for _ in range(iterations):
        patch = cv2.getRectSubPix(image, (tw, th), (c, r)).astype(np.float64)
        s = float(patch.std())
        if s <= 1e-9:
            return col, row, False
        err = (patch - patch.mean()) / s - t
        dp = hinv @ (jac.T @ err.ravel())
        c, r = c - float(dp[0]), r - float(dp[1])
        if abs(c - col) > 1.0 or abs(r - row) > 1.0:
            return col, row, False
        if float(np.hypot(dp[0], dp[1])) < tolerance_px:
            return c, r, True
    return c, r, True
