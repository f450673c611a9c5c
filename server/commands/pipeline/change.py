"""`slopewatch pipeline change`: compare an epoch's surface model with the reference and write the products.

A thin wrapper of server.epoch.change.compare_with_reference (what the server's change stage calls): reads
two surface folders as `slopewatch pipeline surface` writes them, finds their pictures and cameras, and
writes --out (staged beside it, renamed when complete) with the products server/epoch/change_products.py
lists (the slope-frame rasters, their map-view twins in the site's EPSG, vectors, virtual points, series)
and report.json. Exit 3 when the data refuses the comparison (no stable ground, no overlap).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from server.commands.pipeline._exits import EXIT_OK, call_service
from server.epoch.change import ChangeOptions, SurfaceSide, compare_with_reference, drop_weak_cells
from server.epoch.change_products import write_series
from server.epoch.folder import EpochPictures, load_epoch_site
from shared.config import load_config
from shared.config.site import SiteConfig
from shared.errors import SlopewatchError

NAME = "change"
HELP = "compare an epoch's surface model with the reference: difference, change mask, vectors, grids, series"
TRACK_KEYS = ("left", "right")
# kept under their former names for the tests and benches that call them
_drop_weak_cells = drop_weak_cells
_write_series = write_series

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line arguments."""
    parser.add_argument("--site", type=Path, required=True, help="site.toml (stable areas, virtual points)")
    parser.add_argument("--reference", type=Path, required=True, help="reference epoch surface folder")
    parser.add_argument("--epoch", type=Path, required=True, help="epoch surface folder to compare")
    parser.add_argument("--out", type=Path, required=True, help="products folder (must not exist or be empty)")
    parser.add_argument("--frame", choices=("slope", "map"), default="slope", help="grid to compare (default slope)")
    parser.add_argument("--stable", type=Path, default=None,
                        help="stable mask GeoTIFF on the grid (non-zero = stable) instead of the site polygons")
    parser.add_argument("--threshold-m", type=float, default=0.05, help="change threshold (default 0.05 m)")
    parser.add_argument("--k-sigma", type=float, default=2.0, help="threshold in stable-ground sigmas (default 2)")
    parser.add_argument("--min-cell-fraction", type=float, default=0.25,
                        help="leave out cells holding fewer points than this fraction of the median count "
                             "(hole edges, where gross errors gather; default 0.25, 0 keeps all)")
    parser.add_argument("--min-area-m2", type=float, default=4.0,
                        help="smallest changed region kept (default 4 m^2: one 2 x 2 m output cell)")
    parser.add_argument("--no-coregister", action="store_true", help="skip the stable-ground co-registration")
    parser.add_argument("--no-area-matcher", action="store_true", help="skip the seed 001 comparison matcher")
    parser.add_argument("--area-source", choices=("ortho", "shaded"), default="ortho",
                        help="what the seed 001 matcher correlates: orthoimages or shaded relief (default ortho)")
    parser.add_argument("--max-displacement-m", type=float, default=0.8,
                        help="largest move since the reference that the matchers search for (default 0.8 m)")
    parser.add_argument("--area-max-displacement-m", type=float, default=2.0,
                        help="search radius of the area matcher and the virtual points (default 2 m, or "
                             "--max-displacement-m when larger): NCC search is cheap and slides outrun 0.8 m")
    parser.add_argument("--point-radius-m", type=float, default=6.0,
                        help="virtual points: median of the chips within this distance (default 6 m)")
    parser.add_argument("--pictures", choices=("auto", "off"), default="auto",
                        help="virtual points tracked in the stereo pictures (auto: the pictures each surface folder's "
                             "report.json names; off: from the surface grids only)")
    parser.add_argument("--reference-pictures", type=Path, nargs=2, metavar=("LEFT", "RIGHT"), default=None,
                        help="the reference epoch's left and right pictures (instead of its report.json inputs)")
    parser.add_argument("--epoch-pictures", type=Path, nargs=2, metavar=("LEFT", "RIGHT"), default=None,
                        help="the epoch's left and right pictures (instead of its report.json inputs)")
    parser.add_argument("--epoch-site", type=Path, default=None,
                        help="site.toml whose cameras describe the epoch pictures (default: a site.toml beside "
                             "them, as the stabilise stage writes, else --site)")
    parser.add_argument("--previous", type=Path, nargs="*", default=[],
                        help="earlier change folders (same site): their virtual_points.json rows extend the series")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def options_from(args: argparse.Namespace) -> ChangeOptions:
    """The comparison options of the command line (checked by the service, naming the option)."""
    return ChangeOptions(frame=args.frame, stable_mask=args.stable, threshold_m=args.threshold_m,
                         k_sigma=args.k_sigma, min_cell_fraction=args.min_cell_fraction, min_area_m2=args.min_area_m2,
                         coregister=not args.no_coregister, area_matcher=not args.no_area_matcher,
                         area_source=args.area_source, max_displacement_m=args.max_displacement_m,
                         area_max_displacement_m=args.area_max_displacement_m, point_radius_m=args.point_radius_m,
                         track_in_pictures=args.pictures != "off")


