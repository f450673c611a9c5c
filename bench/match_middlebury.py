"""Benchmark: the dense matcher on Middlebury pairs, side by side with plain OpenCV SGBM in the same run.

Pairs (../shared/data, see each SOURCE.txt): 2014 Motorcycle (quarter size, GT +inf = unknown), 2003 Cones
(quarter size, GT 0 = unknown), 2001 Tsukuba (col3 vs col4, GT value / 16, 0 = unknown).
Variants:
  plain-sgbm       cv2.StereoSGBM 3-way, block 5, P1 = 8 cn b^2, P2 = 32 cn b^2, uniqueness 10, speckle
                   100/2, disp12MaxDiff 1 (the common settings); its invalid pixels are holes
  ours             server.pipeline.match.match_pair with fill_holes=True (what `disparity --fill` writes)
  ours-measured    the same run, only the pixels it measured (holes left as holes)
  ours-colour-sgbm match_pair with SGBM on the BGR images (grey=False), filled: what colour adds
  ours-no-refine   match_pair without the least-squares sub-pixel step, filled
Metrics over ALL pixels with valid ground truth (holes counted as bad): bad-2.0, bad-1.0, bad-0.5; MAE and
median error over the pixels a variant gives; density. Times: median of --runs runs.
Writes bench/reports/match_middlebury.json and .md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench_common import SHARED_DATA  # noqa: E402
from middlebury import imread, load_motorcycle  # noqa: E402

from server.pipeline.match import MatchParams, match_pair, plain_sgbm  # noqa: E402

DATA = SHARED_DATA


def load_pairs() -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]]:
    """name -> (left, right, ground truth with NaN unknown, disparity search range)."""
    out = {}
    out["motorcycle-q"] = (*load_motorcycle(), (0, 80))
    c = DATA / "middlebury2003-cones-q"
    gt = imread(c / "disp_left.tif", cv2.IMREAD_UNCHANGED).astype(np.float32)
    gt[gt == 0] = np.nan
    out["cones-q"] = (imread(c / "left.png", cv2.IMREAD_GRAYSCALE),
                      imread(c / "right.png", cv2.IMREAD_GRAYSCALE), gt, (0, 64))
    t = DATA / "middlebury2001-tsukuba"
    gt = imread(t / "truedisp.row3.col3.pgm", cv2.IMREAD_UNCHANGED).astype(np.float32) / 16.0
    gt[gt == 0] = np.nan
    out["tsukuba"] = (imread(t / "scene1.row3.col3.ppm"), imread(t / "scene1.row3.col4.ppm"),
                      gt, (0, 16))
    return out


def score(d: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Middlebury-style numbers, holes counted as bad."""
    valid = np.isfinite(gt)
    have = np.isfinite(d) & valid
    err = np.where(have, np.abs(np.where(have, d, 0) - np.where(valid, gt, 0)), np.inf)[valid]
    kept = err[np.isfinite(err)]
    return {"bad2_all_pct": float(100 * np.mean(err > 2.0)), "bad1_all_pct": float(100 * np.mean(err > 1.0)),
            "bad05_all_pct": float(100 * np.mean(err > 0.5)), "bad2_kept_pct": float(100 * np.mean(kept > 2.0)),
            "mae_kept_px": float(np.mean(kept)), "median_err_px": float(np.median(kept)),
            "density_pct": float(100 * have.sum() / valid.sum()), "gt_pixels": int(valid.sum())}


def timed(fn: Callable[[], Any], runs: int) -> tuple[Any, float, list[float]]:
    """Result of the last run, median seconds, all seconds."""
    secs = []
    result = None
    for _ in range(runs):
        t0 = time.perf_counter()
        result = fn()
        secs.append(time.perf_counter() - t0)
    return result, statistics.median(secs), secs


def main() -> int:
    """Run every variant on every pair and write the report."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    results: dict[str, Any] = {}
    for name, (left, right, gt, (lo, hi)) in load_pairs().items():
        row: dict[str, Any] = {"size_px": [int(left.shape[1]), int(left.shape[0])], "range_px": [lo, hi]}
        d, sec, secs = timed(lambda: plain_sgbm(left, right, lo, hi - 1), args.runs)  # noqa: B023
        row["plain-sgbm"] = {**score(d, gt), "seconds": sec, "seconds_runs": secs}
        ours, sec, secs = timed(lambda: match_pair(left, right, lo, hi, replace(MatchParams(), fill_holes=True)),  # noqa: B023
                                args.runs)
        row["ours"] = {**score(ours.disparity_px, gt), "seconds": sec, "seconds_runs": secs,
                       "qc": ours.qc.as_dict()}
        row["ours-measured"] = {**score(np.where(ours.measured, ours.disparity_px, np.nan), gt), "seconds": sec}
        col, sec, secs = timed(lambda: match_pair(left, right, lo, hi,  # noqa: B023
                                                  replace(MatchParams(), fill_holes=True, grey=False)), args.runs)
        row["ours-colour-sgbm"] = {**score(col.disparity_px, gt), "seconds": sec, "seconds_runs": secs}
        nr, sec, secs = timed(lambda: match_pair(left, right, lo, hi,  # noqa: B023
                                                 replace(MatchParams(), fill_holes=True, refine=False)), args.runs)
        row["ours-no-refine"] = {**score(nr.disparity_px, gt), "seconds": sec, "seconds_runs": secs}
        results[name] = row
        print(name, {k: (round(v["bad2_all_pct"], 2), round(v["mae_kept_px"], 3))
                     for k, v in row.items() if isinstance(v, dict)}, flush=True)
    report = {
        "benchmark": "match_middlebury", "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "opencv": cv2.__version__, "numpy": np.__version__,
                    "note": "2 cores shared with other jobs: times are indicative"},
        "runs": args.runs, "params": json.loads(json.dumps(MatchParams().__dict__, default=lambda o: o.__dict__)),
        "results": results,
    }
    out = ROOT / "bench" / "reports" / "match_middlebury"
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    lines = ["# Dense matching on Middlebury, beside plain OpenCV SGBM", "",
             f"{report['date_utc']}, {os.cpu_count()} CPUs (shared), OpenCV {cv2.__version__}, median of "
             f"{args.runs} runs. bad-x = % of ALL pixels with valid ground truth whose error > x px or that have no "
             "disparity (holes count as bad); MAE / median over the pixels a variant gives.", ""]
    for name, row in results.items():
        lines += [f"## {name} ({row['size_px'][0]} x {row['size_px'][1]} px, range {row['range_px']})", "",
                  "| variant | bad-2.0 all | bad-1.0 all | bad-0.5 all | bad-2.0 kept | MAE px | median px | "
                  "density | time s |", "|---|---|---|---|---|---|---|---|---|"]
        for variant, v in row.items():
            if not isinstance(v, dict):
                continue
            lines.append(f"| {variant} | {v['bad2_all_pct']:.2f}% | {v['bad1_all_pct']:.2f}% | "
                         f"{v['bad05_all_pct']:.2f}% | {v['bad2_kept_pct']:.2f}% | {v['mae_kept_px']:.3f} | "
                         f"{v['median_err_px']:.3f} | {v['density_pct']:.1f}% | {v['seconds']:.3f} |")
        lines.append("")
    out.with_suffix(".md").write_text("\n".join(lines))
    print(f"wrote {out}.json/.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
