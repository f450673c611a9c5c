"""Bench: the whole chain on rendered twin pictures: twin render -> pipeline surface -> pipeline change.

Measures what a user gets from stereo surfaces (the surface stage is another module; this bench measures
the change stage on its real input): repeatability on the `stable` scenario (difference RMS / mean on the
grid after stable-ground co-registration, false change area), at the default cell and at coarser cells
(--cells: both epochs re-gridded with `pipeline surface --cell-m`); detection on the `saxe` scenario (recall
of the cells whose true change exceeds 5 cm, the normal difference of the true surfaces as the product defines
it and the plain height change beside it; false area on ground the twin keeps still); and the
vectors of the `saxe` scenario against the twin's truth (world coordinates mapped into the twin's slope
frame).

Each later epoch is first stabilised against epoch 0 (`pipeline stabilise`, 3-DoF rotation) and its box
rotations folded into a copy of site.toml, as the server's processing queue does, unless --no-stabilise.

Run: /work/venv/bin/python bench/change_twin_stereo.py [--scale 1.0] [--no-stabilise] [--cells 0.5,1.0]
     -> bench/reports/change_twin_stereo{_x1.0}.{json,md}  (no suffix at the default scale 0.25)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from server.pipeline.grid import sample_bilinear
from server.products.geotiff import read_geotiff
from server.products.vectors import read_vectors_csv

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out" / "change_stereo"
REPORTS = ROOT / "bench" / "reports"
SCALE = 0.25
STABILISE = True
CELLS_M: tuple[float, ...] = (0.5, 1.0)  # coarser slope-grid cells for the repeatability sweep


def sw(*args: str) -> tuple[dict[str, Any], float]:
    """Run a slopewatch command with --json; its report and wall time."""
    t0 = time.perf_counter()
    extra = [] if args[0] == "twin" else ["--json"]  # twin render always prints JSON
    proc = subprocess.run([sys.executable, "-m", "shared.cli", *args, *extra], capture_output=True, text=True,
                          timeout=3600, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {proc.stderr.strip()[-2000:]}")
    text = proc.stdout
    return json.loads(text[text.index("{"):]), time.perf_counter() - t0


def chain(scenario: str, epochs: int, seed: int, cell_m: float | None = None,
          twin_from: Path | None = None, lsm_window_px: int | None = None) -> dict[str, Any]:
    """Render (or reuse twin_from's pictures), build the surfaces (epoch 0 as reference), compare later epochs."""
    tag = "" if cell_m is None else f"_cell{cell_m:g}"
    tag += "" if lsm_window_px is None else f"_lsm{lsm_window_px}"
    base = OUT / f"{scenario}{tag}"
    reuse = os.environ.get("REUSE") == "1" and base.exists()  # re-evaluate earlier outputs (timings then 0)
    if base.exists() and not reuse:
        shutil.rmtree(base)
    base.mkdir(parents=True, exist_ok=True)
    twin = base / "twin" if twin_from is None else twin_from
    t_render = 0.0
    if not reuse and twin_from is None:
        _, t_render = sw("twin", "render", "--out", str(twin), "--epochs", str(epochs), "--seed", str(seed),
                         "--scenario", scenario, "--scale", str(SCALE))
    site = str(twin / "site.toml")
    surf: list[Path] = []
    t_surf: list[float] = []
    for k in range(epochs):
        e = twin / "epochs" / f"{k:03d}"
        pics, pair_site = {c: str(e / f"{c}.jpg") for c in ("left", "right")}, site
        stab = (base if twin_from is None else twin_from.parent) / f"stabilised_{k:03d}"
        if k and STABILISE and not reuse and not (stab / "site.toml").exists():
            pics, pair_site = stabilise_epoch(twin, k, stab)
        elif k and STABILISE:
            pics, pair_site = {c: str(e / f"{c}.jpg") for c in ("left", "right")}, str(stab / "site.toml")
        args = ["pipeline", "surface", "--site", pair_site, "--left", pics["left"], "--right", pics["right"],
                "--out", str(base / f"surface_{k:03d}")]
        if cell_m is not None:
            args += ["--cell-m", str(cell_m)]
        if lsm_window_px is not None:
            args += ["--lsm-window-px", str(lsm_window_px)]
        if k:
            args += ["--reference", str(surf[0])]
        t = 0.0
        if not reuse:
            _, t = sw(*args)
        surf.append(base / f"surface_{k:03d}")
        t_surf.append(t)
    out: dict[str, Any] = {"render_s": t_render, "surface_s": t_surf, "epochs": {}, "twin": str(twin),
                           "reference": str(surf[0]), "surfaces": [str(f) for f in surf]}
    for k in range(1, epochs):
        if (base / f"change_{k:03d}").exists():
            shutil.rmtree(base / f"change_{k:03d}")  # the change stage is what this bench measures: always rerun
        # search radius: the lobe's motion since epoch 0 (the twin says 1.5 m at the last epoch) plus margin
        rep, t = sw("pipeline", "change", "--site", site, "--reference", str(surf[0]), "--epoch", str(surf[k]),
                    "--out", str(base / f"change_{k:03d}"), "--max-displacement-m", "0.8" if k == 1 else "2.0")
        out["epochs"][k] = {"report": rep, "change_s": t, "folder": str(base / f"change_{k:03d}"),
                            "truth": str(twin / "truth" / f"{k:03d}")}
    return out


def stabilise_epoch(twin: Path, k: int, out: Path) -> tuple[dict[str, str], str]:
    """Epoch k's box rotations against epoch 0, folded into a copy of site.toml (as the processing queue does)."""
    import tomllib

    import tomli_w

    from server.processing.photogrammetry import corrected_orientation

    out.mkdir(parents=True, exist_ok=True)
    site = twin / "site.toml"
    doc = tomllib.loads(site.read_text())
    pics = {}
    for cam in ("left", "right"):
        ref, img = (twin / "epochs" / f"{e:03d}" / f"{cam}.jpg" for e in (0, k))
        rep, _ = sw("pipeline", "stabilise", "--site", str(site), "--camera", cam, "--reference", str(ref),
                    "--image", str(img))
        if rep.get("verdict") != "ok":
            raise RuntimeError(f"epoch {k} {cam} not stabilised: {rep.get('reason')}")
        doc["cameras"][cam]["orientation"] = corrected_orientation(doc["cameras"][cam]["orientation"],
                                                                   np.array(rep["rotation"]))
        pics[cam] = str(img)
    (out / "site.toml").write_text(tomli_w.dumps(doc))
    return pics, str(out / "site.toml")


def vector_truth(folder: Path, truth_stem: Path, name: str) -> dict[str, Any]:
    """Errors of a matcher's world vectors against the twin's Lagrangian displacement."""
    doc = json.loads(truth_stem.with_suffix(".json").read_text())
    arr = np.load(truth_stem.with_suffix(".npz"))
    fr = doc["slope_frame"]
    origin, axes = np.array(fr["origin_world_m"]), np.array(fr["axes_rows_world"])
    c = read_vectors_csv(folder / f"vectors_{name}.csv")
    s_w = np.column_stack([c["x1_m"], c["y1_m"], c["z1_m"]])
    e_w = np.column_stack([c["x2_m"], c["y2_m"], c["z2_m"]])
    s = (s_w - origin) @ axes.T
    meas = (e_w - s_w) @ axes.T
    u, v = arr["u_m"], arr["v_m"]
    u1, v1 = (u if u.ndim == 1 else u[0, :]), (v if v.ndim == 1 else v[:, 0])
    cols, rows = (s[:, 0] - u1[0]) / (u1[1] - u1[0]), (s[:, 1] - v1[0]) / (v1[1] - v1[0])
    d = arr["displacement_slope_m"]
    tr = np.stack([sample_bilinear(d[..., k].astype(float), cols, rows) for k in range(3)], axis=1)
    ok = np.all(np.isfinite(tr), axis=1)
    err = np.linalg.norm(meas[ok] - tr[ok], axis=1)
    mag = np.linalg.norm(tr[ok], axis=1)
    cosang = np.sum(meas[ok] * tr[ok], axis=1) / np.maximum(np.linalg.norm(meas[ok], axis=1) * mag, 1e-12)
    ang = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    res: dict[str, Any] = {"vectors": int(ok.sum())}
    for label, lo, hi in (("all", 0.0, 99.0), ("0.1-0.5 m", 0.1, 0.5), ("> 0.5 m", 0.5, 99.0), ("< 0.1 m", 0, 0.1)):
        sel = (mag >= lo) & (mag < hi)
        if sel.any():
            res[label] = {"n": int(sel.sum()), "rms_3d_m": float(np.sqrt(np.mean(err[sel] ** 2))),
                          "median_3d_m": float(np.median(err[sel])), "direction_median_deg": float(np.median(ang[sel]))}
    return res


def detection(change_dir: Path, reference: Path, twin: Path, k: int, sigma_m: float,
              min_area_m2: float = 4.0) -> dict[str, Any]:
    """Recall of truly changed cells (> 5 cm) and false area on still ground (change_twin.md's test).

    The truth is Eulerian, like the difference: the twin's moved-ground DEM of epoch k minus epoch 0 at each
    cell's reference point, both 0.25 m DEMs along the twin's Ze (truth fine_dem_w_m), averaged over the cell.
    Two definitions of the true change: the product's own (dem_difference.normal_difference: the height change
    times the cosine of the true reference surface's slope at the cell, the distance between the surfaces, as
    change_twin.py takes it), and the plain height change along Ze (keys ending in _ze); on rough ground the
    two differ by the micro-relief's cosine (median 0.90 on the twin), so a height change of 5.5 cm can be a
    surface distance below 5 cm. Recall is also given over the true changed regions at least min_area_m2 large
    (the change mask drops smaller regions by design).
    """
    from scipy import ndimage
    from scipy.interpolate import RegularGridInterpolator

    from server.pipeline.dem_difference import normal_difference
    from shared.geometry.slope_frame import SlopeFrame
    from shared.twin.api import load_truth

    diff_r = read_geotiff(change_dir / "difference.tif")
    det = read_geotiff(change_dir / "change_mask.tif").array > 0.5
    h_ref = read_geotiff(reference / "surface_slope.tif").array
    fr = json.loads((reference / "surface.json").read_text())["slope_frame"]
    site_frame = SlopeFrame(np.array(fr["origin_m"], float), np.array(fr["axes"], float))
    measured = np.isfinite(diff_r.array) & np.isfinite(h_ref)
    # every cell (holes placed on the nearest reference height), so that the true surface's slope is known
    # at the measured cells' edges too
    near = ndimage.distance_transform_edt(~np.isfinite(h_ref), return_distances=False, return_indices=True)
    h_all = h_ref[near[0], near[1]]
    rows, cols = (a.ravel() for a in np.indices(h_ref.shape))
    t = diff_r.transform
    n_sub = max(2, int(np.ceil(abs(t.a) / 0.125)))  # truth averaged over each cell, as a cell height is
    off = (np.arange(n_sub) + 0.5) / n_sub
    su, sv = (a.ravel() for a in np.meshgrid(off, off))
    u = (t.c + (cols[:, None] + su[None, :]) * t.a).ravel()
    v = (t.f + (rows[:, None] + sv[None, :]) * t.e).ravel()
    world = site_frame.to_world(np.column_stack([u, v, np.repeat(h_all[rows, cols], n_sub * n_sub)]))
    names = ("fine_u_m", "fine_v_m", "fine_dem_w_m", "u_m", "v_m", "moving_weight")
    a0, doc = load_truth(twin, 0, names)
    ak, _ = load_truth(twin, k, names)
    tf = doc["slope_frame"]
    twin_frame = SlopeFrame(np.array(tf["origin_world_m"], float), np.array(tf["axes_rows_world"], float))
    q = twin_frame.to_slope(world)[:, [1, 0]]

    def dem(a: dict[str, Any]) -> Any:
        return RegularGridInterpolator((a["fine_v_m"], a["fine_u_m"]), a["fine_dem_w_m"].astype(np.float64),
                                       bounds_error=False, fill_value=np.nan)(q)

    cos_n = float(abs(site_frame.axes[2] @ twin_frame.axes[2]))
    per_cell = (len(rows), n_sub * n_sub)
    d0, dk = dem(a0), dem(ak)
    shape = h_ref.shape
    h0_true = (np.mean(d0.reshape(per_cell), axis=1) * cos_n).reshape(shape)
    hk_true = (np.mean(dk.reshape(per_cell), axis=1) * cos_n).reshape(shape)
    change_ze = hk_true - h0_true
    change_n = normal_difference(h0_true, hk_true, (abs(t.a), abs(t.e)))
    weight = np.max(RegularGridInterpolator((a0["v_m"], a0["u_m"]), ak["moving_weight"].astype(np.float64),
                                            method="nearest", bounds_error=False, fill_value=np.nan)(q).reshape(
        per_cell), axis=1).reshape(shape)
    cell_area = abs(t.a * t.e)
    out: dict[str, Any] = {"frame_normal_cos": cos_n, "sigma_m": sigma_m, "min_area_m2": min_area_m2}
    for suffix, truth in (("", change_n), ("_ze", change_ze)):
        ok = measured & np.isfinite(truth)
        big = ok & (np.abs(truth) > 0.05)
        clear = ok & (np.abs(truth) > 0.05 + 2 * sigma_m * np.sqrt(2))
        small = big & (np.abs(truth) <= 0.10)
        labels, _ = ndimage.label(np.isfinite(truth) & (np.abs(truth) > 0.05), structure=np.ones((3, 3), bool))
        region_m2 = np.bincount(labels.ravel()) * cell_area
        large = big & (region_m2[labels] >= min_area_m2)
        out.update({f"cells{suffix}": int(ok.sum()), f"true_changed_cells_gt_5cm{suffix}": int(big.sum()),
                    f"recall_gt_5cm{suffix}": float(det[big].mean()) if big.any() else None,
                    f"recall_5_to_10cm{suffix}": float(det[small].mean()) if small.any() else None,
                    f"recall_gt_5cm_plus_2sigma{suffix}": float(det[clear].mean()) if clear.any() else None,
                    f"recall_gt_5cm_min_area{suffix}": float(det[large].mean()) if large.any() else None})
        if not suffix:
            still = ok & (weight == 0)
            out.update({"cells": int(ok.sum()), "still_cells": int(still.sum()),
                        "false_area_on_still_ground": float(det[still].mean()), "flagged_cells": int(det[ok].sum())})
    moved = measured & (np.abs(change_ze) > 0.01)
    out["median_cos_true_slope"] = float(np.nanmedian(change_n[moved] / change_ze[moved]))
    return out


def tail(diff: np.ndarray, surfaces: list[str]) -> dict[str, Any]:
    """Where the difference's tail sits: cells next to holes in either surface, and the cells of largest spread."""
    from scipy import ndimage

    grids = [read_geotiff(Path(f) / "surface_slope.tif", band=None) for f in surfaces]
    if any(g.array.shape[1:] != diff.shape for g in grids):
        return {}
    height = [g.array[0] for g in grids]
    spread = np.fmax(grids[0].array[2], grids[1].array[2])
    ok = np.isfinite(diff)
    near = ndimage.binary_dilation(~np.isfinite(height[0]) | ~np.isfinite(height[1]), iterations=2)

    def rms(sel: np.ndarray) -> float | None:
        return float(np.sqrt(np.mean(diff[sel] ** 2))) if sel.any() else None

    out: dict[str, Any] = {"near_holes_fraction": float(near[ok].mean()), "rms_near_holes_m": rms(ok & near),
                           "rms_away_from_holes_m": rms(ok & ~near)}
    for q in (99, 95):
        thr = np.nanpercentile(spread[ok], q)
        out[f"rms_spread_below_p{q}_m"] = rms(ok & (spread <= thr))
    return out


def repeatability(e1: dict[str, Any], times: dict[str, Any], surfaces: list[str] | None = None) -> dict[str, Any]:
    """Difference statistics of the stable pair (no motion anywhere: every flagged cell is false change)."""
    diff = read_geotiff(Path(e1["folder"]) / "difference.tif").array
    mask = read_geotiff(Path(e1["folder"]) / "change_mask.tif").array > 0.5
    ok = np.isfinite(diff)
    rep = e1["report"]
    return {
        "tail": tail(diff, surfaces) if surfaces else {},
        "difference_rms_m": float(np.sqrt(np.mean(diff[ok] ** 2))), "difference_mean_m": float(np.mean(diff[ok])),
        "difference_nmad_m": float(1.4826 * np.median(np.abs(diff[ok] - np.median(diff[ok])))),
        "cell_m": float(rep["grid"]["cell_m"][0]), "cells": int(ok.sum()),
        "false_change_fraction": float(mask[ok].mean()), "stable_before": rep["stable_before"],
        "area_of_interest_after": rep.get("area_of_interest_after"),
        "stable_after": rep["stable_after"], "coregistration_shift_m": rep["coregistration"]["shift_m"],
        "icp_after": rep["icp_after_coregistration"], "times_s": times}


def main() -> int:
    """Run both scenarios and write the report."""
    global SCALE, STABILISE, OUT
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scale", type=float, default=SCALE, help="twin picture scale (1.0 = 21 MP)")
    parser.add_argument("--no-stabilise", action="store_true", help="feed the raw pictures to the surface stage")
    parser.add_argument("--cells", default=",".join(f"{c:g}" for c in CELLS_M),
                        help="coarser cells (m) for the repeatability sweep, comma-separated; '' for none")
    parser.add_argument("--lsm-windows", default="",
                        help="other sub-pixel windows (px) for a repeatability + detection sweep, e.g. 9,11")
    args = parser.parse_args()
    SCALE, STABILISE = args.scale, not args.no_stabilise
    cells = [float(c) for c in args.cells.split(",") if c.strip()]
    windows = [int(w) for w in args.lsm_windows.split(",") if w.strip()]
    suffix = "" if SCALE == 0.25 else f"_x{SCALE:g}"
    OUT = OUT.with_name(OUT.name + suffix)
    OUT.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {}
    st = chain("stable", 2, 3)
    e1 = st["epochs"][1]
    results["stable"] = repeatability(e1, {"render": st["render_s"], "surface": st["surface_s"],
                                           "change": e1["change_s"]}, st["surfaces"])
    results["stable_cells"] = {}
    for cell in cells:  # the same pictures re-gridded at a coarser cell: resolution against precision
        sc = chain("stable", 2, 3, cell_m=cell, twin_from=Path(st["twin"]))
        results["stable_cells"][f"{cell:g}"] = repeatability(sc["epochs"][1], {"surface": sc["surface_s"],
                                                                                "change": sc["epochs"][1]["change_s"]})
    sx = chain("saxe", 3, 3)
    results["saxe"] = {}
    for k, e in sx["epochs"].items():
        cm = e["report"]["change_mask"]
        results["saxe"][str(k)] = {"stable_after": e["report"]["stable_after"],
                                   "change_mask": cm,
                                   "detection": detection(Path(e["folder"]), Path(sx["reference"]), Path(sx["twin"]),
                                                          k, float(cm.get("sigma_m") or 0.0)),
                                   "matchers": {n: vector_truth(Path(e["folder"]), Path(e["truth"]), n)
                                                for n in ("relaxation", "area", "icp_voxels")},
                                   "change_s": e["change_s"]}
    results["lsm_windows"] = {}
    for w in windows:  # the same pictures with another sub-pixel window: precision against fine detail
        sw_st = chain("stable", 2, 3, twin_from=Path(st["twin"]), lsm_window_px=w)
        sw_sx = chain("saxe", 3, 3, twin_from=Path(sx["twin"]), lsm_window_px=w)
        results["lsm_windows"][str(w)] = {
            "stable": repeatability(sw_st["epochs"][1], {"surface": sw_st["surface_s"]}, sw_st["surfaces"]),
            "saxe": {str(k): detection(Path(e["folder"]), Path(sw_sx["reference"]), Path(sx["twin"]), k,
                                       float(e["report"]["change_mask"].get("sigma_m") or 0.0))
                     for k, e in sw_sx["epochs"].items()}}
    report = {"bench": "change_twin_stereo", "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "machine": {"platform": platform.platform(), "python": sys.version.split()[0], "cpus": os.cpu_count()},
              "scale": SCALE, "stabilised": STABILISE, "results": results}
    REPORTS.mkdir(parents=True, exist_ok=True)
    (REPORTS / f"change_twin_stereo{suffix}.json").write_text(json.dumps(report, indent=2))
    (REPORTS / f"change_twin_stereo{suffix}.md").write_text(markdown(report))
    print(markdown(report))
    return 0


def _stats(d: dict[str, Any] | None) -> str:
    if not d:
        return "n/a"
    return (f"RMS {d['rms'] * 100:.1f} cm, NMAD {d['nmad'] * 100:.1f} cm, mean {d['mean'] * 1000:.1f} mm "
            f"({d['count']} cells)")


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{x * 100:.1f} %"


def markdown(rep: dict[str, Any]) -> str:
    """Human summary."""
    r = rep["results"]
    s = r["stable"]
    lines = ["# Whole chain on rendered twin pictures: render -> surface -> change", "",
             f"{rep['date_utc']}, {rep['machine']['platform']}, image scale {rep['scale']}; later epochs "
             f"{'stabilised against epoch 0 first' if rep.get('stabilised') else 'NOT stabilised'}; one run.", "",
             "## Repeatability, `stable` scenario (epoch 1 vs 0; box rotation noise, new image noise)", "",
             f"Normal difference over the whole grid after co-registration: RMS {s['difference_rms_m'] * 100:.1f} cm, "
             f"NMAD {s['difference_nmad_m'] * 100:.1f} cm, mean {s['difference_mean_m'] * 1000:.1f} mm; on stable "
             f"ground before co-registration mean {s['stable_before']['mean'] * 1000:.1f} mm, RMS "
             f"{s['stable_before']['rms'] * 100:.1f} cm. Shift found (m): {s['coregistration_shift_m']}. "
             f"False change area: {s['false_change_fraction'] * 100:.2f} %. Timings (s): {s['times_s']}.", "",
             f"Inside the site's areas of interest: {_stats(s.get('area_of_interest_after'))}.", "",
             "Cell size against precision (the same pictures, both epochs gridded at the cell; after "
             "co-registration, whole grid):", "",
             "| cell m | cells | RMS | NMAD | mean | false change |", "|---|---|---|---|---|---|"]
    for c in [s, *r.get("stable_cells", {}).values()]:
        lines.append(f"| {c['cell_m']:.2f} | {c['cells']} | {c['difference_rms_m'] * 100:.1f} cm | "
                     f"{c['difference_nmad_m'] * 100:.1f} cm | {c['difference_mean_m'] * 1000:.1f} mm | "
                     f"{c['false_change_fraction'] * 100:.2f} % |")
    t = s.get("tail") or {}
    if t:
        lines += ["", f"Where the tail sits: the {t['near_holes_fraction'] * 100:.1f} % of cells within 2 cells of a "
                  f"hole in either surface have RMS {t['rms_near_holes_m'] * 100:.1f} cm, the others "
                  f"{t['rms_away_from_holes_m'] * 100:.1f} cm; without the 1 % / 5 % of cells of largest point spread "
                  f"(either epoch) RMS {t['rms_spread_below_p99_m'] * 100:.1f} / "
                  f"{t['rms_spread_below_p95_m'] * 100:.1f} cm."]
    lw = r.get("lsm_windows") or {}
    if lw:
        lines += ["", "Sub-pixel window against precision and detail (the same pictures; `pipeline surface "
                  "--lsm-window-px`; default 7):", "",
                  "| window px | RMS | NMAD | RMS without the 1 % largest-spread cells | recall > 5 cm (normal "
                  "difference of the truth), epoch 1 / 2 | "
                  "recall 5-10 cm, epoch 1 | false area, epoch 1 |", "|---|---|---|---|---|---|---|"]
        rows = [("7", {"stable": s, "saxe": {k: e["detection"] for k, e in r["saxe"].items()}}), *lw.items()]
        for w, x in rows:
            st_, dt = x["stable"], x["saxe"]
            t99 = (st_.get("tail") or {}).get("rms_spread_below_p99_m")
            lines.append(f"| {w} | {st_['difference_rms_m'] * 100:.1f} cm | {st_['difference_nmad_m'] * 100:.1f} cm | "
                         f"{'-' if t99 is None else f'{t99 * 100:.1f} cm'} | "
                         + " / ".join(_pct(dt[k]["recall_gt_5cm"]) for k in sorted(dt)) + " | "
                         f"{_pct(dt['1']['recall_5_to_10cm'])} | {_pct(dt['1']['false_area_on_still_ground'])} |")
    lines += ["", "## Detection, `saxe` scenario (change mask against the twin's Eulerian change)", "",
              "True change as the product defines it (the normal difference of the true surfaces: height change x "
              "cosine of the true reference's slope at the cell, as change_twin.md); in brackets against the plain "
              "height change along Ze (the definition of reports before 2026-12-17, which on rough ground is larger "
              "than the surface distance by 1 / cosine: median cosine "
              + " / ".join(f"{e['detection'].get('median_cos_true_slope', float('nan')):.2f}"
                           for e in r["saxe"].values()) + "); regions >= 4 m2: recall over the true changed regions "
              "at least the change mask's minimum area.", "",
              "| epoch | cells | true > 5 cm | recall > 5 cm | recall 5-10 cm | recall > 5 cm + 2 sigma | "
              "recall, regions >= 4 m2 | sigma | false area on still ground |", "|---|---|---|---|---|---|---|---|---|"]

    def both(d: dict[str, Any], key: str) -> str:
        return f"{_pct(d[key])} ({_pct(d.get(key + '_ze'))})" if key + "_ze" in d else _pct(d[key])

    for k, e in r["saxe"].items():
        d = e["detection"]
        lines.append(f"| {k} | {d['cells']} | {d['true_changed_cells_gt_5cm']} | {both(d, 'recall_gt_5cm')} | "
                     f"{both(d, 'recall_5_to_10cm')} | {both(d, 'recall_gt_5cm_plus_2sigma')} | "
                     f"{both(d, 'recall_gt_5cm_min_area') if 'recall_gt_5cm_min_area' in d else '-'} | "
                     f"{d['sigma_m'] * 100:.1f} cm | {d['false_area_on_still_ground'] * 100:.2f} % |")
    lines += ["",
              "## Vectors, `saxe` scenario, against the twin truth", "",
              "| epoch | matcher | bin | n | RMS 3D | median 3D | direction median |", "|---|---|---|---|---|---|---|"]
    for k, e in r["saxe"].items():
        for name, m in e["matchers"].items():
            for b in ("all", "< 0.1 m", "0.1-0.5 m", "> 0.5 m"):
                if b in m:
                    x = m[b]
                    lines.append(f"| {k} | {name} | {b} | {x['n']} | {x['rms_3d_m'] * 100:.1f} cm | "
                                 f"{x['median_3d_m'] * 100:.1f} cm | {x['direction_median_deg']:.1f} deg |")
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