def _side(folder: Path, given: list[Path] | None, site: SiteConfig) -> SurfaceSide:
    pics = _pictures_of(folder, given)
    pictures = None if pics is None else EpochPictures(dict(zip(TRACK_KEYS, pics, strict=True)))
    return SurfaceSide(folder, pictures, site)


def _epoch_site(args: argparse.Namespace, side: SurfaceSide, site: SiteConfig) -> SiteConfig:
    """--epoch-site, else a site.toml beside the epoch's pictures (as the stabilise stage writes), else --site."""
    path = args.epoch_site
    if path is None and side.pictures is not None:
        beside = Path(side.pictures.files["left"]).parent / "site.toml"
        path = beside if beside.is_file() else None
    return site if path is None else load_epoch_site(path, site, "--epoch-site ")


def run(args: argparse.Namespace) -> int:
    """compare_with_reference on the folders named; print the report."""
    options = options_from(args)
    options.check()
    site = load_config(args.site, SiteConfig)
    previous = _previous_rows(args.previous, site.site_id) if args.previous else None
    reference = _side(args.reference, args.reference_pictures, site)
    epoch = _side(args.epoch, args.epoch_pictures, site)
    epoch = SurfaceSide(epoch.surface_dir, epoch.pictures, _epoch_site(args, epoch, site))
    meta_path = args.epoch / "surface.json"
    try:
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    except (json.JSONDecodeError, UnicodeDecodeError):
        meta = {}  # compare_with_reference names what is wrong with it
    when, source = _epoch_time(args.epoch, meta if isinstance(meta, dict) else {})
    result = call_service(NAME, lambda: compare_with_reference(site, reference, epoch, args.out, options,
                                                               epoch_time_utc=when, time_source=source,
                                                               previous_rows=previous))
    if isinstance(result, int):
        return result
    report = result.report
    if args.json:
        from shared.clitools import print_json
        print_json(report)
    else:
        m = report["matchers"]["relaxation"]
        print(f"change: stable NMAD {report['stable_after']['nmad']:.3f} m, changed "
              f"{report['change_mask']['changed_area_m2']:.1f} m2, {m['vectors']} vectors "
              f"(median {m['median_magnitude_m']:.3f} m); wrote {args.out}")
    return EXIT_OK


def _previous_rows(folders: list[Path], site_id: str) -> list[dict[str, Any]]:
    """Series rows of earlier change folders; refuses another site's or a newer format."""
    from server.products.series_files import read_series_json

    rows: list[dict[str, Any]] = []
    for folder in folders:
        path = folder / "virtual_points.json"
        if not path.is_file():
            raise SlopewatchError(f"--previous {folder}: no virtual_points.json (not a change folder)")
        doc = read_series_json(path)
        if doc.get("meta", {}).get("site_id") != site_id:
            raise SlopewatchError(f"--previous {folder}: belongs to site {doc.get('meta', {}).get('site_id')!r}")
        rows += [r for r in doc["rows"] if isinstance(r, dict)]
    return rows


def _pictures_of(folder: Path, given: list[Path] | None) -> list[Path] | None:
    """The left and right pictures of a surface folder: given, else its report.json inputs (None if absent)."""
    if given is not None:
        for pic in given:
            if not pic.is_file():
                raise SlopewatchError(f"{pic}: no such picture")
        return list(given)
    try:
        inputs = json.loads((folder / "report.json").read_text())["inputs"]
        pics = [Path(inputs["left"]), Path(inputs["right"])]
    except (OSError, KeyError, TypeError, ValueError):
        return None
    return pics if all(p.is_file() for p in pics) else None


def _epoch_time(folder: Path, meta: dict[str, Any]) -> tuple[str | None, str]:
    """When the epoch was taken: surface.json, else the left picture's capture sidecar named in report.json."""
    for key in ("time_utc", "captured_at_utc"):
        if isinstance(meta.get(key), str):
            return meta[key], f"surface.json {key}"
    try:
        rep = json.loads((folder / "report.json").read_text())
        left = Path(rep["inputs"]["left"])
        for cand in (left, folder / left, Path.cwd() / left):
            side = cand.with_name(cand.name + ".json")
            if side.is_file():
                return str(json.loads(side.read_text())["captured_at_utc"]), f"sidecar {side.name}"
    except (OSError, KeyError, TypeError, ValueError):
        pass
    return None, "unknown (products dated by their creation time)"
