"""Gridding a point cloud into a surface model: per-cell height (robust plane), count, spread, precision, ortho.

The grid lives in a plane frame: the slope frame (seed 000 eqs. 1-3; height along Ze, cells in (Xe, Ye)),
which works on faces steeper than 45 degrees, or the world frame for a map-view export (height = Z).
Cell (row, col) covers a <= u < a + cell, b <= v < b + cell with u = u0 + col * cell and, for the slope frame,
v = v0 + row * cell (rows run down the dip, +Ye); for the map view rows run south (v = v_top - row * cell).

Per cell: the height at the cell centre from a robust plane fitted to the cell's points (height="plane",
the default), count, spread = NMAD = 1.4826 median |h - median|, precision, and the mean colour (orthoimage;
the stereo stage passes no colours and samples the picture at the cell centres instead, orthoimage.py).
The plane: points within max(3 spread, 2 cm) of the cell median (the median is robust to the vegetation and
gross errors that survive the filters) are fitted by least squares h = a + b du + c dv about the cell centre,
and a is the height; precision = median(sigma) sqrt((A^-1)_00), A the points' moment matrix (1/sqrt(count)
for evenly spread points). A median estimates the median of wherever the points happen to fall, so on a
sloping cell it moves when holes move between epochs; the plane's centre value does not (full-res twin,
stable pair: NMAD of the normal difference 2.16 -> 1.88 cm at 0.28 m cells, 1.90 -> 1.52 cm at 0.5 m; against
the truth NMAD 3.33 -> 3.16 cm). Cells with fewer than 6 inliers, or points bunched on one side (moment
determinant below 5 % of evenly spread points), keep the median (height="median" everywhere: precision
1.2533 median(sigma) / sqrt(count), the standard error of a median).
The plane also takes the points of the 8 neighbouring cells, weighted 0.15 (edge) and 0.0225 (corner): a
moving least-squares plane. A cell's own 16 pixels share most of their 7 px matching windows, so their errors
are nearly one error; the neighbours' are partly independent (full-res twin, stable pair: normal difference RMS
2.13 -> 1.70 cm, NMAD 1.73 -> 1.38 cm; weight 0.25 gave 1.58 cm but followed fine relief less, DEM against the
truth NMAD 4.18 against 3.89 cm at 0.15 and 3.41 cm with own points only). A neighbour whose centre lies more
than 4 robust scales off the cell's own plane is on other ground (a scarp, a boulder's edge) and is left out; a
cell without a plane of its own is judged the other way round, its points against the neighbour's plane (two
such cells against each other along the grid's median slope: a quarter of the cells at 21 MP have no plane).
Precision stays that of the cell's own points: with the neighbours' correlated errors it describes the
difference at NMAD(difference / precision) 1.02 on that pair, against 1.28 before with own points alone.
Everything is vectorised with sorts and bincounts; memory is O(points).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from shared.geometry.slope_frame import SlopeFrame

Array = NDArray[np.float64]
F32 = NDArray[np.float32]
NMAD_K = 1.4826
MEDIAN_SE_K = 1.2533
PLANE_MIN_POINTS = 6
PLANE_INLIER_K = 3.0  # inliers: within this many spreads (NMAD) of the cell median
PLANE_INLIER_MIN_M = 0.02
PLANE_MIN_DET = 0.05  # of an even spread's normalised moment determinant (1/144)
PLANE_CHUNK_POINTS = 1 << 20
GATE_K = 4.0  # a neighbour more than 4 robust scales off a cell's plane lies on other ground
NEIGHBOUR_WEIGHT = 0.15  # the plane also takes the 8 neighbours' points at 0.15 (edge) / 0.0225 (corner)


@dataclass(frozen=True)
class GridSpec:
    """Where a grid lies in its plane: first cell corner (u0, v0), cell size, shape, row direction."""

    u0_m: float
    v0_m: float
    cell_m: float
    rows: int
    cols: int
    rows_down_v: bool = True  # True: v grows with row (slope frame); False: v falls with row (map view)

    def cell_index(self, u: Array, v: Array) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """(row, col) of coordinates; outside cells are -1."""
        col = np.floor((u - self.u0_m) / self.cell_m).astype(np.int64)
        rowf = (v - self.v0_m) / self.cell_m if self.rows_down_v else (self.v0_m - v) / self.cell_m
        row = np.floor(rowf).astype(np.int64)
        bad = (col < 0) | (col >= self.cols) | (row < 0) | (row >= self.rows)
        col[bad] = -1
        row[bad] = -1
        return row, col

    def centres(self) -> tuple[Array, Array]:
        """u, v of every cell centre, (rows, cols) each."""
        cols = self.u0_m + (np.arange(self.cols) + 0.5) * self.cell_m
        step = self.cell_m if self.rows_down_v else -self.cell_m
        rows = self.v0_m + (np.arange(self.rows) + 0.5) * step
        uu, vv = np.meshgrid(cols, rows)
        return uu, vv

    def transform(self) -> tuple[float, float, float, float, float, float]:
        """GDAL-style affine (a, b, c, d, e, f): u = a col + b row + c, v = d col + e row + f (cell corners)."""
        e = self.cell_m if self.rows_down_v else -self.cell_m
        return (self.cell_m, 0.0, self.u0_m, 0.0, e, self.v0_m)


@dataclass(frozen=True)
class SurfaceGrid:
    """A gridded surface model and its QC layers (NaN / 0 where a cell has no point)."""

    spec: GridSpec
    frame: SlopeFrame | None  # None: map view in world coordinates
    height_m: F32
    count: NDArray[np.int32]
    spread_m: F32
    precision_m: F32
    ortho_rgb: NDArray[np.uint8]  # (rows, cols, 3)

    @property
    def coverage(self) -> float:
        """Fraction of cells holding at least one point."""
        return float((self.count > 0).mean())

    def cell_centres_world(self) -> tuple[Array, NDArray[np.bool_]]:
        """World coordinates (rows, cols, 3) of every cell centre at its height, and the valid mask."""
        uu, vv = self.spec.centres()
        hh = self.height_m.astype(np.float64)
        uvw = np.stack([uu, vv, hh], axis=-1)
        xyz = uvw if self.frame is None else self.frame.to_world(uvw)
        return xyz, np.isfinite(self.height_m)


def grid_spec_for(u: Array, v: Array, cell_m: float, rows_down_v: bool = True,
                  max_cells: int = 60_000_000) -> GridSpec:
    """The smallest grid (aligned to multiples of the cell size) holding all coordinates."""
    if not cell_m > 0:
        raise ValueError(f"cell size {cell_m} m must be positive")
    if len(u) == 0:
        raise ValueError("no points to grid")
    u0 = math.floor(float(u.min()) / cell_m) * cell_m
    u1 = math.ceil(float(u.max()) / cell_m + 1e-9) * cell_m
    cols = max(1, round((u1 - u0) / cell_m))
    if rows_down_v:
        v0 = math.floor(float(v.min()) / cell_m) * cell_m
        rows = max(1, round((math.ceil(float(v.max()) / cell_m + 1e-9) * cell_m - v0) / cell_m))
    else:
        v0 = math.ceil(float(v.max()) / cell_m + 1e-9) * cell_m
        rows = max(1, round((v0 - math.floor(float(v.min()) / cell_m) * cell_m) / cell_m))
    if rows * cols > max_cells:
        raise ValueError(f"grid of {rows} x {cols} cells at {cell_m} m is too large: points spread too far "
                         "(gross outliers?) or the cell is too small")
    return GridSpec(u0, v0, cell_m, rows, cols, rows_down_v)


def _group_median(keys: NDArray[np.int64], values: Array) -> tuple[NDArray[np.int64], Array, NDArray[np.int64]]:
    """Unique keys, the median of values per key and the count per key.

    One sort of a float64 composite key * span + (value - min) orders by key, then value (much faster than
    lexsort or an argsort and gathers); span exceeds the value range by 1, so key and value come back exactly
    from the sorted composite (the value to within ~2e-16 x key x span: 0.1 um for 5 M keys over 300 m).
    """
    vmin = float(values.min())
    span = float(values.max()) - vmin + 1.0
    comp = keys.astype(np.float64)
    comp *= span
    comp += values - vmin
    comp.sort(kind="quicksort")
    k = comp / span
    k += 0.5 / span
    np.floor(k, out=k)  # comp / span lies in [key, key + 1 - 1 / span]
    starts = np.flatnonzero(np.concatenate(([True], k[1:] != k[:-1])))
    counts = np.diff(np.append(starts, len(k)))
    uniq = k[starts].astype(np.int64)
    lo = starts + (counts - 1) // 2
    hi = starts + counts // 2
    vals_lo = comp[lo] - k[lo] * span + vmin  # the values back only where the medians need them
    vals_hi = comp[hi] - k[hi] * span + vmin
    return uniq, 0.5 * (vals_lo + vals_hi), counts


def to_frame(frame: SlopeFrame, xyz_m: Array) -> Array:
    """World points (N, 3) to slope coordinates, column by column (faster than a (N, 3) @ (3, 3) product).

    Each column is summed in place in the output (at 6 M points a temporary is 50 MB: fifteen of them and a
    column_stack copy cost 0.5 s), in the same order of operations. The output is column-major (an (N, 3) view
    of a (3, N) array): its columns, which is how the grid reads it, are contiguous.
    """
    a = frame.axes
    d = [xyz_m[:, i] - frame.origin_m[i] for i in range(3)]
    out = np.empty((3, len(xyz_m))).T
    tmp = np.empty(len(xyz_m))
    for r in range(3):
        col = out[:, r]
        np.multiply(a[r, 0], d[0], out=col)
        np.multiply(a[r, 1], d[1], out=tmp)
        col += tmp
        np.multiply(a[r, 2], d[2], out=tmp)
        col += tmp
    return out


def _with_neighbours(sums: Array, med: Array, plane: tuple[Array, Array, Array], spec: GridSpec,
                     weight: float) -> Array:
    """Each cell's nine moment sums plus its 8 neighbours' weighted by weight (edge) or weight^2 (corner).

    The neighbours' sums are moved to the cell's own centre and median: a point at du, dv, dh about the
    neighbour (dr, dc) is at du + dc, dv +- dr, dh + (med_neighbour - med_cell) about the cell. plane holds each
    cell's own centre height and slopes (per cell, NaN slopes: no plane of its own); a neighbour whose centre
    is more than GATE_K robust scales of that offset (over the grid, per direction) off the cell's plane
    lies on other ground, across a scarp or a boulder's edge, and is left out. A cell without a plane of its
    own (few or bunched points) is judged the other way round: its points' mean height against the neighbour's
    plane where they lie; two cells without planes against each other along the grid's median slope.
    """
    rows, cols = spec.rows, spec.cols
    own = sums.reshape(9, rows, cols)
    med_g = np.where(np.isfinite(med), med, 0.0).reshape(rows, cols)
    centre, slope_u, slope_v = (x.reshape(rows, cols) for x in plane)
    lone = ~np.isfinite(slope_u)
    with np.errstate(divide="ignore", invalid="ignore"):
        # a cell stands for its ground by a height at a position (cell units about its centre): its plane's
        # centre value, or without a plane its inliers' mean height at their mean position (on plane ground
        # the plane's height there); NaN for an empty cell
        pu = np.where(lone, own[1] / own[0], 0.0)
        pv = np.where(lone, own[2] / own[0], 0.0)
        level = np.where(lone, centre + own[6] / own[0], centre)
    ground_u, ground_v = (float(np.nanmedian(x)) if np.isfinite(x).any() else 0.0 for x in (slope_u, slope_v))
    # the slopes a pair is judged along: the cell's own; a cell without a plane takes the neighbour's, and two
    # without the grid's median (a lone neighbour's entry below stands for the median)
    judge_u = np.where(lone, ground_u, slope_u)
    judge_v = np.where(lone, ground_v, slope_v)
    total = own.copy()
    for dr, dc in ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)):
        t = (slice(max(-dr, 0), rows - max(dr, 0)), slice(max(-dc, 0), cols - max(dc, 0)))  # the cells ...
        n = (slice(max(dr, 0), rows - max(-dr, 0)), slice(max(dc, 0), cols - max(-dc, 0)))  # ... their neighbours
        a, b = float(dc), float(dr if spec.rows_down_v else -dr)
        with np.errstate(invalid="ignore"):
            # the neighbour's ground against the cell's plane; a cell without a plane against the neighbour's,
            # and two without against the grid's median slope
            du, dv = a + pu[n] - pu[t], b + pv[n] - pv[t]
            lone_t = lone[t]
            s_u = np.where(lone_t, judge_u[n], judge_u[t])
            s_v = np.where(lone_t, judge_v[n], judge_v[t])
            off = np.abs(level[n] - (level[t] + du * s_u + dv * s_v))
            # the scale from the cells with planes; every 4th offset is plenty for a median
            known = off[np.isfinite(off) & ~lone_t][::4]
            limit = max(GATE_K * NMAD_K * float(np.median(known)) if known.size else 0.0, PLANE_INLIER_MIN_M)
            w = np.where(off <= limit, weight ** (abs(dr) + abs(dc)), 0.0)
        o, tot = own[(slice(None), *n)], total[(slice(None), *t)]
        s0, su, sv, bh = (o[i] * w for i in (0, 1, 2, 6))  # the four sums the moves need; the rest added in place
        for i in (3, 4, 5, 7, 8):
            tot[i] += o[i] * w
        m = med_g[n] - med_g[t]
        su_moved, sv_moved = su + a * s0, sv + b * s0
        tot[0] += s0
        tot[1] += su_moved
        tot[2] += sv_moved
        tot[6] += bh + m * s0
        tot[7] += m * su_moved
        tot[8] += m * sv_moved
        if a:
            tot[3] += 2 * a * su + a * a * s0
            tot[4] += a * sv
            tot[7] += a * bh
        if b:
            tot[5] += 2 * b * sv + b * b * s0
            tot[4] += b * su
            tot[8] += b * bh
        if a and b:
            tot[4] += a * b * s0
    return total.reshape(9, -1)


def _solve_planes(sums: Array, slopes: bool = True) -> tuple[Array, Array | None, Array | None, Array,
                                                             NDArray[np.bool_]]:
    """Per cell: the plane h = a + b du + c dv (cell units; b, c only with slopes), (A^-1)_00, a sound fit."""
    s0, su, sv, suu, suv, svv, bh, buh, bvh = sums
    # the adjugate of [[s0, su, sv], [su, suu, suv], [sv, suv, svv]] (symmetric), applied to (bh, buh, bvh)
    c00 = suu * svv - suv * suv
    c01 = sv * suv - su * svv
    c02 = su * suv - sv * suu
    det = s0 * c00 + su * c01 + sv * c02
    fit = (s0 >= PLANE_MIN_POINTS) & (det > PLANE_MIN_DET * s0 ** 3 / 144.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (bh * c00 + buh * c01 + bvh * c02) / det
        if not slopes:
            return a, None, None, c00 / det, fit
        c12 = sv * su - s0 * suv
        b = (bh * c01 + buh * (s0 * svv - sv * sv) + bvh * c12) / det
        c = (bh * c02 + buh * c12 + bvh * (s0 * suu - su * su)) / det
        return a, b, c, c00 / det, fit


def _plane_centres(uvh_m: Array, row: NDArray[np.int64], col: NDArray[np.int64], inside: NDArray[np.bool_],
                   med: Array, spread: F32, spec: GridSpec, n_cells: int,
                   neighbour_weight: float) -> tuple[Array, Array, NDArray[np.bool_]]:
    """Per cell: the robust plane's height at the centre; (A^-1)_00 of the cell's own points and where their fit is
    sound (the precision's terms).

    The nine moment sums of the inliers are accumulated over chunks of points, so the extra memory is a few
    chunk-sized temporaries and nine per-cell sums (the two grids are built at once at 21 MP).
    """
    c = spec.cell_m
    inlier_m = np.maximum(PLANE_INLIER_K * spread, PLANE_INLIER_MIN_M)
    sums = np.zeros((9, n_cells))
    for a in range(0, len(row), PLANE_CHUNK_POINTS):
        b = a + PLANE_CHUNK_POINTS
        sel = inside[a:b]
        r, cc, pts = row[a:b], col[a:b], uvh_m[a:b]
        if not sel.all():
            r, cc, pts = r[sel], cc[sel], pts[sel]
        key = r * spec.cols + cc
        dh = pts[:, 2] - med[key]
        keep = np.abs(dh) <= inlier_m[key]
        key, r, cc, dh, pts = key[keep], r[keep], cc[keep], dh[keep], pts[keep]
        du = (pts[:, 0] - spec.u0_m) / c - cc - 0.5
        # dv along +v about the centre; v falls with row in a map view
        dv = (pts[:, 1] - spec.v0_m) / c + (-(r + 0.5) if spec.rows_down_v else r + 0.5)
        sums[0] += np.bincount(key, minlength=n_cells)
        for i, x in enumerate((du, dv, du * du, du * dv, dv * dv, dh, du * dh, dv * dh), start=1):
            sums[i] += np.bincount(key, weights=x, minlength=n_cells)
    a0, slope_u, slope_v, inv00, fit_own = _solve_planes(sums, slopes=neighbour_weight > 0)
    centre = np.where(fit_own, med + a0, med)
    if slope_u is not None and slope_v is not None:
        plane = (centre, np.where(fit_own, slope_u, np.nan), np.where(fit_own, slope_v, np.nan))
        del a0, slope_u, slope_v  # the grid stage's memory peak is here, in two threads
        pooled = _with_neighbours(sums, med, plane, spec, neighbour_weight)
        del plane
        a0, _, _, _, fit = _solve_planes(pooled, slopes=False)
        centre = np.where(fit, med + a0, centre)  # a pooled fit that is not sound keeps the cell's own
    return centre, np.where(fit_own, inv00, np.nan), fit_own


def grid_points(uvh_m: Array, sigma_m: F32, rgb: NDArray[np.uint8] | None, spec: GridSpec,
                frame: SlopeFrame | None, height_method: str = "plane",
                neighbour_weight: float = NEIGHBOUR_WEIGHT) -> SurfaceGrid:
    """Grid points already expressed in the grid's plane frame: columns (u, v, height)."""
    if height_method not in ("plane", "median"):
        raise ValueError(f"cell height method '{height_method}': expected 'plane' or 'median'")
    if not 0.0 <= neighbour_weight <= 1.0:
        raise ValueError(f"cell neighbour weight {neighbour_weight}: expected 0 (own points only) .. 1")
    row, col = spec.cell_index(uvh_m[:, 0], uvh_m[:, 1])
    inside = row >= 0
    key = (row * spec.cols + col)[inside]
    h = uvh_m[inside, 2]
    n_cells = spec.rows * spec.cols
    height = np.full(n_cells, np.nan, np.float32)
    count = np.zeros(n_cells, np.int32)
    spread = np.full(n_cells, np.nan, np.float32)
    precision = np.full(n_cells, np.nan, np.float32)
    ortho = np.zeros((n_cells, 3), np.uint8)
    if key.size:
        cells, med, counts = _group_median(key, h)
        height[cells] = med
        count[cells] = counts
        med_of_point = np.full(n_cells, np.nan)  # NaN where a cell is empty: its neighbours gate nothing on it
        med_of_point[cells] = med
        _, mad, _ = _group_median(key, np.abs(h - med_of_point[key]))
        spread[cells] = NMAD_K * mad
        _, sig_med, _ = _group_median(key, sigma_m[inside].astype(np.float64))
        precision[cells] = MEDIAN_SE_K * sig_med / np.sqrt(counts)
        if height_method == "plane":
            centre, inv00, fit_own = _plane_centres(uvh_m, row, col, inside, med_of_point, spread, spec, n_cells,
                                                    neighbour_weight)
            height[cells] = centre[cells]
            fit_c = fit_own[cells]
            precision[cells[fit_c]] = sig_med[fit_c] * np.sqrt(inv00[cells[fit_c]])
        if rgb is not None:  # None: the caller makes the orthoimage itself (orthoimage.py), left black here
            for ch in range(3):
                sums = np.bincount(key, weights=rgb[inside, ch].astype(np.float64), minlength=n_cells)
                ortho[cells, ch] = np.round(sums[cells] / counts).astype(np.uint8)
    shape = (spec.rows, spec.cols)
    return SurfaceGrid(spec, frame, height.reshape(shape), count.reshape(shape), spread.reshape(shape),
                       precision.reshape(shape), ortho.reshape((*shape, 3)))


def slope_surface(xyz_m: Array, sigma_m: F32, rgb: NDArray[np.uint8] | None, frame: SlopeFrame, cell_m: float,
                  spec: GridSpec | None = None, height_method: str = "plane",
                  neighbour_weight: float = NEIGHBOUR_WEIGHT) -> SurfaceGrid:
    """Surface model in the slope frame (height along Ze); spec fixes the grid (e.g. the reference's)."""
    uvw = to_frame(frame, xyz_m)
    spec = spec or grid_spec_for(uvw[:, 0], uvw[:, 1], cell_m, rows_down_v=True)
    return grid_points(uvw, sigma_m, rgb, spec, frame, height_method, neighbour_weight)


def map_view_surface(xyz_m: Array, sigma_m: F32, rgb: NDArray[np.uint8] | None, cell_m: float,
                     height_method: str = "plane", neighbour_weight: float = NEIGHBOUR_WEIGHT) -> SurfaceGrid:
    """Map-view surface model in world coordinates (north-up rows, height = Z)."""
    spec = grid_spec_for(xyz_m[:, 0], xyz_m[:, 1], cell_m, rows_down_v=False)
    return grid_points(np.asarray(xyz_m, float), sigma_m, rgb, spec, None, height_method, neighbour_weight)


def mesh_from_grid(surface: SurfaceGrid, max_step_cells: float = 3.0) -> tuple[Array, NDArray[np.uint8],
                                                                              NDArray[np.int32]]:
    """Triangulated mesh of the grid: world vertices (V, 3), vertex colours (V, 3), faces (F, 3).

    Two triangles per 2 x 2 block of filled cells; a triangle is dropped where its heights jump by more than
    max_step_cells cell sizes (a depth discontinuity, not a surface).
    """
    xyz, valid = surface.cell_centres_world()
    index = np.full(valid.shape, -1, np.int64)
    index[valid] = np.arange(int(valid.sum()))
    h = surface.height_m
    tl, tr = index[:-1, :-1], index[:-1, 1:]
    bl, br = index[1:, :-1], index[1:, 1:]
    h_tl, h_tr, h_bl, h_br = h[:-1, :-1], h[:-1, 1:], h[1:, :-1], h[1:, 1:]
    limit = max_step_cells * surface.spec.cell_m
    faces = []
    for a, b, c, ha, hb, hc in ((tl, bl, tr, h_tl, h_bl, h_tr), (tr, bl, br, h_tr, h_bl, h_br)):
        with np.errstate(invalid="ignore"):
            span = np.maximum(np.maximum(ha, hb), hc) - np.minimum(np.minimum(ha, hb), hc)
        ok = (a >= 0) & (b >= 0) & (c >= 0) & (span <= limit)
        faces.append(np.stack([a[ok], b[ok], c[ok]], axis=1))
    tri = np.concatenate(faces).astype(np.int32) if faces else np.zeros((0, 3), np.int32)
    return xyz[valid], surface.ortho_rgb[valid], tri
