"""Correspondences between two epochs' surface models (seed 000 sect. 3.1 (2)-(3), sect. 3.2 eqs. 16-17).

Harris features on the earlier orthoimage inside changed areas; for each, the n best similarity peaks
(R = rho + q Var, eq. 12) in a search window of the later orthoimage are its candidates; probability
relaxation with the cubic-surface terrain constraint picks one (eqs. 10-15); the 3D vector between the
feature on the earlier surface and the chosen point on the later surface is dF (eq. 16), |dF| (eq. 17).

Both epochs are grids on one plane (map view or slope frame: the caller resamples them onto one grid);
coordinates are (x, y) of the plane in metres and the height of the surface model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import maximum_filter

from server.pipeline.grid import BoolArray, FloatArray, GridGeometry, sample_bilinear
from server.pipeline.harris import HarrisParams, harris_features
from server.pipeline.relaxation import RelaxationParams, relax
from server.pipeline.similarity import refine_translation, similarity_map, subpixel_peak, top_peaks


@dataclass(frozen=True)
class EpochGrid:
    """One epoch on the common grid: surface height (m) and grey orthoimage, NaN = no data."""

    height: FloatArray
    ortho: FloatArray
    geometry: GridGeometry


@dataclass(frozen=True)
class MatchParams:
    """Correspondence settings; each value and why."""

    candidates: int = 5  # seed 000: "the closest 3 to 5 points"; 5 keeps the true one on repetitive texture
    template_half_px: int = 7  # 15 x 15 px: enough texture for a stable NCC, small against slope curvature
    max_displacement_m: float = 0.8  # search radius: above the largest move expected between epochs
    q: float = 0.5  # eq. 12 weight of the variance term: correlation dominates, contrast breaks ties
    min_rho: float = 0.3  # candidates below this correlation carry no information
    # ... and a weak one is not accepted as the match (an addition to the seed's residual test, as the area
    # matcher's IMCORR floor). Full-res twin, saxe: epoch 2's one gross error (1.2 m, uphill instead of down)
    # had rho 0.35, every other accepted vector of both epochs >= 0.66; 0.6 dropped 40 % of the (good) vectors
    # of a test pair with noise 0.7 x the texture's contrast, 0.5 drops 3-8 %
    accept_min_rho: float = 0.5
    min_separation_px: int = 2  # candidate peaks closer than 2 px are one peak
    harris: HarrisParams = field(default_factory=HarrisParams)
    relaxation: RelaxationParams = field(default_factory=RelaxationParams)


@dataclass(frozen=True)
class Vectors:
    """3D displacement vectors: start on the earlier surface, end on the later one (metres)."""

    start_m: FloatArray
    end_m: FloatArray
    quality: FloatArray  # similarity (R or rho) of the accepted match
    probability: FloatArray
    residual_m: FloatArray
    method: str
    stats: dict[str, float] = field(default_factory=dict)

    @property
    def delta_m(self) -> FloatArray:
        """dF = (X2 - X1, Y2 - Y1, Z2 - Z1), seed 000 eq. 16."""
        return np.asarray(self.end_m - self.start_m, dtype=np.float64)

    @property
    def magnitude_m(self) -> FloatArray:
        """|dF|, seed 000 eq. 17."""
        return np.asarray(np.linalg.norm(self.delta_m, axis=1), dtype=np.float64)

    def __len__(self) -> int:
        return int(self.start_m.shape[0])


def plane_xy(geometry: GridGeometry, cols: FloatArray, rows: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Plane coordinates (m) of fractional pixel positions (col, row), pixel centres at +0.5."""
    a, b, c, d, e, f = geometry.transform
    mx, my = geometry.metres_per_unit()
    x = (a * (cols + 0.5) + b * (rows + 0.5) + c) * mx
    y = (d * (cols + 0.5) + e * (rows + 0.5) + f) * my
    return np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)


PATCH_CHUNK = 2048  # patches per block of patch_height_changes: its (chunk, k, k) arrays stay in the caches


