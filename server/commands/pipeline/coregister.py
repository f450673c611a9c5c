"""`slopewatch pipeline coregister`: align a DEM to a reference DEM (Nuth & Kääb 2011) and report the shift."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from server.commands.pipeline._exits import EXIT_OK, EXIT_UNCONVERGED
from shared.clitools import print_json
from shared.errors import SlopewatchError

NAME = "coregister"
HELP = "align DEM.tif to REFERENCE.tif (Nuth & Kääb slope/aspect); print the shift and REF-DEM statistics"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line arguments."""
    parser.add_argument("reference", type=Path, help="reference DEM (GeoTIFF)")
    parser.add_argument("dem", type=Path, help="DEM to align (GeoTIFF); the result stays on its grid")
    parser.add_argument("--out", type=Path, required=True, help="aligned DEM to write (GeoTIFF)")
    parser.add_argument("--stable", type=Path, default=None,
                        help="stable-ground mask (GeoTIFF, non-zero = stable), any grid")
    parser.add_argument("--max-iterations", type=int, default=30, help="Nuth & Kääb iterations at most")
    parser.add_argument("--tolerance-px", type=float, default=0.001,
                        help="stop when the shift increment is below this (pixels)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    """Read both DEMs, bring the reference onto the DEM grid, fit, write the aligned DEM, report; exit 4 (nothing
    written) when the fit did not converge."""
    from server.pipeline.coregister import CoregistrationError, coregister_dem
    from server.pipeline.nuth_kaab import NuthKaabParams
    from server.pipeline.resample import GridMismatchError, geometry_of, resample_onto
    from server.products.geotiff import read_geotiff, write_geotiff

    if args.out.resolve() in (args.reference.resolve(), args.dem.resolve()):
        raise SlopewatchError("--out must not overwrite an input")
    if args.max_iterations < 1 or not args.tolerance_px > 0:
        raise SlopewatchError("--max-iterations must be >= 1 and --tolerance-px > 0")
    ref = read_geotiff(args.reference)
    dem = read_geotiff(args.dem)
    for label, raster in (("reference", ref), ("DEM", dem)):
        if not np.isfinite(raster.array).any():
            raise SlopewatchError(f"{label} {args.reference if label == 'reference' else args.dem}: "
                                  "all cells are nodata")
    try:
        ref_on_dem = resample_onto(ref.array, ref.transform, ref.crs, dem.transform, dem.shape, dem.crs)
        stable = None
        if args.stable is not None:
            mask = read_geotiff(args.stable)
            flags = np.where(np.isfinite(mask.array), (mask.array != 0).astype(np.float64), np.nan)
            on_grid = resample_onto(flags, mask.transform, mask.crs, dem.transform, dem.shape, dem.crs,
                                    method="nearest")
            stable = np.isfinite(on_grid) & (on_grid > 0.5)
    except GridMismatchError as exc:
        raise SlopewatchError(f"{args.reference} / {args.dem}: {exc}") from exc
    geometry = geometry_of(dem.transform, dem.shape, dem.crs)
    params = NuthKaabParams(max_iterations=args.max_iterations, tolerance_px=args.tolerance_px)
    try:
        result = coregister_dem(ref_on_dem, dem.array, geometry, stable, params)
    except CoregistrationError as exc:
        raise SlopewatchError(f"cannot co-register {args.dem} to {args.reference}: {exc}") from exc
    report = result.report()
    if not result.fit.converged:
        # an unconverged fit can be off by kilometres: write nothing, say so, exit with its own code
        s, m = report["shift_px"], report["shift_m"]
        print(f"slopewatch pipeline coregister: not converged after {result.fit.iterations} iterations "
              f"(last shift x={s['x']:.3f} px y={s['y']:.3f} px, east {m['x']:.1f} m north {m['y']:.1f} m; "
              f"--tolerance-px {args.tolerance_px:g}); nothing written to {args.out}", file=sys.stderr)
        return EXIT_UNCONVERGED
    tags = {"source_dem": args.dem.name, "reference": args.reference.name,
            "coregistration": "nuth_kaab_2011",
            "shift_px": f"{result.fit.x_px:.6f},{result.fit.y_px:.6f}",
            "shift_m": ",".join(f"{v:.6f}" for v in result.shift_m)}
    write_geotiff(args.out, result.aligned, dem.transform, dem.crs, nodata=-9999.0, tags=tags)
    report.update({"reference": str(args.reference), "dem": str(args.dem), "out": str(args.out),
                   "grid": {"crs": dem.crs.to_string() if dem.crs else None, "shape": list(dem.shape),
                            "pixel_size_m": list(geometry.pixel_size_m()), "geographic": geometry.geographic},
                   "stable_mask": str(args.stable) if args.stable else None})
    if args.json:
        print_json(_finite(report))
    else:
        s, b, a = report["shift_px"], report["before"], report["after"]
        m = report["shift_m"]
        print(f"coregister: shift x={s['x']:.3f} px y={s['y']:.3f} px "
              f"(east {m['x']:.3f} m, north {m['y']:.3f} m, up {m['z']:.3f} m); NMAD {b['nmad']:.3f} -> "
              f"{a['nmad']:.3f} m; wrote {args.out}")
    return EXIT_OK


def _finite(obj: object) -> object:
    """Replace NaN/inf by None so the JSON stays standard."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj
