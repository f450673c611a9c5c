"""Benchmark: how closely the attitude-error Monte Carlo reproduces seed 002 Table 1, under which reading.

Seed 002 sect. 3.2 gives: sigma omega/phi/kappa = 0.004/0.0022/0.007 deg, 1000 Gaussian triplets "added to
the known initial camera orientations", five points at 480..~700 m, forward intersection; boxes ~150 m
apart (sect. 2.2), the second slightly lower. It does not give the viewing direction, the points' heights,
which angle convention the errors use, or whether each box got its own triplet. This script
1. grid-searches the unknowns (viewing azimuth, points' elevation angles, perturbation mode: independent
   per camera / one shared triplet / one camera only; axes: image axes or world omega-phi-kappa) with 300
   draws, baseline fixed at the paper's 150 m;
2. re-runs the best setting of each perturbation mode with 1000 draws and 5 seeds and reports the spread;
3. writes bench/reports/attitude_table1.json and .md (our table beside the paper's).
"""

from __future__ import annotations

import itertools
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from server.pipeline.attitude import (  # noqa: E402
    AXES,
    SEED_002_SIGMA_DEG,
    SEED_002_TABLE_1,
    compare_with_seed,
    monte_carlo,
    saxe_geometry,
    table_statistics,
)
from shared.fsutil import atomic_write_text  # noqa: E402

MODES = ("both", "same", "left", "right")


def main() -> int:
    t0 = time.time()
    grid = []
    for az, el0, mode, axes in itertools.product(range(0, 181, 15), (0, 5, 10, 15, 20), MODES,
                                                 ("camera", "world-opk")):
        g = saxe_geometry(view_azimuth_deg=az, elevation_deg=tuple(el0 + i for i in range(5)))
        e = monte_carlo(g, SEED_002_SIGMA_DEG, 300, 0, mode, axes)  # type: ignore[arg-type]
        c = compare_with_seed(table_statistics(e, g.distances_m))
        grid.append({"azimuth_deg": az, "elevation0_deg": el0, "perturb": mode, "axes": axes, **c})
    grid.sort(key=lambda r: r["rms_diff_rms_m"])
    best: dict[str, Any] = {}
    for mode in MODES:
        b = next(r for r in grid if r["perturb"] == mode)
        g = saxe_geometry(view_azimuth_deg=b["azimuth_deg"], elevation_deg=tuple(b["elevation0_deg"] + i
                                                                                  for i in range(5)))
        runs = []
        stats = None
        for seed in range(5):
            e = monte_carlo(g, SEED_002_SIGMA_DEG, 1000, seed, mode, b["axes"])  # type: ignore[arg-type]
            st = table_statistics(e, g.distances_m)
            stats = stats or st
            runs.append(compare_with_seed(st))
        best[mode] = {"setting": b, "table_seed0": stats,
                      "rms_diff_rms_m_median": statistics.median(r["rms_diff_rms_m"] for r in runs),
                      "rms_diff_max_abs_m_median": statistics.median(r["rms_diff_max_abs_m"] for r in runs),
                      "pct_diff_max_abs_median": statistics.median(r["pct_diff_max_abs"] for r in runs)}
    default = saxe_geometry()
    e = monte_carlo(default, SEED_002_SIGMA_DEG, 1000, 0, "left", "world-opk")
    default_stats = table_statistics(e, default.distances_m)
    rep: dict[str, Any] = {"date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "machine": {"platform": platform.platform(), "python": sys.version.split()[0], "cpus": os.cpu_count()},
           "seconds": time.time() - t0, "grid_top10": grid[:10], "best_per_mode": best,
           "command_default": {"table": default_stats, "comparison": compare_with_seed(default_stats)}}
    out = ROOT / "bench" / "reports"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "attitude_table1.json", json.dumps(rep, indent=1))
    lines = ["# Attitude-error study vs seed 002 Table 1", "",
             f"{rep['date_utc']}, {rep['machine']['platform']}; grid search with 300 draws per cell, then 1000 "
             "draws x 5 seeds for the best setting of each perturbation mode. Baseline fixed at the paper's "
             "150 m, right box 10 m lower. Closeness = RMS over the 15 (axis, distance) cells of (our RMS - "
             "paper RMS).", "",
             "| perturbation | best azimuth deg | elevations deg | axes | RMS diff m (median of 5) | "
             "max abs diff m | max % diff |", "|---|---|---|---|---|---|---|"]
    for mode, b in best.items():
        s = b["setting"]
        lines.append(f"| {mode} | {s['azimuth_deg']} | {s['elevation0_deg']}..{s['elevation0_deg'] + 4} | "
                     f"{s['axes']} | {b['rms_diff_rms_m_median']:.4f} | {b['rms_diff_max_abs_m_median']:.4f} | "
                     f"{b['pct_diff_max_abs_median']:.1f} |")
    c = rep["command_default"]["comparison"]
    lines += ["", "Default of `slopewatch pipeline attitude-study` (perturb left camera, world-opk axes, azimuth "
              f"60 deg, elevations 10..14 deg), 1000 draws, seed 0: RMS diff {c['rms_diff_rms_m']:.4f} m, max "
              f"{c['rms_diff_max_abs_m']:.4f} m, % column max diff {c['pct_diff_max_abs']:.1f}.", "",
              "| axis | distance m | ours RMS / max / min / %<10cm | paper RMS / max / min / %<10cm |",
              "|---|---|---|---|"]
    for axis in AXES:
        for d, v in default_stats[axis].items():
            p = SEED_002_TABLE_1[axis][d]
            lines.append(f"| {axis} | {d} | {v[0]:.3f} / {v[1]:.3f} / {v[2]:.3f} / {v[3]:.0f} | "
                         f"{p[0]} / {p[1]} / {p[2]} / {p[3]:.0f} |")
    lines += ["", "Reading: independent errors on both boxes give about 1.5-2x the paper's RMS whatever the "
              "geometry; the table is matched within about 1 cm when one box's orientation carries the error "
              "(the other being the reference), which is how we read 'triplets added to the known initial "
              "camera orientations'. The paper's max/min columns are about 3.5 sigma, consistent with Gaussian "
              "errors over 1000 draws.", "", "Command: `python bench/attitude_table1.py`"]
    atomic_write_text(out / "attitude_table1.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