def _rows_median(dz: FloatArray) -> FloatArray:
    """np.nanmedian(dz, axis=1) to the bit, for rows holding at least one finite value.

    numpy takes rows this short through a masked sort (NaN last, the mean of the two middle values); rows
    without NaN need only their middle value, found by a partition (both middles are the same value).
    """
    out = np.empty(len(dz))
    k = dz.shape[1]
    full = np.isfinite(dz).all(axis=1)
    if full.any():
        mid = np.partition(dz[full], [(k - 1) // 2, k // 2], axis=1)
        out[full] = (mid[:, (k - 1) // 2] + mid[:, k // 2]) / 2.0
    if not full.all():
        out[~full] = np.nanmedian(dz[~full], axis=1)
    return out


def _patch_changes(h1: FloatArray, h2: FloatArray, cols: NDArray[np.int64], rows: NDArray[np.int64],
                   dcols: FloatArray, drows: FloatArray, off: NDArray[np.int64]) -> FloatArray:
    """One block of patch_height_changes: sample_bilinear's arithmetic, done separably.

    A patch's sample columns depend on the patch and the column only, its rows on the row only, so floors,
    fractions and bounds are (N, k) arrays and only the four gathers and the weighting are (N, k, k), in
    sample_bilinear's order of operations (the same values to the bit).
    """
    h, w = h2.shape
    k = off.size
    x = (cols[:, None] + off[None, :]).astype(np.float64) + dcols[:, None]
    y = (rows[:, None] + off[None, :]).astype(np.float64) + drows[:, None]
    c0, r0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fc, fr = x - c0, y - r0
    in_c = (c0 >= 0) & (c0 < w) & ((c0 + 1 < w) | (fc == 0))
    in_r = (r0 >= 0) & (r0 < h) & ((r0 + 1 < h) | (fr == 0))
    c0c, c1c = np.clip(c0, 0, w - 1), np.clip(c0 + 1, 0, w - 1)
    top, bottom = (np.clip(r0, 0, h - 1) * w)[:, :, None], (np.clip(r0 + 1, 0, h - 1) * w)[:, :, None]
    flat = np.ascontiguousarray(h2).ravel()
    v00, v01 = flat.take(top + c0c[:, None, :]), flat.take(top + c1c[:, None, :])
    v10, v11 = flat.take(bottom + c0c[:, None, :]), flat.take(bottom + c1c[:, None, :])
    fc3, fr3 = fc[:, None, :], fr[:, :, None]
    zc, zr = fc3 == 0, fr3 == 0
    with np.errstate(invalid="ignore"):
        if zc.any() or zr.any():  # a zero-weight neighbour must not spread its NaN (sample_bilinear's rule)
            v01 = np.where(zc, v00, v01)
            v10 = np.where(zr, v00, v10)
            v11 = np.where(zc | zr, np.where(zc, v10, v01), v11)
        z2 = v00 * (1 - fc3) * (1 - fr3) + v01 * fc3 * (1 - fr3) + v10 * (1 - fc3) * fr3 + v11 * fc3 * fr3
    inside = in_r[:, :, None] & in_c[:, None, :]
    if not inside.all():
        z2 = np.where(inside, z2, np.nan)
    z1 = np.ascontiguousarray(h1).ravel().take((rows[:, None] + off[None, :])[:, :, None] * h1.shape[1]
                                               + (cols[:, None] + off[None, :])[:, None, :])
    dz = (z2 - z1).reshape(len(rows), k * k)
    enough = np.isfinite(dz).sum(axis=1) * 2 >= k * k
    out = np.full(len(rows), np.nan)
    if enough.any():
        out[enough] = _rows_median(dz[enough])
    return out


def patch_height_changes(h1: FloatArray, h2: FloatArray, cols: NDArray[np.int64], rows: NDArray[np.int64],
                         dcols: FloatArray, drows: FloatArray, half_px: int) -> FloatArray:
    """patch_height_change for N patches at once (checked against it in the tests), in blocks of PATCH_CHUNK."""
    if len(rows) == 0:
        return np.zeros(0)
    off = np.arange(-half_px, half_px + 1)
    cols, rows = np.asarray(cols, np.int64), np.asarray(rows, np.int64)
    dcols, drows = np.asarray(dcols, np.float64), np.asarray(drows, np.float64)
    out = np.full(len(rows), np.nan)
    # a patch moved by a non-finite shift samples nothing (sample_bilinear's NaN outside the grid)
    good = np.flatnonzero(np.isfinite(dcols) & np.isfinite(drows))
    for i in range(0, len(good), PATCH_CHUNK):
        pick = good[i : i + PATCH_CHUNK]
        out[pick] = _patch_changes(h1, h2, cols[pick], rows[pick], dcols[pick], drows[pick], off)
    return out


def _grey32(image: FloatArray) -> NDArray[np.float32]:
    fill = float(np.nanmean(image)) if np.isfinite(image).any() else 0.0
    return np.where(np.isfinite(image), image, fill).astype(np.float32)


def patch_height_change(h1: FloatArray, h2: FloatArray, col: int, row: int, dcol: float, drow: float,
                        half_px: int) -> float:
    """Median of h2(q + d) - h1(q) over the (2 half + 1)^2 patch around (col, row): the vertical part of a
    patch's move, robust to the height noise of single cells (NaN when fewer than half the cells have data)."""
    rr, cc = np.mgrid[row - half_px : row + half_px + 1, col - half_px : col + half_px + 1]
    z1 = h1[rr, cc].ravel()
    z2 = sample_bilinear(h2, (cc + dcol).ravel().astype(np.float64), (rr + drow).ravel().astype(np.float64))
    dz = z2 - z1
    dz = dz[np.isfinite(dz)]
    return float(np.median(dz)) if dz.size * 2 >= rr.size else float("nan")


def find_candidates(earlier: EpochGrid, later: EpochGrid, features: NDArray[np.int64], params: MatchParams,
                    ) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray, FloatArray]:
    """Per feature: start (F, 3), candidate disparities (F, n, 3), similarity R (F, n), valid, rho (F, n)."""
    n = params.candidates
    hw = params.template_half_px
    px_w, px_h = earlier.geometry.pixel_size_m()
    s = math.ceil(params.max_displacement_m / min(px_w, px_h)) + 1
    i1, i2 = _grey32(earlier.ortho), _grey32(later.ortho)
    nan1, nan2 = ~np.isfinite(earlier.ortho), ~np.isfinite(later.ortho)
    f = len(features)
    disp = np.zeros((f, n, 3))
    sim = np.zeros((f, n))
    rho_out = np.zeros((f, n))
    valid = np.zeros((f, n), dtype=bool)
    cols = features[:, 0].astype(np.float64)
    rows = features[:, 1].astype(np.float64)
    x1, y1 = plane_xy(earlier.geometry, cols, rows)
    z1 = earlier.height[features[:, 1], features[:, 0]] if f else np.zeros(0)
    start = np.column_stack([x1, y1, z1])
    found: list[tuple[int, int, int, int, float, float, float, float]] = []  # (i, j, col, row, dc, dr, R, rho)
    for i, (c, r) in enumerate(features):
        if not np.isfinite(z1[i]) or nan1[r - hw : r + hw + 1, c - hw : c + hw + 1].any():
            continue
        tpl = i1[r - hw : r + hw + 1, c - hw : c + hw + 1]
        if tpl.std() <= 0:
            continue
        r0, c0 = r - hw - s, c - hw - s
        win = i2[r0 : r + hw + s + 1, c0 : c + hw + s + 1]
        if win.shape != (2 * (hw + s) + 1, 2 * (hw + s) + 1) or r0 < 0 or c0 < 0:
            continue
        big, rho = similarity_map(tpl, win, params.q)
        bad = nan2[r0 : r + hw + s + 1, c0 : c + hw + s + 1]
        if bad.any():  # a placement touching no-data is not a candidate (top_peaks skips -inf)
            touched = maximum_filter(bad.astype(np.uint8), size=2 * hw + 1)[hw:-hw, hw:-hw] > 0
            big = np.where(touched, -np.inf, big)
        for j, (pr, pc) in enumerate(top_peaks(big, n, params.min_separation_px)):
            if rho[pr, pc] < params.min_rho:
                continue
            sc, sr = subpixel_peak(rho, pr, pc)
            fc, fr, _ = refine_translation(tpl, i2, c + sc - s, r + sr - s)  # parabola -> Lucas-Kanade
            found.append((i, j, int(c), int(r), fc - c, fr - r, float(big[pr, pc]), float(rho[pr, pc])))
    if found:  # the candidates' heights and plane positions for all at once (the same values, one by one)
        fi, fj, fc_, fr_ = (np.array([cand[k] for cand in found], dtype=np.int64) for k in range(4))
        dc_, dr_, big_, rho_ = (np.array([cand[k] for cand in found], dtype=np.float64) for k in range(4, 8))
        dz = patch_height_changes(earlier.height, later.height, fc_, fr_, dc_, dr_, hw)
        x2, y2 = plane_xy(later.geometry, fc_ + dc_, fr_ + dr_)
        ok = np.isfinite(dz)
        fi, fj = fi[ok], fj[ok]
        disp[fi, fj] = np.column_stack([x2[ok] - x1[fi], y2[ok] - y1[fi], dz[ok]])
        sim[fi, fj], rho_out[fi, fj], valid[fi, fj] = big_[ok], rho_[ok], True
    return start, disp, sim, valid, rho_out


def match_correspondences(earlier: EpochGrid, later: EpochGrid, changed: BoolArray | None,
                          params: MatchParams | None = None) -> Vectors:
    """Harris + candidates + relaxation: accepted 3D vectors from earlier to later inside changed cells."""
    p = params or MatchParams()
    if earlier.height.shape != later.height.shape or earlier.ortho.shape != earlier.height.shape:
        raise ValueError("both epochs must be on one grid (height and ortho of equal shape)")
    px = min(earlier.geometry.pixel_size_m())
    border = p.template_half_px + math.ceil(p.max_displacement_m / px) + 2
    hp = HarrisParams(**{**p.harris.__dict__, "border_px": max(border, p.harris.border_px)})
    features = harris_features(earlier.ortho, changed, hp)
    start, disp, sim, valid, rho = find_candidates(earlier, later, features, p)
    res = relax(start, disp, sim, valid, p.relaxation)
    rho_best = rho[np.arange(len(features)), np.maximum(res.best, 0)]
    weak = res.accepted & (rho_best < p.accept_min_rho)
    ok = res.accepted & ~weak
    idx = np.nonzero(ok)[0]
    best = res.best[idx]
    end = start[idx] + disp[idx, best]
    stats = {"features": float(len(features)), "with_candidates": float(np.count_nonzero(valid.any(axis=1))),
             "accepted": float(len(idx)), "weak_correlation_rejected": float(np.count_nonzero(weak)),
             "iterations": float(res.iterations),
             "converged": float(res.converged)}
    return Vectors(start_m=start[idx], end_m=end, quality=sim[idx, best], probability=res.probability[idx, best],
                   residual_m=res.residual_m[idx, best], method="harris_relaxation_seed000", stats=stats)
