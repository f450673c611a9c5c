"""Bench: co-registration applied only when significant, the orthoimage moved only when it agrees (#29.2).

Synthetic DEM pairs on one 150 x 150 grid of 1 m cells (the hilly terrain of tests/pipeline/test_coreg.py, 5 cm
noise on both), each with a DEM artefact and no shift (warp, tilt, band of bias) or a true shift and no
artefact, and orthoimages (a random texture) that carry the true shift only. For each case: the Nuth & Kaab
estimate, its sigma (the larger of the cosine fit's residual sigma and the 3 x 3 parts' spread), the decision,
and the orthoimage check; "before" = the shift applied whatever (and the orthoimage moved with it), "after" =
the decisions (coregister_dem with both orthoimages: a shift the DEM alone cannot show is applied when the
orthoimages agree on it and their own shift is significant). Scored by the error of the DEM shift applied and
of the orthoimage shift (px) against the truth.

Run: .venv/bin/python bench/coreg_significance.py -> bench/reports/coreg_significance.{json,md}
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from server.pipeline.coregister import coregister_dem  # noqa: E402
from server.pipeline.grid import GridGeometry, shift_bilinear  # noqa: E402
from tests.pipeline.test_coreg import grid_xy, terrain  # noqa: E402

SHAPE = (150, 150)
GEOM = GridGeometry(transform=(1, 0, 0, 0, -1, 0), shape=SHAPE)
CASES: dict[str, tuple[str, tuple[float, float]]] = {
    "warp, no shift": ("warp", (0.0, 0.0)), "tilt, no shift": ("tilt", (0.0, 0.0)),
    "band of bias, no shift": ("band", (0.0, 0.0)), "no artefact, no shift": ("none", (0.0, 0.0)),
    "shift (1.4, -0.7) px": ("none", (1.4, -0.7)), "shift (0.3, 0.2) px": ("none", (0.3, 0.2)),
    "shift (0.3, 0.2) px + warp": ("warp", (0.3, 0.2)),
}


def _case(artefact: str, shift: tuple[float, float], seed: int) -> dict[str, Any]:
    from rasterio.transform import Affine

    tr = Affine(1.0, 0.0, 0.0, 0.0, -1.0, 0.0)
    rng = np.random.default_rng(seed)
    e, n = grid_xy(tr, SHAPE)
    art = {"none": 0.0 * e, "warp": 0.3 * np.sin(e / 40.0) * np.cos(n / 55.0), "tilt": 0.002 * e + 0.001 * n,
           "band": 0.25 * np.exp(-((n + 75.0) / 12.0) ** 2)}[artefact]
    ref = terrain(e, n) + rng.normal(0, 0.05, SHAPE)
    dem = terrain(*grid_xy(tr, SHAPE, *shift)) + art + rng.normal(0, 0.05, SHAPE)
    tex = np.asarray(cv2.GaussianBlur(rng.uniform(0, 255, SHAPE).astype(np.float32), (0, 0), 1.5), float)
    moved = shift_bilinear(tex, -shift[0], -shift[1])  # moved(c, r) = tex(c + x, r + y): the DEM's convention
    stable = np.ones(SHAPE, bool)
    out: dict[str, Any] = {}
    for name, z in (("before", None), ("after", 3.0)):
        res = coregister_dem(ref, dem, GEOM, stable, significance_z=z, orthos=(tex, moved))
        check = res.ortho_check
        ortho = (res.fit.x_px, res.fit.y_px) if (z is None or (check and check["agrees"])) else (0.0, 0.0)
        est = res.estimated or res.fit
        out[name] = {"estimated_px": [est.x_px, est.y_px], "sigma_px": [est.sigma_x_px, est.sigma_y_px],
                     "applied_px": [res.fit.x_px, res.fit.y_px], "ortho_moved_px": list(ortho),
                     "dem_error_px": math.hypot(res.fit.x_px - shift[0], res.fit.y_px - shift[1]),
                     "ortho_error_px": math.hypot(ortho[0] - shift[0], ortho[1] - shift[1]),
                     "decision": res.significance()["horizontal"] if z is not None else "applied (no test)",
                     "ortho_check": None if check is None or z is None else check["decision"]}
    return out


def main() -> int:
    """Run the cases and write the report."""
    results = {label: _case(a, s, seed=11 + k) for k, (label, (a, s)) in enumerate(CASES.items())}
    report = {"bench": "coreg_significance", "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "machine": {"platform": platform.platform(), "cpus": os.cpu_count()}, "results": results}
    (ROOT / "bench" / "reports" / "coreg_significance.json").write_text(json.dumps(report, indent=2) + "\n")
    lines = ["# Co-registration significance and the orthoimage check (issue #29.2)", "",
             f"{report['date_utc']}, {platform.platform()}; synthetic DEM pairs (module docstring); px = 1 m cells; "
             "before: the shift applied whatever, the orthoimage moved with it; after: applied only beyond 3 sigma, "
             "the orthoimage moved only when its own stable-ground shift agrees.", "",
             "| case | estimated px | sigma px | after: decision | ortho | DEM error px before / after "
             "| ortho error px before / after |", "|---|---|---|---|---|---|---|"]
    for label, r in results.items():
        b, a = r["before"], r["after"]
        lines.append(f"| {label} | ({a['estimated_px'][0]:+.3f}, {a['estimated_px'][1]:+.3f}) | "
                     f"({a['sigma_px'][0]:.3f}, {a['sigma_px'][1]:.3f}) | {a['decision']} | "
                     f"{a['ortho_check'] or 'not moved (no shift applied)'} | {b['dem_error_px']:.3f} / "
                     f"{a['dem_error_px']:.3f} | {b['ortho_error_px']:.3f} / {a['ortho_error_px']:.3f} |")
    (ROOT / "bench" / "reports" / "coreg_significance.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
