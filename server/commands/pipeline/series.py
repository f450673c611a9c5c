"""`slopewatch pipeline series`: velocity and acceleration with uncertainty of point series read from a CSV.

The same estimator as the server and `pipeline change` (server.pipeline.series.kinematics_at), so GNSS or
total-station prisms (seed 002 surveys the boxes' prisms) can be compared with the camera points. Reads
--in CSV with the columns time (ISO 8601 with a zone), point, east, north, up (metres: coordinates or
displacements) and optionally sigma (metres, each component), and writes into --out (staged, renamed when
complete):
  velocity.csv                 time, point, component (east, north, up), velocity_m_per_day,
                               velocity_sigma_m_per_day, acceleration_m_per_day2, acceleration_sigma_m_per_day2
                               (empty cells where there is no estimate; report.json says why)
  velocity.png                 velocity per point and component with the 95 % band
  series.{csv,json,png}        as `pipeline change` writes its series: displacement from each point's first
                               epoch (dx east, dy north, dz up), |dF|, weekly robust average, its kinematics
  report.json                  inputs, window, per point: epochs, gross errors, latest estimates, notes
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from shared.errors import SlopewatchError

if TYPE_CHECKING:
    from server.products.series_files import PointSeries

NAME = "series"
HELP = "velocity and acceleration with 1-sigma errors of point series from a CSV (GNSS, prisms, camera points)"
REPORT_FORMAT = "slopewatch-series-report"
REPORT_VERSION = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line arguments."""
    from server.pipeline.series import DEFAULT_WINDOW_DAYS

    parser.add_argument("--in", dest="in_csv", type=Path, required=True,
                        help="CSV: time, point, east, north, up (m)[, sigma (m)]")
    parser.add_argument("--out", type=Path, required=True, help="products folder (must not exist or be empty)")
    parser.add_argument("--window-days", type=float, default=DEFAULT_WINDOW_DAYS,
                        help=f"fit window (default {DEFAULT_WINDOW_DAYS:g} days)")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")


def run(args: argparse.Namespace) -> int:
    """Read, estimate per point and component, write the products."""
    from server.epoch.surface_folder import discard, jsonable, publish, staging_dir
    from shared.fsutil import atomic_write_text

    if not np.isfinite(args.window_days) or args.window_days <= 0:
        raise SlopewatchError(f"--window-days {args.window_days}: expected a positive number of days")
    if not args.in_csv.is_file():
        raise SlopewatchError(f"--in {args.in_csv}: no such file")
    from server.products.series_files import read_point_series_csv

    series = read_point_series_csv(args.in_csv)
    stage = staging_dir(args.out)
    try:
        report = write_products(stage, series, args.window_days)
        report["input"] = str(args.in_csv)
        atomic_write_text(stage / "report.json", json.dumps(jsonable(report), indent=2, allow_nan=False) + "\n")
        publish(stage, args.out)
    except BaseException:
        discard(stage)
        raise
    if args.json:
        from shared.clitools import print_json
        print_json(jsonable(report))
    else:
        n_rows = sum(p["epochs"] for p in report["points"].values())
        print(f"series: {len(report['points'])} point(s), {n_rows} epoch(s), {args.window_days:g}-day window; "
              f"wrote {args.out}")
    return 0


