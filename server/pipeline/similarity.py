"""Similarity of an image patch with every position of a search window: NCC, variance term, sub-pixel peaks.

R = rho + q Var (seed 000 eq. 12): rho is the normalised cross-correlation clipped to [0, 1]; Var is the
variance similarity 2 s1 s2 / (s1^2 + s2^2) of the two patches' standard deviations (1 when the texture
contrast agrees, towards 0 when one patch is flat or saturated), so q Var is in [0, q] and R in [0, 1 + q].
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
PATCH_BLOCK = 2048  # patches per block of sample_patches' windows: its (block, h, w) arrays stay in the caches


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


def subpixel_peak(surface: NDArray[Any], row: int, col: int) -> tuple[float, float]:
    """Sub-pixel (col, row) of a peak by separable parabolas through the 3 x 3 neighbourhood.

    The five values are taken as Python floats (float64, exact for float32 surfaces too): called once per chip,
    numpy's scalar arithmetic and np.clip cost more than the parabolas themselves.
    """
    h, w = surface.shape
    dc = dr = 0.0
    mid = float(surface[row, col])
    if 0 < col < w - 1:
        left, right = float(surface[row, col - 1]), float(surface[row, col + 1])
        den = left - 2 * mid + right
        if den < 0:
            dc = min(max(0.5 * (left - right) / den, -0.5), 0.5)
    if 0 < row < h - 1:
        up, down = float(surface[row - 1, col]), float(surface[row + 1, col])
        den = up - 2 * mid + down
        if den < 0:
            dr = min(max(0.5 * (up - down) / den, -0.5), 0.5)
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


def _patch_grid(cols: FloatArray, rows: FloatArray, shape: tuple[int, int], image_shape: tuple[int, ...]) -> tuple[
        FloatArray, FloatArray, NDArray[np.intp], NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]:
    """Per patch: column and row fractions (N, 1, w), (N, h, 1) and the clamped neighbour indices xa, xb, ya, yb."""
    th, tw = shape
    ih, iw = image_shape
    x = cols[:, None] - (tw - 1) * 0.5 + np.arange(tw)[None, :]
    y = rows[:, None] - (th - 1) * 0.5 + np.arange(th)[None, :]
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None, :], (y - y0)[:, :, None]
    xa, xb = np.clip(x0, 0, iw - 1).astype(np.intp), np.clip(x0 + 1, 0, iw - 1).astype(np.intp)
    ya, yb = np.clip(y0, 0, ih - 1).astype(np.intp), np.clip(y0 + 1, 0, ih - 1).astype(np.intp)
    return fx, fy, xa, xb, ya, yb


def _sample_gathered(flat: FloatArray, iw: int, fx: FloatArray, fy: FloatArray, xa: NDArray[np.intp],
                     xb: NDArray[np.intp], ya: NDArray[np.intp], yb: NDArray[np.intp]) -> FloatArray:
    """The bilinear patches by four gathers: any neighbour indices (clamped at the image's borders)."""
    ya_, yb_ = ya[:, :, None] * iw, yb[:, :, None] * iw
    xa_, xb_ = xa[:, None, :], xb[:, None, :]
    top = flat.take(ya_ + xa_) * (1 - fx) + flat.take(ya_ + xb_) * fx
    bottom = flat.take(yb_ + xa_) * (1 - fx) + flat.take(yb_ + xb_) * fx
    return np.asarray(top * (1 - fy) + bottom * fy, dtype=np.float64)


def sample_patches(image: NDArray[np.floating[Any]], cols: FloatArray, rows: FloatArray, shape: tuple[int, int],
                   ) -> FloatArray:
    """(N, h, w) bilinear patches of image centred on (cols, rows), borders replicated (cv2.getRectSubPix).

    Patches whose neighbour rows and columns are consecutive (all but those at the image's borders) take one
    (h + 1, w + 1) window each and interpolate its h + 1 rows once, a row serving as the bottom of one output
    row and the top of the next; the others take four gathers. Both do the same arithmetic on the same values
    (the same result to the bit), the first with a third of the memory traffic.
    """
    th, tw = shape
    iw = image.shape[1]
    fx, fy, xa, xb, ya, yb = _patch_grid(cols, rows, shape, image.shape)
    image64 = np.ascontiguousarray(image, dtype=np.float64)
    flat = image64.ravel()  # flat takes: faster than 2-D fancy indexing
    regular = (np.all(xa == xa[:, :1] + np.arange(tw), axis=1) & np.all(xb == xa + 1, axis=1)
               & np.all(ya == ya[:, :1] + np.arange(th), axis=1) & np.all(yb == ya + 1, axis=1))
    if not regular.any():
        return _sample_gathered(flat, iw, fx, fy, xa, xb, ya, yb)
    out = np.empty((len(cols), th, tw))
    fast = np.flatnonzero(regular)
    windows = np.lib.stride_tricks.sliding_window_view(image64, (th + 1, tw + 1))
    for i in range(0, len(fast), PATCH_BLOCK):
        pick = fast[i : i + PATCH_BLOCK]
        win = windows[ya[pick, 0], xa[pick, 0]]  # (n, h + 1, w + 1)
        fxp, fyp = fx[pick], fy[pick]
        rows_h = win[:, :, :tw] * (1 - fxp) + win[:, :, 1:] * fxp  # each window row interpolated once
        out[pick] = rows_h[:, :th] * (1 - fyp) + rows_h[:, 1:] * fyp
    rest = np.flatnonzero(~regular)
    if rest.size:
        out[rest] = _sample_gathered(flat, iw, fx[rest], fy[rest], xa[rest], xb[rest], ya[rest], yb[rest])
    return out


def refine_translations(templates: NDArray[np.float32], image: NDArray[np.float32], cols: FloatArray,
                        rows: FloatArray, iterations: int = 12, tolerance_px: float = 0.002,
                        ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """refine_translation for N templates (N, h, w) at once: (cols, rows, converged), same rules per template.

    The fast path of the area matcher (checked against refine_translation in the tests): every still
    moving template takes its Lucas-Kanade step together, patches sampled bilinearly in one gather.
    """
    n, th, tw = templates.shape
    col0, row0 = np.asarray(cols, dtype=np.float64), np.asarray(rows, dtype=np.float64)
    out_c, out_r, ok = col0.copy(), row0.copy(), np.zeros(n, dtype=bool)
    if n == 0:
        return out_c, out_r, ok
    t = templates.astype(np.float64)
    t = (t - t.mean(axis=(1, 2), keepdims=True)) / np.maximum(
        templates.std(axis=(1, 2), dtype=np.float32).astype(np.float64), 1e-6)[:, None, None]
    gy, gx = np.gradient(t, axis=(1, 2))
    jac = np.stack([gx.reshape(n, -1), gy.reshape(n, -1)], axis=2)  # (N, h w, 2)
    hess = np.einsum("nki,nkj->nij", jac, jac)
    good = np.linalg.cond(hess) <= 1e6
    hinv = np.zeros_like(hess)
    hinv[good] = np.linalg.inv(hess[good])
    active = np.flatnonzero(good)
    c, r = col0.copy(), row0.copy()
    image64 = image.astype(np.float64)  # once, not in every step's sample_patches
    for _ in range(iterations):
        if active.size == 0:
            break
        patch = sample_patches(image64, c[active], r[active], (th, tw)).reshape(active.size, -1)
        sd = patch.std(axis=1)
        flat = sd <= 1e-9
        err = (patch - patch.mean(axis=1, keepdims=True)) / np.where(flat, 1.0, sd)[:, None] \
            - t[active].reshape(active.size, -1)
        dp = np.einsum("nij,nj->ni", hinv[active], np.einsum("nki,nk->ni", jac[active], err))
        nc, nr = c[active] - dp[:, 0], r[active] - dp[:, 1]
        off = (np.abs(nc - col0[active]) > 1.0) | (np.abs(nr - row0[active]) > 1.0)
        done = ~flat & ~off & (np.hypot(dp[:, 0], dp[:, 1]) < tolerance_px)
        c[active], r[active] = np.where(flat, c[active], nc), np.where(flat, r[active], nr)
        failed = flat | off
        c[active[failed]], r[active[failed]] = col0[active[failed]], row0[active[failed]]
        out_c[active[done]], out_r[active[done]] = c[active[done]], r[active[done]]
        ok[active[done]] = True
        active = active[~(failed | done)]
    # templates that used every step end where they are, as refine_translation
    out_c[active], out_r[active], ok[active] = c[active], r[active], True
    return out_c, out_r, ok
