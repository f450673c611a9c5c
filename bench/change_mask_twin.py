"""Bench: the change mask before and after issue #29.3's coherent and region tests, on both twin layouts.

For each layout (shared/twin/README.md "Layouts"): the `saxe` scenario, 2 epochs, rendered at --scale
without box rotations (the mask is measured here, not the stabilisation: bench/stabilise_twin.py), epoch 0's
surface and epoch 1's on it (`pipeline surface`, `--reference`), and `pipeline change` (the default mask;
search radius 2 m: the lobes have moved 1.5 m / 1.2 m by epoch 1 of 2).
On the same difference grid and the same stable cells (the site's stable areas, as the command takes them)
the mask is computed twice in one run: "before" = the per-cell, smoothed and quarter tests alone
(ChangeMaskParams(coherent_window_m=0, region_test=False)), "after" = the defaults. Each is scored against the
twin's truth with change_twin_stereo.detection: recall of the cells whose true change exceeds 5 cm, false area
on ground the twin keeps still (goal of #29.3: <= 2 % with recall >= 95 %), and its regions; the relaxation
vectors the command sought inside the "after" mask are scored against the truth (vector_truth).

Run: .venv/bin/python bench/change_mask_twin.py [--scale 0.25] [--layouts saxe,flank]
     -> bench/reports/change_mask_twin_x<scale>.{json,md}
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from change_twin_stereo import detection, sw, vector_truth  # noqa: E402

from server.pipeline.change_mask import ChangeMask, ChangeMaskParams, change_mask  # noqa: E402
from server.pipeline.dem_difference import nmad  # noqa: E402
from server.products.geotiff import read_geotiff, write_geotiff  # noqa: E402

OUT = ROOT / "bench" / "out" / "change_mask"
REPORTS = ROOT / "bench" / "reports"
BEFORE = ChangeMaskParams(coherent_window_m=0.0, region_test=False)


def stable_cells(site_toml: Path, surface: Path, shape: tuple[int, int]) -> np.ndarray:
    """The site's stable areas on the reference slope grid, as `pipeline change` takes them."""
    from server.pipeline.site_masks import polygon_masks
    from shared.config import load_config
    from shared.config.site import SiteConfig
    from shared.geometry.camera import camera_from_site
    from shared.geometry.slope_frame import SlopeFrame

    site = load_config(site_toml, SiteConfig)
    ref = read_geotiff(surface / "surface_slope.tif")
    fr = json.loads((surface / "surface.json").read_text())["slope_frame"]
    frame = SlopeFrame(np.array(fr["origin_m"], float), np.array(fr["axes"], float))
    rows, cols = shape
    rr, cc = np.mgrid[0:rows, 0:cols]
    t = ref.transform
    gx, gy = t.a * (cc + 0.5) + t.b * (rr + 0.5) + t.c, t.d * (cc + 0.5) + t.e * (rr + 0.5) + t.f
    world = frame.to_world(np.stack([gx.ravel(), gy.ravel(), np.nan_to_num(ref.array).ravel()], axis=1))
    cams = {k: camera_from_site(s) for k, s in site.cameras.items() if s.orientation is not None}
    polys: dict[str, list[list[tuple[float, float]]]] = {}
    for poly in site.stable_areas:
        polys.setdefault(poly.camera, []).append([(float(x), float(y)) for x, y in poly.vertices_px])
    st, _ = polygon_masks(world, cams, polys, {})
    return np.asarray(st.reshape(rows, cols), bool)


def _mask_folder(change_dir: Path, folder: Path, cm: ChangeMask) -> Path:
    """A folder holding a mask beside the command's difference grid, for detection()."""
    folder.mkdir(parents=True, exist_ok=True)
    diff = read_geotiff(change_dir / "difference.tif")
    shutil.copy(change_dir / "difference.tif", folder / "difference.tif")
    write_geotiff(folder / "change_mask.tif", cm.mask.astype(np.uint8), diff.transform, diff.crs, nodata=None)
    return folder


def _region_sizes(mask: np.ndarray, cell_area: float) -> dict[str, float]:
    from scipy import ndimage

    labels, n = ndimage.label(mask, structure=np.ones((3, 3), bool))
    sizes = np.bincount(labels.ravel())[1:] * cell_area
    return {"regions": int(n), "median_region_m2": float(np.median(sizes)) if n else 0.0,
            "regions_under_25_m2": int(np.count_nonzero(sizes < 25.0))}