def write_products(stage: Path, series: list[PointSeries], window_days: float) -> dict[str, Any]:
    """velocity.csv/png and the series files for every point; returns the report."""
    from server.pipeline.series import estimate_kinematics, robust_moving_average
    from server.products.series_files import (
        COMPONENTS,
        write_series,
        write_series_png,
        write_velocity_csv,
        write_velocity_png,
    )

    t0 = min(p.times[0] for p in series)
    vel_rows: list[dict[str, Any]] = []
    series_rows: list[dict[str, Any]] = []
    plot_mag: dict[str, tuple[list[float], list[float], list[float]]] = {}
    plot_vel: dict[str, tuple[list[float], dict[str, tuple[list[float], list[float]]]]] = {}
    points: dict[str, Any] = {}
    for p in series:
        t = np.array([(x - t0).total_seconds() / 86400.0 for x in p.times])
        sigma = p.sigma_m if bool(np.all(np.isfinite(p.sigma_m))) else None  # the reader refuses a partial one
        first = np.array([p.enu_m[np.flatnonzero(np.isfinite(p.enu_m[:, k]))[0], k]
                          if np.isfinite(p.enu_m[:, k]).any() else np.nan for k in range(3)])
        disp = p.enu_m - first  # displacement from the point's first epoch: coordinates lose nothing here
        info: dict[str, Any] = {"epochs": len(t), "components": {}}
        comps: dict[str, tuple[list[float], list[float]]] = {}
        per_comp = []
        for k, comp in enumerate(COMPONENTS):
            kin = estimate_kinematics(t, disp[:, k], sigma, window_days)
            per_comp.append(kin)
            notes = sorted({n for n in kin.notes if n is not None})
            info["components"][comp] = {
                "gross_errors": int(kin.outlier.sum()), "estimated": int(np.isfinite(kin.velocity).sum()),
                "latest_velocity_m_per_day": kin.velocity[-1],
                "latest_velocity_sigma_m_per_day": kin.velocity_sigma[-1],
                "latest_acceleration_m_per_day2": kin.acceleration[-1],
                "latest_acceleration_sigma_m_per_day2": kin.acceleration_sigma[-1],
                "notes": notes[:20]}
            comps[comp] = (kin.velocity.tolist(), kin.velocity_sigma.tolist())
        for i, when in enumerate(p.times):  # time order, then east, north, up
            for comp, kin in zip(COMPONENTS, per_comp, strict=True):
                vel_rows.append({"time": when.isoformat().replace("+00:00", "Z"), "point": p.point, "component": comp,
                                 "velocity_m_per_day": kin.velocity[i],
                                 "velocity_sigma_m_per_day": kin.velocity_sigma[i],
                                 "acceleration_m_per_day2": kin.acceleration[i],
                                 "acceleration_sigma_m_per_day2": kin.acceleration_sigma[i]})
        mag = np.linalg.norm(disp, axis=1)
        ma = robust_moving_average(t, mag, window_days=7.0)  # seed 002: weekly, for display
        kin_m = estimate_kinematics(t, mag, sigma, window_days)
        for i, when in enumerate(p.times):
            series_rows.append({"time_utc": when.isoformat().replace("+00:00", "Z"), "point": p.point,
                                "dx_m": disp[i, 0], "dy_m": disp[i, 1], "dz_m": disp[i, 2], "magnitude_m": mag[i],
                                "sigma_m": p.sigma_m[i], "count": 1, "smoothed_m": ma.value[i],
                                "smoothed_sigma_m": ma.sigma[i],
                                "gross_error": bool(kin_m.outlier[i] or ma.rejected[i]),
                                "velocity_m_per_day": kin_m.velocity[i],
                                "velocity_sigma_m_per_day": kin_m.velocity_sigma[i],
                                "acceleration_m_per_day2": kin_m.acceleration[i],
                                "acceleration_sigma_m_per_day2": kin_m.acceleration_sigma[i]})
        plot_mag[p.point] = (t.tolist(), mag.tolist(), ma.value.tolist())
        plot_vel[p.point] = (t.tolist(), comps)
        points[p.point] = info
    write_velocity_csv(stage / "velocity.csv", vel_rows)
    write_velocity_png(stage / "velocity.png", plot_vel, "Velocity per component")
    write_series(stage, "series", series_rows, meta={"window_days": 7.0, "kinematics_window_days": window_days,
                                                     "origin": "displacement from each point's first epoch"})
    write_series_png(stage / "series.png", plot_mag, "Point series |dF|")
    return {"format": REPORT_FORMAT, "format_version": REPORT_VERSION, "window_days": window_days,
            "time_origin_utc": t0.isoformat().replace("+00:00", "Z"), "points": points}
