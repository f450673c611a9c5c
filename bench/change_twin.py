"""Bench: change measurement against the digital twin's exact truth (repeatability, detection, vectors).

Surfaces come from bench/change_twin_surfaces.py (the twin's moved ground on a slope-frame grid, with
injected per-cell height noise and a per-epoch misalignment that co-registration must remove), because
stereo surfaces of rendered twin pictures are a separate stage; where `slopewatch pipeline surface` output
exists for twin renders, bench/change_twin_stereo.py measures the whole chain.

  repeatability  twin `stable` scenario, 2 epochs, different noise + misalignment: difference RMS and mean
                 on the area of interest after co-registration (target RMS <= 2 cm, |mean| <= 5 mm)
  detection      saxe epoch 1 vs 0: recall of cells whose true normal change exceeds 5 cm, false area on
                 stable ground (targets >= 95 %, <= 2 %)
  vectors        saxe epochs 1 and 2 vs 0: seed 000 relaxation matcher and seed 001 area NCC side by side,
                 3D error RMS and direction error against the truth, per magnitude bin (target 2 cm, 10 deg
                 for 0.1-0.5 m)

Run: /work/venv/bin/python bench/change_twin.py  -> bench/reports/change_twin.{json,md}
"""

from __future__ import annotations

import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from change_twin_surfaces import Window, make_twin_surfaces

from server.pipeline.grid import sample_bilinear
from server.products.geotiff import read_geotiff
from server.products.vectors import read_vectors_csv
from shared.geometry.slope_frame import SlopeFrame

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out" / "change_twin"
REPORTS = ROOT / "bench" / "reports"
WINDOW = Window(u0_m=30.0, v0_m=-25.0, width_m=70.0, height_m=60.0, cell_m=0.25)
NOISE_M = 0.015  # per-cell height noise of a gridded stereo surface (seed 002: 2-4 cm point repeatability)
OFFSETS = {1: (0.08, -0.05, 0.02), 2: (-0.06, 0.04, -0.015)}


def change(root: Path, ref: int, ep: int, out: Path) -> tuple[dict[str, Any], float]:
    """Run the change command; return its report and wall time."""
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "shared.cli", "pipeline", "change", "--site", str(root / "site.toml"),
                           "--reference", str(root / "epochs" / f"{ref:03d}"),
                           "--epoch", str(root / "epochs" / f"{ep:03d}"), "--out", str(out), "--json"],
                          capture_output=True, text=True, check=True, timeout=1800)
    return json.loads(proc.stdout), time.perf_counter() - t0


def vector_errors(out: Path, truth: Path, frame: SlopeFrame, name: str) -> dict[str, Any]:
    """3D and direction errors of a matcher's vectors against the truth, overall and per magnitude bin."""
    t = np.load(truth)
    d, u, v = t["displacement_slope_m"], t["u_m"][0], t["v_m"][:, 0]
    c = read_vectors_csv(out / f"vectors_{name}.csv")
    s = frame.to_slope(np.column_stack([c["x1_m"], c["y1_m"], c["z1_m"]]))
    e = frame.to_slope(np.column_stack([c["x2_m"], c["y2_m"], c["z2_m"]]))
    cols, rows = (s[:, 0] - u[0]) / WINDOW.cell_m, (s[:, 1] - v[0]) / WINDOW.cell_m
    tr = np.stack([sample_bilinear(d[..., k].astype(float), cols, rows) for k in range(3)], axis=1)
    meas = e - s
    err = np.linalg.norm(meas - tr, axis=1)
    mag = np.linalg.norm(tr, axis=1)
    cosang = np.sum(meas * tr, axis=1) / np.maximum(np.linalg.norm(meas, axis=1) * mag, 1e-12)
    ang = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    out_d: dict[str, Any] = {"vectors": len(err)}
    for label, lo, hi in (("all", 0.0, 99.0), ("0.1-0.5 m", 0.1, 0.5), ("< 0.1 m", 0.0, 0.1), ("> 0.5 m", 0.5, 99)):
        sel = (mag >= lo) & (mag < hi)
        if sel.any():
            out_d[label] = {"n": int(sel.sum()), "rms_3d_m": float(np.sqrt(np.mean(err[sel] ** 2))),
                            "median_3d_m": float(np.median(err[sel])), "gross_gt_5cm": float(np.mean(err[sel] > 0.05)),
                            "direction_rms_deg": float(np.sqrt(np.mean(ang[sel] ** 2))),
                            "direction_median_deg": float(np.median(ang[sel]))}
    return out_d