def run_layout(layout: str, scale: float, seed: int) -> dict[str, Any]:
    """Render, surface, change, and both masks for one layout."""
    from shared.twin.api import render_scene
    from shared.twin.config import scenario_config

    base = OUT / f"{layout}_x{scale:g}"
    if base.exists():
        shutil.rmtree(base)
    base.mkdir(parents=True)
    cfg = scenario_config("saxe", seed=seed, epochs=2, scale=scale, layout=layout)
    cfg.rotation_sigma_deg = (0.0, 0.0, 0.0)
    cfg.jump_probability = 0.0
    t0 = time.perf_counter()
    twin = base / "twin"
    render_scene(cfg, twin, workers=2)
    times: dict[str, float] = {"render_s": time.perf_counter() - t0}
    site = twin / "site.toml"
    surf = [base / "surface_000", base / "surface_001"]
    for k, folder in enumerate(surf):
        e = twin / "epochs" / f"{k:03d}"
        args = ["pipeline", "surface", "--site", str(site), "--left", str(e / "left.jpg"), "--right",
                str(e / "right.jpg"), "--out", str(folder)]
        if k:
            args += ["--reference", str(surf[0])]
        _, times[f"surface_{k}_s"] = sw(*args)
    change_dir = base / "change_001"
    rep, times["change_s"] = sw("pipeline", "change", "--site", str(site), "--reference", str(surf[0]), "--epoch",
                                str(surf[1]), "--out", str(change_dir), "--max-displacement-m", "2.0")
    diff_r = read_geotiff(change_dir / "difference.tif")
    diff = np.asarray(diff_r.array, np.float64)
    cell_area = abs(diff_r.transform.a * diff_r.transform.e)
    stable = stable_cells(site, surf[0], diff.shape) & np.isfinite(diff)
    written = read_geotiff(change_dir / "change_mask.tif").array > 0.5
    out: dict[str, Any] = {"layout": layout, "cell_m": float(abs(diff_r.transform.a)),
                           "cells": int(np.isfinite(diff).sum()),
                           "stable_cells": int(stable.sum()), "stable_nmad_m": nmad(diff[stable]),
                           "stable_rms_m": float(np.sqrt(np.mean(diff[stable] ** 2))), "times_s": times,
                           "command_report_mask": rep.get("change_mask")}
    sigma = float(rep["change_mask"]["sigma_m"] or 0.0)
    for name, params in (("before", BEFORE), ("after", ChangeMaskParams())):
        t1 = time.perf_counter()
        cm = change_mask(diff, cell_area, stable, params=params)
        mask_s = time.perf_counter() - t1
        if name == "after":
            out["command_mask_identical"] = bool(np.array_equal(cm.mask, written))
        folder = _mask_folder(change_dir, base / f"mask_{name}", cm)
        det = detection(folder, surf[0], twin, 1, sigma)
        out[name] = {"detection": det, "mask_s": mask_s, "changed_area_m2": cm.changed_area_m2,
                     "region_test": None if cm.region_test is None else cm.region_test.as_dict(),
                     **_region_sizes(cm.mask, cell_area)}
    try:
        out["vectors_relaxation_after"] = vector_truth(change_dir, twin / "truth" / "001", "relaxation")
    except (OSError, KeyError, ValueError) as exc:
        out["vectors_relaxation_after"] = {"error": repr(exc)}
    return out


def main() -> int:
    """Run the layouts and write the report."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scale", type=float, default=0.25)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--layouts", default="saxe,flank")
    args = ap.parse_args()
    results = {lay: run_layout(lay, args.scale, args.seed) for lay in args.layouts.split(",")}
    report = {"bench": "change_mask_twin", "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "machine": {"platform": platform.platform(), "python": platform.python_version(),
                          "cpus": os.cpu_count()},
              "scale": args.scale, "seed": args.seed, "results": results}
    tag = f"x{args.scale:g}"
    (REPORTS / f"change_mask_twin_{tag}.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    lines = [f"# Change mask before / after the coherent and region tests (issue #29.3), scale {args.scale:g}", "",
             f"{report['date_utc']}, {platform.platform()}, {os.cpu_count()} CPUs; `saxe` scenario epoch 1 against 0 "
             "(no box rotations), seed "
             f"{args.seed}; both masks on the same difference grid and stable cells in one run; truth and scoring "
             "as change_twin_stereo.md (recall of cells whose true change > 5 cm; false area on ground the twin "
             "keeps still). Goal: false area <= 2 % with recall >= 95 %.", "",
             "| layout | cell m | stable NMAD / RMS | mask | recall > 5 cm | recall 5-10 cm "
             "| false area on still ground | regions (< 25 m2) | z used | candidates -> kept |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for lay, r in results.items():
        for name in ("before", "after"):
            m = r[name]
            d, rt = m["detection"], m["region_test"] or {}
            rec = d.get("recall_gt_5cm")
            r510 = d.get("recall_5_to_10cm")
            z = "n/a" if not rt else f"{rt['z']:.1f}"
            ck = "n/a" if not rt else f"{rt['candidates']} -> {rt['kept']}"
            noise = f"{100 * r['stable_nmad_m']:.1f} / {100 * r['stable_rms_m']:.1f} cm"
            lines.append(f"| {lay} | {r['cell_m']:.2f} | {noise} "
                         f"| {name} | {'n/a' if rec is None else f'{100 * rec:.1f} %'} | "
                         f"{'n/a' if r510 is None else f'{100 * r510:.1f} %'} | "
                         f"{100 * d['false_area_on_still_ground']:.2f} % | {m['regions']} ({m['regions_under_25_m2']}) "
                         f"| {z} | {ck} |")
    lines += ["", "Relaxation vectors sought inside the new mask, against the truth:", "",
              "| layout | bin | n | RMS 3D | median 3D | direction median |", "|---|---|---|---|---|---|"]
    for lay, r in results.items():
        v = r.get("vectors_relaxation_after", {})
        for label in ("all", "< 0.1 m", "0.1-0.5 m", "> 0.5 m"):
            if label in v:
                b = v[label]
                lines.append(f"| {lay} | {label} | {b['n']} | {100 * b['rms_3d_m']:.1f} cm | "
                             f"{100 * b['median_3d_m']:.1f} cm | {b['direction_median_deg']:.1f} deg |")
    lines += ["", "The command's own mask equals the 'after' mask: "
              + ", ".join(f"{lay} {r.get('command_mask_identical')}" for lay, r in results.items())
              + "; times (s): " + "; ".join(f"{lay} {json.dumps({k: round(v, 1) for k, v in r['times_s'].items()})}"
                                            for lay, r in results.items())]
    (REPORTS / f"change_mask_twin_{tag}.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {REPORTS / f'change_mask_twin_{tag}.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
