"""Virtual-point displacements of `slopewatch pipeline change` on a finished demo run, against twin truth.

Usage: python bench/change_demo_points.py DEMO_DIR (the folder `slopewatch demo` filled: twin/, server/products/).
Runs the change command for every non-reference epoch (the twin epoch each shows comes from the demo clock:
the stations' epoch_every_s / epoch_zero_utc and the epoch's time in the demo database) into a temporary
folder, with the epoch's stabilised site.toml as the processing queue passes it, compares each virtual point's
world displacement with the twin's exact field, and writes bench/reports/change_demo_points.{json,md}.
"""

from __future__ import annotations

import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _twin_epochs(demo: Path, n_epochs: int) -> dict[int, int]:
    """DB epoch id -> the twin epoch its pictures show, by the demo clock the stations ran (democlock.py)."""
    import sqlite3
    import tomllib
    from datetime import UTC, datetime

    from shared.twin.democlock import demo_epoch

    camera = tomllib.loads((demo / "stations" / "left" / "station.toml").read_text())["camera"]
    zero = camera["epoch_zero_utc"]
    with sqlite3.connect(demo / "server" / "slopewatch.db") as db:
        times = db.execute("SELECT id, t_utc FROM epochs").fetchall()
    return {int(i): demo_epoch(datetime.fromisoformat(t).replace(tzinfo=UTC), float(camera["epoch_every_s"]),
                               n_epochs, zero) for i, t in times}


def main(demo: Path) -> int:
    """Run, score, write the report."""
    from server.commands.pipeline import change
    from shared.config import load_config
    from shared.config.site import SiteConfig
    from shared.twin.api import load_twin_config
    from shared.twin.scene import scene_for

    scene = scene_for(load_twin_config(demo / "twin"))
    site = load_config(demo / "twin" / "site.toml", SiteConfig)
    products = demo / "server" / "products"
    epochs = sorted(p for p in products.glob("epoch-*") if (p / "surface" / "surface.json").is_file())
    shown = _twin_epochs(demo, scene.config.epochs)
    reference, later = epochs[0], epochs[1:]
    rows, runs = [], []
    lobe_xy = np.array([[v.x_m, v.y_m] for v in site.virtual_points if v.zone != "stable"])
    with tempfile.TemporaryDirectory() as tmp:
        for folder, mode in [(f, m) for f in later for m in ("auto", "off")]:
            db_epoch = int(folder.name.split("-")[1])
            twin_epoch = shown[db_epoch]
            out = Path(tmp) / f"{folder.name}-{mode}"
            import argparse
            parser = argparse.ArgumentParser()
            change.add_arguments(parser)
            argv = ["--site", str(demo / "twin" / "site.toml"), "--reference", str(reference / "surface"),
                    "--epoch", str(folder / "surface"), "--out", str(out), "--pictures", mode]
            if (folder / "stabilised" / "site.toml").exists():  # the epoch's box rotations, as the queue passes them
                argv += ["--epoch-site", str(folder / "stabilised" / "site.toml")]
            args = parser.parse_args(argv)
            t0 = time.perf_counter()
            change.run(args)
            runs.append(time.perf_counter() - t0)
            rep = json.loads((out / "report.json").read_text())
            disp = scene.displacement(twin_epoch)
            from server.products.vectors import read_vectors_csv

            area = read_vectors_csv(out / "vectors_area.csv")
            near = np.min(np.hypot(np.asarray(area["x1_m"])[:, None] - lobe_xy[:, 0],
                                   np.asarray(area["y1_m"])[:, None] - lobe_xy[:, 1]), axis=1) < 15.0
            area_lobe = {"vectors": len(near), "within_15m_of_lobe_points": int(near.sum()),
                         "median_magnitude_near_lobe_m": float(np.median(np.asarray(area["magnitude_m"])[near]))
                         if near.any() else None}
            for vp, got in zip(site.virtual_points, rep["virtual_points"], strict=True):
                xyz = np.array([[vp.x_m, vp.y_m, vp.z_m]])
                if disp is None:
                    true = np.zeros(3)
                else:
                    s = scene.frame.to_slope(xyz)
                    d = disp.sample(s[:, 0].astype(np.float32), s[:, 1].astype(np.float32))
                    true = np.asarray(scene.frame.vectors_to_world(np.asarray(d, np.float64)))[0]
                meas = np.array([np.nan if got[k] is None else got[k] for k in ("dx_m", "dy_m", "dz_m")])
                rows.append({"db_epoch": db_epoch, "twin_epoch": twin_epoch, "point": vp.id,
                             "source": rep["virtual_points_source"]["method"],
                             "measured_m": None if got["magnitude_m"] is None else float(got["magnitude_m"]),
                             "true_m": float(np.linalg.norm(true)),
                             "vector_error_m": None if not np.all(np.isfinite(meas)) else
                             float(np.linalg.norm(meas - true)), "count": got["count"],
                             "area_vectors": area_lobe})
    doc = {"machine": {"python": sys.version.split()[0], "platform": platform.platform(),
                       "processor": platform.processor()},
           "inputs": str(demo), "reference": reference.name, "seconds_per_epoch_median": float(np.median(runs)),
           "rows": rows}
    (ROOT / "bench" / "reports").mkdir(parents=True, exist_ok=True)
    (ROOT / "bench" / "reports" / "change_demo_points.json").write_text(json.dumps(doc, indent=2) + "\n")
    lines = ["# Virtual points of `pipeline change` on a demo run against twin truth", "",
             f"Inputs: {demo} (reference {reference.name}); median {doc['seconds_per_epoch_median']:.1f} s per "
             "epoch (one run each).", "",
             "picture_tracking = --pictures auto (default); grid_area_ncc = --pictures off (the grid fallback).", "",
             "| DB epoch | twin epoch | point | source | measured m | true m | vector error m | count |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        def f(v: object) -> str:
            return "-" if v is None else f"{v:.3f}"
        lines.append(f"| {r['db_epoch']} | {r['twin_epoch']} | {r['point']} | {r['source']} | {f(r['measured_m'])} | "
                     f"{f(r['true_m'])} | {f(r['vector_error_m'])} | {r['count']} |")
    lines += ["", "Area matcher (seed 001) over the area of interest, grid fallback runs:", "",
              "| DB epoch | vectors | within 15 m of lobe points | median magnitude there m |", "|---|---|---|---|"]
    seen = set()
    for r in rows:
        if r["source"] == "grid_area_ncc" and r["db_epoch"] not in seen:
            seen.add(r["db_epoch"])
            a = r["area_vectors"]
            lines.append(f"| {r['db_epoch']} | {a['vectors']} | {a['within_15m_of_lobe_points']} | "
                         f"{a['median_magnitude_near_lobe_m']:.3f} |")
    (ROOT / "bench" / "reports" / "change_demo_points.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/demo2")))