def main() -> int:
    """Generate the surfaces, run the change stage, compare with the truth, write the report."""
    OUT.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {}
    # --- repeatability: stable scenario
    st = OUT / "stable"
    if st.exists():
        shutil.rmtree(st)
    make_twin_surfaces(st, scenario="stable", seed=5, epochs=2, window=WINDOW, height_noise_m=NOISE_M,
                       offsets_m=OFFSETS)
    rep, secs = change(st, 0, 1, OUT / "stable_change")
    diff = read_geotiff(OUT / "stable_change" / "difference.tif").array
    ok = np.isfinite(diff)
    results["repeatability"] = {
        "scenario": "stable", "noise_per_cell_m": NOISE_M, "misalignment_m": OFFSETS[1],
        "coregistration_shift_m": rep["coregistration"]["shift_m"],
        "area_of_interest": "whole window (the slope; no motion anywhere)",
        "difference_rms_m": float(np.sqrt(np.mean(diff[ok] ** 2))), "difference_mean_m": float(np.mean(diff[ok])),
        "before_rms_m": rep["coregistration"]["before"]["rms"], "stable_after": rep["stable_after"],
        "icp_after": rep["icp_after_coregistration"], "seconds": secs,
        "pass": bool(np.sqrt(np.mean(diff[ok] ** 2)) <= 0.02 and abs(np.mean(diff[ok])) <= 0.005)}
    # --- saxe: detection and vectors
    sx = OUT / "saxe"
    if sx.exists():
        shutil.rmtree(sx)
    info = make_twin_surfaces(sx, scenario="saxe", seed=5, epochs=4, window=WINDOW, height_noise_m=NOISE_M,
                              offsets_m=OFFSETS)
    clean = OUT / "saxe_clean"
    if clean.exists():
        shutil.rmtree(clean)
    make_twin_surfaces(clean, scenario="saxe", seed=5, epochs=4, window=WINDOW, height_noise_m=0.0, image_noise=0.0)
    fr: Any = info["frame"]
    frame = SlopeFrame(np.array(fr["origin_m"]), np.array(fr["axes"]))
    from server.pipeline.dem_difference import normal_difference
    h0 = read_geotiff(clean / "epochs" / "000" / "surface_slope.tif").array
    vecs: dict[str, Any] = {}
    for ep in (1, 2):
        rep, secs = change(sx, 0, ep, OUT / f"saxe_change_{ep}")
        h1 = read_geotiff(clean / "epochs" / f"{ep:03d}" / "surface_slope.tif").array
        true_diff = normal_difference(h0, h1, (WINDOW.cell_m, WINDOW.cell_m))
        t = np.load(sx / "truth" / f"{ep:03d}.npz")
        moving = np.linalg.norm(t["displacement_slope_m"], axis=-1) > 1e-4
        det = read_geotiff(OUT / f"saxe_change_{ep}" / "change_mask.tif").array > 0.5
        ok = np.isfinite(true_diff)
        big = ok & (np.abs(true_diff) > 0.05)
        clear = ok & (np.abs(true_diff) > 0.05 + 2 * NOISE_M * math.sqrt(2))
        results[f"detection_epoch_{ep}"] = {
            "true_changed_cells_gt_5cm": int(big.sum()),
            "recall_gt_5cm": float(det[big].mean()) if big.any() else None,
            "recall_gt_5cm_plus_2sigma": float(det[clear].mean()) if clear.any() else None,
            "false_area_on_stable_ground": float(det[ok & ~moving].mean()),
            "mask_threshold_m": rep["change_mask"]["threshold_m"], "sigma_m": rep["change_mask"]["sigma_m"],
            "stable_after": rep["stable_after"], "seconds": secs}
        vecs[f"epoch_{ep}"] = {name: vector_errors(OUT / f"saxe_change_{ep}", sx / "truth" / f"{ep:03d}.npz",
                                                    frame, name) for name in ("relaxation", "area", "icp_voxels")}
        vecs[f"epoch_{ep}"]["matcher_stats"] = rep["matchers"]
    results["vectors"] = vecs
    report = {"bench": "change_twin", "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "machine": {"platform": platform.platform(), "python": sys.version.split()[0], "cpus": os.cpu_count()},
              "window": WINDOW.__dict__, "results": results}
    REPORTS.mkdir(parents=True, exist_ok=True)
    (REPORTS / "change_twin.json").write_text(json.dumps(report, indent=2))
    (REPORTS / "change_twin.md").write_text(markdown(report))
    print(markdown(report))
    return 0


def _f(x: Any, unit: str = "", scale: float = 1.0, nd: int = 1) -> str:
    return "-" if x is None else f"{x * scale:.{nd}f}{unit}"


def markdown(rep: dict[str, Any]) -> str:
    """Human summary."""
    r = rep["results"]
    rp = r["repeatability"]
    lines = ["# Change measurement against the digital twin's truth", "",
             f"{rep['date_utc']}, {rep['machine']['platform']}, Python {rep['machine']['python']}. Surfaces: "
             f"twin ground on a {rep['window']['cell_m']} m slope-frame grid ({rep['window']['width_m']} x "
             f"{rep['window']['height_m']} m at u0={rep['window']['u0_m']}, v0={rep['window']['v0_m']}), per-cell "
             f"height noise {NOISE_M * 100:.1f} cm, per-epoch misalignment (bench/change_twin_surfaces.py); one run.",
             "", "## Repeatability (stable scenario)", "",
             f"Difference after co-registration: RMS {_f(rp['difference_rms_m'], ' cm', 100)}, mean "
             f"{_f(rp['difference_mean_m'], ' mm', 1000)} (before: RMS {_f(rp['before_rms_m'], ' cm', 100)}); "
             f"shift found {rp['coregistration_shift_m']} for a planted {rp['misalignment_m']} (m). "
             f"Target RMS <= 2 cm, |mean| <= 5 mm: {'PASS' if rp['pass'] else 'FAIL'}.", "",
             "## Detection (saxe)", "",
             "| epoch | true cells > 5 cm | recall > 5 cm | recall > 5 cm + 2 sigma | false area on stable ground |",
             "|---|---|---|---|---|"]
    for ep in (1, 2):
        d = r[f"detection_epoch_{ep}"]
        lines.append(f"| {ep} | {d['true_changed_cells_gt_5cm']} | {_f(d['recall_gt_5cm'], ' %', 100)} | "
                     f"{_f(d['recall_gt_5cm_plus_2sigma'], ' %', 100)} | "
                     f"{_f(d['false_area_on_stable_ground'], ' %', 100, 2)} |")
    lines += ["", "## Vectors (saxe), both matchers against the truth", "",
              "| epoch | matcher | bin | n | RMS 3D | median 3D | > 5 cm | direction RMS |",
              "|---|---|---|---|---|---|---|---|"]
    for ep in (1, 2):
        for name in ("relaxation", "area", "icp_voxels"):
            v = r["vectors"][f"epoch_{ep}"][name]
            for b in ("all", "< 0.1 m", "0.1-0.5 m", "> 0.5 m"):
                if b in v:
                    x = v[b]
                    lines.append(f"| {ep} | {name} | {b} | {x['n']} | {_f(x['rms_3d_m'], ' cm', 100)} | "
                                 f"{_f(x['median_3d_m'], ' cm', 100)} | {_f(x['gross_gt_5cm'], ' %', 100)} | "
                                 f"{_f(x['direction_rms_deg'], ' deg')} |")
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
